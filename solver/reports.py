"""Reports people look at: convergence plots, iteration histories, the day simulation's
series, summary, figures and index.html."""

from __future__ import annotations

import csv
import html
import json
from pathlib import Path
from typing import Any

import numpy as np

from solver.results import EmpcResult, json_safe
from solver.simulation import MethodRun, Simulation, relative_cost_deviation, series_rows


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
        path.write_text(json.dumps(json_safe(rows), indent=1, allow_nan=False))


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


# ----------------------------------------------------------------------------- the day


def _plt():  # noqa: ANN202 - matplotlib's pyplot module
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _hours(sim: Simulation, run: MethodRun) -> np.ndarray:
    """Hours of the day of each step (from the profile's interval index)."""
    return np.array([s.k for s in run.steps]) * sim.prof.step_minutes / 60.0


def write_simulation(sim: Simulation, summary: dict[str, Any], out: str | Path) -> list[Path]:
    """series.csv, summary.json, the figures and index.html in ``out``; returns the paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = series_rows(sim)
    series = out / "series.csv"
    with series.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    (out / "summary.json").write_text(json.dumps(json_safe(summary), indent=2, allow_nan=False))
    figures = plot_simulation(sim, out)
    index = write_index(summary, figures, out)
    return [series, out / "summary.json", *figures, index]


def plot_simulation(sim: Simulation, out: Path) -> list[Path]:
    """The paper's figures (a)-(e) as PNG files."""
    plt = _plt()
    net, runs = sim.net, sim.runs
    first = next(iter(runs.values()))
    ref = runs.get("centralized")
    dist = next((r for m, r in runs.items() if m != "centralized"), None)
    h = _hours(sim, first)
    paths: list[Path] = []

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        path = out / name
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)

    # (a) demand and net load
    fig, ax = plt.subplots(figsize=(9, 4))
    ms = [s.measurement for s in first.steps]
    ax.plot(h, [m.demand_mw for m in ms], label="active demand P (MW)")
    ax.plot(h, [m.load_q_mvar.sum() for m in ms], label="reactive demand Q (Mvar)")
    ax.plot(h, [m.demand_mw - m.solar_p_mw.sum() - m.pvg_mw.sum() for m in ms],
            label="net load: P - solar - virtual generation (MW)")
    ax.plot(h, [m.solar_p_mw.sum() for m in ms], ":", label="solar (MW)")
    ax.set(xlabel="hour of day", ylabel="MW / Mvar", title=f"(a) demand, {net.name}")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save(fig, "a_demand.png")

    # (b) the boundary: V, angle, P and Q over the tie lines; convergence at the peak
    tie = np.flatnonzero(net.buses.area[net.branches.f] != net.buses.area[net.branches.t])
    fig, axs = plt.subplots(2, 3, figsize=(14, 7))
    for name, run, style in [(m, r, "-" if m == "centralized" else "--")
                             for m, r in runs.items()]:
        hh = _hours(sim, run)
        for t in tie[:2]:
            f, to = net.branches.f[t], net.branches.t[t]
            lab = f"{net.buses.ids[f]}-{net.buses.ids[to]}"
            axs[0, 0].plot(hh, [s.measurement.vm_pu[f] for s in run.steps], style,
                           label=f"{name} |V| {net.buses.ids[f]}")
            axs[0, 0].plot(hh, [s.measurement.vm_pu[to] for s in run.steps], style,
                           label=f"{name} |V| {net.buses.ids[to]}")
            axs[0, 1].plot(hh, [s.measurement.va_deg[f] - s.measurement.va_deg[to]
                                for s in run.steps], style, label=f"{name} angle {lab}")
            axs[1, 0].plot(hh, [s.measurement.pf_mw[t] for s in run.steps], style,
                           label=f"{name} P {lab}")
            axs[1, 1].plot(hh, [s.measurement.qf_mvar[t] for s in run.steps], style,
                           label=f"{name} Q {lab}")
    axs[0, 0].set(title="(b) |V| at the boundary buses", ylabel="p.u.")
    axs[0, 1].set(title="angle across the tie line", ylabel="degrees")
    axs[1, 0].set(title="P over the tie line (from end)", ylabel="MW", xlabel="hour")
    axs[1, 1].set(title="Q over the tie line (from end)", ylabel="Mvar", xlabel="hour")
    if dist is not None:
        cons = [max(s.result.consensus_violation, 1e-16) for s in dist.steps]
        axs[0, 2].semilogy(_hours(sim, dist), cons, ".", ms=3)
        axs[0, 2].axhline(1e-6, color="k", lw=0.6, ls=":")
        axs[0, 2].set(title=f"{dist.method}: final consensus violation per step",
                      xlabel="hour")
        peak = int(np.argmax([s.measurement.demand_mw for s in dist.steps]))
        hist = dist.steps[peak].result.history
        j_ref = dist.steps[peak].reference_objective
        if j_ref is None and ref is not None:
            j_ref = ref.steps[peak].result.objective
        if hist and j_ref:
            axs[1, 2].semilogy([x["iteration"] for x in hist],
                               [max(abs(x["objective"] - j_ref) / abs(j_ref), 1e-16)
                                for x in hist], "o-", label="|J - J_c| / |J_c|")
            axs[1, 2].semilogy([x["iteration"] for x in hist],
                               [max(x["consensus_violation"], 1e-16) for x in hist], "s--",
                               label="consensus violation")
            axs[1, 2].legend(fontsize=8)
        axs[1, 2].set(title=f"convergence at the peak step ({dist.steps[peak].timestamp[11:16]})",
                      xlabel=f"{dist.method} iteration")
    for ax in axs.ravel():
        ax.grid(alpha=0.3, which="both")
    for ax in axs[:, :2].ravel():
        ax.legend(fontsize=6)
    save(fig, "b_consensus.png")

    # (c) LMPs and the controllable demand
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    lmp = np.array([s.plan.lmp_usd_per_mwh[0] for s in first.steps])
    for j in range(net.n_bus):
        ax1.plot(h, lmp[:, j], lw=0.8, label=f"bus {net.buses.ids[j]}")
    ax1.plot(h, [sim.prof.price_usd_per_mwh[s.k] for s in first.steps], "k:",
             label="wholesale price")
    ax1.set(title=f"(c) locational marginal prices ({first.method})", ylabel="$/MWh")
    ax1.legend(fontsize=6, ncol=4)
    d = net.demand
    avail = [np.sum(np.maximum(s.measurement.load_p_mw[d.load], 0) * d.vg_max_fraction)
             for s in first.steps]
    ax2.fill_between(h, avail, alpha=0.3, label="controllable demand available (MW)")
    ax2.plot(h, [s.measurement.pvg_mw.sum() for s in first.steps],
             label="virtual generation cleared (MW)")
    ax2.set(xlabel="hour of day", ylabel="MW")
    ax2.legend(fontsize=8)
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    save(fig, "c_lmp_demand_response.png")

    # (d), (e) generation centralized vs distributed, and the cost deviation
    for key, title, unit, name in (("pg_mw", "(d) active generation", "MW", "d_active.png"),
                                   ("qg_mvar", "(e) reactive generation", "Mvar",
                                    "e_reactive.png")):
        nrow = 2 if (key == "pg_mw" and dist is not None and ref is not None) else 1
        fig, axs = plt.subplots(nrow, 1, figsize=(9, 3.8 * nrow), squeeze=False)
        ax = axs[0, 0]
        for m, run in runs.items():
            vals = np.array([getattr(s.measurement, key) for s in run.steps])
            for j in range(net.gens.n):
                ax.plot(_hours(sim, run), vals[:, j], "-" if m == "centralized" else "--",
                        label=f"{m} {net.gens.ids[j]}")
        ax.set(title=f"{title}, centralized vs distributed", ylabel=unit, xlabel="hour")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        if nrow == 2:
            dev = relative_cost_deviation(sim, dist.method)
            axs[1, 0].semilogy(_hours(sim, dist), np.maximum(dev, 1e-16), ".", ms=3)
            axs[1, 0].axhline(1e-6, color="k", lw=0.6, ls=":")
            axs[1, 0].set(title=f"relative cost deviation, {dist.method} vs centralized",
                          xlabel="hour", ylabel="|J - J_c| / |J_c|")
            axs[1, 0].grid(alpha=0.3, which="both")
        save(fig, name)
    return paths


def write_index(summary: dict[str, Any], figures: list[Path], out: Path) -> Path:
    """index.html: the summary table and the figures, one file to open."""
    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.6g}"
        return html.escape(str(v))

    top = {k: v for k, v in summary.items() if not isinstance(v, dict | list)}
    rows = "".join(f"<tr><th>{html.escape(k)}</th><td>{cell(v)}</td></tr>" for k, v in top.items())
    per = summary.get("per_method", {})
    methods = list(per)
    keys = list(next(iter(per.values()))) if per else []
    head = "".join(f"<th>{html.escape(m)}</th>" for m in methods)
    body = "".join(
        f"<tr><th>{html.escape(k)}</th>" + "".join(f"<td>{cell(per[m][k])}</td>" for m in methods)
        + "</tr>" for k in keys
    )
    imgs = "".join(f'<figure><img src="{p.name}" alt="{p.stem}"><figcaption>{p.stem}'
                   f"</figcaption></figure>" for p in figures)
    title = f"{cell(summary.get('case'))} {cell(summary.get('date'))}"
    style = (
        "body{font-family:sans-serif;margin:2em;max-width:1400px}"
        "table{border-collapse:collapse;margin-bottom:1.5em}"
        "td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}img{max-width:100%}"
    )
    page = "\n".join([
        "<!doctype html>",
        f'<html lang="en"><head><meta charset="utf-8"><title>dempc simulation: {title}</title>',
        f"<style>{style}</style></head><body>",
        f"<h1>EMPC day simulation: {title}</h1>",
        f"<table>{rows}</table>",
        f"<h2>Per method</h2><table><tr><th></th>{head}</tr>{body}</table>",
        '<p>Time series: <a href="series.csv">series.csv</a>; '
        'summary: <a href="summary.json">summary.json</a>.</p>',
        imgs,
        "</body></html>",
        "",
    ])
    path = out / "index.html"
    path.write_text(page)
    return path
