"""Distributed EMPC timing, measured in one run (printed as ratios; not a test).

1. ALADIN against ADMM: iterations and seconds to reach 1e-4 and 1e-6 (relative objective
   gap to the centralized solve and consensus violation both <= tol) on lebanon13 (2 areas,
   T = 5, the peak window) and MATPOWER case118 (4 graph areas, T = 1). ADMM with rho0 in
   1e2, 1e3, 1e4 (fixed) and with residual balancing, max_iter = 1000.
2. lebanon13 MPC, 24 consecutive steps around the peak, serial: ALADIN time per step over
   centralized time per step (goal <= 5x), and where ALADIN's time goes.
3. case300, 8 graph areas, T = 1: centralized against ALADIN on the serial, process and
   Ray executors (goal: parallel ALADIN no slower than centralized).

    .venv/bin/python benchmarks/aladin.py [--quick]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from solver.admm import AdmmSettings, AdmmSolver
from solver.aladin import AladinSettings, AladinSolver
from solver.cases import load_case, load_case_with_day
from solver.centralized import CentralizedSolver
from solver.inputs import EmpcInputs, constant_profiles, peak_index, window
from solver.mpc import MpcSettings, MpcStep, make_solver, run_mpc
from solver.network import Network, graph_areas

ROOT = Path(__file__).resolve().parents[1]
TOLS = (1e-4, 1e-6)


def lebanon13() -> tuple[Network, EmpcInputs]:
    net, prof = load_case_with_day("lebanon13")
    return net, window(net, prof, peak_index(prof), 5)


def matpower(name: str, n_areas: int) -> tuple[Network, EmpcInputs]:
    net = load_case(ROOT / "tests" / "data" / "matpower" / f"{name}.m")
    if len(np.unique(net.buses.area)) < n_areas:
        net = net.with_areas(graph_areas(net, n_areas))
    return net, window(net, constant_profiles(net, 1), 0, 1)


def reached(history: tuple[dict, ...], j_ref: float, tol: float) -> tuple[int, float] | None:
    """First iteration with gap and consensus <= tol, and the local + QP seconds up to it."""
    t = 0.0
    for h in history:
        t += h["local_seconds"] + h["qp_seconds"]
        gap = abs(h["objective"] - j_ref) / abs(j_ref)
        if gap <= tol and h["consensus_violation"] <= tol:
            return int(h["iteration"]), t
    return None


def gap(j: float, j_ref: float) -> float:
    return abs(j - j_ref) / abs(j_ref)


# ----------------------------------------------------------------------------- 1. ALADIN vs ADMM


def tolerance_table(label: str, net: Network, inp: EmpcInputs, admm_iter: int) -> None:
    T = inp.T
    ref = CentralizedSolver(net, T, inp.dt_h).solve(inp)
    print(f"\n{label}: centralized J = {ref.objective:.6f} ({ref.status}, "
          f"{ref.solve_seconds * 1e3:.1f} ms)")
    head = "  ".join(f"{'tol ' + format(t, '.0e'):>17}" for t in TOLS)
    print(f"  {'method':<28}{head}  {'stop':>15} {'iters':>5} {'wall s':>7} "
          f"{'final gap':>9} {'cons':>8}")
    runs: list[tuple[str, Callable[[], AladinSolver | AdmmSolver]]] = [
        ("ALADIN (defaults)", lambda: AladinSolver(net, T, inp.dt_h, AladinSettings())),
    ]
    for rho in (1e2, 1e3, 1e4):
        s = AdmmSettings(rho0=rho, balance=False, max_iter=admm_iter)
        runs.append((f"ADMM rho0={rho:.0e} fixed", lambda s=s: AdmmSolver(net, T, inp.dt_h, s)))
    s = AdmmSettings(max_iter=admm_iter, balance=True)
    runs.append((f"ADMM rho0={s.rho0:.0e} balanced", lambda: AdmmSolver(net, T, inp.dt_h, s)))
    for name, make in runs:
        with make() as solver:
            res = solver.solve(inp)
        cells = []
        for tol in TOLS:
            hit = reached(res.history, ref.objective, tol)
            cells.append(f"{'not reached':>17}" if hit is None
                         else f"{hit[0]:>5} it {hit[1]:>7.3f} s")
        print(f"  {name:<28}{'  '.join(cells)}  {res.status:>15} {res.iterations:>5} "
              f"{res.solve_seconds:>7.2f} {gap(res.objective, ref.objective):>9.1e} "
              f"{res.consensus_violation:>8.1e}")


# ----------------------------------------------------------------------------- 2. MPC per step


def mpc_comparison(steps: int) -> None:
    net, prof = load_case_with_day("lebanon13")
    dt_h = prof.step_minutes / 60
    settings = MpcSettings(horizon=5, steps=steps, start=peak_index(prof) - steps // 2)
    out: dict[str, list[MpcStep]] = {}
    for method in ("centralized", "aladin"):
        solver = make_solver(method, net, settings.horizon, dt_h, "serial")
        try:
            out[method] = run_mpc(net, prof, solver, settings)
        finally:
            solver.close()
    print(f"\nlebanon13 MPC, T=5, {steps} steps from interval {settings.start} (peak "
          f"{peak_index(prof)}), serial:")
    mean: dict[str, float] = {}
    for method, recs in out.items():
        sec = np.array([r.seconds for r in recs])
        iters = np.array([r.result.iterations for r in recs])
        solved = sum(r.solved for r in recs)
        mean[method] = float(sec.mean())
        later = float(sec[1:].mean()) if sec.size > 1 else float("nan")
        print(f"  {method:<12} mean {sec.mean() * 1e3:8.1f} ms/step  (first step "
              f"{sec[0] * 1e3:.1f} ms, later mean {later * 1e3:.1f} ms, median "
              f"{np.median(sec) * 1e3:.1f} ms, max {sec.max() * 1e3:.1f} ms); "
              f"iterations mean {iters.mean():.1f}, solved {solved}/{len(recs)}")
    ratio = mean["aladin"] / mean["centralized"]
    later = {m: float(np.mean([r.seconds for r in recs[1:]])) for m, recs in out.items()}
    print(f"  ALADIN/centralized per step: {ratio:.1f}x (goal <= 5)   "
          f"[first step excluded: {later['aladin'] / later['centralized']:.1f}x]")
    recs = out["aladin"]
    hist = [h for r in recs for h in r.result.history]
    local = sum(h["local_seconds"] for h in hist)
    local_max = sum(h["local_max_seconds"] for h in hist)
    qp = sum(h["qp_seconds"] for h in hist)
    total = sum(r.seconds for r in recs)
    other = total - local - qp
    n = len(recs)
    print(f"  ALADIN time per step (mean over {n} steps, {len(hist)} iterations in all):")
    print(f"    local solves, all areas (serial wall): {local / n * 1e3:8.1f} ms "
          f"({local / total:5.1%})")
    print(f"    local max (slowest area per iter)    : {local_max / n * 1e3:8.1f} ms")
    print(f"    coordination QP                      : {qp / n * 1e3:8.1f} ms "
          f"({qp / total:5.1%})")
    print(f"    rest (inputs, result assembly)       : {other / n * 1e3:8.1f} ms "
          f"({other / total:5.1%})")
    par = (local_max + qp + other) / n
    print(f"    parallel estimate (local max + QP + rest): {par * 1e3:.1f} ms/step -> "
          f"{par / mean['centralized']:.1f}x centralized")


# ----------------------------------------------------------------------------- 3. executors


def executors(name: str, n_areas: int, repeats: int) -> None:
    net, inp = matpower(name, n_areas)
    t0 = time.perf_counter()
    cen = CentralizedSolver(net, 1, inp.dt_h)
    build = time.perf_counter() - t0
    secs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ref = cen.solve(inp)
        secs.append(time.perf_counter() - t0)
    c = float(np.median(secs))
    print(f"\n{name}, {n_areas} graph areas, T=1 (solve wall time, build excluded):")
    print(f"  {'centralized':<18} {'':>6} {c:8.3f} s  {ref.status:<15} (build {build:.2f} s, "
          f"median of {repeats}, J = {ref.objective:.4f})")
    for kind in ("serial", "process", "ray"):
        try:
            t0 = time.perf_counter()
            solver = AladinSolver(net, 1, inp.dt_h, executor=kind)
            build = time.perf_counter() - t0
            try:
                t0 = time.perf_counter()
                res = solver.solve(inp)
                wall = time.perf_counter() - t0
            finally:
                solver.close()
        except Exception as exc:  # e.g. Ray failing to start: report, keep going
            print(f"  ALADIN {kind:<11} failed: {type(exc).__name__}: {exc}")
            continue
        print(f"  ALADIN {kind:<11} {res.iterations:>3} it {wall:8.3f} s  {res.status:<15} "
              f"(build {build:.2f} s, gap {gap(res.objective, ref.objective):.1e}, cons "
              f"{res.consensus_violation:.1e}) -> {wall / c:.1f}x centralized"
              + ("  (goal <= 1x)" if kind != "serial" else ""))
    try:
        import ray

        if ray.is_initialized():
            ray.shutdown()
    except ImportError:
        pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="ADMM max_iter 100, 6 MPC steps, case118 for the executors (< 1 min)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    admm_iter = 100 if args.quick else 1000
    print(f"1. Iterations / seconds (cumulative local + QP) to gap <= tol and consensus <= tol"
          f" (ADMM max_iter {admm_iter})")
    tolerance_table("lebanon13, 2 areas, T=5, peak window", *lebanon13(), admm_iter)
    tolerance_table("case118, 4 graph areas, T=1", *matpower("case118", 4), admm_iter)
    print("\n2. ALADIN vs centralized in the MPC loop")
    mpc_comparison(6 if args.quick else 24)
    print("\n3. Executors")
    if args.quick:
        executors("case118", 4, 3)
    else:
        executors("case300", 8, 5)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
