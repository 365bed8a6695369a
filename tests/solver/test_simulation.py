"""The receding-horizon loop, the plant and the day simulation's outputs (short runs)."""

from __future__ import annotations

import csv
import json
from dataclasses import replace

import numpy as np
import pytest
from conftest import matpower_path, run_cli

from solver.cases import load_case
from solver.centralized import CentralizedSolver
from solver.inputs import constant_profiles, peak_index, window
from solver.mpc import MpcSettings, run_mpc
from solver.plant import Plant, PlantSettings
from solver.reports import write_simulation
from solver.simulation import simulate, summarize

NOON = 144  # 12:00, the 12 steps around the day's 12:25 peak


@pytest.fixture(scope="module")
def both(lebanon13, lebanon13_profiles):
    """12 steps of both methods from 12:00 with a 3 % forecast error."""
    settings = MpcSettings(steps=12, start=NOON, forecast_error=0.03, seed=1)
    sim = simulate(lebanon13, lebanon13_profiles, ("centralized", "aladin"), settings)
    return sim, summarize(sim)


def test_zero_forecast_error_reproduces_the_first_interval(lebanon13, lebanon13_profiles):
    net, prof = lebanon13, lebanon13_profiles
    k = peak_index(prof)
    inp = window(net, prof, k, 5, x0_pu_h=np.full(net.n_bus, 5e-5))
    plan = CentralizedSolver(net, 5, inp.dt_h).solve(inp)
    assert plan.ok
    m = Plant(net, prof, PlantSettings(forecast_error=0.0)).measure(k, plan, inp)
    assert m.converged
    np.testing.assert_allclose(m.vm_pu, plan.vm_pu[0], atol=1e-8)
    np.testing.assert_allclose(m.va_deg, plan.va_deg[0], atol=1e-7)
    np.testing.assert_allclose(m.pg_mw, plan.pg_mw[0], atol=1e-7)
    np.testing.assert_allclose(m.qg_mvar, plan.qg_mvar[0], atol=1e-7)
    assert m.losses_mw == pytest.approx(plan.losses_mw[0], abs=1e-8)
    np.testing.assert_allclose(m.x_pu_h, plan.x_pu_h[1])
    assert m.voltage_violation_pu <= 1e-8 and m.q_violation_mvar <= 1e-6
    assert m.flow_violation_mva <= 1e-6
    # 20 % more demand than planned: the feeder end drops below 0.9 p.u. by about 0.02
    # and a branch runs over its rating; the measurement says so.
    more = replace(prof, load_p_mw=prof.load_p_mw * 1.2, load_q_mvar=prof.load_q_mvar * 1.2)
    m2 = Plant(net, more, PlantSettings()).measure(k, plan, inp)
    assert m2.converged
    assert m2.voltage_violation_pu == pytest.approx(0.9 - m2.vm_pu.min())
    assert 0.01 < m2.voltage_violation_pu < 0.05 and m2.flow_violation_mva > 0.5


def test_plant_energy_balance_with_forecast_error(both):
    """Generation + solar + virtual generation = realized load + energy-state charging +
    losses (branches and shunts), at every step; the slack takes up the forecast error."""
    sim, _ = both
    net = sim.net
    dt = sim.step_hours
    for run in sim.runs.values():
        x_prev = np.zeros(net.n_bus)
        for st in run.steps:
            m = st.measurement
            assert m.converged
            shunt = float(np.sum(net.buses.gs_mw * m.vm_pu**2))
            charge = float(np.sum(m.x_pu_h - x_prev)) / dt * net.base_mva
            supply = m.pg_mw.sum() + m.solar_p_mw.sum() + m.pvg_mw.sum()
            assert supply == pytest.approx(m.load_p_mw.sum() + charge + m.losses_mw + shunt,
                                           abs=1e-7)
            x_prev = m.x_pu_h
        # The forecast error moved the realized demand off the forecast.
        realized = run.array(lambda s: s.measurement.demand_mw)
        forecast = np.array([sim.prof.load_p_mw[s.k].sum() for s in run.steps])
        assert np.max(np.abs(realized - forecast)) > 1e-3


def test_summary_of_a_short_run(both):
    sim, s = both
    assert s["steps"] == 12 and s["methods"] == ["centralized", "aladin"]
    assert s["failed_steps"] == 0
    assert s["max_relative_cost_deviation"] <= 1e-6
    assert s["mean_relative_cost_deviation"] <= s["max_relative_cost_deviation"]
    assert s["max_consensus_violation"] <= 1e-6
    assert s["max_lmp_deviation_usd_per_mwh"] <= 0.01
    assert 3.0 <= s["loss_pct_min"] <= s["loss_pct_max"] <= 6.0
    per = s["per_method"]
    for m, run in sim.runs.items():
        cost = sum(st.measurement.cost_usd_per_h for st in run.steps) * sim.step_hours
        assert per[m]["total_cost_usd"] == pytest.approx(cost)
        assert per[m]["virtual_generation_mwh"] >= 0
        assert per[m]["seconds"] > 0 and per[m]["steps"] == 12
    # Each method ran its own closed loop; they agree to the solvers' accuracy.
    assert per["aladin"]["total_cost_usd"] == pytest.approx(
        per["centralized"]["total_cost_usd"], rel=1e-6)
    assert per["aladin"]["iterations_max"] <= 20


def test_determinism_with_a_seed(lebanon13, lebanon13_profiles):
    def run(seed):
        sim = simulate(lebanon13, lebanon13_profiles, ("centralized",),
                       MpcSettings(steps=4, start=NOON, forecast_error=0.05, seed=seed))
        return np.array([[st.measurement.pg_mw[0], st.measurement.vm_pu.min(),
                          st.result.objective] for st in sim.runs["centralized"].steps])

    a, b, c = run(3), run(3), run(4)
    np.testing.assert_array_equal(a, b)
    assert np.max(np.abs(a - c)) > 1e-4


def test_failed_step_is_shown_and_the_previous_plan_applied(lebanon13, lebanon13_profiles):
    class FailsAtStep2(CentralizedSolver):
        calls = 0

        def solve(self, inp, warm=None):
            res = super().solve(inp, warm)
            FailsAtStep2.calls += 1
            return replace(res, status="max_iterations") if FailsAtStep2.calls == 3 else res

    solver = FailsAtStep2(lebanon13, 5, 5 / 60)
    steps = run_mpc(lebanon13, lebanon13_profiles, solver, MpcSettings(steps=5, start=NOON))
    assert [s.solved for s in steps] == [True, True, False, True, True]
    assert [s.fallback for s in steps] == [False, False, True, False, False]
    np.testing.assert_allclose(steps[2].plan.pg_mw[0], steps[1].plan.pg_mw[1])
    assert all(s.measurement.converged for s in steps)


def test_outputs_are_written(both, tmp_path):
    sim, s = both
    paths = write_simulation(sim, s, tmp_path)
    names = {p.name for p in paths}
    assert {"series.csv", "summary.json", "index.html"} <= names
    pngs = [p for p in paths if p.suffix == ".png"]
    assert len(pngs) == 5
    for p in pngs:
        assert p.stat().st_size > 10_000
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    html = (tmp_path / "index.html").read_text()
    assert all(p.name in html for p in pngs) and "max_relative_cost_deviation" in html
    with (tmp_path / "series.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 24
    assert {"pg_SUB_mw", "qg_SUB_mvar", "vg_DC1_mw", "lmp_5_usd_per_mwh", "x_5_pu_h",
            "loss_pct", "iterations", "consensus_violation", "method"} <= set(rows[0])
    assert {r["method"] for r in rows} == {"centralized", "aladin"}
    assert json.loads((tmp_path / "summary.json").read_text())["steps"] == 12


def test_simulate_command(tmp_path):
    out = tmp_path / "sim"
    r = run_cli("simulate", "--method", "centralized", "--steps", "3", "--start", "12:00",
                "--out", out, "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["steps"] == 3 and summary["methods"] == ["centralized"]
    assert (out / "index.html").is_file() and (out / "b_consensus.png").is_file()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--method", "simplex"], "--method: unknown method"),
        (["--start", "25:00"], "--start: expected HH:MM"),
        (["--date", "2026-01-01"], "--date 2026-01-01"),
        (["--executor", "gpu"], "--executor: unknown executor"),
    ],
)
def test_simulate_bad_options_are_clear_errors(args, message, tmp_path):
    r = run_cli("simulate", "--steps", "1", "--out", tmp_path, *args)
    assert r.returncode == 2
    assert message in r.stderr and "Traceback" not in r.stderr


def test_plant_reproduces_a_meshed_case_with_pv_buses():
    """case30: five generators at PV buses besides the slack; the plant holds their P and |V|
    and its power flow gives back the optimizer's Q, angles and slack P."""
    net = load_case(matpower_path("case30"))
    prof = constant_profiles(net, 1)
    inp = window(net, prof, 0, 1)
    plan = CentralizedSolver(net, 1, inp.dt_h).solve(inp)
    assert plan.ok and net.gens.n == 6
    m = Plant(net, prof, PlantSettings()).measure(0, plan, inp)
    assert m.converged
    np.testing.assert_allclose(m.vm_pu, plan.vm_pu[0], atol=1e-7)
    np.testing.assert_allclose(m.va_deg, plan.va_deg[0], atol=1e-6)
    np.testing.assert_allclose(m.pg_mw, plan.pg_mw[0], atol=1e-5)
    np.testing.assert_allclose(m.qg_mvar, plan.qg_mvar[0], atol=1e-5)
    # With 10 % more load the slack alone takes up the difference.
    more = Plant(net, replace(prof, load_p_mw=prof.load_p_mw * 1.1,
                              load_q_mvar=prof.load_q_mvar * 1.1), PlantSettings())
    m2 = more.measure(0, plan, inp)
    slack = np.flatnonzero(net.gens.bus == net.ref_bus)
    others = np.setdiff1d(np.arange(net.gens.n), slack)
    np.testing.assert_allclose(m2.pg_mw[others], plan.pg_mw[0][others])
    assert m2.pg_mw[slack].sum() > plan.pg_mw[0][slack].sum() + 0.1 * net.loads.p_mw.sum() * 0.9


def test_simulate_shows_failed_steps(tmp_path):
    """ADMM held to 20 iterations fails every step: reported, the loop goes on."""
    r = run_cli("simulate", "--method", "admm", "--steps", "3", "--start", "12:00",
                "--max-iter", "20", "--out", tmp_path, "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["failed_steps"] == 3 and s["per_method"]["admm"]["fallback_steps"] == 2
    assert "3 steps failed" in r.stderr
    with (tmp_path / "series.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["status"] for r in rows] == ["max_iterations"] * 3
    assert [r["fallback"] for r in rows] == ["False", "True", "True"]


def test_simulate_a_matpower_case_split_into_areas(tmp_path):
    """A case without profiles (its loads every interval) and a graph split: both methods."""
    r = run_cli("simulate", matpower_path("case118"), "--areas", "4", "--steps", "2",
                "--horizon", "2", "--out", tmp_path, "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["methods"] == ["centralized", "aladin"] and s["failed_steps"] == 0
    assert s["max_relative_cost_deviation"] <= 1e-6
    assert s["max_lmp_deviation_usd_per_mwh"] <= 0.01
    assert (tmp_path / "index.html").is_file()
