"""The ADMM baseline: same decomposition and agents as ALADIN, against the centralized solve."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from conftest import matpower_path, run_cli

from solver.admm import AdmmSettings, AdmmSolver
from solver.cases import load_case
from solver.centralized import CentralizedSolver
from solver.inputs import constant_profiles, peak_index, window


def test_admm_converges_on_case30_three_areas():
    net = load_case(matpower_path("case30"))
    inp = window(net, constant_profiles(net, 1), 0, 1)
    ref = CentralizedSolver(net, 1, inp.dt_h).solve(inp)
    with AdmmSolver(net, 1, inp.dt_h, replace(AdmmSettings(), eps=1e-5, dual_eps=1e-4)) as s:
        res = s.solve(inp)
    gap = [abs(h["objective"] - ref.objective) / ref.objective for h in res.history]
    cons = [h["consensus_violation"] for h in res.history]
    first = next(i for i, (g, c) in enumerate(zip(gap, cons, strict=True))
                 if g <= 1e-4 and c <= 1e-4)
    # Slow but convergent: hundreds of iterations where ALADIN needs 12.
    assert 50 < first < 1000
    assert gap[-1] <= 1e-3
    assert np.max(np.abs(res.lmp_usd_per_mwh - ref.lmp_usd_per_mwh)) <= 0.5


def test_admm_iteration_limit_and_executors_agree(lebanon13, lebanon13_profiles):
    net, prof = lebanon13, lebanon13_profiles
    inp = window(net, prof, peak_index(prof), 5)
    settings = replace(AdmmSettings(), max_iter=3)
    with AdmmSolver(net, 5, inp.dt_h, settings, "serial") as s1:
        a = s1.solve(inp)
    with AdmmSolver(net, 5, inp.dt_h, settings, "process") as s2:
        b = s2.solve(inp)
    assert a.status == b.status == "max_iterations" and a.iterations == 3
    assert a.consensus_violation > 1e-6
    for ha, hb in zip(a.history, b.history, strict=True):
        assert ha["objective"] == pytest.approx(hb["objective"], rel=1e-12)
    assert np.all(np.isfinite(a.lmp_usd_per_mwh))


def test_solve_command_with_admm():
    r = run_cli("solve", "lebanon13", "--method", "admm", "--start", "12:25", "--max-iter", "5",
                "--json")
    assert r.returncode == 1  # not converged in 5 iterations: reported, not hidden
    out = json.loads(r.stdout)
    assert out["method"] == "admm" and out["status"] == "max_iterations"
    assert out["iterations"] == 5 and out["consensus_violation"] > 0
