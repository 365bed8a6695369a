"""T = 1 on a MATPOWER case is MATPOWER's ACOPF: compare with PYPOWER's runopf and makeYbus."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from pypower import api as pp
from pypower.makeYbus import makeYbus

from solver.centralized import CentralizedSolver
from solver.inputs import constant_profiles, window
from solver.network import make_ybus

PYPOWER_CASES = {"case9": pp.case9, "case14": pp.case14, "case30": pp.case30}


@pytest.fixture(scope="module", params=sorted(PYPOWER_CASES))
def opf_pair(request, networks):
    """(network, our T = 1 result, PYPOWER's runopf result) for one case."""
    name = request.param
    ref = pp.runopf(PYPOWER_CASES[name](), pp.ppoption(VERBOSE=0, OUT_ALL=0))
    assert ref["success"], f"pypower failed on {name}"
    net = networks(name)
    inp = window(net, constant_profiles(net, 1), 0, 1)
    # The plain-ACOPF defaults of a MATPOWER case (docs/solver.md): x limits 0, no ramp limits.
    assert np.all(net.buses.energy_min_pu_h == 0) and np.all(net.buses.energy_max_pu_h == 0)
    assert not np.any(np.isfinite(net.gens.ramp_up_mw_per_h))
    res = CentralizedSolver(net, 1, inp.dt_h).solve(inp)
    return name, net, res, ref


def test_objective_matches_pypower(opf_pair):
    name, _, res, ref = opf_pair
    assert res.status == "optimal"
    assert res.objective == pytest.approx(ref["f"], rel=1e-5), name


def test_lmps_match_pypower(opf_pair):
    name, net, res, ref = opf_pair
    # Same bus order: our buses are the case's rows, pypower's result keeps them.
    np.testing.assert_array_equal(net.buses.ids, ref["bus"][:, 0].astype(int))
    lam_p = ref["bus"][:, 13]
    assert np.ptp(lam_p) > 0.1  # congestion / losses: prices differ between buses
    np.testing.assert_allclose(res.lmp_usd_per_mwh[0], lam_p, atol=0.01, rtol=0)


def test_reactive_prices_match_pypower(opf_pair):
    _, _, res, ref = opf_pair
    np.testing.assert_allclose(res.lmp_q_usd_per_mvarh[0], ref["bus"][:, 14], atol=0.01, rtol=0)


def test_dispatch_and_voltages_match_pypower(opf_pair):
    _, net, res, ref = opf_pair
    on = ref["gen"][:, 7] > 0
    np.testing.assert_allclose(res.pg_mw[0], ref["gen"][on, 1], atol=1e-2, rtol=0)
    np.testing.assert_allclose(res.vm_pu[0], ref["bus"][:, 7], atol=1e-3, rtol=0)
    np.testing.assert_allclose(res.va_deg[0], ref["bus"][:, 8], atol=1e-2, rtol=0)
    # Generators sit at the case's buses.
    np.testing.assert_array_equal(net.buses.ids[net.gens.bus], ref["gen"][on, 0].astype(int))


@pytest.mark.parametrize("name", ["case30", "case118", "case300"])
@pytest.mark.parametrize("shift_deg", [0.0, 7.5])
def test_ybus_matches_pypower_makeybus(name, shift_deg, networks):
    """Taps (case118/300), line charging, shunts; with ``shift_deg`` a phase shifter is put on
    the first branch of both models (the cases have none)."""
    ppc = pp.ext2int(getattr(pp, name)())
    net = networks(name)
    assert net.branches.n == ppc["branch"].shape[0]
    if shift_deg:
        ppc["branch"][0, 9] = shift_deg
        shift = net.branches.shift_deg.copy()
        shift[0] = shift_deg
        net = replace(net, branches=replace(net.branches, shift_deg=shift))
    ybus, yf, yt = makeYbus(ppc["baseMVA"], ppc["bus"], ppc["branch"])
    ours, our_yf, our_yt = make_ybus(net)
    assert ours.shape == ybus.shape == (net.n_bus, net.n_bus)
    scale = abs(ybus).max()
    assert abs(ours - ybus).max() <= 1e-10 * scale
    assert abs(our_yf - yf).max() <= 1e-10 * scale
    assert abs(our_yt - yt).max() <= 1e-10 * scale
    # The phase shifter makes Ybus unsymmetric: the comparison above saw it.
    assert (abs(ybus - ybus.T).max() > 1e-3) == bool(shift_deg)
