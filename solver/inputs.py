"""What changes between MPC steps: forecasts, bids, prices and the measured state.

``Profiles`` is a day (or any stretch) of time series for a network's elements;
``EmpcInputs`` is the window of T intervals one EMPC solve needs, plus the measured state.
Profile files are CSV with the columns documented in ``solver/data/lebanon13/README.md``.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, replace
from datetime import datetime
from pathlib import Path

import numpy as np

from solver.network import CaseError, Network


@dataclass(frozen=True)
class Profiles:
    """Time series, one row per interval of ``step_minutes``."""

    timestamps: tuple[str, ...]  # ISO 8601 with offset, or "" when synthetic
    step_minutes: float
    load_p_mw: np.ndarray  # (N, n_load)
    load_q_mvar: np.ndarray  # (N, n_load)
    solar_p_mw: np.ndarray  # (N, n_solar)
    price_usd_per_mwh: np.ndarray  # (N,) wholesale price at the substation
    bid_a: np.ndarray  # (N, n_dc) $/MW^2h
    bid_b: np.ndarray  # (N, n_dc) $/MWh
    bid_c: np.ndarray  # (N, n_dc) $/h

    @property
    def n(self) -> int:
        return int(self.price_usd_per_mwh.size)


@dataclass(frozen=True)
class GeneratorOffers:
    """(T, n_bid) each participant generator's offer per interval (``Generators.bid``): off
    (no offer: P = Q = 0), or on between its P limits at the cost A P^2 + B P + C ($/h).

    With ``Generators.bid_segments`` = K > 0 an offer may also have steps, (T, n_bid, K):
    step j of ``seg_mw[k, i, j]`` MW at ``seg_price_usd_per_mwh[k, i, j]`` $/MWh, a variable
    in [0, its MW] each. Where an offer is on and has a step of more than 0 MW, its P is the
    sum of the steps taken (and still within [p_min, p_max]) and it pays their prices on
    top of A P^2 + B P + C: a step offer is A = B = C = 0, p_min 0 and p_max the sum of its
    steps. None (or no step above 0 MW): no steps, a quadratic offer."""

    on: np.ndarray  # bool
    a_usd_per_mw2h: np.ndarray
    b_usd_per_mwh: np.ndarray
    c_usd_per_h: np.ndarray
    p_min_mw: np.ndarray
    p_max_mw: np.ndarray
    seg_mw: np.ndarray | None = None  # (T, n_bid, K)
    seg_price_usd_per_mwh: np.ndarray | None = None  # (T, n_bid, K)


@dataclass(frozen=True)
class StorageInputs:
    """Per battery (``Network.storage``): its measured state of charge, the cost of each MWh
    it discharges (its wear, (T, n)), the least state of charge it must have, and what is
    left at the horizon's end is worth (``value_usd_per_mwh`` a MWh).

    ``soc_target_mwh``: (n,) the least state of charge at the horizon's end, or (T, n) the
    least at the end of each interval k (soc[k+1]); NaN: no target. A target above soc_max
    is soc_max. No bound can make a solve infeasible: the lower bound at the end of interval
    k is at most soc0 + (k+1) dT eta_c P_ch_max (the most the battery can reach charging at
    its rating from soc0), the upper at least soc0 - (k+1) dT P_dis_max / eta_d (the least
    it can reach discharging at its rating), so a measured soc0 outside [soc_min, soc_max]
    or a target out of reach is met as closely as it can be: charging (discharging) at the
    rating until within reach."""

    soc0_mwh: np.ndarray  # (n,)
    wear_usd_per_mwh: np.ndarray  # (T, n)
    value_usd_per_mwh: np.ndarray  # (n,)
    soc_target_mwh: np.ndarray  # (n,) at the horizon's end, or (T, n) per interval
    # (T, n) bool: whether the battery takes part in interval k; one that does not neither
    # charges nor discharges there (its owner made no offer). None: every interval.
    available: np.ndarray | None = None


@dataclass(frozen=True)
class EmpcInputs:
    """One EMPC solve's data: T intervals of forecasts and bids, and the measured state."""

    dt_h: float
    load_p_mw: np.ndarray  # (T, n_load)  P_DS_hat
    load_q_mvar: np.ndarray  # (T, n_load)  Q_DS_hat
    solar_p_mw: np.ndarray  # (T, n_solar)  P_GS_hat
    price_usd_per_mwh: np.ndarray  # (T,)  c1 of the price-following generators
    bid_a: np.ndarray  # (T, n_dc)
    bid_b: np.ndarray
    bid_c: np.ndarray
    x0_pu_h: np.ndarray  # (n_bus,)  measured bus energy state
    pg_prev_mw: np.ndarray  # (n_gen,)  last applied P_GC; NaN = no ramp limit at k = 0
    # (T, n_dc) the most each resource may give up (MW), as the market's offers set it;
    # None = the case's rule, vg_max_fraction x its load's forecast (the paper: 20%).
    vg_max_mw: np.ndarray | None = None
    # (T, n_dc, K) the steps of the participants' step bids (``ControllableDemand.segments``
    # = K): the MW of each and its price; None = no steps (every step's MW is 0).
    seg_mw: np.ndarray | None = None
    seg_price_usd_per_mwh: np.ndarray | None = None
    # The participant generators' offers (None: the network has none, or none offers).
    gen_offers: GeneratorOffers | None = None
    storage: StorageInputs | None = None  # the batteries' (None: the network has none)

    @property
    def T(self) -> int:
        return int(self.price_usd_per_mwh.size)


def constant_profiles(net: Network, n: int, step_minutes: float = 5.0) -> Profiles:
    """The case's nominal loads repeated (a MATPOWER case without profiles)."""
    nd = net.demand.n
    return Profiles(
        timestamps=("",) * n,
        step_minutes=step_minutes,
        load_p_mw=np.tile(net.loads.p_mw, (n, 1)),
        load_q_mvar=np.tile(net.loads.q_mvar, (n, 1)),
        solar_p_mw=np.tile(net.solar.p_max_mw, (n, 1)),
        price_usd_per_mwh=np.full(n, 40.0),
        bid_a=np.zeros((n, nd)),
        bid_b=np.full((n, nd), 1e3),
        bid_c=np.zeros((n, nd)),
    )


def window(
    net: Network,
    prof: Profiles,
    start: int,
    T: int,
    x0_pu_h: np.ndarray | None = None,
    pg_prev_mw: np.ndarray | None = None,
) -> EmpcInputs:
    """Intervals ``start .. start+T-1`` of the profiles (wrapping past the end)."""
    rows = (start + np.arange(T)) % prof.n
    return EmpcInputs(
        dt_h=prof.step_minutes / 60.0,
        load_p_mw=prof.load_p_mw[rows],
        load_q_mvar=prof.load_q_mvar[rows],
        solar_p_mw=prof.solar_p_mw[rows],
        price_usd_per_mwh=prof.price_usd_per_mwh[rows],
        bid_a=prof.bid_a[rows],
        bid_b=prof.bid_b[rows],
        bid_c=prof.bid_c[rows],
        x0_pu_h=np.zeros(net.n_bus) if x0_pu_h is None else np.asarray(x0_pu_h, float),
        pg_prev_mw=np.full(net.gens.n, np.nan) if pg_prev_mw is None else pg_prev_mw,
    )


def with_state(inputs: EmpcInputs, x0_pu_h: np.ndarray, pg_prev_mw: np.ndarray) -> EmpcInputs:
    return replace(inputs, x0_pu_h=np.asarray(x0_pu_h, float), pg_prev_mw=pg_prev_mw)


def peak_index(prof: Profiles) -> int:
    """The interval of the highest total demand."""
    return int(np.argmax(prof.load_p_mw.sum(axis=1)))


# ----------------------------------------------------------------------------- CSV profiles


def profile_columns(net: Network) -> list[str]:
    cols = ["timestamp", "price_usd_per_mwh"]
    for i in net.loads.ids:
        cols += [f"load_{i}_p_mw", f"load_{i}_q_mvar"]
    cols += [f"pv_{i}_p_mw" for i in net.solar.ids]
    for i in net.demand.ids:
        cols += [f"bid_{i}_a_usd_per_mw2h", f"bid_{i}_b_usd_per_mwh", f"bid_{i}_c_usd_per_h"]
    return cols


def read_profiles(path: str | Path, net: Network) -> Profiles:
    """Read a profile CSV for ``net``; errors name the file, line and column."""
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError) as exc:
        raise CaseError(f"{path}: cannot read: {exc}") from exc
    if not rows:
        raise CaseError(f"{path}: empty profile file")
    header, body = rows[0], rows[1:]
    missing = [c for c in profile_columns(net) if c not in header]
    if missing:
        raise CaseError(f"{path}:1: missing column {missing[0]!r} for case {net.name}")
    if not body:
        raise CaseError(f"{path}: no data rows")
    col = {c: k for k, c in enumerate(header)}
    data = np.full((len(body), len(header)), np.nan)
    for r, row in enumerate(body):
        line = r + 2
        if len(row) != len(header):
            raise CaseError(f"{path}:{line}: {len(row)} fields, the header has {len(header)}")
        for name, k in col.items():
            if name == "timestamp":
                continue
            try:
                v = float(row[k])
            except ValueError:
                raise CaseError(f"{path}:{line}: column {name}: not a number: {row[k]!r}") from None
            if not math.isfinite(v):
                raise CaseError(f"{path}:{line}: column {name}: not a finite number")
            if v < 0 and name.endswith("_a_usd_per_mw2h"):
                raise CaseError(f"{path}:{line}: column {name}: {v} < 0 (a bid's quadratic "
                                "coefficient A must be >= 0: a convex cost)")
            data[r, k] = v
    ts = tuple(row[col["timestamp"]] for row in body)

    def take(names: list[str]) -> np.ndarray:
        return data[:, [col[c] for c in names]].reshape(len(body), len(names))

    step = _step_minutes(ts, path)
    return Profiles(
        timestamps=ts,
        step_minutes=step,
        load_p_mw=take([f"load_{i}_p_mw" for i in net.loads.ids]),
        load_q_mvar=take([f"load_{i}_q_mvar" for i in net.loads.ids]),
        solar_p_mw=take([f"pv_{i}_p_mw" for i in net.solar.ids]),
        price_usd_per_mwh=take(["price_usd_per_mwh"])[:, 0],
        bid_a=take([f"bid_{i}_a_usd_per_mw2h" for i in net.demand.ids]),
        bid_b=take([f"bid_{i}_b_usd_per_mwh" for i in net.demand.ids]),
        bid_c=take([f"bid_{i}_c_usd_per_h" for i in net.demand.ids]),
    )


def _step_minutes(ts: tuple[str, ...], path: Path) -> float:
    try:
        times = [datetime.fromisoformat(t) for t in ts]
    except ValueError as exc:
        raise CaseError(f"{path}: column timestamp: {exc}") from None
    if len(times) < 2:
        return 5.0
    steps = {(b - a).total_seconds() / 60.0 for a, b in zip(times, times[1:], strict=False)}
    if len(steps) != 1 or min(steps) <= 0:
        raise CaseError(f"{path}: timestamps are not evenly spaced")
    return steps.pop()
