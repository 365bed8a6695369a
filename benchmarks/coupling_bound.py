"""What a coordinator in the coupling space costs at the least, against the centralized solve
(measured in one run; not a test).

The issue's parallel goal asks ALADIN's ideal-parallel time (per iteration the slowest area
plus the coordinator, summed) to be below the centralized IPOPT solve. A coordinator that
never assembles the whole QP does, per ALADIN iteration, at least one round of:

- each area, in parallel: factor its KKT block on a working set and condense it onto its
  consensus rows (one solve per consensus column): the slowest area counts;
- the coordinator: one factorization of the coupled system of the consensus rows,
  sum_i E_i' S_i E_i + I / mu (the areas' Schur complements S_i, as ``solver.condense``
  forms them, summed on the rows they share).

This measures both at ALADIN's first local solutions, on the cheapest terms: the exact
Hessian (no flipped, dense blocks), the local active set as the working set, no iterative
refinement, and the coupled system factored by whichever of a sparse LU and a dense
factorization (Cholesky where it is definite, else LDL') is quicker. One such round times
the fewest ALADIN iterations the case has taken (``--iterations``; 16 for case2869pegase in
16 graph areas at T = 5, in ``benchmarks/figures/scale_2869_t5.json``) is a lower bound on
the coordinator's part of the ideal-parallel time, before any active-set round, local solve
or communication.

    .venv/bin/python benchmarks/coupling_bound.py [--case matpower:case2869pegase]
        [--areas 16] [--horizon 5] [--iterations 16] [--repeats 3]
"""

from __future__ import annotations

import argparse
import functools
import time
from collections.abc import Callable

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scale import load

from solver import condense
from solver.aladin import AladinSettings, AladinSolver
from solver.centralized import CentralizedSolver


def best_of(repeats: int, fn: Callable[[], object]) -> float:
    """The least wall time of ``repeats`` calls (the machine is shared: the least is the
    closest to the work itself)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def coupled_matrix(schurs: list[np.ndarray], rows_of: list[np.ndarray], n_cons: int,
                   mu: float) -> sp.csc_matrix:
    """sum_i E_i' S_i E_i + I / mu on the consensus rows."""
    rows, cols, vals = [np.arange(n_cons)], [np.arange(n_cons)], [np.full(n_cons, 1.0 / mu)]
    for s, r in zip(schurs, rows_of, strict=True):
        rows.append(np.repeat(r, r.size))
        cols.append(np.tile(r, r.size))
        vals.append(s.ravel())
    return sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(n_cons, n_cons))


def dense_factorization(m: np.ndarray) -> tuple[str, Callable[[], object]]:
    """The cheapest dense factorization that holds for m, and a call doing it: Cholesky of
    m or of -m (the condensed system is definite where the areas' blocks are convex), else
    LDL' (Bunch-Kaufman)."""
    for signed, name in ((m, "Cholesky"), (-m, "Cholesky of -M")):
        try:
            sla.cho_factor(signed)
        except np.linalg.LinAlgError:
            continue
        return name, functools.partial(sla.cho_factor, signed)
    return "LDL'", lambda: sla.ldl(m)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="matpower:case2869pegase")
    ap.add_argument("--areas", type=int, default=16)
    ap.add_argument("--horizon", type=int, default=5)
    ap.add_argument("--iterations", type=int, default=16,
                    help="the fewest ALADIN iterations the case has taken (the bound's factor)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    net, inp = load(args.case, args.areas, args.horizon)
    T = args.horizon

    cen = CentralizedSolver(net, T, inp.dt_h)
    ref = cen.solve(inp)  # the first solve (build, warm-up) is not counted
    t_cen = best_of(args.repeats, lambda: cen.solve(inp))
    print(f"{args.case}, {args.areas} areas, T = {T}: centralized {ref.status}, "
          f"{t_cen:.2f} s a solve", flush=True)

    settings = AladinSettings(coordinator="condensed")
    with AladinSolver(net, T, inp.dt_h, settings, executor="serial") as solver:
        starts = solver._begin(inp)  # the step's data to the agents, as solve() begins
        t0 = time.perf_counter()
        steps = solver.pool.call("step", [
            (np.zeros(r.size), z, settings.rho0, True, True, False, None)
            for r, z in zip(solver.rows_of, starts, strict=True)])
        print(f"first local solves: {time.perf_counter() - t0:.1f} s "
              f"(slowest area {max(st.seconds for st in steps):.2f} s)", flush=True)
        n_areas = len(solver.rows_of)
        solver.pool.call("qp_begin", [(None, settings.hess_floor, settings.active_tol)] * n_areas)
        condense._Refined.steps = 0  # no iterative refinement: the least a condensing costs
        per_area = np.full(n_areas, np.inf)
        schurs: list[np.ndarray] = []
        for _ in range(args.repeats):
            blocks = solver.pool.call("qp_condense", [()] * n_areas)
            per_area = np.minimum(per_area, [b[3] for b in blocks])
            schurs = [b[0] for b in blocks]
        n_cons = solver.part.n_cons
        mat = coupled_matrix(schurs, solver.rows_of, n_cons, settings.mu0)
    dense = mat.toarray()
    t_sparse = best_of(args.repeats, lambda: spla.splu(mat, permc_spec="MMD_AT_PLUS_A"))
    how, factor = dense_factorization(dense)
    t_dense = best_of(args.repeats, factor)
    t_coupled = min(t_sparse, t_dense)
    sizes = [r.size for r in solver.rows_of]
    t_round = float(per_area.max()) + t_coupled
    print(f"condensing, exact Hessian, no refinement: slowest area {per_area.max():.3f} s "
          f"(median {np.median(per_area):.3f} s; consensus columns an area "
          f"{min(sizes)}-{max(sizes)})")
    print(f"coupled system of the {n_cons} consensus rows ({mat.nnz} entries): sparse LU "
          f"{t_sparse:.3f} s, dense {how} {t_dense:.3f} s")
    print(f"one round: {t_round:.3f} s = {t_round / t_cen:.2f} x the centralized solve")
    print(f"x {args.iterations} iterations: {args.iterations * t_round:.1f} s = "
          f"{args.iterations * t_round / t_cen:.1f} x the centralized solve "
          f"(the coordinator's part alone, one round an iteration)")
    print(f"the coordinator's budget per iteration, were the local solves free: "
          f"{t_cen / args.iterations:.3f} s")


if __name__ == "__main__":
    main()
