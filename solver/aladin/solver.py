"""ALADIN: the EMPC ACOPF distributed over control areas (formulation note, ALADIN section).

Each area agent solves its local NLP; the coordinator solves the coordination QP and
updates the primal guesses z and the consensus multipliers lambda. What made it converge
on lebanon13 and the meshed MATPOWER cases (``docs/aladin.md`` and this
project's measurements): the objective scaled to O(1) marginal costs; Hessians made
positive definite per area only while the consensus violation is large; the limits
(bounds, branch and angle limits) decided by the QP's own active set rather than by the
local steps, with exact bounds in the local NLPs (no IPOPT bound relaxation); and prices
taken from the coordinator's multipliers of the P state equations.
"""

from __future__ import annotations

import copy
import logging
import time
import warnings
from dataclasses import dataclass, field, replace
from types import SimpleNamespace
from typing import Any, NamedTuple

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from solver import condense
from solver.agents import AgentSpec, LocalStep, make_executor
from solver.centralized import IpoptSettings
from solver.formulation import EmpcModel, build_model
from solver.inputs import EmpcInputs
from solver.network import CaseError, Network
from solver.results import EmpcResult, assemble

log = logging.getLogger("dempc.aladin")


@dataclass(frozen=True)
class AladinSettings:
    """The paper's schedule as defaults: rho 1e2 -> 1e5 (x1.5), mu 1e3 (x2) -> 1e8, full
    steps. mu, the coordination QP's penalty on its consensus slack, goes past the paper's
    1e5: across a short low-impedance tie line (MATPOWER's case69 and case141 cut into 3-4
    graph areas) a consensus gap of 1e-5 in |V| is megawatts of flow, and at mu = 1e5 the QP
    keeps the gap in its slack instead of closing it (consensus stalled at 4.5e-5)."""

    rho0: float = 1e2
    rho_max: float = 1e5
    rho_factor: float = 1.5
    mu0: float = 1e3
    mu_max: float = 1e8
    mu_factor: float = 2.0
    # Both penalties weighted per consensus row by its tie lines' series admittance y
    # (``Partition.cons_admittance``, p.u., clipped to 1..ADMITTANCE_CAP): the QP's slack
    # penalty mu y, the local proximal term rho y^0.5 on the row's two variables. Across a
    # short tie line (y = 400-800 p.u. on the 100-bus feeder) a gap of 5e-3 rad is 3 p.u.
    # of flow; with unit weights the QP left it in its slack and an area exported it at the
    # wholesale price (the local objectives' sum at -52 % of the optimum for 6 iterations).
    # Measured (ALADIN iterations, unit -> these weights): lebanon13 T = 5 13 -> 8, the
    # 100-bus feeder 18 -> 9, case69 21 -> 11, case118 4 areas 18 -> 13; case300's 20
    # random partitions 18 / 24 / 37 -> 15 / 20 / 26. A slack power of 1.5 took 1-3 fewer
    # iterations on the feeders but diverged on a case118 partition into 14 areas (ties of
    # 3-77 p.u.), as 1.25 did. Larger prox powers made local NLPs fail (IPOPT's search
    # direction too small at rho y = 1e7), a slack power of 2 made the QP's working set swing.
    slack_admittance_power: float = 1.0
    prox_admittance_power: float = 0.5
    eps: float = 1e-6  # stop: consensus violation (max abs, p.u./rad) <= eps ...
    # ... and the dual residual rho ||y - z||_inf <= dual_eps (scaled cost units). With rho at
    # 1e5, eps = 1e-6 would ask ||y - z|| <= 1e-11, below the local NLPs' accuracy.
    dual_eps: float = 1e-6
    step_eps: float = 1e-7  # ... or the QP step ||dy||_inf <= step_eps
    # The dual residual alone can be small while the coordinator still moves (the local
    # steps agree with z, but z is not yet the coupled problem's KKT point): it counts only
    # with the QP step also <= step_accept. That was 1e-6 until case69 in 2 graph areas
    # stopped at a step of 9.8e-7 with its objective 2.4e-6 off (a step of 1e-6 p.u. is
    # 5e-4 $/h there, against 80 $/h); at 1e-7, the step_eps test's own level, the dual
    # residual adds nothing, and the run takes one more iteration (gap 1.3e-10).
    step_accept: float = 1e-7
    # ... or a plateau: consensus <= eps over the last ``plateau`` iterations with the
    # objective within ``plateau_rel`` (relative) over them. case1354pegase in 8 graph
    # areas reached consensus 1e-7 and a gap of 6e-10 to the centralized solve by iteration
    # 21, then stayed there (consensus 4e-8 - 9e-8, the objective the same to 8 digits) with
    # rho (y - z) at 0.1 and the QP step above 1e-7: the local solves' accuracy.
    plateau: int = 5
    plateau_rel: float = 1e-8
    # ... or the coordination QP's model of the objective, |grad' dy + 1/2 dy' H dy| with
    # the areas' exact Hessians, changing by at most model_eps (relative) along its step:
    # consistent local solutions that the coupled problem's model cannot improve. On a
    # nearly flat optimal face neither the QP step nor the dual residual goes to 0:
    # case1354pegase in 8 graph areas traded 0.2 p.u. of reactive power between two
    # generators of equal linear cost every other iteration from iteration 20 on (the
    # model's change 2e-8 relative) and stopped on the plateau rule at 40; with this test
    # at 24, gap 1.8e-8. The lebanon13 day: 3.8 iterations a step instead of 4.0, the same
    # cost deviation (3.5e-8). None: off (the condensed and interior coordinators' steps
    # do not bring the Hessians here, so it is off for them).
    model_eps: float | None = 1e-8
    # ... and the dual-residual and step tests above count only where that model changes
    # by at most model_accept (relative; None: always). With the exact QP from consensus
    # 1e-3, the lebanon13 day's first step stopped on the step test at iteration 6 (step
    # 8.8e-8 p.u.) with the model's change at 1.1e-7 and a cost deviation of 1.07e-7.
    model_accept: float | None = 1e-7
    # Inexact local solves: while the consensus violation is above loose_above (and at a
    # warm MPC step's first iteration), the areas' warm IPOPT solves stop at tol loose_tol
    # instead of the ipopt settings' 1e-10; such an iteration's QP is the convexified one
    # (its rows near their limits are known only to loose_tol: case300 in 8 areas ran the
    # exact QP's primal active-set method 500 rounds unsettled from such a guess), and no
    # stopping test counts on it. Measured on the lebanon13 day (96 steps): IPOPT
    # iterations per local solve 8.6 -> 7.5, the same 3.8 ALADIN iterations a step and
    # cost deviation (3.5e-8); case300 in 8 areas (T = 1) 19 iterations either way. With
    # loose_above 1e-5 / 1e-4: 6.7 / 7.0 IPOPT iterations, but 4.1 / 4.0 ALADIN iterations
    # a step, and 24 / 21 on case300. None: every solve to the ipopt settings' tol.
    loose_tol: float | None = 1e-5
    loose_above: float = 1e-3
    max_iter: int = 50
    alpha: tuple[float, float, float] = (1.0, 1.0, 1.0)  # a1 (y - z), a2 dy, a3 lambda
    # Step-size rule: "full" (the paper's full steps, alpha as given); "damped": when the
    # consensus violation grows, the next QP step and lambda step are halved (down to
    # step_min), and each iteration that improves it doubles them back to alpha; "auto":
    # full steps until the consensus violation exceeds both the first iteration's and
    # loose_above (ALADIN going away from consensus), damped from there on. case2869pegase
    # on a random partition into 13 areas (``benchmarks/partitions.py``'s seed 11, areas
    # of 3-736 buses, T = 1) diverged with full steps (consensus 0.15 at iteration 1,
    # 3.4 at 12, a local NLP failed at 14); damped from iteration 3 on, it takes 23
    # iterations (gap 8.6e-10; 26 since the areas' cold solves are monotone, 33 since
    # ``_held_or_piqp``). No other measured run's consensus comes back above its first
    # iteration's, so their iterates are the full steps'.
    step_rule: str = "auto"
    step_min: float = 1 / 16
    cost_scale: float | None = None  # None: per solve, baseMVA x mean marginal cost
    # The areas' Hessians convexified (``convexify``) while the consensus violation is above
    # flip_until (and at loose iterations); below it the QP has the exact Hessians. While
    # flipped, the QP is a poor model: case1354pegase in 8 graph areas crept from a gap of
    # 1.3e-3 to 5.4e-4 over iterations 3-13 at flip_until 1e-5, and the first exact QP
    # reached the optimum in two iterations. At 1e-3 (1e-5 until 2026-12-18), iterations
    # (T = 1 unless said): case1354pegase 22 -> 14; lebanon13 at its peak, T = 5, 8 -> 7;
    # case69 T = 5 11 -> 10; the 300-bus feeder T = 5 17 -> 13, the 1,000-bus 16 -> 12;
    # case118 in 4 areas 13 -> 12; case300 in 8 19 either way (T = 1 and 5); case300's 20
    # random partitions 15 / 20 / 26 -> 14 / 19 / 25, case118's 12 / 14 / 20 -> 10 / 12 / 15;
    # case2869pegase in 16 areas 32 -> 34 (1e-4: 43; it swings along a flat face, below).
    flip_until: float = 1e-3
    # The exact QP's step with a second-order correction (Nocedal & Wright, sec. 18.3): its
    # working set solved again with the rows linearized at y + dy instead of y (the areas'
    # constraint values there: one more call of the areas and one more KKT solve), so that
    # z = y + dy meets the areas' constraints to second order. Without it, a step along a
    # curved limit (the power balances, a line's |S|) left z off the areas' feasible sets,
    # and the local solves moved their uncoupled variables to get back (P of a generator
    # by 2e-2 p.u. under a reactive step of 0.4), which broke consensus: case2869pegase in
    # 16 graph areas swung between consensus 1e-7 and 1e-3 every other iteration from its
    # 18th to its 34th. On case118 in 4 areas the balances' residual at z fell from 8.7e-2
    # to 4.2e-3 at the first exact QP and from 4.4e-4 to 8.8e-7 at the next. Iterations
    # (T = 1 unless said), without -> with: case2869pegase 34 -> 22, case1354pegase 14 ->
    # 12, case300 in 8 areas 19 -> 15 (T = 1 and 5), case118 in 4 12 -> 10, the 300-bus
    # feeder (T = 5) 13 -> 11; lebanon13 at its peak, case69, case141 and the 100-bus
    # feeder unchanged; the lebanon13 day 3.78 -> 3.20 a step. Only on the exact QP's own
    # step (not on a convexified one, nor with the condensed and interior coordinators).
    second_order: bool = True
    hess_floor: float = 1e-4
    active_tol: float = 1e-6
    # Active-set changes in one coordination QP. case2869pegase's first exact QP at T = 5
    # (16 graph areas, ALADIN's iteration 12) settles in 826 rounds from PIQP's point of
    # its flipped copy, one blocking row a round along directions of nearly no curvature
    # (generators trading power, 8 p.u. in its step): 85 s with the bordered KKT solves.
    # At 500 it was stopped unsettled, and the proximal and convexified steps that took
    # its place left the objective 5.3e-4 off the optimum at consensus 3.9e-8.
    qp_max_rounds: int = 2000
    qp_guess_rounds: int = 4  # primal-dual active-set rounds tried first
    # "full": the coordination QP assembled and solved whole here, its limits by active
    # sets; "interior": each area condenses its block onto its consensus rows (in
    # parallel, ``solver.condense``), the coordinator solves the coupled system of those
    # rows only, by a primal-dual interior-point method; "condensed": the same condensing
    # with the active-set working set found by primal-dual rounds (the full QP if they do
    # not settle); "auto": "full" below ``interior_from`` variables, "interior" above.
    # Measured at T = 5 since the full QP's KKT solve eliminates the working bounds: the
    # 300-bus feeder (5,165 variables) 19 iterations and 46 s full, about 300 s interior;
    # case300 in 8 areas (5,880) 21 and 38 s full, interior not done in 50 minutes; the
    # 1,000-bus feeder (17,205) about 20 s an iteration full, 84 s interior. (Before the
    # elimination, the full QP had not finished its first QP there in 25 minutes, and the
    # threshold was 5,000.) case1354pegase at T = 5 in 8 areas (24,410 variables), since
    # the PIQP forms and the active-set changes of 2026-12-18: full, 24 iterations and
    # 663 s (beside another benchmark), gap 1.8e-8; interior, 40 s an interior-point
    # iteration at step lengths of 1e-3 in its first QP, stopped after 3 (the threshold
    # was 20,000 until then). The interior coordinator has not finished a case above
    # 5,000 variables quicker than the full one.
    coordinator: str = "auto"
    interior_from: int = 200000
    condensed_rounds: int = 30
    # How the coordinators make the areas' Hessians positive definite while consensus is
    # above flip_until: "flip" (eigenvalues mirrored: exact, but each block of the sparsity
    # graph becomes dense), "dominant" (each row's diagonal raised to make it diagonally
    # dominant: sparse, only the rows that need it move) or "shift" (each block shifted by
    # its smallest eigenvalue, sparse). With the admittance weights, "shift" made ALADIN
    # diverge on case118 (4 areas, T = 1; "flip": 13 iterations, "dominant": 15) and took 10
    # iterations and 45 s on the 100-bus feeder at T = 5 ("flip": 7 and 26 s). On case300 at
    # T = 5 in 2 areas (blocks of up to 498 variables), the full QP: "dominant" 23
    # iterations and 115 s, "flip" 20 and 621 s (the interior-point coordinator, flipped:
    # not done in 25 minutes). At T = 1 "dominant" is the less robust (docs/aladin.md).
    convexify: str = "flip"
    interior_iter: int = 60  # "interior": the coordinator's interior-point iterations
    interior_sigma: float = 0.1  # ... centering
    interior_tol: float = 1e-10  # ... residuals and complementarity to reach
    # ... or, once complementarity is there, residuals stalled (no tenfold gain in 10
    # iterations) at most this: the solves' accuracy as z / t reaches 1e10 (the 1,000-bus
    # feeder's first QP: 1e-11 at complementarity 1e-5, then 1e-8, then, driven on, 1e-3).
    interior_stall: float = 1e-7
    polish_rounds: int = 2  # condensed active-set rounds polishing its solution
    # Across MPC steps (warm starts): "keep" the last rho and mu (measured on the lebanon13
    # day: 6.4 iterations per step instead of 10.7, and 10x smaller cost deviations) or
    # "reset" them to rho0, mu0.
    warm_penalties: str = "keep"
    # Local bounds kept exact (no IPOPT bound relaxation): the coordinator puts active
    # variables exactly on their bounds, and a 1e-8 relaxation stalls consensus at 1e-8.
    ipopt: IpoptSettings = field(
        default_factory=lambda: IpoptSettings(tol=1e-10, bound_relax=0.0)
    )


@dataclass(frozen=True)
class Partition:
    """Areas, their buses, and the consensus rows between copies and owners."""

    areas: tuple[int, ...]
    buses: tuple[np.ndarray, ...]  # global bus indices per area
    models: tuple[EmpcModel, ...]  # only used for layouts on the coordinator side
    consensus: tuple[sp.csr_matrix, ...]  # A_i (n_cons x n_y_i)
    cons_k: np.ndarray  # interval of each consensus row
    cons_pair: np.ndarray  # (copy, quantity) pair id of each row
    n_cons: int
    # Per row: the series admittance |1 / (r + jx)| (p.u.) of the tie lines between the
    # copied bus and the copying area's own buses.
    cons_admittance: np.ndarray


def check_area_map(net: Network, areas: dict[int, np.ndarray] | None = None) -> None:
    """A clear error for a bad area map, before any solve."""
    area = net.buses.area
    if area.shape != (net.n_bus,):
        raise CaseError(f"{net.name}: area map has {area.size} entries for {net.n_bus} buses")
    if np.any(area <= 0):
        k = int(np.flatnonzero(area <= 0)[0])
        raise CaseError(f"{net.name}: bus {net.buses.ids[k]} has no area (area {area[k]})")
    if len(np.unique(area)) < 2:
        raise CaseError(f"{net.name}: distributed solve needs at least 2 areas, the map has 1")


def partition(net: Network, T: int, dt_h: float) -> Partition:
    check_area_map(net)
    amap = net.areas()
    areas = tuple(sorted(amap))
    models = tuple(build_model(net, T, dt_h, amap[a]) for a in areas)
    owner = np.empty(net.n_bus, dtype=int)
    pos_in_owner = np.empty(net.n_bus, dtype=int)
    for i, a in enumerate(areas):
        owner[amap[a]] = i
        pos_in_owner[amap[a]] = np.arange(amap[a].size)
    rows_i: list[list[int]] = [[] for _ in areas]
    cols_i: list[list[int]] = [[] for _ in areas]
    vals_i: list[list[float]] = [[] for _ in areas]
    cons_k, cons_pair, cons_adm = [], [], []
    br = net.branches
    y_series = 1.0 / np.abs(br.r_pu + 1j * br.x_pu)
    r, pair = 0, 0
    for i, m in enumerate(models):
        n_own = m.owned.size
        own_i = owner == i
        for c, bus in enumerate(m.copies):
            o = owner[bus]
            mo = models[o]
            ties = ((br.f == bus) & own_i[br.t]) | ((br.t == bus) & own_i[br.f])
            adm = float(y_series[ties].sum())
            for q in ("vm", "va"):
                mine, theirs = getattr(m.layout, q), getattr(mo.layout, q)
                for k in range(T):
                    rows_i[i].append(r)
                    cols_i[i].append(int(mine[k, n_own + c]))
                    vals_i[i].append(1.0)
                    rows_i[o].append(r)
                    cols_i[o].append(int(theirs[k, pos_in_owner[bus]]))
                    vals_i[o].append(-1.0)
                    cons_k.append(k)
                    cons_pair.append(pair)
                    cons_adm.append(adm)
                    r += 1
                pair += 1
    consensus = tuple(
        sp.csr_matrix((vals_i[i], (rows_i[i], cols_i[i])), shape=(r, models[i].layout.n))
        for i in range(len(areas))
    )
    return Partition(
        areas=areas,
        buses=tuple(amap[a] for a in areas),
        models=models,
        consensus=consensus,
        cons_k=np.array(cons_k, dtype=int),
        cons_pair=np.array(cons_pair, dtype=int),
        n_cons=r,
        cons_admittance=np.array(cons_adm),
    )


# The weights' admittance range: 1 to 1e3 p.u. Past it (the synthetic feeders' trunk ties,
# 2e3-3e4 p.u.) consensus reached 2e-8 in 7 iterations on the 300-bus feeder but the
# stopping test never held (the local solves' accuracy under rho y^0.5 = 1e7); with the cap
# it converged in 15 (unit weights: not in 50).
ADMITTANCE_CAP = 1e3


def admittance_weight(part: Partition, power: float) -> np.ndarray:
    """Per consensus row min(max(1, y), ADMITTANCE_CAP)^power, y its tie lines' series
    admittance (p.u.)."""
    return np.clip(part.cons_admittance, 1.0, ADMITTANCE_CAP) ** power


def auto_cost_scale(net: Network, inp: EmpcInputs) -> float:
    """baseMVA x the mean marginal cost at mid dispatch ($/MWh): makes multipliers O(1)."""
    g = net.gens
    lo = np.where(np.isfinite(g.pmin_mw), g.pmin_mw, 0.0)
    hi = np.where(np.isfinite(g.pmax_mw), g.pmax_mw, lo)  # Inf: no limit, take Pmin
    mid = np.clip((lo + hi) / 2, 0, None)
    c1 = np.where(g.price_following, float(np.mean(inp.price_usd_per_mwh)), g.c1)
    each = np.abs(2 * g.c2 * mid + c1)
    if g.pwl is not None:  # a piecewise-linear P cost: its mean slope
        p_terms = np.flatnonzero(~g.pwl.reactive)
        slope = np.bincount(g.pwl.term, np.abs(g.pwl.slope), g.pwl.n)
        count = np.bincount(g.pwl.term, None, g.pwl.n)
        np.add.at(each, g.pwl.gen[p_terms], slope[p_terms] / count[p_terms])
    marginal = float(np.mean(each))
    return net.base_mva * max(marginal, 1.0)


@dataclass(frozen=True)
class AladinWarm:
    z: tuple[np.ndarray, ...]
    lam: np.ndarray
    rho: float
    mu: float
    cost_scale: float


def _block_diag(mats: list[sp.spmatrix]) -> sp.coo_matrix:
    """The areas' blocks side by side on the diagonal (``sp.block_diag`` without its
    generic checks: two of these per coordination QP)."""
    rows, cols, vals, r0, c0 = [], [], [], 0, 0
    for m in mats:
        c = m.tocoo()
        rows.append(c.row + r0)
        cols.append(c.col + c0)
        vals.append(c.data)
        r0, c0 = r0 + m.shape[0], c0 + m.shape[1]
    return sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(r0, c0))


EPS_ROW = 1e-12  # -eps I on the KKT matrix's working rows


class _Kkt:
    """One coordination QP's KKT matrix, assembled once; each active-set round adds its
    working rows of M (taken straight from M's CSR arrays) and solves.

    [H   A'     C'  U ]
    [A   -I/mu  0   0 ]   C = [J_eq; M_W], -eps I on C's block (keeps the matrix regular
    [C   0      0   0 ]   when working rows are linearly dependent, at no visible cost in
    [U'  0      0   -I]   accuracy)

    The flipped Hessian comes as H + U U' (``solver.condense.flip_split``: its blocks'
    own entries and a low-rank correction), carried by the extra unknowns w = U' dy of
    the last rows: eliminating w gives back H + U U' exactly, without its dense blocks
    (the 1,000-bus feeder's first KKT matrix: 0.66 M entries instead of 2.25 M, factored
    in 0.57 s instead of 1.5 s). Callers see the solution without w.

    The working rows that are bounds (M's identity rows) are first not added: their
    variables are fixed at the limit and eliminated, their columns moved to the right-hand
    side, and each bound's multiplier is the residual of its variable's row (on the
    lebanon13 day a third of the variables sit at a bound, so the factored matrix is a
    third smaller). A working set that holds more than it can (dependent or inconsistent
    rows, met in the guessing rounds) shows as multipliers past ``KAPPA_WHOLE`` (1e17 on
    case1354pegase's first QPs, 2e14 in 4 of the lebanon13 day's first 1,205 solves); it
    is solved again with the bounds as rows, whose -eps I then spreads the conflict over
    them too, as before the elimination. Not in the guessing rounds (``whole=False``):
    there the whole solve's multipliers stayed at 1e10-1e14 too (14 of case1354pegase's
    QP solves at T = 1), and at T = 5 those solves were 27 % of its run; without them the
    iterates are the same (every case measured, the lebanon13 day, the random partitions).
    """

    KAPPA_WHOLE = 1e8  # -eps kappa then moves a row by 1e-4
    # SuperLU's column ordering: COLAMD (its default), and from ORDERING_FROM rows minimum
    # degree on A'A. With the low-rank columns, the 1,000-bus feeder's first KKT matrix
    # (23,566 rows) factors in 0.57 s with 5.6 M entries in L + U by MMD_ATA; COLAMD took
    # 1.5 s and 14 M (MMD on A' + A: 128 s). case1354pegase's (6,775 rows): the first
    # alone 0.70 s against 0.53 s, but its first 6 QPs 22.9 s against 28.8 s with COLAMD.
    # Below, MMD_ATA's own cost shows: case300 in 8 areas at T = 1 (1,609 rows) 27 ms
    # against 13 ms.
    ORDERING_FROM = 5000

    def __init__(self, h: sp.spmatrix, u: sp.spmatrix, a: sp.spmatrix, j_eq: sp.spmatrix,
                 m_rows: sp.csr_matrix, mu: np.ndarray) -> None:
        n, nc, ne, r = h.shape[0], a.shape[0], j_eq.shape[0], u.shape[1]
        hc, ac, ec, uc = h.tocoo(), a.tocoo(), j_eq.tocoo(), u.tocoo()
        ext = n + nc + ne
        diag = np.arange(n, ext + r)
        self.rows = np.concatenate([hc.row, n + ac.row, ac.col, n + nc + ec.row, ec.col,
                                    uc.row, ext + uc.col, diag])
        self.cols = np.concatenate([hc.col, ac.col, n + ac.row, ec.col, n + nc + ec.row,
                                    ext + uc.col, uc.row, diag])
        self.vals = np.concatenate([hc.data, ac.data, ac.data, ec.data, ec.data, uc.data,
                                    uc.data, np.r_[-1.0 / mu, np.full(ne, -EPS_ROW),
                                                   -np.ones(r)]])
        self.n, self.nc, self.ext, self.base = n, nc, ext, ext + r
        self.n_ineq = m_rows.shape[0] - n  # M's rows before its identity rows
        self.m = m_rows
        self._base: SimpleNamespace | None = None  # the factors later solves border
        # The whole solves (the working bounds as rows too): the same solves on a copy
        # that eliminates none, with its own base, so that they are bordered as well.
        self._whole: _Kkt | None = None

    def solve(self, act: np.ndarray, rhs: np.ndarray, whole: bool = True) -> np.ndarray:
        """Solve with the rows ``act`` of M as working rows; regularize (delta I on H,
        -1e-10 I on C) if the matrix is singular; ``whole``: solve again with the bounds
        as rows where the multipliers exceed KAPPA_WHOLE. ``rhs`` and the solution are laid out as
        the whole KKT system's: [dy, consensus, J_eq multipliers, act's multipliers]."""
        ext, base = self.ext, self.base
        rhs = np.r_[rhs[:ext], np.zeros(base - ext), rhs[ext:]]  # w's rows: w - u' dy = 0
        def without_w(sol: np.ndarray) -> np.ndarray:
            return np.r_[sol[:ext], sol[base:]]

        try:
            sol = without_w(self._reduced(act, rhs))
            if not whole or np.max(np.abs(sol[self.n + self.nc :]),
                                   initial=0.0) <= self.KAPPA_WHOLE:
                return sol
        except RuntimeError:  # singular even regularized: the whole system's -eps may hold
            pass
        if self._whole is None:
            self._whole = copy.copy(self)
            self._whole.n_ineq = self.m.shape[0]  # every working row a row, none eliminated
            self._whole._base = None
        return without_w(self._whole._reduced(act, rhs))

    def _with_rows(self, act: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The matrix's entries with the rows ``act`` of M added (both triangles, -eps I)."""
        m, base = self.m, self.base
        start = m.indptr[act]
        count = m.indptr[act + 1] - start
        at = base + np.repeat(np.arange(act.size), count)
        idx = np.repeat(start - np.cumsum(count) + count, count) + np.arange(count.sum())
        cols, vals = m.indices[idx], m.data[idx]
        w = base + np.arange(act.size)
        return (np.concatenate([self.rows, at, cols, w]),
                np.concatenate([self.cols, cols, at, w]),
                np.concatenate([self.vals, vals, vals, np.full(act.size, -EPS_ROW)]))

    def _reduced(self, act: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """The solve with the working bounds' variables fixed and eliminated: by the
        Schur complement on the base factorization where there is one (``_schur``), else
        factored anew, which becomes the base."""
        n, base = self.n, self.base
        bound = act >= self.n_ineq
        pos_g, pos_b = np.flatnonzero(~bound), np.flatnonzero(bound)
        fix = act[bound] - self.n_ineq
        rows, cols, vals = self._with_rows(act[~bound])
        b = np.r_[rhs[:base], rhs[base + pos_g]]
        # The unknowns without the fixed variables.
        keep = np.ones(base + pos_g.size, dtype=bool)
        keep[fix] = False
        kr = keep[rows]
        x = None if self._base is None else self._schur(act[~bound], fix, rhs[base + pos_b], b,
                                                        (rows, cols, vals))
        if x is None:
            new = np.cumsum(keep) - 1  # renumbered
            x = np.zeros(keep.size)
            x[fix] = rhs[base + pos_b]
            kc = keep[cols]
            moved = kr & ~kc
            b = b - np.bincount(rows[moved], vals[moved] * x[cols[moved]], minlength=b.size)
            inner = kr & kc
            dim = int(keep.sum())
            kkt0 = sp.csc_matrix((vals[inner], (new[rows[inner]], new[cols[inner]])),
                                 shape=(dim, dim))
            x[keep], lu = self._factored(kkt0, b[keep], n - fix.size)
            if lu is not None and dim >= self.SCHUR_FROM:  # the base of later solves
                self._base = SimpleNamespace(
                    g=act[~bound], fix=fix, lu=lu, keep=keep, new=new, cache={},
                    csc=sp.csc_matrix((vals, (rows, cols)), shape=(keep.size, keep.size)))
        out = np.empty(base + act.size)
        out[:base] = x[:base]
        out[base + pos_g] = x[base:]
        # A bound's multiplier closes its variable's row: K_j x + kappa_j = rhs_j.
        row = ~kr
        k_x = np.bincount(rows[row], vals[row] * x[cols[row]], minlength=keep.size)
        out[base + pos_b] = rhs[fix] - k_x[fix]
        return out

    def _factored(
        self, kkt0: sp.csc_matrix, b: np.ndarray, n_free: int
    ) -> tuple[np.ndarray, spla.SuperLU | None]:
        """The sparse solve, regularized (delta on the n_free variables' diagonal, -1e-10
        on the rows) while the matrix is singular, and the LU factors of the matrix as
        given (None where it had to be regularized)."""
        dim = kkt0.shape[0]
        delta = 0.0
        for _attempt in range(8):
            if delta:
                reg = np.r_[np.full(n_free, delta), np.zeros(self.nc),
                            np.full(dim - n_free - self.nc, -1e-10)]
                kkt = (kkt0 + sp.diags(reg, format="csc")).tocsc()
            else:
                kkt = kkt0
            with warnings.catch_warnings():
                warnings.simplefilter("error", spla.MatrixRankWarning)
                try:
                    lu = spla.splu(kkt, permc_spec="MMD_ATA" if dim >= self.ORDERING_FROM
                                   else "COLAMD")
                    sol = lu.solve(b)
                    if np.all(np.isfinite(sol)):
                        return sol, None if delta else lu
                except (RuntimeError, spla.MatrixRankWarning):
                    pass
            delta = 1e-8 if delta == 0 else delta * 100
        raise RuntimeError("the coordination QP's KKT system is singular")

    # Working sets that differ from the base's by more than SCHUR_MAX rows are factored
    # anew (and become the base); a Schur solve whose backward error is past SCHUR_TOL
    # too (the Schur complement ill-conditioned: dependent rows).
    SCHUR_MAX = 120
    SCHUR_TOL = 1e-12
    # Below SCHUR_FROM rows a factorization costs less than the bordering's bookkeeping
    # (case118 in 4 areas, 757 rows: 1 ms against 4 ms).
    SCHUR_FROM = 3000

    def _schur(
        self, g: np.ndarray, fix: np.ndarray, fix_val: np.ndarray, b: np.ndarray,
        coo: tuple[np.ndarray, np.ndarray, np.ndarray],
    ) -> np.ndarray | None:
        """The reduced solve of the working set (general rows ``g``, bounds holding the
        variables ``fix`` at ``fix_val``; ``b`` the right-hand side over the unknowns before
        the elimination, ``coo`` the matrix's entries there) by the Schur complement on the
        base's factors: the base's system bordered with one unknown per change (Nocedal
        & Wright, sec. 16.5). A general row added: its multiplier, with the row's entries
        and -eps. A base row dropped: an unknown nu in its own equation and the equation
        kappa = 0. A bound added: its multiplier, with dy_j = value. A bound dropped: its
        variable back, with its column. Per active-set round, triangular solves with the
        base's factors instead of a factorization (kept per change: a round adds one or a
        few). The solution in the layout of the unknowns before elimination (the fixed
        variables at their values); None where it differs from the base by more than
        ``SCHUR_MAX`` changes or its backward error is past ``SCHUR_TOL``."""
        bs, base = self._base, self.base
        held = np.isin(g, bs.g)  # the working set's general rows that the base holds too
        kept = np.isin(bs.g, g)  # the base's general rows that the working set keeps
        g_add, g_del = g[~held], bs.g[~kept]
        add_at = base + np.flatnonzero(~held)  # the added rows' multipliers, in x
        del_at = base + np.flatnonzero(~kept)  # the dropped rows', among the base's unknowns
        order = np.argsort(bs.g)
        held_at = base + order[np.searchsorted(bs.g, g[held], sorter=order)]  # the held rows'
        fix_add = fix[~np.isin(fix, bs.fix)]
        fix_del = bs.fix[~np.isin(bs.fix, fix)]
        keys = ([("g", int(r)) for r in g_add] + [("nu", int(r)) for r in g_del]
                + [("b", int(j)) for j in fix_add] + [("x", int(j)) for j in fix_del])
        spots = np.r_[add_at, del_at, fix_add, fix_del]  # each change's unknown or equation
        k = len(keys)
        if k > self.SCHUR_MAX:
            return None
        val = dict(zip(fix.tolist(), fix_val, strict=True))
        both = np.array([j for j in bs.fix.tolist() if j in val], dtype=int)
        still = set(both.tolist())  # the variables fixed in the base and still
        x_both = np.array([val[j] for j in both.tolist()])
        dim_b = int(bs.keep.sum())
        # The base's right-hand side: b over its unknowns (a dropped row's: 0, as its nu
        # takes up the equation), less the still-fixed variables' columns.
        b_base = np.zeros(bs.keep.size)
        b_base[:base] = b[:base]
        b_base[held_at] = b[base + np.flatnonzero(held)]
        x_fixed = np.zeros(bs.keep.size)
        x_fixed[both] = x_both
        b_base -= bs.csc @ x_fixed
        b_p = b_base[bs.keep]
        # The border: E (base unknowns x changes) and F (changes x changes), and the
        # changes' right-hand side.
        m = self.m
        e_cols, f = [], np.zeros((k, k))
        b_q = np.zeros(k)
        free = {int(j): g_add.size + g_del.size + fix_add.size + i
                for i, j in enumerate(fix_del)}
        for i, (key, at) in enumerate(zip(keys, spots.tolist(), strict=True)):
            kind, j = key
            cached = bs.cache.get(key)
            col = None if cached is None else cached[0]
            if kind == "g":  # a general row: m_r dy - eps kappa_r = limit
                lo, hi = m.indptr[j], m.indptr[j + 1]
                idx, v = m.indices[lo:hi], m.data[lo:hi]
                f[i, i] = -EPS_ROW
                b_q[i] = b[at]
                for jj, vv in zip(idx.tolist(), v.tolist(), strict=True):
                    if jj in free:
                        f[i, free[jj]] = f[free[jj], i] = vv
                    elif jj in still:
                        b_q[i] -= vv * val[jj]
                if col is None:
                    in_p = bs.keep[idx]
                    col = sp.csc_matrix((v[in_p], (bs.new[idx[in_p]], np.zeros(in_p.sum(), int))),
                                        shape=(dim_b, 1))
            elif kind == "nu":  # a dropped row: kappa_r = 0
                if col is None:
                    col = sp.csc_matrix(([1.0], ([bs.new[at]], [0])), shape=(dim_b, 1))
            elif kind == "b":  # a bound added: dy_j = value
                b_q[i] = val[j]
                if col is None:
                    col = sp.csc_matrix(([1.0], ([bs.new[j]], [0])), shape=(dim_b, 1))
            else:  # a bound dropped: dy_j back, its own row
                c = bs.csc[:, [j]].tocoo()
                b_q[i] = b[j] - float(c.data @ x_fixed[c.row])  # (K is symmetric)
                for rr, vv in zip(c.row.tolist(), c.data.tolist(), strict=True):
                    if rr in free:
                        f[i, free[rr]] += vv
                if col is None:
                    in_p = bs.keep[c.row]
                    col = sp.csc_matrix((c.data[in_p], (bs.new[c.row[in_p]],
                                                        np.zeros(in_p.sum(), int))),
                                        shape=(dim_b, 1))
            if cached is None:  # the column and its solve with the base's factors, kept
                bs.cache[key] = (col, bs.lu.solve(col.toarray().ravel()))
            e_cols.append(col)
        if k:
            e = sp.hstack(e_cols, format="csc")
            zm = np.column_stack([bs.cache[key][1] for key in keys])
            t = bs.lu.solve(b_p)
            schur = f - (e.T @ zm)
            try:
                x_q = np.linalg.solve(schur, b_q - e.T @ t)
            except np.linalg.LinAlgError:
                return None
            x_p = t - zm @ x_q
        else:
            x_p, x_q = bs.lu.solve(b_p), np.zeros(0)
        # Back to the layout of the unknowns before elimination.
        x = np.zeros(base + g.size)
        full = np.zeros(bs.keep.size)
        full[bs.keep] = x_p
        x[:base] = full[:base]
        x[base + np.flatnonzero(held)] = full[held_at]
        x[add_at] = x_q[: g_add.size]
        x[fix_del] = x_q[k - fix_del.size :]
        x[fix] = fix_val
        # The backward error of the working set's own system (its unfixed rows).
        rows, cols, vals = coo
        res = np.bincount(rows, vals * x[cols], minlength=x.size) - b
        res[fix] = 0.0
        scale = float(np.max(np.abs(vals))) * float(np.max(np.abs(x))) + float(np.max(np.abs(b)))
        if not np.all(np.isfinite(x)) or float(np.max(np.abs(res))) > self.SCHUR_TOL * scale:
            return None
        return x


class _Qp(NamedTuple):
    """One coordination QP's data (see ``AladinSolver._coordinate``)."""

    m_rows: sp.csr_matrix  # [J_ineq; I]
    j_eq: sp.csr_matrix
    h: sp.csc_matrix
    u: sp.csc_matrix  # the Hessian is h + u u' (see _Kkt)
    a: sp.csc_matrix
    grad: np.ndarray
    y: np.ndarray
    lam: np.ndarray
    mu: np.ndarray  # per consensus row
    r_eq: np.ndarray
    m_lo: np.ndarray
    m_hi: np.ndarray
    fixed: np.ndarray
    base: int  # offset of the working rows' multipliers in the KKT solution
    kkt: _Kkt  # the KKT matrix but for the working rows, assembled once per QP


class DistributedSolver:
    """What ALADIN and ADMM share: the partition, the compiled area agents on an executor,
    the per-solve cost scale, the result assembly and the shifted warm start."""

    method = "distributed"

    def __init__(
        self,
        net: Network,
        T: int,
        dt_h: float,
        ipopt: IpoptSettings,
        executor: str = "serial",
        ray_address: str | None = None,
        cost_scale: float | None = None,
        sigma_uncoupled: float = 1.0,
        prox_admittance_power: float = 0.0,
        loose_tol: float | None = None,
    ) -> None:
        """``sigma_uncoupled``: weight of the proximal term on the variables no consensus row
        touches (ALADIN keeps 1; ADMM drops it, as consensus ADMM has none);
        ``prox_admittance_power``: the consensus variables' weight is
        :func:`admittance_weight` of their rows (ADMM keeps 0: weight 1); ``loose_tol``:
        the agents' IPOPT tol for the warm solves asked to be loose (None: none are)."""
        self.net, self.T, self.dt_h = net, T, dt_h
        check_area_map(net)
        self.fixed_scale = cost_scale
        self.cost_scale = self.fixed_scale or 1.0  # set per solve unless fixed
        self.part = partition(net, T, dt_h)
        p = self.part
        self.rows_of = [np.unique(a.tocoo().row) for a in p.consensus]
        # All areas' consensus rows side by side: sum_i A_i y_i = A y (the coordinator's A).
        self.consensus = sp.hstack(p.consensus, format="csc")
        self.sigma = sigma = [np.full(m.layout.n, sigma_uncoupled) for m in p.models]
        weight = admittance_weight(p, prox_admittance_power)
        for sig, a in zip(sigma, p.consensus, strict=True):
            coo = a.tocoo()
            sig[coo.col] = 0.0
            np.maximum.at(sig, coo.col, weight[coo.row])
        builders = [
            (
                AgentSpec(area, net, buses, T, dt_h, ipopt, loose_tol),
                p.consensus[i][self.rows_of[i]],
                sigma[i],
            )
            for i, (area, buses) in enumerate(zip(p.areas, p.buses, strict=True))
        ]
        self.executor_kind = executor
        self.pool = make_executor(executor, builders, ray_address)

    def close(self) -> None:
        self.pool.close()

    def __enter__(self) -> DistributedSolver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _begin(self, inp: EmpcInputs, warm: bool = False) -> list[np.ndarray]:
        """Send the step's data to the agents (``warm``: an MPC step after the last one, so
        their first local solves start warm); returns their flat starts."""
        p = self.part
        self.cost_scale = self.fixed_scale or auto_cost_scale(self.net, inp)
        starts = self.pool.call("set_inputs", [(inp, self.cost_scale, warm) for _ in p.areas])
        # The step's variable bounds and constraint bounds of all areas, stacked.
        box = [m.bounds(inp) for m in p.models]
        gbox = [m.g_bounds(inp) for m in p.models]
        self._lo, self._hi = (np.concatenate([b[j] for b in box]) for j in (0, 1))
        self._lbg, self._ubg = (np.concatenate([b[j] for b in gbox]) for j in (0, 1))
        return [np.asarray(x) for x in starts]

    def _communication_seconds(self, t_local: float, steps: list[LocalStep]) -> float:
        """Wall time of the local phase not spent in the local solves themselves: the
        slowest one with parallel executors, all of them with the serial one."""
        times = [st.seconds for st in steps]
        busy = sum(times) if self.executor_kind == "serial" else max(times)
        return max(t_local - busy, 0.0)

    @staticmethod
    def _local_failure(steps: list[LocalStep], it: int) -> str:
        st = next(st for st in steps if st.status != "optimal")
        return (
            f"area {st.area}: local NLP failed at iteration {it}: IPOPT "
            f"{st.ipopt_message} ({st.status})"
        )

    def _result(
        self, inp: EmpcInputs, steps: list[LocalStep], kappa: list[np.ndarray],
        z: list[np.ndarray], lam: np.ndarray, rho: float, mu: float, status: str, message: str,
        iterations: int, seconds: float, cons_viol: float, history: tuple[dict[str, float], ...],
    ) -> EmpcResult:
        net, T, p = self.net, self.T, self.part
        n, ng, nd = net.n_bus, net.gens.n, net.demand.n
        vm, va = np.ones((T, n)), np.zeros((T, n))
        pg, qg, pvg = np.zeros((T, ng)), np.zeros((T, ng)), np.zeros((T, nd))
        x = np.zeros((T, n))
        lam_p, lam_q = np.full((T, n), np.nan), np.full((T, n), np.nan)
        objective = np.nan
        if steps and len(steps) == len(p.models):
            objective = sum(st.f for st in steps)
            for i, (m, st) in enumerate(zip(p.models, steps, strict=True)):
                y, lay, own = st.y, m.layout, m.owned.size
                vm[:, m.owned] = y[lay.vm[:, :own]]
                va[:, m.owned] = y[lay.va[:, :own]]
                pg[:, m.gens] = y[lay.pg]
                qg[:, m.gens] = y[lay.qg]
                pvg[:, m.dcs] = y[lay.pvg]
                x[:, m.owned] = y[lay.x]
                if kappa:
                    lam_p[:, m.owned] = kappa[i][m.rows.p_balance]
                    lam_q[:, m.owned] = kappa[i][m.rows.q_balance]
        return assemble(
            net, inp, status=status, method=self.method, objective=objective,
            iterations=iterations, solve_seconds=seconds, consensus_violation=cons_viol,
            vm_pu=vm, va_rad=va, pg_pu=pg, qg_pu=qg, pvg_pu=pvg, x_pu_h=x,
            lam_p=lam_p, lam_q=lam_q, cost_scale=self.cost_scale, history=history,
            message=message,
            warm=AladinWarm(z=tuple(z), lam=lam, rho=rho, mu=mu, cost_scale=self.cost_scale),
        )

    def shifted(self, result: EmpcResult) -> AladinWarm:
        """Warm start for the next MPC step: z and lambda moved one interval earlier."""
        w: AladinWarm = result.warm
        p = self.part
        z = tuple(m.shift(zi) for m, zi in zip(p.models, w.z, strict=True))
        lam = w.lam.copy()
        if self.T > 1:
            table = np.empty((self.T, p.cons_pair.max() + 1), dtype=int)
            table[p.cons_k, p.cons_pair] = np.arange(p.n_cons)
            lam[table[:-1]] = w.lam[table[1:]]
        return AladinWarm(z=z, lam=lam, rho=w.rho, mu=w.mu, cost_scale=w.cost_scale)


class AladinSolver(DistributedSolver):
    """Compiled distributed EMPC: agents per area and the ALADIN coordinator."""

    method = "aladin"

    def __init__(
        self,
        net: Network,
        T: int,
        dt_h: float,
        settings: AladinSettings | None = None,
        executor: str = "serial",
        ray_address: str | None = None,
        cost_scale: float | None = None,
    ) -> None:
        self.settings = s = settings or AladinSettings()
        if s.step_rule not in ("full", "damped", "auto"):
            raise ValueError(f"step_rule {s.step_rule!r}: 'full', 'damped' or 'auto'")
        if s.warm_penalties not in ("keep", "reset"):
            raise ValueError(f"warm_penalties {s.warm_penalties!r}: 'keep' or 'reset'")
        if s.coordinator not in ("auto", "full", "condensed", "interior"):
            raise ValueError(
                f"coordinator {s.coordinator!r}: 'auto', 'full', 'condensed' or 'interior'")
        condense.check_convexify(s.convexify)
        super().__init__(net, T, dt_h, s.ipopt, executor, ray_address, cost_scale or s.cost_scale,
                         prox_admittance_power=s.prox_admittance_power,
                         loose_tol=s.loose_tol)
        if s.coordinator == "auto":
            n_vars = sum(m.layout.n for m in self.part.models)
            self.settings = s = replace(
                s, coordinator="interior" if n_vars >= s.interior_from else "full")
        self.mu_weight = admittance_weight(self.part, s.slack_admittance_power)
        # The coordination QP's last working set (lower, upper), the next QP's first guess,
        # and the inequality rows of g it was over (the rows of M before the bounds).
        self._last_work: tuple[np.ndarray, np.ndarray] | None = None
        self._last_ineq: np.ndarray | None = None
        self._flipped = False  # whether the last coordination QP had convexified Hessians
        # The last coordination QP's own step per area, before its second-order correction:
        # what the model and step stopping tests measure.
        self._qp_step: list[np.ndarray] = []
        self._corrected = False  # whether the last QP's step had its second-order correction
        self._prox = 0.0  # the last QP's proximal term (``_proximal``; 0: none)

    # ------------------------------------------------------------------------------
    def solve(self, inp: EmpcInputs, warm: AladinWarm | EmpcResult | None = None) -> EmpcResult:
        s, p = self.settings, self.part
        if isinstance(warm, EmpcResult):
            warm = warm.warm
        t_start = time.perf_counter()
        starts = self._begin(inp, warm is not None)
        if warm is not None:
            # The next MPC step: the first QP's guess moves one interval with it.
            self._last_work = self._shifted_work(np.flatnonzero(self._lbg != self._ubg))
            z = [zi.copy() for zi in warm.z]
            lam = warm.lam * (warm.cost_scale / self.cost_scale)  # same prices, new scale
            rho, mu = (warm.rho, warm.mu) if s.warm_penalties == "keep" else (s.rho0, s.mu0)
        else:
            z, lam, rho, mu = starts, np.zeros(p.n_cons), s.rho0, s.mu0
        a_mats = p.consensus
        history: list[dict[str, float]] = []
        status, message = "max_iterations", ""
        kappa: list[np.ndarray] = []
        steps: list[LocalStep] = []
        cons_viol = np.inf
        dual_eps = s.dual_eps
        duals: list[tuple[np.ndarray, np.ndarray] | None] = [None] * len(p.areas)
        damp, prev_viol = 1.0, np.inf
        damped = s.step_rule == "damped"
        it = 0
        for it in range(1, s.max_iter + 1):
            t0 = time.perf_counter()
            light = s.coordinator != "full"
            # Far from consensus (and at a warm step's first iteration, before it is known)
            # the local solves need not be exact: the coordinator's step corrects them. A
            # cold solve's first local solves start cold, to the ipopt settings' tol.
            loose = (s.loose_tol is not None and (it > 1 or warm is not None)
                     and cons_viol > s.loose_above)
            args = [(lam[self.rows_of[i]], z[i], rho, True, light, loose, duals[i])
                    for i in range(len(p.areas))]
            steps = self.pool.call("step", args)
            t_local = time.perf_counter() - t0
            if any(st.status != "optimal" for st in steps):
                status, message = "local_failure", self._local_failure(steps, it)
                log.warning(message)
                break
            ys = [st.y for st in steps]
            resid = sum(a @ y for a, y in zip(a_mats, ys, strict=True))
            cons_viol = float(np.max(np.abs(resid))) if resid.size else 0.0
            # The dual residual in the proximal term's own weights: rho Sigma (y - z).
            dual = rho * max(float(np.max(np.abs(sig * (y - zi))))
                             for y, zi, sig in zip(ys, z, self.sigma, strict=True))
            t1 = time.perf_counter()
            dy, lam_qp, kappa, kappa_x = self._coordinate(steps, ys, lam, mu, cons_viol, loose)
            # The next local solves start from the QP's primal-dual point (where the
            # coordinator has the bounds' multipliers: the full QP).
            duals = ([None] * len(p.areas) if kappa_x is None
                     else list(zip(kappa, kappa_x, strict=True)))
            t_qp = time.perf_counter() - t1 - self._area_wall
            obj = sum(st.f for st in steps)
            # (the condensed and interior coordinators' light steps leave the Hessians with
            # the areas: None there)
            model = None if light else self.cost_scale * abs(sum(
                float(st.grad @ d + 0.5 * d @ (st.hess @ d))
                for st, d in zip(steps, self._qp_step, strict=True)
            )) / max(abs(obj), 1.0)
            history.append(
                dict(
                    iteration=it, objective=obj, consensus_violation=cons_viol,
                    dual_residual=dual, rho=rho, mu=mu,
                    step_norm=float(max(np.max(np.abs(d)) for d in self._qp_step)),
                    step_size=damp,
                    model_change=model, convexified=float(self._flipped),
                    corrected=float(self._corrected), qp_prox=self._prox,
                    local_tol=s.loose_tol if loose else s.ipopt.tol,
                    ipopt_iterations=float(sum(st.iterations for st in steps)),
                    local_seconds=t_local + self._area_wall, qp_seconds=t_qp,
                    local_max_seconds=max(st.seconds for st in steps) + self._area_seconds,
                    qp_rounds=self._rounds,
                    communication_seconds=self._communication_seconds(t_local, steps),
                )
            )
            log.info("aladin it %d obj %.8g cons %.2e dual %.2e", it, obj, cons_viol, dual)
            step_norm = history[-1]["step_norm"]
            # Converged: consensus, and either the dual residual (with a small coordinator
            # step) or the coordinator's Newton step alone (which goes to 0 at a KKT point
            # even when rho |y - z| stalls at rho x the local solvers' accuracy).
            # A small step in p.u. can still be worth much of the objective (the
            # coordinator's model): the step tests count only where the model is small too.
            model_ok = s.model_accept is None or model is None or model <= s.model_accept
            small_dual = model_ok and dual <= dual_eps and step_norm <= s.step_accept
            small_step = model_ok and step_norm <= s.step_eps
            last = history[-s.plateau:]
            objs = [h["objective"] for h in last]
            plateau = (len(last) == s.plateau
                       and all(h["consensus_violation"] <= s.eps for h in last)
                       and max(objs) - min(objs) <= s.plateau_rel * max(abs(obj), 1.0))
            flat = s.model_eps is not None and model is not None and model <= s.model_eps
            if (cons_viol <= s.eps and not loose
                    and (small_dual or small_step or plateau or flat)):
                status = "optimal"
                break
            first_viol = history[0]["consensus_violation"]
            if (s.step_rule == "auto" and not damped
                    and cons_viol > max(first_viol, s.loose_above)):
                damped = True
                log.info("aladin: consensus %.1e above the first iteration's %.1e: damped "
                         "steps from here", cons_viol, first_viol)
            if damped:
                grew = cons_viol > prev_viol
                damp = max(damp / 2, s.step_min) if grew else min(damp * 2, 1.0)
            prev_viol = cons_viol
            history[-1]["step_size"] = damp  # the damping of this iteration's update
            a1, a2, a3 = s.alpha
            a2, a3 = a2 * damp, a3 * damp
            z = [zi + a1 * (y - zi) + a2 * d for zi, y, d in zip(z, ys, dy, strict=True)]
            lam = lam + a3 * (lam_qp - lam)
            if rho < s.rho_max:
                rho = min(rho * s.rho_factor, s.rho_max)
            if mu < s.mu_max:
                mu = min(mu * s.mu_factor, s.mu_max)
        seconds = time.perf_counter() - t_start
        return self._result(inp, steps, kappa, z, lam, rho, mu, status, message, it,
                            seconds, cons_viol, tuple(history))

    # ------------------------------------------------------------------------------
    def _coordinate(
        self, steps: list[LocalStep], ys: list[np.ndarray], lam: np.ndarray, mu: float,
        cons_viol: float, loose: bool = False,
    ) -> tuple[list[np.ndarray], np.ndarray, list[np.ndarray], list[np.ndarray] | None]:
        """The coordination QP, with its limits handled by active sets over sparse KKT solves.
        Returns per area dy and the multipliers of g, the consensus rows' multipliers, and
        per area the multipliers of the variable bounds (None from the condensed and
        interior coordinators, whose areas keep theirs).

        min sum 1/2 dy' H dy + g' dy + lam' s + 1/2 s' diag(mu w) s   (w: admittance weights)
        s.t. sum A (y + dy) = s                    (consensus, slack s)
             J_eq dy = b_eq - h(y)                 (equality rows of the local problems)
             l <= M dy <= u,  M = [J_ineq; I]      (linearized inequalities and the bounds)
        For a working set W of rows of M held at a limit, one sparse solve of
        [H  A'     C'] [dy    ]   [-g           ]
        [A  -I/mu  0 ] [lam_qp] = [-A y - lam/mu]      C = [J_eq; M_W]
        [C  0      0 ] [kappa ]   [r            ]
        gives the QP's solution if dy meets the other rows and the multipliers of W have the
        right signs (the KKT conditions). W comes from, in turn: the last QP's working set
        with a few primal-dual rounds; PIQP's interior-point solution while the QP is convex
        (flipped Hessians); or the primal active-set method (Nocedal & Wright, Alg. 16.3)
        from the rows within ``active_tol`` of a limit. Weakly active limits (the bus energy
        state, Q limits, the two ends of a congested line) switch here, where the coupled
        problem decides, not in the local steps.
        """
        s = self.settings
        # Loose local solutions (``AladinSettings.loose_tol``) keep the convexified QP: its
        # rows near their limits are only known to the loose tol, and the exact QP's primal
        # active-set method ran 500 rounds unsettled from such a guess (case300, 8 areas).
        flip = cons_viol > s.flip_until or loose
        self._flipped = flip
        mu = mu * self.mu_weight
        self._area_wall, self._area_seconds, self._rounds = 0.0, 0.0, 0
        self._prox = 0.0
        work0 = self._last_work  # the last QP's final working set, before this QP's guesses
        if s.coordinator in ("condensed", "interior"):
            run = (self._coordinate_condensed if s.coordinator == "condensed"
                   else self._coordinate_interior)
            got = run(lam, mu, flip)
            if got is not None:
                self._qp_step, self._corrected = got[0], False
                return (*got, None)
            steps = self.pool.call("full_step", [() for _ in steps])

        def hessian(how: str | None) -> tuple[sp.csc_matrix, sp.csc_matrix]:
            """The areas' Hessians convexified by ``how`` (by the areas, in parallel), as
            H + U U' (U of 0 columns but for "flip", whose dense blocks come as sparse
            plus low rank); with None, the exact Hessians."""
            if how is None:
                h = _block_diag([st.hess for st in steps]).tocsc()
                return h, sp.csc_matrix((h.shape[0], 0))
            t0 = time.perf_counter()
            parts = self.pool.call("convexified_hessian", [(how, s.hess_floor)] * len(steps))
            self._area_wall += time.perf_counter() - t0
            self._area_seconds += max(p[2] for p in parts)
            return (_block_diag([p[0] for p in parts]).tocsc(),
                    _block_diag([p[1] for p in parts]).tocsc())

        h, u = hessian(s.convexify if flip else None)
        a = self.consensus
        jac = _block_diag([st.jac for st in steps]).tocsr()
        grad = np.concatenate([st.grad for st in steps])
        y = np.concatenate(ys)
        gv = np.concatenate([st.g for st in steps])
        lbg, ubg, lo, hi = self._lbg, self._ubg, self._lo, self._hi
        n, nc, n_g = h.shape[0], a.shape[0], jac.shape[0]
        eq = np.flatnonzero(lbg == ubg)
        ineq = np.flatnonzero(lbg != ubg)
        j_eq = jac[eq]
        m_rows = sp.vstack([jac[ineq], sp.identity(n, format="csr")], format="csr")
        m_lo = np.r_[lbg[ineq] - gv[ineq], lo - y]
        m_hi = np.r_[ubg[ineq] - gv[ineq], hi - y]
        fixed = m_lo == m_hi
        base = n + nc + eq.size  # where the working rows' multipliers start in sol
        self._last_ineq = ineq
        # Near convergence the active set settles, so the last one is usually right.
        qp = _Qp(m_rows, j_eq, h, u, a, grad, y, lam, mu, lbg[eq] - gv[eq], m_lo, m_hi, fixed,
                 base, _Kkt(h, u, a, j_eq, m_rows, mu))
        # Without a last working set (a cold solve's first QP) the rows near their limits
        # are a poor guess: a convex QP goes to PIQP at once (on the 1,000-bus feeder the
        # guessing rounds took 3 KKT solves, 2 of them singular and solved again whole).
        guess = self._qp_guess(qp, from_limits=not flip)
        interior = None  # PIQP's working set and point, the active-set method's start
        convex = qp
        if guess is None:
            # An interior-point solve of the convex QP (flipped Hessians) finds its active set
            # in one go, which the exact KKT solve of the guess then confirms and polishes.
            # Once the Hessians are no longer flipped, the flipped QP's active set is still
            # a guess worth one PIQP solve before the primal active-set method's rounds.
            if not flip:
                h_c, u_c = hessian(s.convexify)
                convex = qp._replace(h=h_c, u=u_c)
            interior = self._qp_interior(convex, ineq.size)
            if interior is not None:
                self._last_work = interior[:2]
                guess = self._qp_guess(qp)
        if guess is not None:
            dy, sol, used = guess
            rounds, on_exact = 0, True
        else:
            dy, sol, used, rounds, settled = self._qp_active_set(qp, interior)
            on_exact = settled  # (else a proximal step or the convexified QP's, below)
            if not settled and not flip:
                got = self._proximal(qp, work0)
                if got is not None:
                    qp, (dy, sol, used) = got
                    on_exact = True
            if not on_exact and interior is not None:
                # The exact QP's rounds did not settle (its Hessian is indefinite: they can
                # cycle, and their last point is no step at all; case2869pegase's at
                # ALADIN's iteration 17 threw consensus from 9e-6 back to 1.5e-3), nor did
                # the proximal QP's: the convexified QP's solution is a step ALADIN can
                # take. Where the QP is the convexified one and its rounds did not settle
                # (they cycled: case2869pegase on a random partition into 6 areas), PIQP's
                # working set held exactly, as its guessing rounds have failed already, or
                # PIQP's own point where that breaks limits (``_held_or_piqp``).
                self._last_work = interior[:2]
                got = None
                if convex is not qp:
                    log.info("coordination QP: the exact QP did not settle; the convexified "
                             "QP's step instead")
                    convex = convex._replace(kkt=_Kkt(convex.h, convex.u, a, j_eq, m_rows, mu))
                    got = self._qp_guess(convex)
                else:
                    log.info("coordination QP: the convexified QP did not settle; PIQP's "
                             "working set held exactly instead")
                if got is None:
                    got = self._held_or_piqp(convex, interior)
                dy, sol, used = got
        sizes = np.cumsum([0] + [st.y.size for st in steps])
        self._qp_step = [dy[sizes[i] : sizes[i + 1]] for i in range(len(steps))]
        self._corrected = s.second_order and not flip and on_exact
        if self._corrected:
            dy, sol, used = self._second_order(qp, steps, self._qp_step, jac, gv, eq, ineq)
        log.debug("coordination QP: %d active-set rounds", rounds)
        lam_qp = lam + mu * (a @ (y + dy))  # the QP multipliers of the consensus rows
        kappa_g = np.zeros(n_g)
        kappa_g[eq] = sol[n + nc : base]
        k_act = sol[base:]
        in_g = used < ineq.size
        kappa_g[ineq[used[in_g]]] = k_act[in_g]
        gsz = np.cumsum([0] + [st.g.size for st in steps])
        dys = [dy[sizes[i] : sizes[i + 1]] for i in range(len(steps))]
        kappa = [kappa_g[gsz[i] : gsz[i + 1]] for i in range(len(steps))]
        kappa_x = np.zeros(n)  # the working bounds' multipliers (rows of M's identity)
        kappa_x[used[~in_g] - ineq.size] = k_act[~in_g]
        kappa_xs = [kappa_x[sizes[i] : sizes[i + 1]] for i in range(len(steps))]
        return dys, lam_qp, kappa, kappa_xs

    # The exact QP's Hessian plus delta I, delta in turn (scaled cost units per (p.u.)^2).
    PROX_DELTAS = (1e-2, 1e-1, 1.0)
    PROX_ROUNDS = 10

    def _proximal(
        self, qp: _Qp, work0: tuple[np.ndarray, np.ndarray] | None
    ) -> tuple[_Qp, tuple[np.ndarray, np.ndarray, np.ndarray]] | None:
        """Where the exact QP's active-set methods do not settle, the same QP with a
        proximal term 1/2 delta |dy|^2, from the last QP's working set: the QP, and its
        solution as ``_qp_guess`` gives it (None if no delta of ``PROX_DELTAS`` settles).

        The exact QP is flat or indefinite along some directions (reactive power traded
        between generators of equal cost, the angles of an area against its neighbours).
        There its KKT step runs along them for p.u. (case2869pegase in 16 graph areas, at
        consensus 4e-6: 2.3-2.9 p.u.) until rows of M stop it, and which rows do swings
        from round to round: the working sets cycled between two sets (the rounds from the
        last QP's set) or filled with dependent rows (multipliers of 1e12-1e18). The
        convexified QP's step taken instead threw consensus from 1.8e-7 back to 9.7e-2.
        With delta = 0.1 each of 7 unsettled QPs of that run settled within 10 rounds, its
        step 0.01-0.23 p.u. At the coupled problem's solution dy = 0, so the term leaves the
        fixed point as it is; on every QP it slowed ALADIN (case118 in 4 areas: 41
        iterations at delta = 1e-2 instead of 10), so it is only the fallback."""
        for delta in self.PROX_DELTAS:
            h = (qp.h + delta * sp.identity(qp.h.shape[0], format="csc")).tocsc()
            qp_d = qp._replace(h=h, kkt=_Kkt(h, qp.u, qp.a, qp.j_eq, qp.m_rows, qp.mu))
            self._last_work = work0
            got = self._qp_guess(qp_d, rounds=self.PROX_ROUNDS)
            if got is not None:
                log.info("coordination QP: settled with a proximal term of %.0e", delta)
                self._prox = delta
                return qp_d, got
        return None

    def _second_order(
        self, qp: _Qp, steps: list[LocalStep], dys: list[np.ndarray], jac: sp.csr_matrix,
        gv: np.ndarray, eq: np.ndarray, ineq: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The QP's step (``dys``, per area) with a second-order correction: the same working
        set, its rows linearized at y + dy instead of y (the constraints' values there from
        the areas)."""
        t0 = time.perf_counter()
        g_new = np.concatenate(self.pool.call(
            "constraints", [(st.y + d,) for st, d in zip(steps, dys, strict=True)]))
        self._area_wall += time.perf_counter() - t0
        dy = np.concatenate(dys)
        e = g_new - gv - jac @ dy
        shift = np.r_[e[ineq], np.zeros(qp.h.shape[0])]
        qp2 = qp._replace(r_eq=qp.r_eq - e[eq], m_lo=qp.m_lo - shift, m_hi=qp.m_hi - shift)
        sol, used = self._solve_on(qp2, *self._last_work)
        log.info("second-order correction: |e| %.1e, |ddy| %.1e", float(np.max(np.abs(e))),
                 float(np.max(np.abs(sol[: dy.size] - dy))))
        return sol[: dy.size], sol, used

    def _coordinate_condensed(
        self, lam: np.ndarray, mu: np.ndarray, flip: bool, rounds: int | None = None
    ) -> tuple[list[np.ndarray], np.ndarray, list[np.ndarray]] | None:
        """The coordination QP in the coupling space (``solver.condense``): per round, each
        area condenses its block for its working set, the coordinator solves the coupled
        system of the consensus rows, each area takes its step and checks its own rows.
        Settled when no area changes its working set; None if that takes more than
        ``condensed_rounds`` (the full QP then decides). The areas' time goes to
        ``_area_seconds`` (the slowest area per call, summed) and ``_area_wall``."""
        s, n_areas = self.settings, len(self.part.areas)
        t0 = time.perf_counter()
        how = ("flip" if s.coordinator == "condensed" else s.convexify) if flip else None
        self.pool.call("qp_begin", [(how, s.hess_floor, s.active_tol)] * n_areas)
        self._area_wall += time.perf_counter() - t0
        for rnd in range(1, (rounds or s.condensed_rounds) + 1):
            t0 = time.perf_counter()
            blocks = self.pool.call("qp_condense", [()] * n_areas)
            t1 = time.perf_counter()
            try:
                lam_qp, eff = condense.solve_coupled([b[:3] for b in blocks], self.rows_of,
                                                     lam, mu)
            except np.linalg.LinAlgError as exc:
                log.warning("condensed coordination QP: coupled system: %s", exc)
                return None
            t2 = time.perf_counter()
            out = self.pool.call("qp_expand", [(e,) for e in eff])
            t3 = time.perf_counter()
            self._area_wall += (t1 - t0) + (t3 - t2)
            self._area_seconds += max(b[3] for b in blocks) + max(o[3] for o in out)
            self._rounds = rnd
            if all(o[2] for o in out):
                return [o[0] for o in out], lam_qp, [o[1] for o in out]
        if rounds is None:
            log.warning("condensed coordination QP: working set not settled in %d rounds",
                        s.condensed_rounds)
        return None

    def _coordinate_interior(
        self, lam: np.ndarray, mu: np.ndarray, flip: bool
    ) -> tuple[list[np.ndarray], np.ndarray, list[np.ndarray]] | None:
        """The coordination QP by a primal-dual interior-point method in the coupling
        space (``condense.AreaQp``): per iteration each area factors and condenses its
        Newton block, the coordinator solves the coupled system of the consensus rows and
        takes the largest step that keeps every area's slacks and multipliers positive.
        None if it does not converge in ``interior_iter`` iterations."""
        s, n_areas, rows_of = self.settings, len(self.part.areas), self.rows_of
        t0 = time.perf_counter()
        how = s.convexify if flip else None
        comp = self.pool.call("ipm_begin", [(how, s.hess_floor)] * n_areas)
        self._area_wall += time.perf_counter() - t0
        count = max(sum(c[1] for c in comp), 1)
        mu_c = sum(c[0] for c in comp) / count
        lam_qp = lam.copy()
        alpha: float | None = None
        pool = self.pool
        history: list[float] = []

        def timed(method: str, args: list[tuple]) -> list[Any]:
            t0 = time.perf_counter()
            out = pool.call(method, args)
            self._area_wall += time.perf_counter() - t0
            self._area_seconds += max(o[-1] for o in out)
            return out

        for it in range(1, s.interior_iter + 1):
            blocks = timed("ipm_factor", [(alpha, lam_qp[r]) for r in rows_of])
            r_c = -(lam_qp - lam) / mu
            for r, b in zip(rows_of, blocks, strict=True):
                r_c[r] += b[1]
            resid = max(max(b[2] for b in blocks), float(np.max(np.abs(r_c), initial=0)))
            self._rounds = it
            history.append(resid)
            # Done at the tolerances; or stalled at the solves' accuracy (no tenfold gain
            # in 10 iterations, complementarity met, residuals <= interior_stall).
            stalled = (len(history) > 10 and resid > 0.1 * min(history[-11:-1])
                       and resid <= s.interior_stall)
            if mu_c <= s.interior_tol and (resid <= s.interior_tol or stalled):
                return self._polished(lam, mu, flip, lam_qp)
            # Mehrotra: a predictor to complementarity 0, then a corrector centred at
            # sigma mu_c with sigma = (predicted / current)^3, on the same factorizations.
            alpha, dirs = 1.0, []
            for corrector in (False, True):
                target = 0.0
                if corrector:
                    mu_aff = sum(d[1] + d[2] * alpha + d[3] * alpha**2 for d in dirs) / count
                    target = min(max(mu_aff / mu_c, 0.0), 1.0) ** 3 * mu_c
                    # ... but, while the rows are far from met (residual > 1), not far
                    # below the residual (and back up if it fell): a barrier that
                    # collapses first jams the steps at the boundary (the 1,000-bus
                    # feeder's first QP; synthetic:60:3 at T = 5). Kept on later, the
                    # floor costs accuracy (case118's ALADIN stalled at 1e-9).
                    if resid > 1.0:
                        target = max(target, min(mu_c, 0.1 * resid), 1e-3 * resid)
                    # Never far below the tolerance: z / t past 1e12 only costs accuracy.
                    target = max(target, 0.1 * s.interior_tol)
                au = timed("ipm_rhs", [(target, corrector)] * n_areas)
                try:
                    d_lam, eff = condense.solve_coupled(
                        [(b[0], b[1], u[0]) for b, u in zip(blocks, au, strict=True)],
                        rows_of, lam - lam_qp, mu)
                except np.linalg.LinAlgError as exc:
                    log.warning("interior-point coordinator: coupled system: %s", exc)
                    return None
                dirs = timed("ipm_direction", [(e,) for e in eff])
                alpha = min(d[0] for d in dirs)
            mu_c = sum(d[1] + d[2] * alpha + d[3] * alpha**2 for d in dirs) / count
            lam_qp = lam_qp + alpha * d_lam
            log.debug("interior-point it %d alpha %.3f mu %.1e resid %.1e", it, alpha, mu_c, resid)
        if resid <= 1e-6 and mu_c <= 1e-6:  # an inexact step is still a step
            log.info("interior-point coordinator: %d iterations, residual %.1e, "
                     "complementarity %.1e: step taken as is", s.interior_iter, resid, mu_c)
            return self._polished(lam, mu, flip, lam_qp)
        log.warning("interior-point coordinator: not converged in %d iterations (residual "
                    "%.1e, complementarity %.1e)", s.interior_iter, resid, mu_c)
        return None

    def _polished(
        self, lam: np.ndarray, mu: np.ndarray, flip: bool, lam_qp: np.ndarray
    ) -> tuple[list[np.ndarray], np.ndarray, list[np.ndarray]]:
        """The interior point's step, polished: the limits it holds are held exactly in a
        condensed active-set round (``solver.condense.AreaBlock``), kept if that meets the
        QP's KKT conditions (else the interior point's step). An interior point sits near
        the centre of a flat optimal face, which moves from one QP to the next: on case118
        ALADIN's step norm cycled at 1e-6..5e-5 instead of going to 0."""
        n_areas = len(self.part.areas)
        out = self.pool.call("ipm_result", [()] * n_areas)
        rounds = self._rounds
        exact = self._coordinate_condensed(lam, mu, flip, rounds=self.settings.polish_rounds)
        self._rounds = rounds
        if exact is not None:
            return exact
        return [o[0] for o in out], lam_qp, [o[1] for o in out]

    def _qp_guess(
        self, qp: _Qp, from_limits: bool = True, rounds: int | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """A few primal-dual active-set rounds (add the violated rows, drop the wrong-sign
        ones) from the last QP's final working set, or without one from the rows near their
        limits (None at once unless ``from_limits``). The first working set whose solution
        meets the KKT conditions (feasible, multipliers of the right sign) is the QP's
        solution; None if none is found quickly (the primal method then takes over)."""
        m_rows, m_lo, m_hi, fixed = qp.m_rows, qp.m_lo, qp.m_hi, qp.fixed
        last = self._last_work
        if last is None or last[0].size != m_lo.size:
            if not from_limits:
                return None
            last = self._near_limits(qp)
        work_lo, work_hi = last[0] | fixed, last[1] & ~fixed & ~last[0]
        for _round in range(rounds or self.settings.qp_guess_rounds):
            # (a guess that holds more than it can is dropped from, not solved whole)
            sol, act = self._solve_on(qp, work_lo, work_hi, whole=False)
            dy = sol[: qp.h.shape[0]]
            v = m_rows @ dy
            free = ~(work_lo | work_hi)
            add_lo = free & (v < m_lo - 1e-10)
            add_hi = free & (v > m_hi + 1e-10)
            drop = self._wrong_sign(qp, sol, act, work_lo, work_hi) > 1e-12
            if not (add_lo.any() or add_hi.any() or drop.any()):
                self._last_work = (work_lo, work_hi)
                log.debug("coordination QP: working set confirmed in %d rounds", _round + 1)
                return dy, sol, act
            work_lo = (work_lo & ~drop) | add_lo
            work_hi = (work_hi & ~drop) | add_hi
            log.debug("coordination QP: guess round %d: %d rows added, %d dropped", _round + 1,
                      int(add_lo.sum() + add_hi.sum()), int(drop.sum()))
        return None

    def _shifted_work(self, ineq: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The last MPC step's final working set moved one interval earlier, as its
        variables and multipliers are, over this step's inequality rows ``ineq``: the
        limits held at interval k + 1 are held at k now. Unshifted, the first QP of every
        step missed (on the lebanon13 day: 4 wasted rounds and a PIQP solve each)."""
        last, old = self._last_work, self._last_ineq
        if last is None or old is None or last[0].size != old.size + self._lo.size:
            return None
        models, n_g = self.part.models, self._lbg.size
        gsz = np.cumsum([0] + [m.rows.n for m in models])
        ysz = np.cumsum([0] + [m.layout.n for m in models])
        out = []
        for mask in last:
            g = np.zeros(n_g, dtype=bool)
            g[old] = mask[: old.size]
            y = mask[old.size :]
            g = np.concatenate([m.shift_rows(g[gsz[i] : gsz[i + 1]])
                                for i, m in enumerate(models)])
            y = np.concatenate([m.shift(y[ysz[i] : ysz[i + 1]]) for i, m in enumerate(models)])
            out.append(np.r_[g[ineq], y])
        return out[0], out[1]  # one shift of both: still disjoint

    def _near_limits(self, qp: _Qp) -> tuple[np.ndarray, np.ndarray]:
        """The rows within ``active_tol`` of a limit at the local solutions (and the fixed)."""
        tol = self.settings.active_tol
        work_lo = qp.fixed | (qp.m_lo >= -tol)
        return work_lo, ~work_lo & (qp.m_hi <= tol)

    def _solve_on(
        self, qp: _Qp, work_lo: np.ndarray, work_hi: np.ndarray, whole: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """The KKT solve with the working set's rows held at their limits; returns the
        solution and the working rows (in the order of their multipliers in it)."""
        act = np.flatnonzero(work_lo | work_hi)
        r = np.r_[qp.r_eq, np.where(work_lo[act], qp.m_lo[act], qp.m_hi[act])]
        rhs = np.r_[-qp.grad, -(qp.a @ qp.y) - qp.lam / qp.mu, r]
        return qp.kkt.solve(act, rhs, whole), act

    @staticmethod
    def _wrong_sign(
        qp: _Qp, sol: np.ndarray, act: np.ndarray, work_lo: np.ndarray, work_hi: np.ndarray
    ) -> np.ndarray:
        """Per row of M, how far its multiplier has the wrong sign (> 0: drop it). With the
        Lagrangian f + kappa' c, kappa <= 0 at a lower limit and >= 0 at an upper one."""
        k_m = np.zeros(qp.m_lo.size)
        k_m[act] = sol[qp.base :]
        return np.where(work_lo & ~qp.fixed, k_m, 0.0) - np.where(work_hi, k_m, 0.0)

    # PIQP's ways to the convex coordination QP, tried in turn (``_qp_interior``): the
    # consensus slack as unknowns with the cost scaled too, then substituted (mu A'A added
    # to the Hessian) with PIQP's default scaling. Neither solves every QP: substituted,
    # P's entries reach 1e9 once mu is 1e6, and case1354pegase's QPs from ALADIN's
    # iteration 11 stopped at the iteration limit (dual residual 50-4,300), which cost the
    # primal active-set method 26-200 rounds each (up to 94 s); with the slack unknowns
    # they take 27-30 iterations, but case2869pegase's third QP (mu 4e3) took 121, which
    # the substituted form solves in 28. Solved ones take 22-58 iterations. Third, the
    # slack form with PIQP's default scaling: case2869pegase's QP at ALADIN's iteration 8
    # (16 graph areas, mu 1.6e6-1.3e8; piqp 0.7.0) took 64 iterations cost-scaled and was
    # not solved substituted in 200; default, 26.
    PIQP_FORMS = (("slack", True), ("substituted", False), ("slack", False))
    PIQP_MAX_ITER = 60
    # Where no form solves the QP, the attempt with the least dual residual among those
    # feasible to this still starts the active-set method (from dy = 0 and the limits,
    # case2869pegase's QP above ran its primal rounds for minutes).
    PIQP_FEASIBLE = 1e-8

    def _qp_interior(
        self, qp: _Qp, n_ineq: int
    ) -> tuple[np.ndarray, ...] | None:
        """The active set of the convex coordination QP from PIQP (an interior-point QP
        solver), as (lower, upper) masks over the rows of M, its solution dy, and its
        multipliers of the equality rows and of the rows of M (PIQP's Lagrangian is
        c + P x + A' y + G' (z_u - z_l) + (z_bu - z_bl), ours f + kappa' c: y, z_u - z_l);
        where each of ``PIQP_FORMS`` stops unsolved, its best feasible point's (None if
        none is within ``PIQP_FEASIBLE``)."""
        import piqp

        m_rows, j_eq, h, u, a, grad, y, lam, mu, r_eq, m_lo, m_hi, fixed, _, _ = qp
        n, r, nc = h.shape[0], u.shape[1], a.shape[0]
        # With the Hessian's low-rank part as unknowns w = u' dy (cost 1/2 |w|^2), P is
        # indefinite in (dy, w) where h is -h_i's part, but the QP is convex on the rows
        # w = u' dy, and PIQP's regularized KKT steps solve it (the 1,000-bus feeder's and
        # case1354pegase's flipped QPs in 22-28 iterations, as with the dense flip).
        lim = np.flatnonzero(np.isfinite(m_lo[:n_ineq]) | np.isfinite(m_hi[:n_ineq]))
        zero = sp.csr_matrix
        x_lo, x_hi = m_lo[n_ineq:], m_hi[n_ineq:]
        best, best_dual = None, np.inf
        for form, scale_cost in self.PIQP_FORMS:
            if form == "slack":  # unknowns (dy, w, s), s = A (y + dy)
                extra = r + nc
                p_mat = sp.block_diag([sp.triu(h), sp.identity(r), sp.diags(mu)], format="csc")
                c = np.r_[grad, np.zeros(r), lam]
                a_eq = sp.vstack([sp.hstack([j_eq, zero((j_eq.shape[0], extra))]),
                                  sp.hstack([u.T, -sp.identity(r), zero((r, nc))]),
                                  sp.hstack([a, zero((nc, r)), -sp.identity(nc)])],
                                 format="csc")
                b_eq = np.r_[r_eq, np.zeros(r), -(a @ y)]
            else:  # unknowns (dy, w)
                extra = r
                p_mat = sp.block_diag([sp.triu(h + a.T @ sp.diags(mu) @ a), sp.identity(r)],
                                      format="csc")
                c = np.r_[grad + a.T @ (lam + mu * (a @ y)), np.zeros(r)]
                a_eq = sp.vstack([sp.hstack([j_eq, zero((j_eq.shape[0], r))]),
                                  sp.hstack([u.T, -sp.identity(r)])], format="csc")
                b_eq = np.r_[r_eq, np.zeros(r)]
            g_mat = sp.hstack([m_rows[lim], zero((lim.size, extra))], format="csc")
            free = np.full(extra, np.inf)
            solver = piqp.SparseSolver()
            solver.settings.verbose = False
            solver.settings.eps_abs = solver.settings.eps_rel = 1e-9
            solver.settings.preconditioner_scale_cost = scale_cost
            solver.settings.max_iter = self.PIQP_MAX_ITER
            solver.setup(p_mat, c, a_eq, b_eq, g_mat, m_lo[lim], m_hi[lim],
                         np.r_[x_lo, -free], np.r_[x_hi, free])
            status = solver.solve()
            info = solver.result.info
            log.debug("PIQP (%s): %s in %d iterations", form, status, info.iter)
            if status == piqp.PIQP_SOLVED:
                res = solver.result
                break
            if info.primal_res <= self.PIQP_FEASIBLE and info.dual_res < best_dual:
                r_ = solver.result  # copied: the solver goes with the next form
                best = SimpleNamespace(**{k: getattr(r_, k).copy()
                                          for k in ("x", "y", "z_l", "z_u", "z_bl", "z_bu")})
                best_dual = info.dual_res
        else:
            if best is None:
                return None
            log.debug("PIQP not solved: its best point (dual residual %.1e) goes on", best_dual)
            res = best
        v = m_rows @ res.x[:n]
        z_lo, z_hi = np.zeros(m_lo.size), np.zeros(m_lo.size)
        z_lo[lim], z_hi[lim] = res.z_l, res.z_u
        z_lo[n_ineq:], z_hi[n_ineq:] = res.z_bl[:n], res.z_bu[:n]
        # Complementarity: at each limit either the slack or the multiplier is ~0.
        act_lo = fixed | (z_lo > v - m_lo)
        act_hi = ~act_lo & (z_hi > m_hi - v)
        return act_lo, act_hi, res.x[:n].copy(), res.y[: j_eq.shape[0]].copy(), z_hi - z_lo

    HELD_FEASIBLE = 1e-6  # (p.u.) how far the held working set's point may break a limit

    def _held_or_piqp(
        self, qp: _Qp, interior: tuple[np.ndarray, ...]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The step where no working set settles the convexified QP: the KKT solve with
        PIQP's working set held exactly, if that point keeps the QP's other limits (to
        ``HELD_FEASIBLE``); else PIQP's own point and multipliers, laid out as the KKT
        solve's (every finite limit a working row)."""
        sol, used = self._solve_on(qp, *interior[:2])
        dy = sol[: qp.h.shape[0]]
        v = qp.m_rows @ dy
        viol = float(np.max(np.maximum(qp.m_lo - v, v - qp.m_hi), initial=0.0))
        x, kappa_eq, kappa_m = interior[2:]
        log.info("coordination QP: PIQP's working set held: limits broken by %.1e, |dy| "
                 "%.1e; PIQP's point: |dy| %.1e", viol, float(np.max(np.abs(dy))),
                 float(np.max(np.abs(x))))
        if viol <= self.HELD_FEASIBLE:
            return dy, sol, used
        used = np.flatnonzero(np.isfinite(qp.m_lo) | np.isfinite(qp.m_hi))
        lam_qp = qp.lam + qp.mu * (qp.a @ (qp.y + x))
        return x, np.r_[x, lam_qp, kappa_eq, kappa_m[used]], used

    DROP_SHARE = 0.5

    def _qp_active_set(
        self, qp: _Qp, start: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, bool]:
        """The primal active-set method from ``start`` (a working set's lower and upper
        masks and a point of the QP's feasible set on them: PIQP's solution of the QP, or
        of its convexified copy, which has the same rows), else from dy = 0 with the rows
        within ``active_tol`` of a limit. From PIQP's solution of the convexified QP (and
        dropping several rows a round, below): case1354pegase's first exact QP (ALADIN's
        iteration 14) 89 rounds at T = 1 instead of 140, 281 at T = 5 instead of 500
        unsettled; case2869pegase's (16 areas, iteration 17), still one row a round, 293
        rounds in 22 s, where it had run 7.4 minutes from the limits and thrown consensus
        back to 2e-3."""
        m_rows, m_lo, m_hi = qp.m_rows, qp.m_lo, qp.m_hi
        s = self.settings
        n = qp.h.shape[0]
        if start is None:
            (work_lo, work_hi), dy = self._near_limits(qp), np.zeros(n)
        else:
            work_lo, work_hi, dy = start[0] | qp.fixed, start[1] & ~qp.fixed, start[2]
            work_hi &= ~work_lo
        sol = np.zeros(0)
        used = np.zeros(0, dtype=int)
        settled = False
        # The working sets whose stationary point the method has reached. On a convex QP
        # the objective falls from one to the next, so none comes again; on the exact
        # QP's indefinite one a set coming again is a cycle, which no further round
        # leaves (case2869pegase in 16 graph areas: at round 21 of 500, and at 211).
        reached: set[bytes] = set()
        for _round in range(s.qp_max_rounds):
            sol, used = self._solve_on(qp, work_lo, work_hi)
            p = sol[:n] - dy
            free = ~(work_lo | work_hi)
            v, mp = m_rows @ dy, m_rows @ p
            # Ratio test on the rows not in W; a row blocks only if the full step would cross
            # its limit by more than round-off (else degenerate rows cycle: drop, re-add).
            feas = 1e-10
            with np.errstate(divide="ignore", invalid="ignore"):
                t_lo = np.where(free & (mp < 0) & (v + mp < m_lo - feas), (m_lo - v) / mp, np.inf)
                t_hi = np.where(free & (mp > 0) & (v + mp > m_hi + feas), (m_hi - v) / mp, np.inf)
            t_block = float(min(t_lo.min(initial=np.inf), t_hi.min(initial=np.inf)))
            if t_block < 1.0:  # a blocking row: step to it and hold it
                t_block = max(t_block, 0.0)
                dy = dy + t_block * p
                work_lo |= t_lo <= t_block * (1 + 1e-12) + 1e-15
                work_hi |= t_hi <= t_block * (1 + 1e-12) + 1e-15
                continue
            dy = dy + p
            wrong = self._wrong_sign(qp, sol, used, work_lo, work_hi)
            worst = float(np.max(wrong, initial=0.0))
            if worst <= 1e-12:
                settled = True
                break
            key = np.packbits(work_lo).tobytes() + np.packbits(work_hi).tobytes()
            if key in reached:
                log.warning("coordination QP: the active-set method cycles (round %d)",
                            _round + 1)
                break
            reached.add(key)
            # Every row whose multiplier is within DROP_SHARE of the most wrong one goes:
            # the horizon's intervals and the areas are alike, and their rows' multipliers
            # with them (case1354pegase at T = 5 from PIQP's point: one row a round was
            # not settled in 500 rounds, 132 at T = 1).
            drop = wrong >= self.DROP_SHARE * worst
            work_lo[drop] = work_hi[drop] = False
        if not settled and _round + 1 == s.qp_max_rounds:
            log.warning("coordination QP: active set not settled in %d rounds", s.qp_max_rounds)
        self._last_work = (work_lo.copy(), work_hi.copy())
        return dy, sol, used, _round + 1, settled
