"""LMPs are marginal costs: dJ/d(demand at bus i in interval k) = LMP[k, i] (central differences).

J sums $/h rates over the intervals, so one more MW of demand in interval k changes J by
LMP[k, i] $/h per MW. Each perturbed problem is warm-started from the base solution.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from solver.centralized import CentralizedSolver
from solver.inputs import constant_profiles, peak_index, window

H_MW = 1e-3


def _tol(lmp: float) -> float:
    return max(0.05, 1e-3 * abs(lmp))


def _central_difference(solver, inp, base, field, k, j, h=H_MW):
    """(J(+h) - J(-h)) / 2h for a change of ``inp.<field>[k, j]`` by +-h MW."""
    values = []
    for sign in (1.0, -1.0):
        arr = getattr(inp, field).copy()
        arr[k, j] += sign * h
        res = solver.solve(replace(inp, **{field: arr}), warm=base)
        assert res.status == "optimal"
        values.append(res.objective)
    return (values[0] - values[1]) / (2 * h)


@pytest.fixture(scope="module")
def case30_setup(networks):
    net = networks("case30")
    inp = window(net, constant_profiles(net, 1), 0, 1)
    solver = CentralizedSolver(net, 1, inp.dt_h)
    base = solver.solve(inp)
    assert base.status == "optimal"
    return net, inp, solver, base


@pytest.mark.parametrize("load_pos", [0, 4, 10, 19])
def test_case30_lmp_is_marginal_cost_of_demand(case30_setup, load_pos):
    net, inp, solver, base = case30_setup
    bus = net.loads.bus[load_pos]
    d = _central_difference(solver, inp, base, "load_p_mw", 0, load_pos)
    lmp = base.lmp_usd_per_mwh[0, bus]
    assert d == pytest.approx(lmp, abs=_tol(lmp))


def test_case30_lmps_differ_between_buses(case30_setup):
    # Otherwise the marginal-cost test could not tell one bus's price from another's.
    net, _, _, base = case30_setup
    lmps = base.lmp_usd_per_mwh[0, net.loads.bus[[0, 4, 10, 19]]]
    assert np.ptp(lmps) > 1.0


@pytest.fixture(scope="module")
def lebanon_setup(lebanon13, lebanon13_profiles):
    net, prof = lebanon13, lebanon13_profiles
    inp = window(net, prof, peak_index(prof), 5)
    solver = CentralizedSolver(net, 5, inp.dt_h)
    base = solver.solve(inp)
    assert base.status == "optimal"
    return net, inp, solver, base


K = 2  # the interval perturbed


@pytest.mark.parametrize("load_id", ["L1", "L3", "L5", "L7"])
def test_lebanon13_lmp_is_marginal_cost_of_demand(lebanon_setup, load_id):
    """Load perturbation. A participant's VG limit is 20% of its load, so a load change also
    moves a bound; with prohibitive bids (B = 1e6 $/MWh) no VG clears and the bound is idle."""
    net, inp, solver, _ = lebanon_setup
    inp = replace(inp, bid_b=np.full_like(inp.bid_b, 1e6))
    base = solver.solve(inp)
    assert base.status == "optimal"
    assert np.abs(base.pvg_mw).max() < 1e-6
    j = net.loads.ids.index(load_id)
    bus = net.loads.bus[j]
    d = _central_difference(solver, inp, base, "load_p_mw", K, j)
    lmp = base.lmp_usd_per_mwh[K, bus]
    assert d == pytest.approx(lmp, abs=_tol(lmp))


@pytest.mark.parametrize("pv_id", ["PV1", "PV2"])
def test_lebanon13_lmp_is_marginal_value_of_solar(lebanon_setup, pv_id):
    """Solar perturbation with the shipped bids (VG clears): dJ/d(solar) = -LMP."""
    net, inp, solver, base = lebanon_setup
    assert base.pvg_mw.max() > 1e-3  # participants do clear here
    j = net.solar.ids.index(pv_id)
    bus = net.solar.bus[j]
    d = _central_difference(solver, inp, base, "solar_p_mw", K, j)
    lmp = base.lmp_usd_per_mwh[K, bus]
    assert d == pytest.approx(-lmp, abs=_tol(lmp))


def test_lebanon13_lmps_vary_in_space_and_time(lebanon_setup):
    _, _, _, base = lebanon_setup
    lmp = base.lmp_usd_per_mwh
    assert np.ptp(lmp[K]) > 1.0  # losses: prices rise along the feeder
    assert np.ptp(lmp[:, 0]) > 0.5  # the wholesale price moves over the horizon
