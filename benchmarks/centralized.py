"""Centralized EMPC timing, measured in one run (printed as ratios; not a test).

1. lebanon13, T = 5: per-step solve time when the compiled NLP is reused across MPC steps
   (parameters and warm starts) against rebuilding the NLP every step (goal: reuse >= 10x).
2. MATPOWER case118, T = 1: our ACOPF against PYPOWER's runopf (goal: ours <= 0.3x).

    .venv/bin/python benchmarks/centralized.py [--steps 24]
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np

from solver.cases import load_case, load_case_with_day
from solver.centralized import CentralizedSolver
from solver.inputs import constant_profiles, window, with_state

ROOT = Path(__file__).resolve().parents[1]


def mpc_steps(steps: int, reuse: bool) -> list[float]:
    net, prof = load_case_with_day("lebanon13")
    T, start = 5, 12 * 8  # from 08:00
    solver = CentralizedSolver(net, T, prof.step_minutes / 60) if reuse else None
    times, warm, res = [], None, None
    for k in range(steps):
        inp = window(net, prof, start + k, T)
        if res is not None:
            inp = with_state(inp, res.x_pu_h[1], res.pg_mw[0])
        t0 = time.perf_counter()
        if reuse:
            res = solver.solve(inp, warm)
            warm = solver.shifted(res)
        else:
            res = CentralizedSolver(net, T, inp.dt_h).solve(inp)
        times.append(time.perf_counter() - t0)
        assert res.ok, res.status
    return times


def acopf_118(repeats: int) -> tuple[float, float, float]:
    from pypower.api import case118, ppoption, runopf

    net = load_case(ROOT / "tests" / "data" / "matpower" / "case118.m")
    t0 = time.perf_counter()
    solver = CentralizedSolver(net, 1, 5 / 60)
    build = time.perf_counter() - t0
    inp = window(net, constant_profiles(net, 1), 0, 1)
    ours = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = solver.solve(inp)
        ours.append(time.perf_counter() - t0)
    theirs = []
    opt = ppoption(VERBOSE=0, OUT_ALL=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(repeats):
            t0 = time.perf_counter()
            ref = runopf(case118(), opt)
            theirs.append(time.perf_counter() - t0)
    assert res.ok and ref["success"]
    rel = abs(res.objective - ref["f"]) / ref["f"]
    print(f"  case118 objective {res.objective:.4f} vs PYPOWER {ref['f']:.4f} (rel {rel:.1e})")
    return float(np.median(ours)), float(np.median(theirs)), build


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=24)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    reuse = mpc_steps(args.steps, reuse=True)
    rebuild = mpc_steps(args.steps, reuse=False)
    r, b = float(np.median(reuse[1:])), float(np.median(rebuild[1:]))
    print(f"lebanon13 T=5, {args.steps} MPC steps (median per step, first step excluded):")
    print(f"  reused NLP + warm start: {r * 1e3:8.2f} ms")
    print(f"  rebuilt every step     : {b * 1e3:8.2f} ms")
    print(f"  ratio rebuild / reuse  : {b / r:8.1f}x   (goal >= 10x)")
    ours, pyp, build = acopf_118(args.repeats)
    print("case118 T=1 ACOPF (median):")
    print(f"  ours (IPOPT via CasADi): {ours * 1e3:8.2f} ms   (one-off build {build * 1e3:.0f} ms)")
    print(f"  PYPOWER runopf         : {pyp * 1e3:8.2f} ms")
    print(f"  ratio ours / PYPOWER   : {ours / pyp:8.3f}x  (goal <= 0.3x)")
    print(f"  ratio incl. build      : {(ours + build) / pyp:8.3f}x")


if __name__ == "__main__":
    main()
