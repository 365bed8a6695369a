"""Multi-period behaviour on hand-checkable two-bus cases (project JSON written to tmp_path).

The base case (``conftest.two_bus_case``): bus 1 (ref, |V| = 1) with a cheap generator
(10 $/MWh), bus 2 with an 8 MW load and an expensive generator (50 $/MWh), a short line
(r = 0.001, x = 0.01 p.u. on 10 MVA, losses ~ 1e-3 MW). Intervals are 5 min (dt = 1/12 h).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import case_json, two_bus_case, write_case

from solver.cases import load_case
from solver.centralized import CentralizedSolver
from solver.inputs import constant_profiles, window

DT_H = 5.0 / 60.0


def _net(tmp_path, case, stem="case"):
    return load_case(write_case(tmp_path, case_json(case), ".json", stem))


def _solve(net, inp):
    solver = CentralizedSolver(net, inp.T, inp.dt_h)
    res = solver.solve(inp)
    assert res.status == "optimal", res.message
    return solver, res


def _inputs(net, T, **kw):
    return window(net, constant_profiles(net, T), 0, T, **kw)


# ----------------------------------------------------------------------------- (a) ramps


def test_binding_ramp_up_limit(tmp_path):
    case = two_bus_case()
    case["generators"][0]["ramp_up_mw_per_h"] = 12.0  # 1 MW per 5-min interval
    net = _net(tmp_path, case)
    assert np.isfinite(net.gens.ramp_up_mw_per_h[0]) and np.isinf(net.gens.ramp_down_mw_per_h[0])
    inp = _inputs(net, 4, pg_prev_mw=np.array([2.0, 6.0]))
    solver, res = _solve(net, inp)

    cheap, exp = res.pg_mw[:, 0], res.pg_mw[:, 1]
    # The cheap unit climbs as fast as it may from its last set-point: 3, 4, 5, 6 MW.
    np.testing.assert_allclose(cheap, 2.0 + 12.0 * DT_H * np.arange(1, 5), atol=1e-6)
    # The expensive unit covers the rest of the 8 MW load plus the line losses.
    np.testing.assert_allclose(cheap + exp, 8.0 + res.losses_mw, atol=1e-6)
    assert np.all(exp > 1.5)
    # Every ramp row binds at its upper limit (CasADi: positive multiplier).
    lam_ramp = res.warm.lam_g[solver.model.rows.ramp].ravel()
    assert lam_ramp.size == 4 and np.all(lam_ramp > 1e-6)
    # The expensive unit is marginal at bus 2; the ramp-limited cheap unit is not at bus 1.
    np.testing.assert_allclose(res.lmp_usd_per_mwh[:, 1], 50.0, atol=1e-4)
    assert np.all(res.lmp_usd_per_mwh[:, 0] > 45.0)
    # J = the generators' cost rates summed over intervals.
    assert res.objective == pytest.approx((10.0 * cheap + 50.0 * exp).sum(), rel=1e-8)


def test_no_ramp_limit_at_k0_without_last_setpoint(tmp_path):
    case = two_bus_case()
    case["generators"][0]["ramp_up_mw_per_h"] = 12.0
    net = _net(tmp_path, case)
    _, res = _solve(net, _inputs(net, 3))  # pg_prev NaN: k = 0 is free, later steps are not
    np.testing.assert_allclose(res.pg_mw[:, 0], 8.0 + res.losses_mw, atol=1e-6)
    np.testing.assert_allclose(res.pg_mw[:, 1], 0.0, atol=1e-6)
    np.testing.assert_allclose(res.lmp_usd_per_mwh[:, 0], 10.0, atol=1e-4)


def test_binding_ramp_down_limit(tmp_path):
    case = two_bus_case()
    case["generators"][1]["ramp_down_mw_per_h"] = 12.0  # the expensive unit
    net = _net(tmp_path, case)
    inp = _inputs(net, 4, pg_prev_mw=np.array([np.nan, 5.0]))
    solver, res = _solve(net, inp)
    np.testing.assert_allclose(res.pg_mw[:, 1], [4.0, 3.0, 2.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(res.pg_mw.sum(axis=1), 8.0 + res.losses_mw, atol=1e-6)
    lam_ramp = res.warm.lam_g[solver.model.rows.ramp].ravel()
    assert np.all(lam_ramp < -1e-6)  # lower limits bind
    np.testing.assert_allclose(res.lmp_usd_per_mwh[:, 0], 10.0, atol=1e-4)


# ---------------------------------------------------------------------------- (b), (e) energy state

X_MAX = 0.01  # p.u.h on 10 MVA = 0.1 MWh = 1.2 MW for one 5-min interval
PRICES = np.array([10.0, 20.0, 80.0, 100.0])


def _storage_case(x_max=X_MAX):
    case = two_bus_case()
    sub = dict(case["generators"][0], id="SUB", price_following=True, pmin_mw=-20.0, c1=0.0)
    case["generators"] = [sub]
    case["loads"][0]["p_mw"] = 5.0
    case["buses"][1]["energy_max_pu_h"] = x_max
    return case


def test_energy_state_fills_before_price_step(tmp_path):
    net = _net(tmp_path, _storage_case())
    inp = replace(_inputs(net, 4), price_usd_per_mwh=PRICES)
    _, res = _solve(net, inp)
    x = res.x_pu_h
    assert x.shape == (5, 2)
    np.testing.assert_array_equal(x[0], inp.x0_pu_h)  # x[0] is the measured state (0)
    # Charged in the cheapest interval, held, and sold in the most expensive one.
    np.testing.assert_allclose(x[:, 1], [0.0, X_MAX, X_MAX, X_MAX, 0.0], atol=1e-6)
    np.testing.assert_allclose(x[:, 0], 0.0, atol=1e-6)  # bus 1 has no storage
    assert np.all(x >= -1e-6) and np.all(x[:, 1] <= X_MAX + 1e-6)
    # Import: 5 MW + losses, +1.2 MW while charging, -1.2 MW while discharging.
    pg = res.pg_mw[:, 0]
    np.testing.assert_allclose(pg - 5.0 - res.losses_mw, [1.2, 0.0, 0.0, -1.2], atol=1e-5)
    # LMPs: the substation's is the wholesale price; bus 2's is above it (losses), and the
    # multipliers of the state respect x's bounds (x at its max: LMP does not fall after).
    np.testing.assert_allclose(res.lmp_usd_per_mwh[:, 0], PRICES, atol=1e-4)
    lmp2 = res.lmp_usd_per_mwh[:, 1]
    assert np.all(lmp2 > PRICES) and np.all(lmp2 < PRICES * 1.01)
    assert np.all(np.diff(lmp2) > 0)
    # J = sum_k price_k * P_import,k ($/h summed).
    assert res.objective == pytest.approx(float(PRICES @ pg), rel=1e-9)


def test_energy_state_arbitrage_value(tmp_path):
    net = _net(tmp_path, _storage_case())
    net0 = _net(tmp_path, _storage_case(0.0), "nostore")
    inp = replace(_inputs(net, 4), price_usd_per_mwh=PRICES)
    _, with_store = _solve(net, inp)
    _, without = _solve(net0, inp)
    np.testing.assert_allclose(without.x_pu_h, 0.0, atol=1e-6)
    # 1.2 MW bought at 10 and sold at 100 $/MWh saves ~108 $/h-summed (losses aside).
    saving = without.objective - with_store.objective
    assert saving == pytest.approx(1.2 * (100.0 - 10.0), rel=5e-3)


def test_energy_state_starts_from_x0(tmp_path):
    net = _net(tmp_path, _storage_case())
    flat = replace(_inputs(net, 3), price_usd_per_mwh=np.full(3, 40.0))
    x0 = np.array([0.003, 0.004])  # bus 1 has limits 0: it must give its 0.003 p.u.h back
    inp = replace(flat, x0_pu_h=x0)
    _, res = _solve(net, inp)
    _, ref = _solve(net, flat)
    np.testing.assert_array_equal(res.x_pu_h[0], x0)
    np.testing.assert_allclose(res.x_pu_h[1, 0], 0.0, atol=1e-6)
    # The stored energy replaces import: sum over k of the import falls by
    # (x0 total) * base / dt = 0.007 * 10 * 12 = 0.84 MW (in interval-sum terms).
    drop = ref.pg_mw.sum() - res.pg_mw.sum()
    assert drop == pytest.approx(0.007 * 10.0 / DT_H, rel=1e-2)
    assert np.all(res.x_pu_h[:, 1] <= X_MAX + 1e-6) and np.all(res.x_pu_h >= -1e-6)


# ----------------------------------------------------------------------------- (c), (d) VG


def _vg_case(load_q_mvar=0.0, fraction=None):
    case = two_bus_case()
    case["generators"] = [dict(case["generators"][0], c1=40.0)]
    case["loads"][0].update(p_mw=5.0, q_mvar=load_q_mvar)
    dc = {"id": "DC1", "load": "L"}
    if fraction is not None:
        dc["vg_max_fraction"] = fraction
    case["controllable_demand"] = [dc]
    return case


def _with_bids(inp, a, b):
    T = inp.T
    return replace(
        inp,
        bid_a=np.broadcast_to(np.asarray(a, float).reshape(-1, 1), (T, 1)).copy(),
        bid_b=np.broadcast_to(np.asarray(b, float).reshape(-1, 1), (T, 1)).copy(),
    )


def test_cheap_bid_clears_at_max_and_dear_bid_at_zero(tmp_path):
    net = _net(tmp_path, _vg_case())
    inp = _inputs(net, 1)
    _, cheap = _solve(net, _with_bids(inp, 0.0, 10.0))
    _, dear = _solve(net, _with_bids(inp, 0.0, 100.0))
    assert 10.0 < cheap.lmp_usd_per_mwh[0, 1] < 100.0 and 10.0 < dear.lmp_usd_per_mwh[0, 1] < 100
    assert cheap.pvg_mw[0, 0] == pytest.approx(0.2 * 5.0, abs=1e-6)
    assert dear.pvg_mw[0, 0] == pytest.approx(0.0, abs=1e-6)
    # VG is demand given up: the generator serves 1 MW less.
    assert dear.pg_mw[0, 0] - cheap.pg_mw[0, 0] == pytest.approx(1.0, abs=1e-3)


def test_vg_max_fraction_setting(tmp_path):
    net = _net(tmp_path, _vg_case(fraction=0.5))
    _, res = _solve(net, _with_bids(_inputs(net, 1), 0.0, 10.0))
    assert res.pvg_mw[0, 0] == pytest.approx(0.5 * 5.0, abs=1e-6)


def test_interior_vg_marginal_cost_equals_lmp(tmp_path):
    net = _net(tmp_path, _vg_case())
    a, b = 10.0, 30.0
    _, res = _solve(net, _with_bids(_inputs(net, 1), a, b))
    p = res.pvg_mw[0, 0]
    assert 0.1 < p < 0.9  # interior: neither bound active
    assert 2 * a * p + b == pytest.approx(res.lmp_usd_per_mwh[0, 1], abs=1e-3)


def test_interior_vg_with_reactive_share(tmp_path):
    """Q_VG = tan(phi) P_VG: the participant's marginal cost meets LMP + tan(phi) LMP_Q."""
    net = _net(tmp_path, _vg_case(load_q_mvar=2.0))
    assert net.demand.tan_phi[0] == pytest.approx(0.4)
    a, b = 10.0, 30.0
    _, res = _solve(net, _with_bids(_inputs(net, 1), a, b))
    p = res.pvg_mw[0, 0]
    assert 0.1 < p < 0.9
    assert res.qvg_mvar[0, 0] == pytest.approx(0.4 * p, rel=1e-9)
    value = res.lmp_usd_per_mwh[0, 1] + 0.4 * res.lmp_q_usd_per_mvarh[0, 1]
    assert 2 * a * p + b == pytest.approx(value, abs=1e-3)


def test_time_varying_bids_move_vg(tmp_path):
    net = _net(tmp_path, _vg_case())
    a = 10.0
    inp = _with_bids(_inputs(net, 2), a, [35.0, 25.0])
    _, res = _solve(net, inp)
    p = res.pvg_mw[:, 0]
    assert p[1] > p[0] + 0.4  # (40 - 25) / 20 vs (40 - 35) / 20: ~0.75 vs ~0.25 MW
    for k, b in enumerate([35.0, 25.0]):
        assert 0.05 < p[k] < 0.95
        assert 2 * a * p[k] + b == pytest.approx(res.lmp_usd_per_mwh[k, 1], abs=1e-3)
    # The bid costs are in J: A P^2 + B P per interval plus the generator's 40 $/MWh.
    bid_cost = a * p**2 + np.array([35.0, 25.0]) * p
    assert res.objective == pytest.approx(float((40.0 * res.pg_mw[:, 0] + bid_cost).sum()))


def test_offered_mw_per_interval_replace_the_fraction_rule(tmp_path):
    """The market's offers (``vg_max_mw``, MW per interval) bound VG, not 20 % of the load."""
    net = _net(tmp_path, _vg_case())
    inp = _with_bids(_inputs(net, 3), 0.0, 10.0)  # cheap: VG clears at its bound
    res = _solve(net, replace(inp, vg_max_mw=np.array([[0.3], [0.0], [1.7]])))[1]
    np.testing.assert_allclose(res.pvg_mw[:, 0], [0.3, 0.0, 1.7], atol=1e-6)


def test_offered_mw_bound_aladin_as_the_centralized_solve(lebanon13, lebanon13_profiles):
    from solver.aladin import AladinSolver
    from solver.centralized import CentralizedSolver
    from solver.inputs import window

    net, prof = lebanon13, lebanon13_profiles
    inp = window(net, prof, 150, 5)
    cheap = replace(inp, bid_a=np.zeros_like(inp.bid_a), bid_b=np.full_like(inp.bid_b, 1.0))
    caps = np.full((5, net.demand.n), 0.05)
    caps[:, 0] = 0.0  # DC1 offers nothing
    caps[2, 3] = 0.01
    offered = replace(cheap, vg_max_mw=caps)
    c = CentralizedSolver(net, 5, inp.dt_h).solve(offered)
    with AladinSolver(net, 5, inp.dt_h) as al:
        a = al.solve(offered)
    assert c.ok and a.ok
    np.testing.assert_allclose(c.pvg_mw, caps, atol=1e-6)  # 1 $/MWh: everything offered clears
    np.testing.assert_allclose(a.pvg_mw, c.pvg_mw, atol=1e-6)
    np.testing.assert_allclose(a.lmp_usd_per_mwh, c.lmp_usd_per_mwh, atol=1e-4)
