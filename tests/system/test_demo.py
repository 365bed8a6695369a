"""``dempc demo``: the market clearing itself on the replay clock, with simulated devices
that speak HTTP only, reproduces ``dempc simulate`` of the same day and start."""

from __future__ import annotations

import numpy as np
import pytest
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


@pytest.mark.slow  # about 35 s on 2 busy cores: the demo's own devices, run by pytest -m slow
def test_the_demos_battery_and_generator_bid_over_http_and_are_settled():
    """Without --paper the demo's battery (0.25 MW / 0.5 MWh at bus 9) and generator (three
    0.1 MW steps at 55, 70 and 90 $/MWh at bus 4) bid through HTTP with the seven flexible
    loads: no device errors, ALADIN meets the centralized check, the generator sells the
    steps priced below its bus's LMP (and none above), the battery's state of charge
    follows its equation from its initial 0.25 MWh (the field simulator measures it), and
    the summary reports both with their payments."""
    from app.demo import BATTERY, GENERATOR_STEPS

    n = 4
    demo = run_demo(n, "11:00", 0.0, out=lambda _: None)
    assert demo["errors"] == [] and demo["succeeded"] == n and demo["on_time"] == n
    assert demo["max_deviation"] < 1e-6
    soc = BATTERY["soc_initial_mwh"]
    for c in demo["cleared"]:
        gen, bat = sorted(c.devices.values(), key=lambda r: r["kind"])
        assert (gen["kind"], bat["kind"]) == ("generator", "storage")
        lmp = c.lmp[gen["bus"]]  # steps clearly below it whole, clearly above it none
        whole = sum(x["mw"] for x in GENERATOR_STEPS if x["usd_per_mwh"] < lmp - 0.5)
        some = sum(x["mw"] for x in GENERATOR_STEPS if x["usd_per_mwh"] <= lmp + 0.5)
        assert whole - 1e-5 <= gen["p_mw"] <= some + 1e-5, (gen, lmp)
        soc += (0.95 * bat["charge_mw"] - bat["discharge_mw"] / 0.95) * 5 / 60
        assert abs(bat["soc_mwh"] - soc) < 1e-6
    names = [d["name"] for d in demo["devices"]]
    assert names == ["Hospital CHP", "Co-op battery"]
    assert all(float(d["payment_usd"]) != 0 for d in demo["devices"])
