"""Day-simulation timing, measured in one run (printed as ratios; not a test).

1. lebanon13, T = 5: seconds for a full day (288 five-minute MPC steps) per method,
   centralized and ALADIN on the serial executor, through ``simulate`` (goals: ALADIN
   day <= 60 s on 2 cores, centralized day <= 15 s).
2. The same steps with the NLP rebuilt every step (a fresh solver from ``make_solver``,
   solved cold): seconds per step, and the ratio rebuild / reuse per method.

    .venv/bin/python benchmarks/simulation.py [--steps 288] [--rebuild-steps 24] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from solver.cases import load_case_with_day
from solver.inputs import window, with_state
from solver.mpc import MpcSettings, make_solver
from solver.simulation import simulate, summarize

METHODS = ("centralized", "aladin")
DAY = 288
GOAL_DAY = {"centralized": 15.0, "aladin": 60.0}


def rebuild_loop(method: str, net, prof, settings: MpcSettings, steps: int) -> list[float]:
    """Seconds per step (build + cold solve + close) when every step makes a fresh solver."""
    dt_h = prof.step_minutes / 60
    times, res = [], None
    for i in range(steps):
        k = (settings.start + i) % prof.n
        inp = window(net, prof, k, settings.horizon)
        if res is not None and res.ok:
            inp = with_state(inp, res.x_pu_h[1], res.pg_mw[0])
        t0 = time.perf_counter()
        solver = make_solver(method, net, settings.horizon, dt_h, "serial")
        try:
            res = solver.solve(inp)
        finally:
            solver.close()
        times.append(time.perf_counter() - t0)
        if not res.ok:
            print(f"  note: {method} rebuilt step {i} (interval {k}): {res.status} {res.message}")
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=DAY, help="MPC steps of the day run")
    ap.add_argument("--rebuild-steps", type=int, default=24,
                    help="steps of the rebuild-every-step loop (extrapolated per step)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="run the day this many times, the methods alternating; the ratio "
                         "is of each method's quickest loop (a shared machine's noise is "
                         "one-sided: it only adds time)")
    args = ap.parse_args()
    net, prof = load_case_with_day("lebanon13")
    settings = MpcSettings(horizon=5, steps=args.steps, start=0)
    cores = os.cpu_count()

    sim = simulate(net, prof, METHODS, settings, executor="serial")
    loops = {m: [sim.runs[m].seconds] for m in METHODS}
    for _ in range(args.repeat - 1):
        again = simulate(net, prof, METHODS, settings, executor="serial")
        for m in METHODS:
            loops[m].append(again.runs[m].seconds)
    summary = summarize(sim)
    scale = DAY / args.steps
    print(f"lebanon13 T=5, {args.steps} MPC steps from interval 0, serial executor, "
          f"{cores} cores:")
    for m in METHODS:
        run, per = sim.runs[m], summary["per_method"][m]
        day = run.seconds * scale
        note = "" if args.steps == DAY else f" (extrapolated x{scale:.1f} from {args.steps} steps)"
        print(f"  {m:<12} loop {run.seconds:8.2f} s, build {run.build_seconds:5.2f} s, "
              f"{run.seconds / args.steps * 1e3:7.1f} ms/step, iterations mean "
              f"{per['iterations_mean']:.1f} max {per['iterations_max']}, failed "
              f"{per['failed_steps']}, fallback {per['fallback_steps']}")
        print(f"  {m:<12} day  {day:8.1f} s{note}   (goal <= {GOAL_DAY[m]:.0f} s"
              f"{' on 2 cores' if m == 'aladin' else ''}: {day / GOAL_DAY[m]:.2f}x the goal)")
    if summary["max_relative_cost_deviation"] is not None:
        print(f"  ALADIN vs centralized: max relative cost deviation "
              f"{summary['max_relative_cost_deviation']:.1e}, mean "
              f"{summary['mean_relative_cost_deviation']:.1e}, max consensus violation "
              f"{summary['max_consensus_violation']:.1e}")
    a, c = min(loops["aladin"]), min(loops["centralized"])
    if args.repeat > 1:
        for m in METHODS:
            print(f"  {m:<12} loops  " + ", ".join(f"{x:.2f}" for x in loops[m]) + " s")
        pairs = zip(loops["aladin"], loops["centralized"], strict=True)
        each = ", ".join(f"{x / y:.1f}x" for x, y in pairs)
        print(f"  ALADIN/centralized day, quickest loops: {a / c:.1f}x (each pair: {each})")
    else:
        print(f"  ALADIN/centralized day: {a / c:.1f}x")

    n = args.rebuild_steps
    if n <= 0:
        return
    print(f"\nRebuilding the NLP every step ({n} steps from interval 0, fresh solver + cold "
          f"solve), against the reused solver on the same steps of the run above:")
    for m in METHODS:
        rebuild = rebuild_loop(m, net, prof, settings, n)
        same = [st.seconds for st in sim.runs[m].steps[:n]]
        r, u = float(np.mean(rebuild)), float(np.mean(same))
        print(f"  {m:<12} rebuild {r * 1e3:8.1f} ms/step (day {r * DAY:7.1f} s)   reuse "
              f"{u * 1e3:8.1f} ms/step over its first {len(same)} steps (solve only)   "
              f"ratio rebuild/reuse {r / u:6.1f}x")


if __name__ == "__main__":
    main()
