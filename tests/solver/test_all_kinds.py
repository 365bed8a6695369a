"""Every kind of market participant at once, on lebanon13's two control areas: flexible
demand bidding steps and quadratic bids, two participant generators (a quadratic offer in
area 1, a step offer in area 2) and a battery, over 40 minutes of 5-minute intervals at a
wholesale price that is low, then high, with one dear interval among the cheap ones (the
substation's ramp limit lifted, so that the prices at the buses follow it).

- ALADIN meets the centralized solve (objective 1e-6 relative, LMPs 1e-3 $/MWh).
- Each device's dispatch, in both solves, is a best response to its own bus's LMP (an
  independent statement of what each offer means, from its data alone): a quadratic offer
  or bid strictly between its limits at marginal cost 2 A P + B = LMP; a step taken whole
  where its price is below the LMP and not at all where it is above (for demand, whose
  virtual generation brings tan_phi Mvar a MW, the LMP plus tan_phi times the reactive
  price: what a MW it gives up is worth at its bus); the battery charging
  only where a later discharge's price pays for its losses and wear,
  LMP_k <= eta_c eta_d (LMP_l - wear), and discharging only from such a charge."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import assert_matches_centralized

from solver.aladin import AladinSolver
from solver.cases import load_case_with_day
from solver.centralized import CentralizedSolver
from solver.inputs import GeneratorOffers, StorageInputs, window
from solver.network import Storage

T = 8
K = 3  # steps of a bid or an offer (the demand's last step is 0 MW)
PRICES = [20.0, 20.0, 110.0, 20.0, 114.0, 116.0, 118.0, 120.0]  # wholesale, $/MWh
ETA, WEAR, SOC_MIN = 0.95, 2.0, 0.05

STEPPED_DC = np.array([0, 3])  # lebanon13's DC1 (bus 2, area 1) and DC4 (bus 9, area 2)
DC_STEP_MW, DC_STEP_PRICE = [0.05, 0.05, 0.0], [10.0, 60.0, 500.0]
DC_A, DC_B, DC_MAX = 200.0, 30.0, 0.3  # the other participants' quadratic bids (+1 $/MWh each)

GEN_BUSES = (4, 11)  # area 1, area 2
GEN_A, GEN_B, GEN_MAX = 100.0, 40.0, 0.5  # the quadratic offer
GEN_STEP_MW, GEN_STEP_PRICE = [0.05, 0.05, 0.05], [60.0, 10.0, 300.0]  # the step offer
BATTERY_BUS = 9


@pytest.fixture(scope="module")
def market() -> tuple:
    net, prof = load_case_with_day("lebanon13")
    base = window(net, prof, 132, T)  # 11:00 on the shipped day
    g = net.gens
    net = replace(net, gens=replace(g, ramp_down_mw_per_h=np.full(g.n, -np.inf),
                                    ramp_up_mw_per_h=np.full(g.n, np.inf)))
    gens = np.array([net.bus_index(b) for b in GEN_BUSES])
    assert len(set(net.buses.area[gens])) == 2
    one = np.ones(1)
    mnet = net.with_bid_generators(gens, q_min_mvar=[-0.2, -0.2], q_max_mvar=[0.2, 0.2],
                                   s_max_mva=[np.inf, np.inf], ramp_mw_per_h=[np.inf, np.inf],
                                   segments=K)
    mnet = replace(mnet, demand=replace(mnet.demand, segments=K), storage=Storage(
        bus=np.array([net.bus_index(BATTERY_BUS)]), soc_min_mwh=SOC_MIN * one,
        soc_max_mwh=0.5 * one, charge_mw=0.25 * one, discharge_mw=0.25 * one,
        charge_efficiency=ETA * one, discharge_efficiency=ETA * one, s_max_mva=np.inf * one))

    nd = net.demand.n
    stepped = np.isin(np.arange(nd), STEPPED_DC)
    seg_mw = np.where(stepped[None, :, None], np.array(DC_STEP_MW), 0.0).repeat(T, axis=0)
    bid_b = np.where(stepped, 0.0, DC_B + np.arange(nd))
    rows = lambda v: np.tile(np.asarray(v, float), (T, 1))  # noqa: E731
    steps = lambda v: np.tile(np.asarray([[0.0] * K, v], float), (T, 1, 1))  # noqa: E731
    offers = GeneratorOffers(
        on=np.ones((T, 2), bool), a_usd_per_mw2h=rows([GEN_A, 0.0]),
        b_usd_per_mwh=rows([GEN_B, 0.0]), c_usd_per_h=rows([1.0, 0.0]),
        p_min_mw=rows([0.0, 0.0]), p_max_mw=rows([GEN_MAX, sum(GEN_STEP_MW)]),
        seg_mw=steps(GEN_STEP_MW), seg_price_usd_per_mwh=steps(GEN_STEP_PRICE))
    inp = replace(
        base, price_usd_per_mwh=np.asarray(PRICES), bid_a=rows(np.where(stepped, 0.0, DC_A)),
        bid_b=rows(bid_b), bid_c=np.zeros((T, nd)),
        vg_max_mw=rows(np.where(stepped, 0.0, DC_MAX)), seg_mw=seg_mw,
        seg_price_usd_per_mwh=np.broadcast_to(np.array(DC_STEP_PRICE), seg_mw.shape).copy(),
        gen_offers=offers, pg_prev_mw=np.r_[base.pg_prev_mw, np.nan, np.nan],
        storage=StorageInputs(soc0_mwh=SOC_MIN * one, wear_usd_per_mwh=np.full((T, 1), WEAR),
                              value_usd_per_mwh=np.zeros(1), soc_target_mwh=np.full(1, np.nan)))
    ref = CentralizedSolver(mnet, T, inp.dt_h).solve(inp)
    assert ref.ok, ref.message
    with AladinSolver(mnet, T, inp.dt_h) as solver:
        res = solver.solve(inp)
    return mnet, inp, ref, res


def test_aladin_meets_the_centralized_solve_with_every_kind_at_once(market):
    _, _, ref, res = market
    assert_matches_centralized(res, ref, max_iterations=50, lmp_atol=1e-3)
    np.testing.assert_allclose(res.pg_mw[:, 1:], ref.pg_mw[:, 1:], atol=1e-4)
    np.testing.assert_allclose(res.pvg_mw, ref.pvg_mw, atol=1e-4)
    np.testing.assert_allclose(res.storage_soc_mwh, ref.storage_soc_mwh, atol=1e-4)


def _strictly_between(x: np.ndarray, lo: float, hi: np.ndarray | float) -> np.ndarray:
    return (x > lo + 1e-4) & (x < hi - 1e-4)


def _steps_taken(price: np.ndarray, mw: np.ndarray, lmp: np.ndarray, margin: float = 0.5
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(T, n) the MW of the steps priced below each bus's LMP, and where no step's price is
    within ``margin`` $/MWh of it (elsewhere a step may be partly taken)."""
    below = price[None, :, :] < lmp[:, :, None]
    clear = np.all(np.abs(price[None, :, :] - lmp[:, :, None]) > margin, axis=2)
    return (below * mw[None, :, :]).sum(axis=2), clear


@pytest.mark.parametrize("method", ["centralized", "aladin"])
def test_every_device_is_a_best_response_to_its_bus_price(market, method):
    net, inp, ref, res = market
    sol = ref if method == "centralized" else res
    lmp = sol.lmp_usd_per_mwh

    # The quadratic offer: 2 A P + B = LMP between its limits (and it runs: not empty).
    g_quad, g_step = net.gens.bidding
    p, at = sol.pg_mw[:, g_quad], lmp[:, net.gens.bus[g_quad]]
    inside = _strictly_between(p, 0.0, GEN_MAX)
    assert inside.sum() >= 4
    np.testing.assert_allclose(2 * GEN_A * p[inside] + GEN_B, at[inside], atol=1e-3)
    assert np.all(p[~inside & (at < GEN_B)] < 1e-4)  # off where the LMP is below its B

    # The step offer: P = the steps priced below its bus's LMP.
    want, clear = _steps_taken(np.array([GEN_STEP_PRICE]), np.array([GEN_STEP_MW]),
                               lmp[:, [net.gens.bus[g_step]]])
    assert clear.all()
    np.testing.assert_allclose(sol.pg_mw[:, [g_step]], want, atol=1e-5)
    assert set(np.round(want.ravel(), 6)) == {0.05, 0.1}  # cheap and dear intervals

    # The demand's quadratic bids: 2 A P_VG + B = what a MW of it is worth, between 0 and
    # its cap.
    d = net.demand
    worth = lmp[:, d.bus] + d.tan_phi * sol.lmp_q_usd_per_mvarh[:, d.bus]
    quad = np.setdiff1d(np.arange(d.n), STEPPED_DC)
    pvg, at = sol.pvg_mw[:, quad], worth[:, quad]
    b = DC_B + quad[None, :].astype(float)
    inside = _strictly_between(pvg, 0.0, DC_MAX)
    assert inside.sum() >= 10
    np.testing.assert_allclose(2 * DC_A * pvg[inside] + np.broadcast_to(b, pvg.shape)[inside],
                               at[inside], atol=1e-3)
    assert np.all(pvg[at < b - 1e-3] < 1e-4)

    # The demand's step bids: P_VG = the steps priced below what a MW of it is worth.
    n_s = STEPPED_DC.size
    want, clear = _steps_taken(np.tile(DC_STEP_PRICE, (n_s, 1)), np.tile(DC_STEP_MW, (n_s, 1)),
                               worth[:, STEPPED_DC])
    assert clear.all()
    np.testing.assert_allclose(sol.pvg_mw[:, STEPPED_DC], want, atol=1e-5)
    assert set(np.round(want.ravel(), 6)) == {0.05, 0.1}

    # The battery, empty at the start and with nothing worth keeping: it charges only where
    # a later discharge pays for the losses and wear, and discharges only what it charged
    # where that paid.
    at = lmp[:, net.storage.bus[0]]
    ch, dis = sol.storage_charge_mw[:, 0], sol.storage_discharge_mw[:, 0]
    charging, discharging = np.flatnonzero(ch > 1e-4), np.flatnonzero(dis > 1e-4)
    assert charging.size and discharging.size
    for k in charging:
        later = discharging[discharging > k]
        assert later.size and at[k] <= ETA * ETA * (at[later].max() - WEAR) + 1e-3, k
    for k in discharging:
        earlier = charging[charging < k]
        assert earlier.size and ETA * ETA * (at[k] - WEAR) >= at[earlier].min() - 1e-3, k
    # The dear interval among the cheap ones: worth selling in, not buying.
    assert ch[2] < 1e-4 and at[2] > ETA * ETA * (at.max() - WEAR)
    assert np.all(np.minimum(ch, dis) <= 1e-4)
    assert sol.storage_soc_mwh[-1, 0] == pytest.approx(SOC_MIN, abs=1e-5)  # sold it all
