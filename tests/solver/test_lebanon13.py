"""The shipped lebanon13 feeder at its peak, and the ``dempc solve`` command-line contract."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import matpower_path, run_cli, write_case
from pypower import api as pp

from solver.centralized import CentralizedSolver
from solver.inputs import peak_index, window

T = 5


@pytest.fixture(scope="module")
def peak(lebanon13, lebanon13_profiles):
    net, prof = lebanon13, lebanon13_profiles
    k0 = peak_index(prof)
    inp = window(net, prof, k0, T)
    res = CentralizedSolver(net, T, inp.dt_h).solve(inp)
    return net, prof, k0, inp, res


def test_peak_interval_is_the_documented_one(peak):
    _, prof, k0, inp, _ = peak
    assert prof.n == 288 and prof.step_minutes == 5.0
    assert prof.timestamps[k0].startswith("2026-07-15T12:25")  # data README: 6.000 MW at 12:25
    assert inp.load_p_mw[0].sum() == pytest.approx(6.0, abs=1e-5)


def test_peak_solve_is_optimal(peak):
    _, _, _, _, res = peak
    assert res.status == "optimal"
    assert res.T == T and res.vm_pu.shape == (T, 13) and res.x_pu_h.shape == (T + 1, 13)


def test_peak_losses(peak):
    """Losses are the gap of the feeder's energy balance, and a few percent of demand.

    The paper reports 4-6 %; the shipped day with its PV and cleared VG gives 3.96 % in the
    peak interval, 4.45 % with the PV output set to 0 (see the report)."""
    net, _, _, inp, res = peak
    storage_mw = np.diff(res.x_pu_h, axis=0).sum(axis=1) * net.base_mva / inp.dt_h
    supply = res.pg_mw.sum(axis=1) + inp.solar_p_mw.sum(axis=1) + res.pvg_mw.sum(axis=1)
    np.testing.assert_allclose(
        supply - res.demand_mw - storage_mw - res.losses_mw, 0.0, atol=1e-6
    )
    np.testing.assert_allclose(res.demand_mw, inp.load_p_mw.sum(axis=1))
    share = res.losses_mw[0] / res.demand_mw[0]
    assert 0.035 <= share <= 0.06


def test_peak_voltages_within_limits(peak):
    net, _, _, _, res = peak
    tol = 1e-6
    assert np.all(res.vm_pu >= net.buses.vmin_pu - tol)
    assert np.all(res.vm_pu <= net.buses.vmax_pu + tol)
    np.testing.assert_allclose(res.vm_pu[:, net.ref_bus], 1.0, atol=1e-8)
    np.testing.assert_allclose(res.va_deg[:, net.ref_bus], 0.0, atol=1e-10)
    assert res.vm_pu.min() < 0.95  # the far end of the feeder sags at the peak


def test_peak_virtual_generation_within_bounds(peak):
    net, _, _, inp, res = peak
    vg_max = 0.2 * inp.load_p_mw[:, net.demand.load]
    assert np.all(res.pvg_mw >= -1e-6)
    assert np.all(res.pvg_mw <= vg_max + 1e-6)
    assert res.pvg_mw.sum() > 0.1  # some participants clear at the peak
    # Cleared but not at the limit: the marginal bid equals the participant's LMP.
    lmp_p = res.lmp_usd_per_mwh[:, net.demand.bus]
    lmp_q = res.lmp_q_usd_per_mvarh[:, net.demand.bus]
    interior = (res.pvg_mw > 1e-4) & (res.pvg_mw < vg_max - 1e-4)
    assert interior.any()
    marginal = 2 * inp.bid_a * res.pvg_mw + inp.bid_b
    np.testing.assert_allclose(
        marginal[interior], (lmp_p + net.demand.tan_phi * lmp_q)[interior], atol=1e-3
    )
    # Participants whose bid is above their LMP at P = 0 clear nothing.
    idle = inp.bid_b > lmp_p + net.demand.tan_phi * lmp_q + 1e-3
    assert idle.any()
    np.testing.assert_allclose(res.pvg_mw[idle], 0.0, atol=1e-6)


def test_peak_branch_flows_within_ratings(peak):
    net, _, _, _, res = peak
    rate = net.branches.rate_a_mva
    assert np.all(rate > 0)
    s_from = np.hypot(res.pf_mw, res.qf_mvar)
    s_to = np.hypot(res.pt_mw, res.qt_mvar)
    assert np.all(s_from <= rate * (1 + 1e-6))
    assert np.all(s_to <= rate * (1 + 1e-6))
    assert (np.maximum(s_from, s_to) / rate).max() > 0.8  # the ratings are close to binding


def test_peak_substation_price_is_its_marginal_cost(peak):
    """The price-following import: LMP at bus 0 = wholesale price + 2 c2 P (ramps idle)."""
    net, _, _, inp, res = peak
    assert net.gens.price_following[0]
    pg = res.pg_mw[:, 0]
    assert np.all(np.abs(np.diff(pg)) / inp.dt_h < net.gens.ramp_up_mw_per_h[0] - 0.1)
    expected = inp.price_usd_per_mwh + 2 * net.gens.c2[0] * pg
    np.testing.assert_allclose(res.lmp_usd_per_mwh[:, net.ref_bus], expected, atol=1e-4)


# ----------------------------------------------------------------------------- CLI

TOP_KEYS = {"status", "method", "objective", "iterations", "consensus_violation", "solve_seconds",
            "periods"}
PERIOD_KEYS = {"bus", "gen", "virtual_generation", "losses_mw", "demand_mw"}
BUS_KEYS = {"id", "area", "vm_pu", "va_deg", "lmp_usd_per_mwh", "lmp_q_usd_per_mvarh",
            "energy_state_pu_h"}
GEN_KEYS = {"id", "bus", "pg_mw", "qg_mvar"}
VG_KEYS = {"id", "bus", "p_mw", "q_mvar"}


@pytest.fixture(scope="module")
def cli_lebanon():
    proc = run_cli("solve", "lebanon13", "--start", "12:00", "--json")
    return proc


def test_cli_json_contract(cli_lebanon, lebanon13, lebanon13_profiles):
    proc = cli_lebanon
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert TOP_KEYS <= out.keys()
    assert out["status"] == "optimal" and out["method"] == "centralized"
    assert out["consensus_violation"] == 0.0
    assert len(out["periods"]) == 5
    for period in out["periods"]:
        assert PERIOD_KEYS <= period.keys()
        assert [b["id"] for b in period["bus"]] == list(range(13))
        assert [b["area"] for b in period["bus"]] == [1] * 5 + [2] * 8
        for b in period["bus"]:
            assert BUS_KEYS <= b.keys()
        assert [g["id"] for g in period["gen"]] == ["SUB"] and period["gen"][0]["bus"] == 0
        assert all(GEN_KEYS <= g.keys() for g in period["gen"])
        assert [v["id"] for v in period["virtual_generation"]] == [f"DC{i}" for i in range(1, 8)]
        assert [v["bus"] for v in period["virtual_generation"]] == [2, 3, 6, 9, 10, 11, 12]
        assert all(VG_KEYS <= v.keys() for v in period["virtual_generation"])
    # 12:00 is interval 144 of the day: the same solve in-process gives the same numbers.
    net, prof = lebanon13, lebanon13_profiles
    inp = window(net, prof, 144, 5)
    assert prof.timestamps[144].startswith("2026-07-15T12:00")
    res = CentralizedSolver(net, 5, inp.dt_h).solve(inp)
    assert out["objective"] == pytest.approx(res.objective, rel=1e-8)
    first = out["periods"][0]
    assert first["demand_mw"] == pytest.approx(inp.load_p_mw[0].sum(), rel=1e-12)
    np.testing.assert_allclose(
        [b["lmp_usd_per_mwh"] for b in first["bus"]], res.lmp_usd_per_mwh[0], atol=1e-6
    )
    np.testing.assert_allclose(
        [b["energy_state_pu_h"] for b in first["bus"]], res.x_pu_h[1], atol=1e-9
    )


def test_cli_matpower_case9_is_acopf():
    proc = run_cli("solve", matpower_path("case9"), "-T", "1", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    ref = pp.runopf(pp.case9(), pp.ppoption(VERBOSE=0, OUT_ALL=0))
    assert out["status"] == "optimal"
    assert out["objective"] == pytest.approx(ref["f"], rel=1e-5)
    assert len(out["periods"]) == 1
    assert [b["id"] for b in out["periods"][0]["bus"]] == list(range(1, 10))
    np.testing.assert_allclose(
        [g["pg_mw"] for g in out["periods"][0]["gen"]], ref["gen"][:, 1], atol=1e-2
    )


def test_cli_table_output():
    proc = run_cli("solve", matpower_path("case9"), "-T", "2")
    assert proc.returncode == 0, proc.stderr
    assert "status optimal" in proc.stdout
    assert "first interval, per bus:" in proc.stdout
    assert proc.stdout.count("k=") == 2  # one row per interval


def test_cli_failed_solve_exits_1(tmp_path):
    lines = matpower_path("case9").read_text().splitlines()
    # Bus 5's load 90 -> 900 MW: more than the 820 MW of all generators.
    k = next(i for i, ln in enumerate(lines) if ln.split()[:3] == ["5", "1", "90"])
    lines[k] = lines[k].replace("\t90\t", "\t900\t")
    path = write_case(tmp_path, "\n".join(lines) + "\n", ".m", "overload")
    proc = run_cli("solve", path, "-T", "1", "--json")
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    assert "dempc:" in proc.stderr and "failed" in proc.stderr
    out = json.loads(proc.stdout)
    assert out["status"] != "optimal"
    assert out["status"] in proc.stderr


@pytest.mark.parametrize(
    "args, word",
    [
        (("--start", "25:00"), "--start"),
        (("--start", "noon"), "--start"),
        (("--method", "aladin-x"), "--method"),
    ],
)
def test_cli_bad_options_exit_2(args, word):
    proc = run_cli("solve", "lebanon13", *args)
    assert proc.returncode == 2
    assert word in proc.stderr and "Traceback" not in proc.stderr


def test_peak_losses_without_solar_are_in_the_papers_band(peak):
    """Without the PV output (the paper's 4-6 % band is for the feeder's own load flow)."""
    net, _, _, inp, _ = peak
    from dataclasses import replace

    from solver.centralized import CentralizedSolver

    dark = replace(inp, solar_p_mw=np.zeros_like(inp.solar_p_mw))
    res = CentralizedSolver(net, inp.T, inp.dt_h).solve(dark)
    assert res.ok
    share = res.losses_mw[0] / res.demand_mw[0]
    assert 0.04 <= share <= 0.06
