"""Participant generators in the solver (``Network.with_bid_generators``,
``EmpcInputs.gen_offers``): dispatchable generation at a bus whose P limits and cost come
with each run's offer, with its own Q limits, inverter rating and ramp limit.

- Without an offer it is off (P = Q = 0): the problem is the market without it.
- With one it is the same as a case generator of those limits and costs (an independent
  statement of what an offer is): the same objective, prices and dispatch.
- Its dispatch is a best response to its bus's LMP: P = (LMP - B) / 2A within its limits.
- An inverter's rating holds: P^2 + Q^2 <= S^2, binding where the offer is cheap.
- ALADIN meets the centralized solve with generators, step bids and quadratic bids at once.
- Without participant generators the model is the paper's (the day's agreement holds it)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import assert_matches_centralized

from solver.aladin import AladinSolver
from solver.cases import load_case_with_day
from solver.centralized import CentralizedSolver
from solver.inputs import EmpcInputs, GeneratorOffers, peak_index, window

T = 3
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


def _offers(on, a, b, c, p_min, p_max) -> GeneratorOffers:
    def rows(v) -> np.ndarray:
        return np.tile(np.asarray(v, float), (T, 1))

    return GeneratorOffers(on=np.tile(np.asarray(on, bool), (T, 1)), a_usd_per_mw2h=rows(a),
                           b_usd_per_mwh=rows(b), c_usd_per_h=rows(c), p_min_mw=rows(p_min),
                           p_max_mw=rows(p_max))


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
