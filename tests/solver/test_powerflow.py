"""Newton-Raphson AC power flow (solver.powerflow) against PYPOWER's runpf on the same .m files."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import matpower_path
from pypower.api import ppoption, runpf

from solver.cases import load_case
from solver.mfile import read_mfile
from solver.network import Network, branch_flows
from solver.powerflow import PowerFlowResult, newton_power_flow, solve_power_flow

CASES = ["case9", "case30", "case118", "case300"]


@cache
def _ppc(name: str) -> dict:
    """The PYPOWER case dict read from the MATPOWER file (the project's own matrix reader)."""
    path = matpower_path(name)
    fields = read_mfile(path.read_text(encoding="utf-8"), str(path)).fields
    table = {k: fields[k] for k in ("bus", "gen", "branch", "gencost")}
    return {"version": "2", "baseMVA": float(fields["baseMVA"][0, 0]), **table}


@cache
def _case(name: str) -> tuple[Network, dict, dict]:
    """(network, power-flow inputs for solve_power_flow, runpf's results) for one case."""
    ppc, net = _ppc(name), load_case(matpower_path(name))
    bus, gen = ppc["bus"], ppc["gen"][ppc["gen"][:, 7] > 0]
    assert np.array_equal(net.buses.ids, bus[:, 0].astype(int))  # same buses, same order
    n, idx = net.n_bus, {int(b): k for k, b in enumerate(bus[:, 0])}
    gbus = np.array([idx[int(b)] for b in gen[:, 0]])
    pd, qd = np.zeros(n), np.zeros(n)
    np.add.at(pd, net.loads.bus, net.loads.p_mw)
    np.add.at(qd, net.loads.bus, net.loads.q_mvar)
    np.testing.assert_array_equal(pd, bus[:, 2])
    np.testing.assert_array_equal(qd, bus[:, 3])
    pg, qg = np.zeros(n), np.zeros(n)
    np.add.at(pg, gbus, gen[:, 1])
    np.add.at(qg, gbus, gen[:, 2])
    vm = bus[:, 7].copy()
    vm[gbus] = gen[:, 5]
    inputs = {
        "p_inj_mw": pg - pd,
        "q_inj_mvar": qg - qd,
        "vm_set_pu": vm,
        "pv": np.setdiff1d(gbus, [net.ref_bus]),
        "va_start_deg": bus[:, 8].copy(),  # runpf starts from the case's angles (case118: 30°)
    }
    opt = ppoption(VERBOSE=0, OUT_ALL=0, PF_TOL=1e-12, ENFORCE_Q_LIMS=0)
    res, success = runpf(ppc, opt)
    assert success, name
    return net, inputs, res


@pytest.mark.parametrize("name", CASES)
def test_matches_runpf(name):
    net, inputs, ref = _case(name)
    res = solve_power_flow(net, **inputs, tol=1e-12)
    assert isinstance(res, PowerFlowResult)
    assert res.converged and 1 <= res.iterations <= 10 and res.max_mismatch_pu <= 1e-12
    err_vm = np.max(np.abs(res.vm_pu - ref["bus"][:, 7]))
    err_va = np.max(np.abs(res.va_deg - ref["bus"][:, 8]))
    assert err_vm <= 1e-8 and err_va <= 1e-8, (name, err_vm, err_va)
    # The slack's and the PV buses' actual injections are runpf's generator outputs - load.
    gen, bus = ref["gen"][ref["gen"][:, 7] > 0], ref["bus"]
    ref_id = net.buses.ids[net.ref_bus]
    slack_p = gen[gen[:, 0] == ref_id, 1].sum() - bus[net.ref_bus, 2]
    assert res.p_inj_mw[net.ref_bus] == pytest.approx(slack_p, abs=1e-6)
    for k in inputs["pv"]:
        q = gen[gen[:, 0] == net.buses.ids[k], 2].sum() - bus[k, 3]
        assert res.q_inj_mvar[k] == pytest.approx(q, abs=1e-6)
    # Specified injections are met: P at every non-ref bus, Q at PQ buses.
    non_ref = np.arange(net.n_bus) != net.ref_bus
    np.testing.assert_allclose(res.p_inj_mw[non_ref], inputs["p_inj_mw"][non_ref], atol=1e-8)
    pq = non_ref.copy()
    pq[inputs["pv"]] = False
    np.testing.assert_allclose(res.q_inj_mvar[pq], inputs["q_inj_mvar"][pq], atol=1e-8)


@pytest.mark.parametrize("name", CASES)
def test_power_balance_equals_losses(name):
    """Sum of injections = branch losses (pf + pt) + bus-shunt consumption (gs |V|^2)."""
    net, inputs, _ = _case(name)
    res = solve_power_flow(net, **inputs)
    assert res.converged
    pf, _, pt, _ = branch_flows(net, res.vm_pu, res.va_deg)
    losses = np.sum(pf + pt) + np.sum(net.buses.gs_mw * res.vm_pu**2)
    assert losses > 0
    assert np.sum(res.p_inj_mw) == pytest.approx(losses, rel=1e-8)


def test_flat_start_converges_to_same_solution():
    net, inputs, ref = _case("case30")
    res = solve_power_flow(net, **{**inputs, "va_start_deg": None})
    assert res.converged
    np.testing.assert_allclose(res.vm_pu, ref["bus"][:, 7], atol=1e-8)
    np.testing.assert_allclose(res.va_deg, ref["bus"][:, 8], atol=1e-8)


def test_overloaded_case_does_not_converge():
    net, inputs, _ = _case("case9")
    pd, qd = _ppc("case9")["bus"][:, 2], _ppc("case9")["bus"][:, 3]  # loads x20, gens as given
    p, q = inputs["p_inj_mw"] - 19 * pd, inputs["q_inj_mvar"] - 19 * qd
    res = solve_power_flow(net, **{**inputs, "p_inj_mw": p, "q_inj_mvar": q})
    assert not res.converged
    assert res.max_mismatch_pu > 1e-10
    assert res.vm_pu.shape == res.va_deg.shape == res.p_inj_mw.shape == (net.n_bus,)


def test_singular_jacobian_and_nan_do_not_raise():
    n = 3
    zero = sp.csr_matrix((n, n), dtype=complex)  # no branches: J is all zero
    s = np.array([0, -0.5, -0.2j])
    v, ok, it, norm = newton_power_flow(zero, s, np.ones(n, dtype=complex), 0, np.array([], int))
    assert not ok and it == 0 and norm == pytest.approx(0.5)
    np.testing.assert_array_equal(v, np.ones(n))
    net, inputs, _ = _case("case9")
    res = solve_power_flow(net, **{**inputs, "vm_set_pu": np.full(net.n_bus, np.nan)})
    assert not res.converged


def test_ref_in_pv_is_rejected():
    with pytest.raises(ValueError):
        newton_power_flow(sp.eye(2, format="csr", dtype=complex), np.zeros(2), np.ones(2), 0, [0])
