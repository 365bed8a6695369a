"""Step bids in the solver (``ControllableDemand.segments``, ``EmpcInputs.seg_mw`` and
``seg_price_usd_per_mwh``): each step is a variable in [0, its MW] at its price, summed into
the participant's virtual generation.

- With no steps the model is the paper's, variable for variable (the day's agreement and
  every other test hold it); with steps of zero MW a quadratic market solves as without.
- One step of w MW at p $/MWh is the quadratic bid A = 0, B = p, p_flex = w: the same
  problem, so the same objective and prices (an independent statement of what a step is).
- A step is a best response to the participant's bus price: taken whole below the LMP, not
  at all above it.
- ALADIN meets the centralized solve on a market of step bids."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import assert_matches_centralized

from solver.aladin import AladinSolver
from solver.cases import load_case_with_day
from solver.centralized import CentralizedSolver
from solver.inputs import EmpcInputs, peak_index, window

T = 3
K = 3


@pytest.fixture(scope="module")
def market() -> tuple:
    """lebanon13 at its peak, T = 3, with its 7 participants."""
    net, prof = load_case_with_day("lebanon13")
    inp = window(net, prof, min(peak_index(prof), prof.n - T), T)
    return net, inp


def _with_steps(net, k: int = K):
    return replace(net, demand=replace(net.demand, segments=k))


def _steps(inp: EmpcInputs, mw: np.ndarray, price: np.ndarray, quadratic: np.ndarray
           ) -> EmpcInputs:
    """``inp`` where the participants not in ``quadratic`` bid the steps ``mw`` at ``price``
    ((n_dc, K), every interval) and nothing else."""
    nd = inp.bid_a.shape[1]
    steps = ~np.isin(np.arange(nd), quadratic)
    seg_mw = np.where(steps[None, :, None], mw[None], 0.0).repeat(inp.T, axis=0)
    vg_max = np.asarray(inp.vg_max_mw if inp.vg_max_mw is not None else
                        np.full((inp.T, nd), 0.3), float).copy()
    vg_max[:, steps] = 0.0
    zero = np.where(steps[None, :], 0.0, 1.0)
    return replace(inp, seg_mw=seg_mw, seg_price_usd_per_mwh=np.broadcast_to(
        price[None], seg_mw.shape).copy(), vg_max_mw=vg_max, bid_a=inp.bid_a * zero,
        bid_b=inp.bid_b * zero, bid_c=inp.bid_c * zero)


def test_steps_of_zero_mw_solve_as_the_model_without_steps(market):
    net, inp = market
    ref = CentralizedSolver(net, T, inp.dt_h).solve(inp)
    zero = np.zeros((net.demand.n, K))
    res = CentralizedSolver(_with_steps(net), T, inp.dt_h).solve(
        replace(inp, seg_mw=np.zeros((T, net.demand.n, K)),
                seg_price_usd_per_mwh=np.broadcast_to(zero + 50.0, (T, *zero.shape)).copy()))
    assert ref.ok and res.ok
    assert res.objective == pytest.approx(ref.objective, rel=1e-9)
    np.testing.assert_allclose(res.lmp_usd_per_mwh, ref.lmp_usd_per_mwh, atol=1e-6)
    np.testing.assert_allclose(res.pvg_mw, ref.pvg_mw, atol=1e-7)


def test_one_step_is_the_linear_bid_of_its_mw_and_price(market):
    """Participants 0..6 offer w MW at p $/MWh: once as the quadratic bid (A = 0, B = p,
    p_flex = w), once as one step (and their quadratic bids nothing)."""
    net, inp = market
    nd = net.demand.n
    w = np.linspace(0.05, 0.2, nd)
    p = np.linspace(20.0, 120.0, nd)
    linear = replace(inp, bid_a=np.zeros((T, nd)), bid_b=np.tile(p, (T, 1)),
                     bid_c=np.zeros((T, nd)), vg_max_mw=np.tile(w, (T, 1)))
    ref = CentralizedSolver(net, T, inp.dt_h).solve(linear)
    one = np.zeros((nd, 1))
    stepped = _steps(inp, w[:, None] + one, p[:, None] + one, quadratic=np.array([], int))
    res = CentralizedSolver(_with_steps(net, 1), T, inp.dt_h).solve(stepped)
    assert ref.ok and res.ok
    assert res.objective == pytest.approx(ref.objective, rel=1e-7)
    np.testing.assert_allclose(res.lmp_usd_per_mwh, ref.lmp_usd_per_mwh, atol=1e-4)
    np.testing.assert_allclose(res.pvg_mw, ref.pvg_mw, atol=1e-6)
    # Some offers clear and some do not: the comparison is not of two empty markets.
    assert 0 < np.count_nonzero(ref.pvg_mw > 1e-4) < ref.pvg_mw.size


def test_a_step_clears_whole_below_its_bus_price_and_not_above(market):
    """Small steps (10 kW: too small to move the price much) at prices around each
    participant's bus LMP of the market without them: taken whole where the price is
    below the LMP the solve ends with, not at all above it."""
    net, inp = market
    nd = net.demand.n
    base = CentralizedSolver(net, T, inp.dt_h).solve(replace(inp, vg_max_mw=np.zeros((T, nd))))
    lmp = base.lmp_usd_per_mwh[:, net.demand.bus]  # (T, nd)
    mw = np.full((nd, K), 0.01)
    offsets = np.array([-20.0, -5.0, 20.0])  # $/MWh from the bus's LMP
    price = lmp.mean(axis=0)[:, None] + offsets[None, :]
    stepped = _steps(inp, mw, price, quadratic=np.array([], int))
    res = CentralizedSolver(_with_steps(net), T, inp.dt_h).solve(stepped)
    assert res.ok
    after = res.lmp_usd_per_mwh[:, net.demand.bus]
    expected = (price[None, :, :] < after[:, :, None]).astype(float) @ np.ones(K) * 0.01
    # Where a step's price is within 0.5 $/MWh of the price it could be partly taken.
    clear = np.all(np.abs(price[None, :, :] - after[:, :, None]) > 0.5, axis=2)
    assert clear.sum() >= 0.8 * clear.size
    np.testing.assert_allclose(res.pvg_mw[clear], expected[clear], atol=1e-6)
    assert np.all(res.pvg_mw[clear] > 0.015)  # the two cheap steps, at least
    assert np.all(res.pvg_mw[clear] < 0.025)  # never the dear one


def test_aladin_meets_the_centralized_solve_with_step_bids(market):
    """Four participants bid three steps each, three keep quadratic bids."""
    net, inp = market
    nd = net.demand.n
    mw = np.tile([0.03, 0.05, 0.08], (nd, 1))
    price = np.tile([30.0, 60.0, 150.0], (nd, 1)) + np.arange(nd)[:, None]
    stepped = _steps(inp, mw, price, quadratic=np.array([1, 4, 6]))
    snet = _with_steps(net)
    ref = CentralizedSolver(snet, T, inp.dt_h).solve(stepped)
    assert ref.ok
    with AladinSolver(snet, T, inp.dt_h) as solver:
        res = solver.solve(stepped)
    assert_matches_centralized(res, ref, max_iterations=30, lmp_atol=1e-3)
    np.testing.assert_allclose(res.pvg_mw, ref.pvg_mw, atol=1e-4)
    steps = ~np.isin(np.arange(nd), [1, 4, 6])
    assert np.any(res.pvg_mw[:, steps] > 0.03)  # steps clear, beyond the first
