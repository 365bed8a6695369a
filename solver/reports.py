"""Reports people look at: convergence plots and iteration histories."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from solver.results import EmpcResult


def write_history(result: EmpcResult, path: str | Path) -> None:
    """Per-iteration history as CSV (``.csv``) or JSON (anything else)."""
    path = Path(path)
    rows = list(result.history)
    if path.suffix == ".csv":
        keys = sorted({k for r in rows for k in r}, key=lambda k: (k != "iteration", k))
        with path.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys)
            w.writeheader()
            w.writerows(rows)
    else:
        path.write_text(json.dumps(rows, indent=1))


def plot_convergence(result: EmpcResult, path: str | Path, reference: float | None) -> None:
    """Objective against the centralized one, and the consensus violation, per iteration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    its = [h["iteration"] for h in result.history]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    obj = [h["objective"] for h in result.history]
    if reference:
        gap = [max(abs(o - reference) / abs(reference), 1e-16) for o in obj]
        ax1.semilogy(its, gap, "o-")
        ax1.set_ylabel("|J - J_centralized| / |J_centralized|")
    else:
        ax1.plot(its, obj, "o-")
        ax1.set_ylabel("objective J ($/h, summed)")
    ax1.set_xlabel(f"{result.method} iteration")
    ax1.grid(True, which="both", alpha=0.3)
    ax2.semilogy(its, [max(h["consensus_violation"], 1e-16) for h in result.history], "o-",
                 label="consensus violation")
    ax2.semilogy(its, [max(h["dual_residual"], 1e-16) for h in result.history], "s--",
                 label="dual residual rho |y - z|")
    ax2.set_xlabel(f"{result.method} iteration")
    ax2.legend()
    ax2.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"{result.method}: {result.status} after {result.iterations} iterations")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
