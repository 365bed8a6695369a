"""Batteries in the solver (``Network.storage``, ``EmpcInputs.storage``): a state of charge
per battery, soc[k+1] = soc[k] + dT (eta_c P_ch - P_dis / eta_d), never charging and
discharging at once (P_ch P_dis <= ``STORAGE_EXCLUSIVE``), what is left at the end worth a
value or held to a target.

- The state-of-charge equation holds interval by interval; the limits hold.
- Arbitrage as a best response: it charges while the price is low and discharges when it is
  high (the spread covers its losses), and ends empty when what is left is worth nothing,
  full when it is worth more than any price of the horizon, at its target when it has one.
- At negative prices a full battery would charge and discharge at once to burn energy if it
  could (shown with the exclusion taken out); with it, it never does both.
- A target per interval ((T, n): the least state of charge at the end of interval k) is met
  at that interval's end and binds nowhere else; one at the horizon's end only is the
  (n,) target.
- No bound makes a solve infeasible: a target out of reach, a measured state of charge
  below soc_min or above soc_max still solve, the battery charging (discharging) at its
  rating until within reach, at the bound from then on.
- ALADIN meets the centralized solve with a battery in each area."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import assert_matches_centralized

import solver.formulation as formulation
from solver.aladin import AladinSolver
from solver.cases import load_case_with_day
from solver.centralized import CentralizedSolver
from solver.inputs import EmpcInputs, StorageInputs, window
from solver.network import Storage

T = 12  # an hour of 5-minute intervals
ETA = 0.95


def _battery(net, buses=(9,), **kw) -> Storage:
    n = len(buses)

    def col(v) -> np.ndarray:
        return np.full(n, float(v))

    return Storage(bus=np.array([net.bus_index(b) for b in buses]),
                   soc_min_mwh=col(kw.get("soc_min", 0.05)),
                   soc_max_mwh=col(kw.get("soc_max", 0.5)),
                   charge_mw=col(0.25), discharge_mw=col(0.25), charge_efficiency=col(ETA),
                   discharge_efficiency=col(ETA), s_max_mva=col(kw.get("s_max", np.inf)))


@pytest.fixture(scope="module")
def day() -> tuple:
    net, prof = load_case_with_day("lebanon13")
    return net, window(net, prof, 132, T)  # 11:00 on the shipped day


def _inputs(inp: EmpcInputs, n: int, prices, soc0=0.25, value=0.0, target=np.nan,
            wear=2.0) -> EmpcInputs:
    """A target: a number (every battery's at the horizon's end) or an array as is."""
    target = np.full(n, target) if np.ndim(target) == 0 else np.asarray(target, float)
    return replace(inp, price_usd_per_mwh=np.asarray(prices, float),
                   storage=StorageInputs(soc0_mwh=np.full(n, soc0),
                                         wear_usd_per_mwh=np.full((T, n), wear),
                                         value_usd_per_mwh=np.full(n, value),
                                         soc_target_mwh=target))


LOW_HIGH = [20.0] * 6 + [120.0] * 6


def _solve(net, inp):
    res = CentralizedSolver(net, T, inp.dt_h).solve(inp)
    assert res.ok, res.message
    return res


def test_arbitrage_charges_low_discharges_high_and_ends_empty(day):
    """Empty at the start (soc_min): it can only sell what it buys. 20 $/MWh for half an
    hour, 120 for the next: 120 x 0.95^2 - 2 (wear) > 20, so it charges at its rating while
    cheap and sells it all back when dear."""
    net, inp = day
    bnet = replace(net, storage=_battery(net))
    res = _solve(bnet, _inputs(inp, 1, LOW_HIGH, soc0=0.05))
    ch, dis, soc = res.storage_charge_mw[:, 0], res.storage_discharge_mw[:, 0], \
        res.storage_soc_mwh[:, 0]
    dt = inp.dt_h
    np.testing.assert_allclose(soc[1:], soc[:-1] + dt * (ETA * ch - dis / ETA), atol=1e-9)
    assert soc[0] == 0.05
    assert np.all(np.minimum(ch, dis) <= 1e-4)  # never both
    # At its rating while cheap; in the last cheap interval less, as the battery is the
    # marginal resource there (its bus's price between the two: 81.7 $/MWh).
    np.testing.assert_allclose(ch[:5], 0.25, atol=1e-6)
    assert ch[5] > 0.1
    assert np.all(dis[:6] < 1e-4)
    assert np.all(dis[6:] > 1e-3) and np.all(ch[6:] < 1e-4)  # discharging when dear
    assert soc[-1] == pytest.approx(0.05, abs=1e-6)  # what is left is worth nothing
    assert np.all((soc >= 0.05 - 1e-9) & (soc <= 0.5 + 1e-9))
    assert np.all(ch <= 0.25 + 1e-9) and np.all(dis <= 0.25 + 1e-9)


def test_a_battery_is_idle_where_it_is_not_available(day):
    """The arbitrage above with the battery taking part only in intervals 2..9 (its owner
    offered nothing in the others): it neither charges nor discharges in 0, 1, 10 and 11
    (its state of charge unchanged there) and still charges while cheap and sells when
    dear where it may."""
    net, inp = day
    bnet = replace(net, storage=_battery(net))
    on = np.zeros((T, 1), bool)
    on[2:10] = True
    res = _solve(bnet, replace(_inputs(inp, 1, LOW_HIGH, soc0=0.05), storage=replace(
        _inputs(inp, 1, LOW_HIGH, soc0=0.05).storage, available=on)))
    ch, dis = res.storage_charge_mw[:, 0], res.storage_discharge_mw[:, 0]
    soc = res.storage_soc_mwh[:, 0]
    off = ~on[:, 0]
    np.testing.assert_allclose(ch[off], 0.0, atol=1e-9)
    np.testing.assert_allclose(dis[off], 0.0, atol=1e-9)
    np.testing.assert_allclose(res.storage_q_mvar[off, 0], 0.0, atol=1e-9)
    assert soc[1] == pytest.approx(0.05, abs=1e-9) and soc[-1] == pytest.approx(soc[10])
    assert ch[2:5].min() > 0.2 and dis[6:10].min() > 1e-3


def test_what_is_left_is_worth_its_value_or_held_to_its_target(day):
    net, inp = day
    bnet = replace(net, storage=_battery(net))
    full = _solve(bnet, _inputs(inp, 1, LOW_HIGH, value=1000.0))
    # charging at its rating the whole hour: 0.25 + 12 x 5/60 h x 0.95 x 0.25 MW
    assert full.storage_soc_mwh[-1, 0] == pytest.approx(0.25 + T * inp.dt_h * ETA * 0.25,
                                                        abs=1e-6)
    held = _solve(bnet, _inputs(inp, 1, LOW_HIGH, target=0.4))
    assert held.storage_soc_mwh[-1, 0] == pytest.approx(0.4, abs=1e-6)


DEAR = [120.0] * T
STEP_IN = 5 / 60 * ETA * 0.25  # MWh a 5-minute interval at the 0.25 MW rating adds
STEP_OUT = 5 / 60 * 0.25 / ETA  # MWh one at the rating takes out


def test_a_target_per_interval_is_met_at_its_intervals_end(day):
    """At 120 $/MWh throughout, what is left worth nothing: without a target it sells;
    held to 0.3 MWh at the end of interval 3 (soc[4]) it buys just that much by then
    (starting at 0.25: reachable, 0.25 + 4 x 0.0198 = 0.329), and sells after."""
    net, inp = day
    bnet = replace(net, storage=_battery(net))
    target = np.full((T, 1), np.nan)
    target[3] = 0.3
    res = _solve(bnet, _inputs(inp, 1, DEAR, target=target))
    soc = res.storage_soc_mwh[:, 0]
    assert soc[4] == pytest.approx(0.3, abs=1e-6)  # met, and no more (buying costs)
    assert np.all(soc[:4] < 0.3)
    # After it, nothing holds it: it sells at its rating to the end.
    np.testing.assert_allclose(soc[5:], 0.3 - np.arange(1, T - 3) * STEP_OUT, atol=1e-6)
    free = _solve(bnet, _inputs(inp, 1, DEAR))
    assert free.storage_soc_mwh[4, 0] < 0.2  # the target binds: not a test of a free end
    # A (T, n) target only at the last interval is the (n,) target at the horizon's end.
    last = np.full((T, 1), np.nan)
    last[-1] = 0.4
    per_k = _solve(bnet, _inputs(inp, 1, LOW_HIGH, target=last))
    at_end = _solve(bnet, _inputs(inp, 1, LOW_HIGH, target=0.4))
    assert per_k.objective == pytest.approx(at_end.objective, rel=1e-9)
    np.testing.assert_allclose(per_k.storage_soc_mwh, at_end.storage_soc_mwh, atol=1e-7)


def test_bounds_out_of_reach_still_solve_and_charge_as_fast_as_allowed(day):
    """Each infeasible with the bounds as given; each solves, the battery at its rating
    until within reach (worth nothing at the end and 120 $/MWh a MWh to buy: it would not
    charge if it need not)."""
    net, inp = day
    bnet = replace(net, storage=_battery(net))
    k = np.arange(1, T + 1)
    # A target out of reach (0.5 MWh from 0.05: at most 0.05 + 12 x 0.0198 = 0.2875).
    res = _solve(bnet, _inputs(inp, 1, DEAR, soc0=0.05, target=0.5))
    np.testing.assert_allclose(res.storage_charge_mw[:, 0], 0.25, atol=1e-6)
    np.testing.assert_allclose(res.storage_soc_mwh[1:, 0], 0.05 + k * STEP_IN, atol=1e-6)
    # Empty below its minimum (0 < soc_min = 0.05): at its rating for the first two
    # intervals (0.0198, 0.0396), the third only up to soc_min, then held there.
    res = _solve(bnet, _inputs(inp, 1, DEAR, soc0=0.0))
    soc = res.storage_soc_mwh[1:, 0]
    np.testing.assert_allclose(res.storage_charge_mw[:2, 0], 0.25, atol=1e-6)
    np.testing.assert_allclose(soc, np.minimum(0.05, k * STEP_IN), atol=1e-6)
    assert 0.0 < res.storage_charge_mw[2, 0] < 0.25
    # Above its maximum (0.6 > soc_max = 0.5), cheap power and what is left worth much:
    # it keeps all it may, discharging at its rating until at soc_max.
    res = _solve(bnet, _inputs(inp, 1, [20.0] * T, soc0=0.6, value=1000.0))
    np.testing.assert_allclose(res.storage_soc_mwh[1:, 0], np.maximum(0.5, 0.6 - k * STEP_OUT),
                               atol=1e-6)
    np.testing.assert_allclose(res.storage_discharge_mw[:4, 0], 0.25, atol=1e-6)


def test_a_battery_never_charges_and_discharges_at_once_at_negative_prices(day, monkeypatch):
    """A full battery at -50 $/MWh: absorbing power is paid for, and doing both at once
    burns (1 - eta_c eta_d) of what goes through. Without the exclusion it does (the test
    shows the row matters); with it, never."""
    net, inp = day
    bnet = replace(net, storage=_battery(net))
    negative = _inputs(inp, 1, [-50.0] * T, soc0=0.5, wear=0.0)
    monkeypatch.setattr(formulation, "STORAGE_EXCLUSIVE", 1e3)  # the exclusion taken out
    relaxed = _solve(bnet, negative)
    both = np.minimum(relaxed.storage_charge_mw, relaxed.storage_discharge_mw)
    assert np.max(both) > 0.05
    monkeypatch.setattr(formulation, "STORAGE_EXCLUSIVE", 1e-10)
    res = _solve(bnet, negative)
    assert np.max(np.minimum(res.storage_charge_mw, res.storage_discharge_mw)) <= 1e-3
    assert res.objective > relaxed.objective  # the physical battery earns less


def test_an_inverters_rating_holds(day):
    net, inp = day
    bnet = replace(net, storage=_battery(net, s_max=0.1))
    res = _solve(bnet, _inputs(inp, 1, LOW_HIGH, soc0=0.05))
    s2 = (res.storage_discharge_mw - res.storage_charge_mw) ** 2 + res.storage_q_mvar**2
    assert np.all(s2 <= 0.01 * (1 + 1e-6))
    assert np.max(np.abs(res.storage_charge_mw[:, 0])) == pytest.approx(0.1, rel=1e-3)


def test_aladin_meets_the_centralized_solve_with_batteries(day):
    net, inp = day
    bnet = replace(net, storage=_battery(net, buses=(9, 4)))  # one in each area
    assert len(set(net.buses.area[bnet.storage.bus])) == 2
    full = _inputs(inp, 2, LOW_HIGH, soc0=0.05)
    ref = _solve(bnet, full)
    with AladinSolver(bnet, T, inp.dt_h) as solver:
        res = solver.solve(full)
    assert_matches_centralized(res, ref, max_iterations=50, lmp_atol=1e-3)
    np.testing.assert_allclose(res.storage_soc_mwh, ref.storage_soc_mwh, atol=1e-4)
    assert np.all(np.minimum(res.storage_charge_mw, res.storage_discharge_mw) <= 1e-3)
