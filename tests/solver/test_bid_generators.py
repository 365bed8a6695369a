"""Participant generators in the solver (``Network.with_bid_generators``,
``EmpcInputs.gen_offers``): dispatchable generation at a bus whose P limits and cost come
with each run's offer, with its own Q limits, inverter rating and ramp limit.

- Without an offer it is off (P = Q = 0): the problem is the market without it.
- With one it is the same as a case generator of those limits and costs (an independent
  statement of what an offer is): the same objective, prices and dispatch.
- Its dispatch is a best response to its bus's LMP: P = (LMP - B) / 2A within its limits.
- An inverter's rating holds: P^2 + Q^2 <= S^2, binding where the offer is cheap.
- ALADIN meets the centralized solve with generators, step bids and quadratic bids at once.
- Without participant generators the model is the paper's (the day's agreement holds it).

Step offers (``with_bid_generators(..., segments=K)``, ``GeneratorOffers.seg_mw`` and
``seg_price_usd_per_mwh``): P is the sum of the steps taken, each in [0, its MW] at its price.

- Offers without steps on a network that allows them solve as on one that does not.
- One step of w MW at p $/MWh is the offer A = 0, B = p, p_max = w (the same problem).
- A step is a best response to its bus's LMP: taken whole below it, not at all above.
- The offer's cost in the objective is the area under its steps up to P (by hand).
- ALADIN meets the centralized solve with step offers (one off in an interval, one with
  steps of 0 MW in another) next to a quadratic offer."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import assert_matches_centralized

from solver.aladin import AladinSolver
from solver.cases import load_case_with_day
from solver.centralized import CentralizedSolver
from solver.formulation import generator_c1, generator_cost_usd_per_h
from solver.inputs import EmpcInputs, GeneratorOffers, peak_index, window

T = 3
K = 3  # the steps of a step offer
BUSES = (9, 4, 11)  # lebanon13's bus numbers: two in one area, one in the other


@pytest.fixture(scope="module")
def market() -> tuple:
    """lebanon13 at its peak, T = 3, and the same network with three participant
    generators (the third with an inverter rating of 0.1 MVA)."""
    net, prof = load_case_with_day("lebanon13")
    inp = window(net, prof, min(peak_index(prof), prof.n - T), T)
    idx = np.array([net.bus_index(b) for b in BUSES])
    gen_net = net.with_bid_generators(idx, q_min_mvar=[-0.1, -0.2, -0.3],
                                      q_max_mvar=[0.1, 0.2, 0.3],
                                      s_max_mva=[np.inf, np.inf, 0.1],
                                      ramp_mw_per_h=[np.inf, np.inf, np.inf])
    return net, gen_net, inp


@pytest.fixture(scope="module")
def stepped(market) -> tuple:
    """``market``'s network with the same three participant generators, each allowed K
    steps, and the market's LMPs at their buses without them (T, 3)."""
    net, gen_net, inp = market
    idx = np.array([net.bus_index(b) for b in BUSES])
    step_net = net.with_bid_generators(idx, q_min_mvar=[-0.1, -0.2, -0.3],
                                       q_max_mvar=[0.1, 0.2, 0.3],
                                       s_max_mva=[np.inf, np.inf, 0.1],
                                       ramp_mw_per_h=[np.inf, np.inf, np.inf], segments=K)
    lmp = _solve(net, inp).lmp_usd_per_mwh[:, idx]
    return step_net, inp, lmp


def _offers(on, a, b, c, p_min, p_max, seg_mw=None, seg_price=None) -> GeneratorOffers:
    def rows(v) -> np.ndarray:
        return np.tile(np.asarray(v, float), (T, 1))

    def steps(v) -> np.ndarray | None:  # (n_bid, K) every interval
        return None if v is None else np.tile(np.asarray(v, float), (T, 1, 1))

    return GeneratorOffers(on=np.tile(np.asarray(on, bool), (T, 1)), a_usd_per_mw2h=rows(a),
                           b_usd_per_mwh=rows(b), c_usd_per_h=rows(c), p_min_mw=rows(p_min),
                           p_max_mw=rows(p_max), seg_mw=steps(seg_mw),
                           seg_price_usd_per_mwh=steps(seg_price))


def _step_offers(mw, price, on=(True, True, True)) -> GeneratorOffers:
    """Step offers ((3, K) MW and $/MWh): A = B = C = 0, P in [0, the sum of the steps]."""
    mw = np.asarray(mw, float)
    return _offers(on, [0.0] * 3, [0.0] * 3, [0.0] * 3, [0.0] * 3, mw.sum(axis=1), mw, price)


def _with(inp: EmpcInputs, net, offers: GeneratorOffers) -> EmpcInputs:
    pg_prev = np.r_[inp.pg_prev_mw, np.full(net.gens.n - inp.pg_prev_mw.size, np.nan)]
    return replace(inp, gen_offers=offers, pg_prev_mw=pg_prev)


def _solve(net, inp):
    res = CentralizedSolver(net, T, inp.dt_h).solve(inp)
    assert res.ok, res.message
    return res


def test_a_generator_without_an_offer_is_off(market):
    net, gen_net, inp = market
    ref = _solve(net, inp)
    res = _solve(gen_net, _with(inp, gen_net, _offers([False] * 3, [10] * 3, [0] * 3,
                                                      [5] * 3, [0.05] * 3, [0.5] * 3)))
    bid = gen_net.gens.bidding
    np.testing.assert_allclose(res.pg_mw[:, bid], 0.0, atol=1e-9)
    np.testing.assert_allclose(res.qg_mvar[:, bid], 0.0, atol=1e-9)
    assert res.objective == pytest.approx(ref.objective, rel=1e-9)  # its C not paid either
    np.testing.assert_allclose(res.lmp_usd_per_mwh, ref.lmp_usd_per_mwh, atol=1e-6)


def test_an_offer_is_a_generator_of_those_limits_and_costs(market):
    net, gen_net, inp = market
    a, b, c = [60.0, 90.0, 10.0], [35.0, 80.0, 20.0], [1.5, 0.0, 2.0]
    p_min, p_max = [0.0, 0.02, 0.0], [0.4, 0.3, 0.25]
    res = _solve(gen_net, _with(inp, gen_net, _offers([True] * 3, a, b, c, p_min, p_max)))
    g, bid = gen_net.gens, gen_net.gens.bidding
    case_net = replace(gen_net, gens=replace(
        g, bid=None, c2=np.r_[g.c2[:-3], a], c1=np.r_[g.c1[:-3], b], c0=np.r_[g.c0[:-3], c],
        pmin_mw=np.r_[g.pmin_mw[:-3], p_min], pmax_mw=np.r_[g.pmax_mw[:-3], p_max]))
    ref = _solve(case_net, _with(inp, case_net, _offers([False] * 3, *[[0] * 3] * 5)))
    assert res.objective == pytest.approx(ref.objective, rel=1e-8)
    np.testing.assert_allclose(res.lmp_usd_per_mwh, ref.lmp_usd_per_mwh, atol=1e-5)
    np.testing.assert_allclose(res.pg_mw, ref.pg_mw, atol=1e-6)
    assert np.all(res.pg_mw[:, bid[0]] > 0.01)  # the cheap one runs: not an empty test


def test_a_generator_runs_where_its_marginal_cost_meets_its_bus_price(market):
    """A = 100: P* = (LMP - B) / 200 within [0, 0.5]; B = 5000 $/MWh (above every LMP):
    at its P min; a generator at its P max when its marginal cost stays below the LMP."""
    _, gen_net, inp = market
    a, b, p_min, p_max = [100.0, 1.0, 100.0], [40.0, 1000.0, 10.0], [0.0, 0.03, 0.0], \
        [0.5, 0.3, 0.05]
    res = _solve(gen_net, _with(inp, gen_net, _offers([True] * 3, a, b, [0.0] * 3, p_min,
                                                      p_max)))
    bid = gen_net.gens.bidding
    lmp = res.lmp_usd_per_mwh[:, gen_net.gens.bus[bid]]
    want = np.clip((lmp - np.array(b)) / (2 * np.array(a)), p_min, p_max)
    np.testing.assert_allclose(res.pg_mw[:, bid], want, atol=1e-4)
    assert np.all((want[:, 0] > 0.05) & (want[:, 0] < 0.45))  # between its limits
    assert np.allclose(want[:, 1], 0.03) and np.allclose(want[:, 2], 0.05)


def test_an_inverters_rating_holds_and_binds(market):
    """The third generator (S = 0.1 MVA) offers 0.25 MW at 1 $/MWh: it runs at its rating."""
    _, gen_net, inp = market
    res = _solve(gen_net, _with(inp, gen_net, _offers(
        [False, False, True], [0.0] * 3, [1.0] * 3, [0.0] * 3, [0.0] * 3, [0.5, 0.3, 0.25])))
    j = gen_net.gens.bidding[2]
    s2 = res.pg_mw[:, j] ** 2 + res.qg_mvar[:, j] ** 2
    assert np.all(s2 <= 0.1**2 * (1 + 1e-6))
    np.testing.assert_allclose(s2, 0.1**2, rtol=1e-4)
    assert np.all(res.pg_mw[:, j] > 0.09)


def test_aladin_meets_the_centralized_solve_with_every_kind_of_offer(market):
    """Participant generators (one of them rated), four step bids and three quadratic bids,
    on lebanon13's two areas."""
    _, gen_net, inp = market
    nd, K = gen_net.demand.n, 3
    snet = replace(gen_net, demand=replace(gen_net.demand, segments=K))
    steps = np.isin(np.arange(nd), [0, 2, 3, 5])
    seg_mw = np.where(steps[None, :, None], np.array([0.03, 0.05, 0.08])[None, None, :], 0.0)
    seg_mw = np.repeat(seg_mw, T, axis=0)
    price = np.broadcast_to(np.array([30.0, 60.0, 150.0]), seg_mw.shape).copy()
    vg_max = np.where(steps[None, :], 0.0, 0.3).repeat(T, axis=0)
    keep = np.where(steps[None, :], 0.0, 1.0)
    stepped = replace(inp, seg_mw=seg_mw, seg_price_usd_per_mwh=price, vg_max_mw=vg_max,
                      bid_a=inp.bid_a * keep, bid_b=inp.bid_b * keep, bid_c=inp.bid_c * keep)
    full = _with(stepped, snet, _offers([True] * 3, [100.0, 60.0, 10.0], [40.0, 70.0, 20.0],
                                        [1.0, 0.0, 0.5], [0.0, 0.02, 0.0], [0.5, 0.3, 0.25]))
    ref = _solve(snet, full)
    with AladinSolver(snet, T, inp.dt_h) as solver:
        res = solver.solve(full)
    assert_matches_centralized(res, ref, max_iterations=30, lmp_atol=1e-3)
    np.testing.assert_allclose(res.pg_mw, ref.pg_mw, atol=1e-4)
    np.testing.assert_allclose(res.pvg_mw, ref.pvg_mw, atol=1e-4)
    assert np.all(ref.pg_mw[:, snet.gens.bidding[0]] > 0.01)


def test_offers_without_steps_solve_as_on_a_network_without_steps(market, stepped):
    """Quadratic offers on the network whose offers may have steps: without any (None), and
    with steps of 0 MW, the same problem as on ``market``'s network (K = 0)."""
    _, gen_net, inp = market
    step_net = stepped[0]
    quad = dict(on=[True, True, False], a=[60.0, 90.0, 10.0], b=[35.0, 80.0, 20.0],
                c=[1.5, 0.0, 2.0], p_min=[0.0, 0.02, 0.0], p_max=[0.4, 0.3, 0.25])
    ref = _solve(gen_net, _with(inp, gen_net, _offers(**quad)))
    for seg_mw in (None, np.zeros((3, K))):
        res = _solve(step_net, _with(inp, step_net, _offers(
            **quad, seg_mw=seg_mw, seg_price=None if seg_mw is None else seg_mw + 5.0)))
        assert res.objective == pytest.approx(ref.objective, rel=1e-9)
        np.testing.assert_allclose(res.lmp_usd_per_mwh, ref.lmp_usd_per_mwh, atol=1e-6)
        np.testing.assert_allclose(res.pg_mw, ref.pg_mw, atol=1e-7)
    assert np.all(ref.pg_mw[:, gen_net.gens.bidding[0]] > 0.01)


def test_one_step_is_the_offer_of_its_mw_at_its_price(market, stepped):
    """Each generator offers w MW at p $/MWh: once as A = 0, B = p, p_max = w, once as one
    step (its other steps 0 MW)."""
    _, gen_net, inp = market
    step_net = stepped[0]
    w, p = np.array([0.2, 0.15, 0.05]), np.array([40.0, 90.0, 20.0])
    ref = _solve(gen_net, _with(inp, gen_net, _offers([True] * 3, [0.0] * 3, p, [0.0] * 3,
                                                      [0.0] * 3, w)))
    mw, price = np.zeros((3, K)), np.full((3, K), 1e3)
    mw[:, 1], price[:, 1] = w, p
    res = _solve(step_net, _with(inp, step_net, _step_offers(mw, price)))
    assert res.objective == pytest.approx(ref.objective, rel=1e-8)
    np.testing.assert_allclose(res.lmp_usd_per_mwh, ref.lmp_usd_per_mwh, atol=1e-4)
    np.testing.assert_allclose(res.pg_mw, ref.pg_mw, atol=1e-6)
    bid = gen_net.gens.bidding
    assert np.all(ref.pg_mw[:, bid[0]] > 0.19) and np.all(ref.pg_mw[:, bid[1]] < 1e-4)


def test_a_step_is_taken_whole_below_its_bus_price_and_not_above(stepped):
    """Steps of 10 kW (too small to move the price much) at prices around each generator's
    bus LMP of the market without them, in no price order: each taken whole where its
    price is below the LMP the solve ends with, not at all above, P their sum."""
    step_net, inp, before = stepped
    offsets = np.array([20.0, -20.0, -5.0])  # $/MWh from the bus's LMP
    price = before.mean(axis=0)[:, None] + offsets[None, :]
    mw = np.full((3, K), 0.01)
    res = _solve(step_net, _with(inp, step_net, _step_offers(mw, price)))
    bid = step_net.gens.bidding
    after = res.lmp_usd_per_mwh[:, step_net.gens.bus[bid]]
    gap = price[None, :, :] - after[:, :, None]
    assert np.all(np.abs(gap) > 0.5)  # no step within 0.5 $/MWh of its price: none partly
    want = ((gap < 0) * mw[None]).sum(axis=2)
    np.testing.assert_allclose(res.pg_mw[:, bid], want, atol=1e-6)
    np.testing.assert_allclose(want, 0.02)  # the two cheap steps, never the dear one


def _area_under_steps(p_mw: np.ndarray, mw: np.ndarray, price: np.ndarray) -> np.ndarray:
    """(T, n) $/h of P MW along each offer's steps cheapest first ((n, K) steps)."""
    order = np.argsort(price, axis=1)
    mw, price = np.take_along_axis(mw, order, 1), np.take_along_axis(price, order, 1)
    start = np.cumsum(mw, axis=1) - mw  # where each step begins
    taken = np.clip(p_mw[:, :, None] - start[None], 0.0, mw[None])
    return (taken * price[None]).sum(axis=2)


def test_a_step_offers_cost_is_the_area_under_its_steps(stepped):
    """The objective, recomputed by hand from the dispatch: the substation's cost at the
    wholesale price, the participants' bids, and for each step offer the area under its
    steps up to its P: the third generator's rating (0.1 MVA) cuts its second step, taken
    in part."""
    step_net, inp, _ = stepped
    mw = np.array([[0.03, 0.01, 0.02], [0.05, 0.02, 0.0], [0.06, 0.08, 0.01]])
    price = np.array([[200.0, 10.0, 40.0], [0.0, 30.0, 5.0], [20.0, 60.0, 400.0]])
    full = _with(inp, step_net, _step_offers(mw, price))
    res = _solve(step_net, full)
    bid = step_net.gens.bidding
    c1 = generator_c1(step_net, full)
    steps = _area_under_steps(res.pg_mw[:, bid], mw, price)
    pvg = res.pvg_mw
    by_hand = sum(generator_cost_usd_per_h(step_net, c1[k], res.pg_mw[k], res.qg_mvar[k])
                  + float(np.sum(inp.bid_a[k] * pvg[k] ** 2 + inp.bid_b[k] * pvg[k]
                                 + inp.bid_c[k])) + float(steps[k].sum()) for k in range(T))
    assert res.objective == pytest.approx(by_hand, rel=1e-9, abs=1e-6)
    assert steps.sum() > 1.0  # the steps' cost counts: not a test of a 0
    np.testing.assert_allclose(res.pg_mw[:, bid[:2]], [[0.03, 0.07]] * T, atol=1e-6)
    assert np.all((res.pg_mw[:, bid[2]] > 0.07) & (res.pg_mw[:, bid[2]] <= 0.1 + 1e-6))


def test_aladin_meets_the_centralized_solve_with_step_offers(stepped):
    """Step offers in both areas (bus 9's off in interval 1; bus 4's a quadratic offer, its
    steps 0 MW, in interval 2) and a quadratic offer (bus 11), on lebanon13's two areas."""
    step_net, inp, _ = stepped
    mw = np.array([[0.03, 0.05, 0.08], [0.1, 0.05, 0.02], [0.0, 0.0, 0.0]])
    price = np.array([[30.0, 60.0, 150.0], [50.0, 20.0, 90.0], [0.0, 0.0, 0.0]])
    offers = _offers([True] * 3, [0.0, 0.0, 10.0], [0.0, 0.0, 20.0], [0.0, 0.0, 0.5],
                     [0.0] * 3, [*mw[:2].sum(axis=1), 0.25], mw, price)
    on, a, b, p_max, seg_mw = (offers.on.copy(), offers.a_usd_per_mw2h.copy(),
                               offers.b_usd_per_mwh.copy(), offers.p_max_mw.copy(),
                               offers.seg_mw.copy())
    on[1, 0] = False
    a[2, 1], b[2, 1], p_max[2, 1], seg_mw[2, 1] = 60.0, 35.0, 0.3, 0.0
    full = _with(inp, step_net, replace(offers, on=on, a_usd_per_mw2h=a, b_usd_per_mwh=b,
                                        p_max_mw=p_max, seg_mw=seg_mw))
    ref = _solve(step_net, full)
    with AladinSolver(step_net, T, inp.dt_h) as solver:
        res = solver.solve(full)
    assert_matches_centralized(res, ref, max_iterations=30, lmp_atol=1e-3)
    np.testing.assert_allclose(res.pg_mw, ref.pg_mw, atol=1e-4)
    bid = step_net.gens.bidding
    # What each offer means, in the distributed solve too: the cheap steps (below the
    # LMPs of about 74 $/MWh) taken, the dear not; off is off; the quadratic offer of
    # interval 2 at (LMP - B) / 2A.
    want = np.array([[0.08, 0.15], [0.0, 0.15], [0.08, 0.0]])
    lmp = res.lmp_usd_per_mwh[2, step_net.gens.bus[bid[1]]]
    want[2, 1] = (lmp - 35.0) / 120.0
    np.testing.assert_allclose(res.pg_mw[:, bid[:2]], want, atol=1e-4)
    assert 0.2 < want[2, 1] < 0.3
