"""The coordination QP in the coupling space (solver/condense.py) against the whole QP.

Each area condenses its block onto its consensus rows; the coordinator solves only the
coupled system of those rows. The references here assemble the whole QP (every area's
block and the consensus rows) and solve it in one piece: the condensed answers must be
the same, and ALADIN with the condensed coordinators must still meet the centralized solve.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from conftest import assert_matches_centralized, matpower_path

from solver import condense
from solver.aladin import AladinSettings, AladinSolver
from solver.cases import case_profiles_path, load_case
from solver.centralized import CentralizedSolver
from solver.inputs import constant_profiles, peak_index, read_profiles, window
from solver.network import graph_areas


def _lebanon13():
    net = load_case("lebanon13")
    prof = read_profiles(case_profiles_path("lebanon13"), net)
    return net, window(net, prof, peak_index(prof), 5)


def _case30():
    net = load_case(matpower_path("case30"))
    return net, window(net, constant_profiles(net, 1), 0, 1)


def _case118():
    net = load_case(matpower_path("case118"))
    net = net.with_areas(graph_areas(net, 4))
    return net, window(net, constant_profiles(net, 1), 0, 1)


def _first_steps(net, inp, coordinator="full"):
    """An ALADIN solver and its areas' first local steps (with sensitivities)."""
    solver = AladinSolver(net, inp.T, inp.dt_h, AladinSettings(coordinator=coordinator))
    starts = solver._begin(inp)
    lam = np.zeros(solver.part.n_cons)
    steps = solver.pool.call(
        "step", [(lam[r], starts[i], 1e2) for i, r in enumerate(solver.rows_of)])
    assert all(st.status == "optimal" for st in steps)
    return solver, steps, lam


@pytest.mark.parametrize("make", [_lebanon13, _case30], ids=["lebanon13 T=5", "case30 T=1"])
def test_condensed_step_is_the_whole_kkt_solve(make):
    """For a working set of the fixed variables and the limits binding at the local
    solutions with nonzero multipliers, the condensed solve (area Schur complements + the
    coupled system with D taken out) equals one sparse solve of the whole KKT system.
    lebanon13's area 2 has no reference bus: alone it is singular."""
    net, inp = make()
    solver, steps, lam = _first_steps(net, inp)
    mu = 1e3
    blocks = []
    for st, agent in zip(steps, solver.pool.agents, strict=True):
        lbx, ubx, lbg, ubg = agent._bounds
        ineq = np.flatnonzero(lbg != ubg)
        mult = np.r_[st.lam_g[ineq], agent._last[2]]  # the local multipliers of M's rows
        work = (mult < -1e-6, mult > 1e-6)
        blocks.append(condense.AreaBlock(
            condense.flip(st.hess, 1e-4), st.jac, st.grad, st.g, st.y, agent._bounds,
            agent._cons_col, agent._cons_sign, work, 1e-6))
        act = np.flatnonzero(blocks[-1].work_lo | blocks[-1].work_hi)
        c = sp.vstack([blocks[-1].j_eq, blocks[-1].m_rows[act]]).toarray()
        assert np.linalg.matrix_rank(c) == c.shape[0]  # independent rows
    lam_qp, eff = condense.solve_coupled([b.condense() for b in blocks], solver.rows_of, lam, mu)
    works = [(b.work_lo.copy(), b.work_hi.copy()) for b in blocks]  # expand may change them
    dys = [b.expand(e)[0] for b, e in zip(blocks, eff, strict=True)]
    # The whole KKT: [H_i C_i'; C_i -eps] per area, the consensus rows A y - s = 0 with
    # s = (lam_qp - lam) / mu eliminated: sum_i A_i dy_i - lam_qp / mu = -A y - lam / mu.
    kkts, rhss, a_cols = [], [], []
    for b, a, (lo, hi) in zip(blocks, solver.part.consensus, works, strict=True):
        act = np.flatnonzero(lo | hi)
        c = sp.vstack([b.j_eq, b.m_rows[act]])
        na = c.shape[0]
        kkts.append(sp.bmat([[b.h, c.T], [c, -condense.EPS_C * sp.identity(na)]]))
        rhss.append(np.r_[-b.grad, b.r_eq, np.where(lo[act], b.m_lo[act], b.m_hi[act])])
        a_cols.append(sp.hstack([a, sp.csr_matrix((a.shape[0], na))]))
    whole_a = sp.hstack(a_cols)
    y_all = np.concatenate([np.r_[b.y, np.zeros(k.shape[0] - b.n)]
                            for b, k in zip(blocks, kkts, strict=True)])
    n = whole_a.shape[1]
    whole = sp.bmat([[sp.block_diag(kkts), whole_a.T],
                     [whole_a, -sp.identity(whole_a.shape[0]) / mu]], format="csc")
    sol = spla.spsolve(whole, np.r_[np.concatenate(rhss), -(whole_a @ y_all) - lam / mu])
    assert np.max(np.abs(sol[n:] - lam_qp)) <= 1e-7 * max(1.0, np.max(np.abs(lam_qp)))
    off = 0
    for b, k, dy in zip(blocks, kkts, dys, strict=True):
        assert np.max(np.abs(sol[off : off + b.n] - dy)) <= 1e-7 * max(1.0, np.max(np.abs(dy)))
        off += k.shape[0]
    solver.close()


def test_interior_point_coordinator_solves_the_same_qp_as_the_active_set_one():
    """Same convex coordination QP (Hessians flipped), two methods: the active-set QP on
    the whole problem, and the interior-point method in the coupling space."""
    net, inp = _case30()
    full, steps, lam = _first_steps(net, inp)
    mu = 1e3
    dy_full, lam_full, _, _ = full._coordinate(steps, [st.y for st in steps], lam, mu, 1.0).step
    settings = AladinSettings(coordinator="interior", convexify="flip")
    interior = AladinSolver(net, inp.T, inp.dt_h, settings)
    interior._begin(inp)
    for mine, theirs, st in zip(interior.pool.agents, full.pool.agents, steps, strict=True):
        mine._full, mine._last = st, theirs._last  # the same local solutions
    full.close()
    done = interior._coordinate(steps, [st.y for st in steps], lam, mu, 1.0)
    dy_int, lam_int, _, _ = done.step
    assert done.rounds < settings.interior_iter  # converged, no fall-back
    interior.close()
    for a, b in zip(dy_full, dy_int, strict=True):
        assert np.max(np.abs(a - b)) <= 1e-6
    assert np.max(np.abs(lam_full - lam_int)) <= 1e-5 * max(1.0, np.max(np.abs(lam_full)))


def test_an_exact_qp_that_does_not_settle_takes_the_convexified_qps_step(caplog, monkeypatch):
    """Once consensus is below ``flip_until`` the QP has the exact Hessians; if its primal
    active-set rounds do not settle (cut to one here) and neither does the QP with a
    proximal term (``AladinSolver._proximal``, taken out here), the step is the
    convexified QP's: the same as the coordinator's answer to that QP (flipped Hessians)
    from the same point, with the multipliers of that QP."""
    monkeypatch.setattr(AladinSolver, "PROX_DELTAS", ())
    net, inp = _case118()
    full, steps, lam = _first_steps(net, inp)
    mu, ys = 1e3, [st.y for st in steps]
    flipped = full._coordinate(steps, ys, lam, mu, 1.0).step
    full._last_work = None
    full.settings = replace(full.settings, qp_max_rounds=1, qp_guess_rounds=1)
    with caplog.at_level("INFO", logger="dempc.aladin"):
        exact = full._coordinate(steps, ys, lam, mu, 0.1 * full.settings.flip_until).step
    full.close()
    assert "the exact QP did not settle" in caplog.text
    for a, b in zip(flipped[0], exact[0], strict=True):
        assert np.max(np.abs(a - b)) <= 1e-6 * max(1.0, np.max(np.abs(a)))
    assert np.max(np.abs(flipped[1] - exact[1])) <= 1e-6 * max(1.0, np.max(np.abs(flipped[1])))


def _no_working_set_settles(monkeypatch) -> None:
    """No guessing rounds from PIQP's working set, and the primal active-set method cut
    to one unsettled round (its point dy = 0)."""
    guess = AladinSolver._qp_guess

    def no_guess_from_piqp(self, qp, from_limits=True, rounds=None):
        return None if from_limits else guess(self, qp, from_limits, rounds)

    def unsettled(self, qp, start=None):
        sol, used = self._solve_on(qp, *self._near_limits(qp))
        return np.zeros(qp.h.shape[0]), sol, used, 1, False

    monkeypatch.setattr(AladinSolver, "_qp_guess", no_guess_from_piqp)
    monkeypatch.setattr(AladinSolver, "_qp_active_set", unsettled)


def test_a_convexified_qp_that_does_not_settle_takes_piqps_working_set(caplog, monkeypatch):
    """Above ``flip_until`` the QP is the convexified one; if neither the guessing rounds
    from PIQP's working set (taken out here) nor the primal active-set method (cut to one
    round) settle it, the step is the KKT solve with PIQP's working set held, not the
    primal method's last point (dy = 0 here): the same step as the QP's own solution
    where PIQP found its active set. Measured where it mattered: case2869pegase on a
    random partition into 6 areas (seed 4, T = 1), whose convexified QP at ALADIN's
    iteration 12 cycled at round 327 (PIQP stopped at its iteration limit): 38
    iterations with the cycling point's step, 28 with this one."""
    net, inp = _case118()
    full, steps, lam = _first_steps(net, inp)
    mu, ys = 1e3, [st.y for st in steps]
    solved = full._coordinate(steps, ys, lam, mu, 1.0).step
    _no_working_set_settles(monkeypatch)
    full._last_work = None
    with caplog.at_level("INFO", logger="dempc.aladin"):
        fallback = full._coordinate(steps, ys, lam, mu, 1.0).step
    full.close()
    assert "the convexified QP did not settle" in caplog.text
    for a, b in zip(solved[0], fallback[0], strict=True):
        assert np.max(np.abs(a - b)) <= 1e-6 * max(1.0, np.max(np.abs(a)))
    assert np.max(np.abs(solved[1] - fallback[1])) <= 1e-6 * max(1.0, np.max(np.abs(solved[1])))


def test_a_held_working_set_that_breaks_limits_gives_way_to_piqps_point(caplog, monkeypatch):
    """As above, but PIQP's working set, held exactly, breaks the QP's other limits (here:
    a working set of the fixed rows only, whose KKT point ignores every limit): the step is
    then PIQP's own point and multipliers, which solve the QP. Measured where it mattered:
    case2869pegase on a random partition into 3 areas (seed 1, T = 5), whose held set at
    ALADIN's iteration 11 broke limits by 17 p.u. (|dy| 2.6): consensus 1.2e-3 -> 2.3e-2
    and a local NLP failure at iteration 17; with PIQP's point, 22 iterations, gap 2.5e-8."""
    net, inp = _case118()
    full, steps, lam = _first_steps(net, inp)
    mu, ys = 1e3, [st.y for st in steps]
    solved = full._coordinate(steps, ys, lam, mu, 1.0).step
    _no_working_set_settles(monkeypatch)
    interior = AladinSolver._qp_interior

    def only_fixed_held(self, qp, n_ineq):
        got = interior(self, qp, n_ineq)
        return (qp.fixed.copy(), np.zeros_like(qp.fixed), *got[2:])

    monkeypatch.setattr(AladinSolver, "_qp_interior", only_fixed_held)
    full._last_work = None
    with caplog.at_level("INFO", logger="dempc.aladin"):
        fallback = full._coordinate(steps, ys, lam, mu, 1.0).step
    full.close()
    broken = [r.getMessage() for r in caplog.records if "working set held: limits" in r.message]
    assert broken and float(broken[0].split("broken by ")[1].split(",")[0]) > 1e-3
    for a, b in zip(solved[0], fallback[0], strict=True):
        assert np.max(np.abs(a - b)) <= 1e-6 * max(1.0, np.max(np.abs(a)))
    assert np.max(np.abs(solved[1] - fallback[1])) <= 1e-6 * max(1.0, np.max(np.abs(solved[1])))
    # PIQP's multipliers of g are the QP's too (the active rows' signs and sizes).
    for a, b in zip(solved[2], fallback[2], strict=True):
        assert np.max(np.abs(a - b)) <= 1e-5 * max(1.0, np.max(np.abs(a)))


def test_piqp_stopped_short_still_starts_the_active_set_method(monkeypatch, caplog):
    """Where no PIQP form solves the QP in ``PIQP_MAX_ITER`` (cut to 10 here), its best
    feasible point still gives the working set, and ALADIN meets the centralized solve in
    as many iterations (case118 in 4 areas: 13, measured)."""
    net, inp = _case118()
    ref = CentralizedSolver(net, 1, inp.dt_h).solve(inp)
    with AladinSolver(net, 1, inp.dt_h) as solver:
        whole = solver.solve(inp)
    monkeypatch.setattr(AladinSolver, "PIQP_MAX_ITER", 10)
    with caplog.at_level("DEBUG", logger="dempc.aladin"), AladinSolver(net, 1, inp.dt_h) as solver:
        short = solver.solve(inp)
    assert "PIQP not solved: its best point" in caplog.text
    assert_matches_centralized(short, ref)
    assert short.iterations <= whole.iterations + 2


SLOW = pytest.mark.slow  # 13-21 s each: pytest -m slow


@pytest.mark.parametrize(
    ("make", "coordinator"),
    [(_lebanon13, "interior"), (_lebanon13, "condensed"),
     pytest.param(_case30, "interior", marks=SLOW), (_case30, "condensed"),
     pytest.param(_case118, "interior", marks=SLOW),
     pytest.param(_case118, "condensed", marks=SLOW)],
    ids=["lebanon13 T=5 interior", "lebanon13 T=5 condensed", "case30 T=1 interior",
         "case30 T=1 condensed", "case118 4 areas T=1 interior", "case118 4 areas T=1 condensed"],
)
def test_aladin_with_the_coupling_space_coordinators_matches_centralized(make, coordinator):
    net, inp = make()
    ref = CentralizedSolver(net, inp.T, inp.dt_h).solve(inp)
    assert ref.ok
    with AladinSolver(net, inp.T, inp.dt_h, AladinSettings(coordinator=coordinator)) as al:
        res = al.solve(inp)
    assert_matches_centralized(res, ref, max_iterations=30)
    hist = res.history
    assert all(h["qp_rounds"] >= 1 for h in hist)
    # The coordinator's own time is the coupled system's, the areas' is theirs.
    assert all(h["local_max_seconds"] > 0 and h["qp_seconds"] >= 0 for h in hist)


def test_unknown_coordinator_is_refused():
    net, inp = _lebanon13()
    with pytest.raises(ValueError, match="coordinator"):
        AladinSolver(net, 5, inp.dt_h, replace(AladinSettings(), coordinator="dense"))


def test_dominant_convexification_is_positive_definite_and_keeps_the_sparsity():
    """``condense.dominant`` on case118's local Hessians (indefinite: the power-flow terms
    weighted by their multipliers): positive definite with its smallest eigenvalue >= the
    floor (Gershgorin), the same off-diagonal entries, the diagonal raised only on rows that
    were not dominant already; ``flip`` of the same matrix is far denser."""
    net, inp = _case118()
    solver, steps, _ = _first_steps(net, inp)
    solver.close()
    floor = 1e-4
    for st in steps:
        h = sp.csr_matrix((st.hess + st.hess.T) / 2)
        assert np.linalg.eigvalsh(h.toarray())[0] < -1e-3  # indefinite: something to do
        d = condense.dominant(h, floor)
        assert np.linalg.eigvalsh(d.toarray())[0] >= floor * (1 - 1e-9)
        off = sp.csr_matrix(d - sp.diags(d.diagonal()))
        np.testing.assert_array_equal((off - (h - sp.diags(h.diagonal()))).toarray(), 0.0)
        raised = d.diagonal() - h.diagonal()
        assert np.all(raised >= 0)
        row_off = np.asarray(abs(h).sum(axis=1)).ravel() - np.abs(h.diagonal())
        dominant_already = h.diagonal() >= floor + row_off
        assert dominant_already.any() and not dominant_already.all()
        np.testing.assert_array_equal(raised[dominant_already], 0.0)
        assert condense.flip(h, floor).nnz > 3 * d.nnz


def test_flip_split_is_the_flip_as_sparse_plus_low_rank():
    """``flip_split``: s + u u' is the eigenvalue flip of the whole matrix (|w| floored,
    by one dense decomposition here). A block of mostly negative eigenvalues keeps -h's
    entries in s, one of mostly positive ones h's, each with a correction of the minority's
    rank (and the near-zero eigenvalues'); a block of half and half is flipped dense into s,
    and the single variables take max(|h_jj|, floor)."""
    rng = np.random.default_rng(2)
    floor = 1e-4

    def block(k: int, n_neg: int) -> np.ndarray:  # a dense block with n_neg eigenvalues < 0
        q, _ = np.linalg.qr(rng.normal(size=(k, k)))
        w = np.r_[-rng.uniform(1, 5, n_neg), rng.uniform(1, 5, k - n_neg)]
        return (q * w) @ q.T

    blocks = [block(12, 10), block(12, 1), block(10, 5)]
    h = sp.block_diag([*blocks, np.diag([-3.0, 0.0, 2e-5])]).toarray()
    perm = rng.permutation(h.shape[0])  # the blocks interleaved, as in a real layout
    h = h[perm][:, perm]
    s, u = condense.flip_split(sp.csc_matrix(h), floor)
    w, v = np.linalg.eigh(h)
    np.testing.assert_allclose((s + u @ u.T).toarray(), (v * np.maximum(np.abs(w), floor)) @ v.T,
                               atol=1e-12)
    np.testing.assert_allclose(condense.flip(sp.csc_matrix(h), floor).toarray(),
                               (s + u @ u.T).toarray(), atol=1e-12)
    assert u.shape[1] == 2 + 1  # the two lifted blocks' minorities; the half-half is dense
    where = np.argsort(perm)  # each original index's place in h
    first, second = where[:12], where[12:24]
    np.testing.assert_allclose(s.toarray()[np.ix_(first, first)], -h[np.ix_(first, first)])
    np.testing.assert_allclose(s.toarray()[np.ix_(second, second)], h[np.ix_(second, second)])
    np.testing.assert_allclose(s.diagonal()[where[34:]], [3.0, floor, floor])


def test_flip_split_makes_a_block_past_the_flips_order_diagonally_dominant(monkeypatch):
    """A block of more than ``FLIP_MAX_ORDER`` variables (12 here, one of 20 and one of 8
    below it) is not flipped: its rows are ``dominant``'s (its entries, the diagonal
    raised to dominance), sparse and positive definite; the small block is flipped as
    before, exactly."""
    monkeypatch.setattr(condense, "FLIP_MAX_ORDER", 12)
    rng = np.random.default_rng(5)
    floor = 1e-4
    big = sp.random(20, 20, density=0.15, random_state=rng) - 2 * sp.identity(20)
    big = big + big.T + sp.diags(np.ones(19), 1) + sp.diags(np.ones(19), -1)  # connected
    q, _ = np.linalg.qr(rng.normal(size=(8, 8)))
    small = (q * np.r_[-rng.uniform(1, 5, 6), rng.uniform(1, 5, 2)]) @ q.T
    h = sp.block_diag([big, small]).tocsc()
    s, u = condense.flip_split(h, floor)
    full = (s + u @ u.T).toarray()
    np.testing.assert_allclose(full[:20, :20], condense.dominant(big, floor).toarray(), atol=1e-12)
    w, v = np.linalg.eigh(small)
    np.testing.assert_allclose(full[20:, 20:], (v * np.maximum(np.abs(w), floor)) @ v.T,
                               atol=1e-12)
    assert np.all(full[:20, 20:] == 0)
    assert np.linalg.eigvalsh(full)[0] >= floor * (1 - 1e-9)
    assert s[:20, :20].nnz == condense.dominant(big, floor).nnz  # no fill
    assert u.shape[1] <= 2  # the small block's minority only


@pytest.mark.parametrize("make", [_lebanon13, _case118], ids=["lebanon13 T=5", "case118 4 areas"])
def test_aladin_with_dominant_convexification_matches_centralized(make):
    """The full QP with the areas' Hessians made dominant instead of flipped: measured 8
    and 15 iterations (flip: 8 and 13; shift: 11 and 23)."""
    net, inp = make()
    ref = CentralizedSolver(net, inp.T, inp.dt_h).solve(inp)
    settings = AladinSettings(coordinator="full", convexify="dominant")
    with AladinSolver(net, inp.T, inp.dt_h, settings) as al:
        res = al.solve(inp)
    assert_matches_centralized(res, ref, max_iterations=20)


def test_unknown_convexification_is_refused():
    with pytest.raises(ValueError, match="'flip', 'shift' or 'dominant'"):
        condense.convexified(sp.identity(2, format="csc"), "mirror", 1e-4)
    net, inp = _lebanon13()  # at construction, not in the first QP of a solve
    with pytest.raises(ValueError, match="convexify 'mirror'"):
        AladinSolver(net, 5, inp.dt_h, AladinSettings(convexify="mirror"))
