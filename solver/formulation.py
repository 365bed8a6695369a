"""The EMPC ACOPF formulation (docs/formulation.md), as CasADi expressions.

``build_model(net, T, dt_h, owned)`` writes the problem for the buses in ``owned``: their
resources, their balance equations (the state equation for P, the Q balance), the limits of
the branch ends at them and copies of the voltage of every foreign bus they connect to. The
centralized problem owns every bus; an ALADIN area owns its own. One code path writes both,
so they cannot drift apart.

Decision variables, per interval k = 0..T-1 (all p.u. on base_mva, angles in rad):
``Vm, Va`` (local buses: owned, then copies), ``Pg, Qg`` (owned generators),
``Pvg`` (owned participants' virtual generation; ``Qvg = tan_phi * Pvg``), ``y`` (the
cost variables of the owned generators' piecewise-linear costs, $/h) and the bus energy
state ``x[k+1]`` of the owned buses; ``x[0] = x0`` is a parameter.

Constraints (paper eq. pbPm, pbQm, rlimits, flow limits):
  Pg + Pvg + Pgs - Pds - P(V) - (x[k+1] - x[k]) / dT = 0     (P state equation)
  Qg + Qvg       - Qds - Q(V)                      = 0        (Q balance)
  (Pg[k] - Pg[k-1]) / dT in [R_min, R_max]  (k = 0 against the last applied set-point)
  |S_end|^2 <= rate_a^2 at each owned branch end with a rating
  Va_f - Va_t in [angmin, angmax] where the case sets angle limits
  (y - slope_s X) / S >= intercept_s / S for each segment s of a piecewise-linear cost of
  X = Pg or Qg, with y = S u and u the variable (S = baseMVA x the cost's mean slope, so u
  moves like a dispatch in p.u.; see ``pwl_scales``)
  Va = the case's angle at every reference bus
Objective: sum_k sum_g c2 Pg^2 + c1[k] Pg + c0 (+ qc2 Qg^2 + qc1 Qg + qc0) + sum y
+ sum_dc A[k] Pvg^2 + B[k] Pvg + C[k] ($/h with P in MW), divided by ``cost_scale``.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp

from solver.inputs import EmpcInputs
from solver.network import Network, branch_admittances

INF = np.inf
# An area's copy of a neighbour's |V| is kept within the neighbour's limits widened by this
# (p.u.). Free copies let a small area "buy" power through impossible copy voltages: on
# case118 cut at random into [7, 111] buses, the 7-bus area's first local solve put a copy at
# 1.73 p.u. and ALADIN diverged (consensus 1.5 -> 306 in 7 iterations); bounded, 17 iterations.
COPY_VM_MARGIN_PU = 0.05


@dataclass(frozen=True)
class Layout:
    """Where each quantity sits in the decision vector y (index arrays)."""

    vm: np.ndarray  # (T, n_local)
    va: np.ndarray  # (T, n_local)
    pg: np.ndarray  # (T, n_gen_local)
    qg: np.ndarray  # (T, n_gen_local)
    pvg: np.ndarray  # (T, n_dc_local)
    cc: np.ndarray  # (T, n_pwl_local): piecewise-linear cost variables (u = y / S)
    x: np.ndarray  # (T, n_owned): x[k+1]
    n: int


@dataclass(frozen=True)
class ConstraintRows:
    """Where each constraint family sits in g."""

    p_balance: np.ndarray  # (T, n_owned)
    q_balance: np.ndarray  # (T, n_owned)
    ramp: np.ndarray  # (T, n_ramp_gens)
    flow: np.ndarray  # (T, n_limited_ends)
    angle: np.ndarray  # (T, n_angle_limited)
    pwl: np.ndarray  # (T, n_pwl_segments_local)
    n: int


@dataclass(frozen=True)
class EmpcModel:
    """The symbolic EMPC problem for a set of owned buses (all, or one area's)."""

    net: Network
    T: int
    dt_h: float
    cost_scale: float
    owned: np.ndarray  # global bus indices owned, in order
    local_buses: np.ndarray  # owned then copies (global indices)
    gens: np.ndarray  # global generator indices owned
    dcs: np.ndarray  # global participant indices owned
    ramp_gens: np.ndarray  # positions in ``gens`` with a finite ramp limit
    layout: Layout
    rows: ConstraintRows
    y: ca.SX
    p: ca.SX
    f: ca.SX
    g: ca.SX
    n_p: int
    flow_rate_pu: np.ndarray  # (n_limited_ends,) rating of each limited end
    angle_limits_rad: np.ndarray  # (n_angle_limited, 2)
    # Each owned piecewise-linear segment s (row u[term] - slope X >= lb, scaled by S):
    pwl_seg_term: np.ndarray  # (n_seg,) position of its term in layout.cc
    pwl_seg_x: np.ndarray  # (T, n_seg) index in y of its X (Pg or Qg, p.u.)
    pwl_seg_slope: np.ndarray  # (n_seg,) slope / S, per MW (Mvar)
    pwl_seg_lb: np.ndarray  # (n_seg,) intercept / S

    @property
    def copies(self) -> np.ndarray:
        return self.local_buses[self.owned.size :]

    # ------------------------------------------------------------------ numeric data

    def params(self, inp: EmpcInputs) -> np.ndarray:
        """The parameter vector p for these inputs (layout matches ``build_model``)."""
        pfix, qfix = bus_fixed_injections_pu(self.net, inp)
        c1 = generator_c1(self.net, inp)[:, self.gens]
        x0 = np.asarray(inp.x0_pu_h, float)[self.owned]
        pg_prev = np.nan_to_num(inp.pg_prev_mw[self.gens], nan=0.0) / self.net.base_mva
        parts = [
            pfix[:, self.owned].ravel(),
            qfix[:, self.owned].ravel(),
            c1.ravel(),
            inp.bid_a[:, self.dcs].ravel(),
            inp.bid_b[:, self.dcs].ravel(),
            inp.bid_c[:, self.dcs].ravel(),
            x0,
            pg_prev,
        ]
        return np.concatenate(parts)

    def bounds(self, inp: EmpcInputs) -> tuple[np.ndarray, np.ndarray]:
        """Variable bounds lbx, ubx (copies' |V| loosely: their owners bound them)."""
        net, lay, base = self.net, self.layout, self.net.base_mva
        lbx, ubx = np.full(lay.n, -INF), np.full(lay.n, INF)
        n_own = self.owned.size
        b = net.buses
        lbx[lay.vm[:, :n_own]] = b.vmin_pu[self.owned]
        ubx[lay.vm[:, :n_own]] = b.vmax_pu[self.owned]
        # Copies: their owners' |V| limits widened by COPY_VM_MARGIN_PU, so never binding at
        # consensus (where the owner's own limits hold), but no area can price power
        # through a copy voltage no bus can have.
        lbx[lay.vm[:, n_own:]] = np.maximum(b.vmin_pu[self.copies] - COPY_VM_MARGIN_PU, 0.0)
        ubx[lay.vm[:, n_own:]] = b.vmax_pu[self.copies] + COPY_VM_MARGIN_PU
        for ref, angle in zip(net.refs, np.deg2rad(net.ref_angles_deg()), strict=True):
            at = np.flatnonzero(self.owned == ref)
            if at.size:
                lbx[lay.va[:, at[0]]] = angle
                ubx[lay.va[:, at[0]]] = angle
        g = net.gens
        lbx[lay.pg] = g.pmin_mw[self.gens] / base
        ubx[lay.pg] = g.pmax_mw[self.gens] / base
        lbx[lay.qg] = g.qmin_mvar[self.gens] / base
        ubx[lay.qg] = g.qmax_mvar[self.gens] / base
        lbx[lay.pvg] = 0.0
        ubx[lay.pvg] = vg_max_mw(net, inp)[:, self.dcs] / base
        lbx[lay.x] = b.energy_min_pu_h[self.owned]
        ubx[lay.x] = b.energy_max_pu_h[self.owned]
        return lbx, ubx

    def g_bounds(self, inp: EmpcInputs) -> tuple[np.ndarray, np.ndarray]:
        rows, lbg, ubg = self.rows, np.zeros(self.rows.n), np.zeros(self.rows.n)
        g = self.net.gens
        rg = self.gens[self.ramp_gens]
        lbg[rows.ramp] = g.ramp_down_mw_per_h[rg] / self.net.base_mva
        ubg[rows.ramp] = g.ramp_up_mw_per_h[rg] / self.net.base_mva
        first = np.isnan(inp.pg_prev_mw[rg])  # no applied set-point yet: no k = 0 ramp
        lbg[rows.ramp[0, first]] = -INF
        ubg[rows.ramp[0, first]] = INF
        lbg[rows.flow] = -INF
        ubg[rows.flow] = self.flow_rate_pu**2
        lbg[rows.angle] = self.angle_limits_rad[:, 0]
        ubg[rows.angle] = self.angle_limits_rad[:, 1]
        lbg[rows.pwl] = self.pwl_seg_lb
        ubg[rows.pwl] = INF
        return lbg, ubg

    def flat_start(self, inp: EmpcInputs) -> np.ndarray:
        """A starting point: the case's voltages where it has them (a MATPOWER case's VM and
        VA, as MATPOWER's ``opf.start = 2``), else |V| = 1 and the reference angle, clipped
        to the limits; dispatch mid-range (as MATPOWER: 1 p.u. inside a one-sided limit, 0
        with none), each cost variable on its highest segment there."""
        lbx, ubx = self.bounds(inp)
        lay = self.layout
        y0 = np.zeros(lay.n)
        b = self.net.buses
        if b.vm_pu is not None and b.va_deg is not None:  # the case's own voltages
            y0[lay.vm] = b.vm_pu[self.local_buses]
            y0[lay.va] = np.deg2rad(b.va_deg[self.local_buses])
        else:
            y0[lay.vm] = 1.0
            y0[lay.va] = np.deg2rad(self.net.ref_angles_deg()[0])
        lo, hi = np.where(np.isfinite(lbx), lbx, -1e3), np.where(np.isfinite(ubx), ubx, 1e3)
        y0 = np.clip(y0, lo, hi)
        for idx in (lay.pg, lay.qg):
            a, b = lbx[idx], ubx[idx]
            with np.errstate(invalid="ignore"):
                y0[idx] = np.where(
                    np.isfinite(a) & np.isfinite(b), (a + b) / 2,
                    np.where(np.isfinite(a), a + 1, np.where(np.isfinite(b), b - 1, 0.0)),
                )
        y0[lay.x] = np.clip(0.0, lo[lay.x], hi[lay.x])
        if self.pwl_seg_term.size:
            lines = self.pwl_seg_slope * y0[self.pwl_seg_x] * self.net.base_mva + self.pwl_seg_lb
            top = np.full(lay.cc.shape, -INF)
            np.maximum.at(top.T, self.pwl_seg_term, lines.T)
            y0[lay.cc] = top
        return y0

    def shift(self, y: np.ndarray) -> np.ndarray:
        """Shift a solution one interval earlier (last interval repeated): the MPC warm start."""
        lay = self.layout
        return _shifted(y, (lay.vm, lay.va, lay.pg, lay.qg, lay.pvg, lay.cc, lay.x))

    def shift_rows(self, v: np.ndarray) -> np.ndarray:
        """The same shift of a vector over the constraint rows g (their multipliers)."""
        r = self.rows
        return _shifted(v, (r.p_balance, r.q_balance, r.ramp, r.flow, r.angle, r.pwl))


def _shifted(v: np.ndarray, groups: tuple[np.ndarray, ...]) -> np.ndarray:
    """v with each (T, ...) index group moved one interval earlier (the last one kept)."""
    out = v.copy()
    for idx in groups:
        if idx.size and idx.shape[0] > 1:
            out[idx[:-1]] = v[idx[1:]]
    return out


def pwl_scales(net: Network) -> np.ndarray:
    """S of each piecewise-linear cost term ($/h per unit of its variable): baseMVA x the mean
    |slope| of its segments (at least 1 $/MWh), so the variable is of the size of a p.u.
    dispatch and ALADIN's proximal term weighs it like one."""
    pwl = net.gens.pwl
    if pwl is None:
        return np.zeros(0)
    mean = np.bincount(pwl.term, np.abs(pwl.slope), pwl.n) / np.bincount(pwl.term, None, pwl.n)
    return net.base_mva * np.maximum(mean, 1.0)


def bus_fixed_injections_pu(net: Network, inp: EmpcInputs) -> tuple[np.ndarray, np.ndarray]:
    """(T, n) fixed P and Q injections per bus in p.u.: solar minus stochastic demand."""
    T, n, base = inp.T, net.n_bus, net.base_mva
    pfix, qfix = np.zeros((T, n)), np.zeros((T, n))
    np.add.at(pfix.T, net.loads.bus, -inp.load_p_mw.T)
    np.add.at(qfix.T, net.loads.bus, -inp.load_q_mvar.T)
    np.add.at(pfix.T, net.solar.bus, inp.solar_p_mw.T)
    return pfix / base, qfix / base


def generator_c1(net: Network, inp: EmpcInputs) -> np.ndarray:
    """(T, n_gen) linear cost: the wholesale price for price-following generators."""
    c1 = np.tile(net.gens.c1, (inp.T, 1))
    pf = net.gens.price_following
    c1[:, pf] = inp.price_usd_per_mwh[:, None]
    return c1


def generator_cost_usd_per_h(
    net: Network, c1: np.ndarray, pg_mw: np.ndarray, qg_mvar: np.ndarray
) -> float:
    """The generators' cost rate ($/h) at one interval's dispatch: polynomial P costs with
    the linear coefficients ``c1``, reactive power costs and piecewise-linear costs (the
    largest of each cost's lines, as its cost variable is at the optimum)."""
    g = net.gens
    cost = float(np.sum(g.c2 * pg_mw**2 + c1 * pg_mw + g.c0))
    if g.qc2 is not None:
        cost += float(np.sum(g.qc2 * qg_mvar**2 + g.qc1 * qg_mvar + g.qc0))
    if g.pwl is not None:
        pwl = g.pwl
        x = np.where(pwl.reactive[pwl.term], qg_mvar[pwl.gen[pwl.term]],
                     pg_mw[pwl.gen[pwl.term]])
        lines = pwl.slope * x + pwl.intercept
        best = np.full(pwl.n, -np.inf)
        np.maximum.at(best, pwl.term, lines)
        cost += float(np.sum(best))
    return cost


def vg_max_mw(net: Network, inp: EmpcInputs) -> np.ndarray:
    """(T, n_dc) P_VG_max: the offered MW where the inputs carry them, else a fraction of
    the participant's load forecast (paper: 20%)."""
    if inp.vg_max_mw is not None:
        return np.maximum(np.asarray(inp.vg_max_mw, float).reshape(inp.T, net.demand.n), 0.0)
    d = net.demand
    return np.maximum(inp.load_p_mw[:, d.load], 0.0) * d.vg_max_fraction


def _pick(v: ca.SX, idx: np.ndarray) -> ca.SX:
    """Elements idx of a column (an empty column for no indices)."""
    return v[idx.tolist()] if idx.size else ca.SX(0, 1)


def _col(a: np.ndarray) -> ca.DM:
    return ca.DM(np.asarray(a, dtype=float).reshape(-1, 1))


def _sparse_dm(m: sp.spmatrix) -> ca.DM:
    m = sp.csc_matrix(m)
    sparsity = ca.Sparsity(m.shape[0], m.shape[1], m.indptr.tolist(), m.indices.tolist())
    return ca.DM(sparsity, m.data.tolist())


def build_model(
    net: Network,
    T: int,
    dt_h: float,
    owned: np.ndarray | None = None,
    cost_scale: float = 1.0,
) -> EmpcModel:
    """Build the EMPC problem for ``owned`` buses (default: all, the centralized problem)."""
    n = net.n_bus
    owned = np.arange(n) if owned is None else np.asarray(owned, dtype=int)
    is_owned = np.zeros(n, bool)
    is_owned[owned] = True
    br = net.branches
    touch = np.flatnonzero(is_owned[br.f] | is_owned[br.t])
    far = np.r_[br.t[touch][is_owned[br.f[touch]]], br.f[touch][is_owned[br.t[touch]]]]
    copies = np.unique(far[~is_owned[far]])
    local = np.r_[owned, copies].astype(int)
    loc = -np.ones(n, dtype=int)
    loc[local] = np.arange(local.size)
    n_loc, n_own = local.size, owned.size

    gens = np.flatnonzero(is_owned[net.gens.bus])
    dcs = np.flatnonzero(is_owned[net.demand.bus])
    ng, nd = gens.size, dcs.size
    finite_ramp = np.isfinite(net.gens.ramp_up_mw_per_h[gens]) | np.isfinite(
        net.gens.ramp_down_mw_per_h[gens]
    )
    ramp_gens = np.flatnonzero(finite_ramp)
    # Piecewise-linear cost terms of the owned generators and their segments.
    pwl = net.gens.pwl
    if pwl is not None and pwl.n:
        pwl_terms = np.flatnonzero(is_owned[net.gens.bus[pwl.gen]])
        pwl_segments = np.flatnonzero(np.isin(pwl.term, pwl_terms))
    else:
        pwl_terms = pwl_segments = np.zeros(0, dtype=int)
    nc = pwl_terms.size

    # Decision vector layout: per interval [Vm, Va, Pg, Qg, Pvg], then x[1..T].
    per_k = 2 * n_loc + 2 * ng + nd + nc
    base_k = np.arange(T)[:, None] * per_k
    vm = base_k + np.arange(n_loc)
    va = base_k + n_loc + np.arange(n_loc)
    pg = base_k + 2 * n_loc + np.arange(ng)
    qg = base_k + 2 * n_loc + ng + np.arange(ng)
    pvg = base_k + 2 * n_loc + 2 * ng + np.arange(nd)
    x = T * per_k + np.arange(T)[:, None] * n_own + np.arange(n_own)
    cc = base_k + 2 * n_loc + 2 * ng + nd + np.arange(nc)
    layout = Layout(vm=vm, va=va, pg=pg, qg=qg, pvg=pvg, cc=cc, x=x, n=T * per_k + T * n_own)

    # Parameters: Pfix, Qfix (T x n_own), c1 (T x ng), bids A, B, C (T x nd), x0, pg_prev.
    n_p = 2 * T * n_own + T * ng + 3 * T * nd + n_own + ng
    y = ca.SX.sym("y", layout.n)
    p = ca.SX.sym("p", n_p)
    offs = np.cumsum([0, T * n_own, T * n_own, T * ng, T * nd, T * nd, T * nd, n_own, ng])

    def pblock(i: int, shape: tuple[int, int]) -> ca.SX:
        return ca.reshape(p[int(offs[i]) : int(offs[i + 1])], shape[1], shape[0]).T

    pfix, qfix = pblock(0, (T, n_own)), pblock(1, (T, n_own))
    c1, bid_a, bid_b, bid_c = (pblock(i, (T, m)) for i, m in ((2, ng), (3, nd), (4, nd), (5, nd)))
    x0 = p[int(offs[6]) : int(offs[7])]
    pg_prev = p[int(offs[7]) : int(offs[8])]

    # Branch ends at owned buses: (branch, side) with side 0 = from, 1 = to.
    yff, yft, ytf, ytt = branch_admittances(br)
    ends_from = touch[is_owned[br.f[touch]]]
    ends_to = touch[is_owned[br.t[touch]]]
    end_br = np.r_[ends_from, ends_to]
    end_side = np.r_[np.zeros(ends_from.size, int), np.ones(ends_to.size, int)]
    # End at bus a (far end b): S_a = Vm_a^2 conj(Yaa) + Vm_a Vm_b conj(Yab) e^{j(th_a - th_b)}
    y_self = np.where(end_side == 0, yff[end_br], ytt[end_br])
    y_mut = np.where(end_side == 0, yft[end_br], ytf[end_br])
    a_bus = np.where(end_side == 0, br.f[end_br], br.t[end_br])
    b_bus = np.where(end_side == 0, br.t[end_br], br.f[end_br])
    ia, ib = loc[a_bus], loc[b_bus]
    # Incidence: owned bus (position in owned) <- end.
    own_pos = -np.ones(n, dtype=int)
    own_pos[owned] = np.arange(n_own)
    inc = _sparse_dm(
        sp.csr_matrix(
            (np.ones(end_br.size), (own_pos[a_bus], np.arange(end_br.size))),
            shape=(n_own, end_br.size),
        )
    )
    gen_inc = _sparse_dm(
        sp.csr_matrix((np.ones(ng), (own_pos[net.gens.bus[gens]], np.arange(ng))), (n_own, ng))
    )
    dc_inc = _sparse_dm(
        sp.csr_matrix((np.ones(nd), (own_pos[net.demand.bus[dcs]], np.arange(nd))), (n_own, nd))
    )
    tan_phi = net.demand.tan_phi[dcs]
    gsh = net.buses.gs_mw[owned] / net.base_mva
    bsh = net.buses.bs_mvar[owned] / net.base_mva
    rate = br.rate_a_mva[end_br] / net.base_mva
    limited = np.flatnonzero(rate > 0)
    ang_br = touch[is_owned[br.f[touch]]]  # the area owning the from bus imposes it
    ang_lim = (br.angmin_deg[ang_br] > -360) | (br.angmax_deg[ang_br] < 360)
    ang_br = ang_br[ang_lim]
    angle_limits = np.deg2rad(np.c_[br.angmin_deg[ang_br], br.angmax_deg[ang_br]])

    base = net.base_mva
    ys_re, ys_im = _col(y_self.real), _col(y_self.imag)
    ym_re, ym_im = _col(y_mut.real), _col(y_mut.imag)
    gsh, bsh, tan_phi = _col(gsh), _col(bsh), _col(tan_phi)
    c2, c0 = _col(net.gens.c2[gens]), _col(net.gens.c0[gens])
    g_all = net.gens
    q_cost = g_all.qc2 is not None and bool(
        np.any(g_all.qc2[gens] != 0) or np.any(g_all.qc1[gens] != 0)
        or np.any(g_all.qc0[gens] != 0)
    )
    if q_cost:
        qc2, qc1, qc0 = (_col(a[gens]) for a in (g_all.qc2, g_all.qc1, g_all.qc0))
    # segment j: u[term] - slope_j / S X_j >= intercept_j / S, X_j its generator's Pg or Qg
    seg_term, seg_slope, seg_lb = np.zeros(0, dtype=int), np.zeros(0), np.zeros(0)
    seg_x = np.zeros((T, 0), dtype=int)
    if nc:
        term_pos = -np.ones(pwl.n, dtype=int)
        term_pos[pwl_terms] = np.arange(nc)
        seg_term = term_pos[pwl.term[pwl_segments]]
        seg_gen = np.searchsorted(gens, pwl.gen[pwl.term[pwl_segments]])
        seg_x = np.where(pwl.reactive[pwl.term[pwl_segments]], qg[:, seg_gen], pg[:, seg_gen])
        term_scale = pwl_scales(net)[pwl_terms]
        seg_slope = pwl.slope[pwl_segments] / term_scale[seg_term]
        seg_lb = pwl.intercept[pwl_segments] / term_scale[seg_term]
        slope, cc_scale = _col(seg_slope), _col(term_scale)
    cost = 0
    p_bal, q_bal, ramp, flow, angle, pwl_rows = [], [], [], [], [], []
    for k in range(T):
        vmk, vak = y[vm[k].tolist()], y[va[k].tolist()]
        pgk, qgk, pvgk = y[pg[k].tolist()], y[qg[k].tolist()], y[pvg[k].tolist()]
        vma, vmb = vmk[ia.tolist()], vmk[ib.tolist()]
        dth = vak[ia.tolist()] - vak[ib.tolist()]
        vv = vma * vmb
        p_end = vma**2 * ys_re + vv * (ym_re * ca.cos(dth) + ym_im * ca.sin(dth))
        q_end = -(vma**2) * ys_im + vv * (ym_re * ca.sin(dth) - ym_im * ca.cos(dth))
        vm_own = vmk[:n_own]
        p_calc = ca.mtimes(inc, p_end) + gsh * vm_own**2
        q_calc = ca.mtimes(inc, q_end) - bsh * vm_own**2
        x_next = y[x[k].tolist()]
        x_prev = x0 if k == 0 else y[x[k - 1].tolist()]
        p_inj = ca.mtimes(gen_inc, pgk) + ca.mtimes(dc_inc, pvgk) + pfix[k, :].T
        q_inj = ca.mtimes(gen_inc, qgk) + ca.mtimes(dc_inc, tan_phi * pvgk) + qfix[k, :].T
        p_bal.append(p_inj - p_calc - (x_next - x_prev) / dt_h)
        q_bal.append(q_inj - q_calc)
        prev = pg_prev if k == 0 else y[pg[k - 1].tolist()]
        ramp.append((_pick(pgk, ramp_gens) - _pick(prev, ramp_gens)) / dt_h)
        flow.append(_pick(p_end, limited) ** 2 + _pick(q_end, limited) ** 2)
        angle.append(_pick(vak, loc[br.f[ang_br]]) - _pick(vak, loc[br.t[ang_br]]))
        pg_mw, pvg_mw = pgk * base, pvgk * base
        cost += ca.sum1(c2 * pg_mw**2 + c1[k, :].T * pg_mw + c0)
        if q_cost:
            qg_mvar = qgk * base
            cost += ca.sum1(qc2 * qg_mvar**2 + qc1 * qg_mvar + qc0)
        if nc:
            cck = y[cc[k].tolist()]
            x_seg = y[seg_x[k].tolist()] * base
            pwl_rows.append(cck[seg_term.tolist()] - slope * x_seg)
            cost += ca.sum1(cc_scale * cck)
        else:
            pwl_rows.append(ca.SX(0, 1))
        cost += ca.sum1(bid_a[k, :].T * pvg_mw**2 + bid_b[k, :].T * pvg_mw + bid_c[k, :].T)

    families = [p_bal, q_bal, ramp, flow, angle, pwl_rows]
    sizes = [n_own, n_own, ramp_gens.size, limited.size, ang_br.size, pwl_segments.size]
    # g ordered family-major: all P balances (k = 0..T-1), then all Q balances, ...
    g = ca.densify(ca.vertcat(*[e for fam in families for e in fam]))
    starts = np.cumsum([0] + [T * s for s in sizes])
    idx = [starts[i] + np.arange(T * s).reshape(T, s) for i, s in enumerate(sizes)]
    rows = ConstraintRows(
        p_balance=idx[0], q_balance=idx[1], ramp=idx[2], flow=idx[3], angle=idx[4],
        pwl=idx[5],
        n=int(starts[-1]),
    )
    return EmpcModel(
        net=net,
        T=T,
        dt_h=dt_h,
        cost_scale=cost_scale,
        owned=owned,
        local_buses=local,
        gens=gens,
        dcs=dcs,
        ramp_gens=ramp_gens,
        layout=layout,
        rows=rows,
        y=y,
        p=p,
        f=cost / cost_scale,
        g=g,
        n_p=n_p,
        flow_rate_pu=rate[limited],
        angle_limits_rad=angle_limits,
        pwl_seg_term=seg_term,
        pwl_seg_x=seg_x,
        pwl_seg_slope=np.asarray(seg_slope, dtype=float),
        pwl_seg_lb=np.asarray(seg_lb, dtype=float),
    )
