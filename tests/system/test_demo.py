"""``dempc demo``: the market clearing itself on the replay clock, with simulated devices
that speak HTTP only, reproduces ``dempc simulate`` of the same day and start."""

from __future__ import annotations

import numpy as np
from conftest import run_cli

from app.demo import run_demo
from solver.mpc import MpcSettings
from solver.simulation import simulate

N = 6


def test_the_demo_at_speed_0_clears_what_simulate_does(lebanon13, lebanon13_profiles):
    lines: list[str] = []
    demo = run_demo(N, "11:00", 0.0, out=lines.append, paper=True)
    assert demo["errors"] == [] and demo["succeeded"] == N and demo["on_time"] == N
    assert demo["fallbacks"] == 0 and demo["max_deviation"] < 1e-6
    row = lebanon13_profiles.timestamps.index("2026-07-15T11:00:00-04:00")
    sim = simulate(lebanon13, lebanon13_profiles, ("aladin",),
                   MpcSettings(steps=N, start=row)).runs["aladin"]
    ids = sorted(demo["cleared"][0].vg)  # participants DC1..DC7 in registration order
    for c, st in zip(demo["cleared"], sim.steps, strict=True):
        lmp = np.array([c.lmp[int(b)] for b in lebanon13.buses.ids])
        vg = np.array([c.vg[i] for i in ids])
        np.testing.assert_allclose(lmp, st.plan.lmp_usd_per_mwh[0], rtol=0, atol=1e-6)
        np.testing.assert_allclose(vg, st.plan.pvg_mw[0], rtol=0, atol=1e-6)
    # The operator's view of it: where the dashboard is, one line per interval, the summary.
    assert "/dashboard" in lines[2] and "sign in as demo-operator" in lines[2]
    assert lines[3].startswith("11:00 EDT  aladin") and "on time" in lines[3]
    assert len(lines) == 3 + N + 1 and lines[-1].strip().startswith(f"{N} intervals cleared")


def test_dempc_demo_checks_its_options():
    out = run_cli("demo", "--start", "11:02")
    assert out.returncode == 2 and "5-minute grid" in out.stderr
    out = run_cli("demo", "--intervals", "0")
    assert out.returncode == 2 and "--intervals" in out.stderr
