"""AC power flow: Newton-Raphson in polar coordinates (MATPOWER's ``newtonpf``).

Pure functions over plain data. ``newton_power_flow`` works in p.u. on a bus admittance
matrix; ``solve_power_flow`` wraps it for a :class:`~solver.network.Network` (MW / Mvar, p.u.
voltages, degrees). Bus shunts are part of Ybus, so injections are generation minus load.
Non-convergence (iteration limit, singular Jacobian, NaN) is reported, never raised.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from solver.network import Network, make_ybus


@dataclass(frozen=True)
class PowerFlowResult:
    converged: bool
    iterations: int
    max_mismatch_pu: float  # inf-norm of the final P/Q mismatch (p.u.)
    vm_pu: np.ndarray  # (n,) voltage magnitudes (p.u.)
    va_deg: np.ndarray  # (n,) voltage angles (degrees)
    p_inj_mw: np.ndarray  # (n,) net P injection computed from V (MW), incl. slack and PV buses
    q_inj_mvar: np.ndarray  # (n,) net Q injection computed from V (Mvar)


def _ds_dv(ybus: sp.csr_matrix, v: np.ndarray) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """dS/dVm and dS/dVa (sparse complex, p.u.) of S = V conj(Ybus V), MATPOWER's dSbus_dV."""
    ibus = ybus @ v
    diag_v, diag_i = sp.diags(v), sp.diags(ibus)
    diag_vn = sp.diags(v / np.abs(v))
    ds_dvm = diag_v @ (ybus @ diag_vn).conj() + diag_i.conj() @ diag_vn
    ds_dva = 1j * diag_v @ (diag_i - ybus @ diag_v).conj()
    return sp.csr_matrix(ds_dvm), sp.csr_matrix(ds_dva)


def newton_power_flow(
    ybus: sp.csr_matrix,
    s_spec_pu: np.ndarray,
    v0: np.ndarray,
    ref: int | np.ndarray,
    pv: np.ndarray,
    tol: float = 1e-10,
    max_iter: int = 30,
) -> tuple[np.ndarray, bool, int, float]:
    """Solve V conj(Ybus V) = S_spec at PQ buses (P, Q) and PV buses (P); all in p.u.

    ``s_spec_pu`` is the complex net injection (gen - load, p.u.), ignored at ``ref`` and for Q
    at ``pv`` buses; ``v0`` is the complex start, whose magnitude at ``ref`` and ``pv`` buses and
    angle at ``ref`` are held. Returns (V, converged, iterations, inf-norm of the P/Q mismatch
    in p.u.); on failure V is the last finite iterate.
    """
    ybus = sp.csr_matrix(ybus)
    n = ybus.shape[0]
    pv = np.asarray(pv, dtype=int).ravel()
    if np.isin(pv, ref).any():
        raise ValueError("a reference bus cannot be a PV bus")
    is_pq = np.ones(n, dtype=bool)
    is_pq[pv], is_pq[ref] = False, False
    pq = np.flatnonzero(is_pq)
    pvpq = np.r_[pv, pq]
    s_spec = np.asarray(s_spec_pu, dtype=complex)
    v = np.asarray(v0, dtype=complex).copy()

    def mismatch(v: np.ndarray) -> tuple[np.ndarray, float]:
        mis = v * np.conj(ybus @ v) - s_spec
        f = np.r_[mis[pvpq].real, mis[pq].imag]
        norm = float(np.max(np.abs(f))) if f.size else 0.0
        return f, (norm if np.isfinite(norm) else np.inf)

    f, norm = mismatch(v)
    it = 0
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")  # MatrixRankWarning: a singular J gives NaN, seen below
        while norm > tol and it < max_iter:
            ds_dvm, ds_dva = _ds_dv(ybus, v)
            jac = sp.bmat(
                [
                    [ds_dva[pvpq][:, pvpq].real, ds_dvm[pvpq][:, pq].real],
                    [ds_dva[pq][:, pvpq].imag, ds_dvm[pq][:, pq].imag],
                ],
                format="csc",
            )
            try:
                dx = np.atleast_1d(spsolve(jac, -f))
            except (RuntimeError, ValueError, ArithmeticError):
                break
            va, vm = np.angle(v), np.abs(v)
            va[pvpq] += dx[: pvpq.size]
            vm[pq] += dx[pvpq.size :]
            v_new = vm * np.exp(1j * va)
            f_new, norm_new = mismatch(v_new)
            if not (np.all(np.isfinite(v_new)) and np.isfinite(norm_new)):
                break
            v, f, norm, it = v_new, f_new, norm_new, it + 1
    # Converged at ``tol``, or where rounding stops Newton short of it: the mismatch cannot
    # fall below about eps x the largest admittance (feeders with 1e-4 p.u. lines: ~1e-10).
    floor = 100 * np.finfo(float).eps * (abs(ybus).max() if ybus.nnz else 0.0)
    return v, bool(norm <= max(tol, floor)), it, norm


def solve_power_flow(
    net: Network,
    p_inj_mw: np.ndarray,
    q_inj_mvar: np.ndarray,
    vm_set_pu: np.ndarray,
    pv: np.ndarray,
    va_start_deg: np.ndarray | None = None,
    tol: float = 1e-10,
    max_iter: int = 30,
) -> PowerFlowResult:
    """AC power flow of ``net`` with net injections P (MW, at non-ref buses) and Q (Mvar, at PQ
    buses), |V| set-points (p.u.) at the ref and ``pv`` buses (the start elsewhere), and a start
    angle in degrees (flat if None; its ref entry is the reference angle). ``tol`` is in p.u."""
    n = net.n_bus
    ybus, _, _ = make_ybus(net)
    s_spec = (np.asarray(p_inj_mw, float) + 1j * np.asarray(q_inj_mvar, float)) / net.base_mva
    va0 = np.zeros(n) if va_start_deg is None else np.asarray(va_start_deg, dtype=float)
    v0 = np.asarray(vm_set_pu, dtype=float) * np.exp(1j * np.deg2rad(va0))
    v, converged, it, norm = newton_power_flow(ybus, s_spec, v0, net.refs, pv, tol, max_iter)
    with np.errstate(all="ignore"):
        s = v * np.conj(ybus @ v) * net.base_mva
    return PowerFlowResult(
        converged=converged,
        iterations=it,
        max_mismatch_pu=norm,
        vm_pu=np.abs(v),
        va_deg=np.rad2deg(np.angle(v)),
        p_inj_mw=s.real,
        q_inj_mvar=s.imag,
    )
