"""Synthetic radial distribution feeders at scale, scaled from lebanon13 (seeded).

``radial_feeder(n_buses, n_areas, seed)`` returns a tree-shaped feeder and its day, built from
the shipped 13-bus feeder (``solver/data/lebanon13``) so that every number has a lebanon13
counterpart:

- Topology: bus 0 is the substation (reference bus, |V| = 1 by its tap changer) feeding one
  trunk of about sqrt(N) buses; the other buses grow as laterals: each new bus continues
  the lateral just drawn (probability ``extend``) or starts a new one at a random bus with
  fewer than ``max_children`` children. Parents come before children (bus i's parent < i).
- Loads on a share of the other buses, each a copy of one lebanon13 load L1..L7 (its
  power factor and its daily shape), sized around lebanon13's density: 6 MW over its 12
  non-substation buses, so the feeder total peaks near 0.5 MW x (N - 1).
- PV on a share of the buses, capacities around lebanon13's 0.3 MW, each following PV1's
  or PV2's output scaled to its capacity.
- Participants on a share of the loads, as lebanon13 has them (virtual generation up to
  20 % of the load); each bids its template's DCi bid, the quadratic term rescaled to its
  size (the same marginal cost for giving up the same fraction of its load).
- Lines: each branch copies one lebanon13 line's r/x, charging b/x and voltage drop at its
  rating (|z| x rating / baseMVA), its rating being its downstream peak load x a margin;
  the trunk copies the trunk conductor (line 601). All impedances are then scaled by one
  factor (<= 1) so that the linearized (LinDistFlow) drop to the farthest bus at the sum
  of the loads' own peaks, without PV, is at most ``drop_budget_pu``: the deeper the tree,
  the stiffer its conductors.
- The substation import (price following) sized as lebanon13's for its 6 MW peak: P from
  -0.5 to 1.67 x the feeder's peak, Q +-1 x the peak, ramps of the peak per hour, and c2
  such that 2 c2 P_peak = 6 $/MWh (lebanon13: 0.5 $/MW^2h at 6 MW).
- Control areas: a min-max balanced split of the tree into K connected subtrees (K - 1
  tie lines), area 1 holding the substation.
- The day: lebanon13's shipped profiles (timestamps, wholesale price as shipped) mapped
  onto the new loads, PV and participants, values rounded to 6 decimals as in the CSV.

Same (N, K, seed) -> identical feeder; K only changes the area split, not the feeder.
``synthetic:N:K[:seed]`` is the spec string ``solver.cases.load_case`` accepts.
"""

from __future__ import annotations

import csv
import hashlib
import math
import os
import re
import tempfile
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from solver.case_json import SHIPPED, profiles_named, read_case_json
from solver.inputs import Profiles, profile_columns, read_profiles
from solver.network import (
    Branches,
    Buses,
    CaseError,
    ControllableDemand,
    Generators,
    Loads,
    Network,
    Solar,
    validate,
)

SPEC_PREFIX = "synthetic:"
MAX_BUSES = 20_000
SPEC_RULE = (
    f"synthetic:N:K[:seed] with integers 2 <= N <= {MAX_BUSES} buses, 1 <= K <= N/2 areas "
    "and seed >= 0"
)


@dataclass(frozen=True)
class FeederSettings:
    """The generator's choices, each with its lebanon13 counterpart."""

    base_mva: float = 5.0  # lebanon13's
    base_kv: float = 4.16  # lebanon13's primary voltage (informational)
    extend: float = 0.6  # P(next bus continues the lateral): laterals of 2.5 buses on average
    max_children: int = 3  # lebanon13: buses 4 and 6 have 3 children
    load_share: float = 0.8  # non-substation buses with a load (lebanon13: 7 of 12)
    load_density_mw: float = 0.5  # expected peak load per non-substation bus (6 MW / 12)
    load_sigma: float = 0.3  # lognormal spread of a load's size around its template's
    pv_share: float = 0.2  # buses with PV (lebanon13: 2 of 12)
    pv_mw: tuple[float, float] = (0.15, 0.45)  # PV capacity range (lebanon13: 0.3 MW each)
    participant_share: float = 0.5  # loads with a participant (lebanon13: all 7)
    vg_max_fraction: float = 0.2  # the paper's 20 % (lebanon13's)
    bid_b_spread: float = 0.05  # B(t) of a copy: its template's x U[1 - s, 1 + s]
    rating_margin: tuple[float, float] = (1.25, 2.5)  # rating / downstream peak (lebanon13:
    # 1.05-4.1, median 1.9; at least 1.25 so no limit binds where no participant can help)
    min_rating_mva: float = 0.5  # lebanon13's smallest rating: 0.57 MVA
    drop_budget_pu: float = 0.08  # LinDistFlow drop to the farthest bus (|V| >= ~0.92)
    energy_max_pu_h: float = 0.0002  # bus energy state 0..x_max, 0 at the substation


@dataclass(frozen=True)
class _Template:
    net: Network
    prof: Profiles
    # lebanon13's lines (not the transformer or the switch): r/x, b/x, drop at rating (pu)
    trunk: np.ndarray  # (n, 3) the trunk conductor's sections (line 601)
    lateral: np.ndarray  # (n, 3) the other lines


@cache
def _template() -> _Template:
    """lebanon13 and its shipped day (read once)."""
    path = SHIPPED["lebanon13"]
    net = read_case_json(path)
    prof = read_profiles(profiles_named(path), net)
    br = net.branches
    line = br.b_pu > 0  # the transformer and the switch have no charging
    rx, bx = br.r_pu / br.x_pu, br.b_pu / br.x_pu
    drop = np.hypot(br.r_pu, br.x_pu) * br.rate_a_mva / net.base_mva
    head = int(np.flatnonzero(br.f == net.ref_bus)[0])  # the line out of the substation
    trunk = line & np.isclose(rx, rx[head])
    props = np.c_[rx, bx, drop]
    return _Template(net, prof, props[trunk], props[line & ~trunk])


# ----------------------------------------------------------------------------- spec string


def is_synthetic_spec(spec: object) -> bool:
    return str(spec).startswith(SPEC_PREFIX)


def parse_spec(spec: str) -> tuple[int, int, int]:
    """(N, K, seed) of ``synthetic:N:K[:seed]``; CaseError naming the spec and the rule."""
    parts = str(spec).split(":")[1:]
    if len(parts) not in (2, 3):
        raise CaseError(f"{spec}: expected {SPEC_RULE}")
    if not all(re.fullmatch(r"-?[0-9]+", p) for p in parts):
        raise CaseError(f"{spec}: not integers; expected {SPEC_RULE}")
    nums = [int(p) for p in parts]
    n, k = nums[0], nums[1]
    seed = nums[2] if len(nums) == 3 else 0
    check_size(n, k, seed, str(spec))
    return n, k, seed


def check_size(n: int, k: int, seed: int, where: str) -> None:
    if not 2 <= n <= MAX_BUSES:
        raise CaseError(f"{where}: N = {n} buses; the rule is {SPEC_RULE}")
    if not 1 <= k <= n // 2:
        raise CaseError(f"{where}: K = {k} areas for N = {n} buses; the rule is {SPEC_RULE}")
    if seed < 0:
        raise CaseError(f"{where}: seed {seed} is negative; the rule is {SPEC_RULE}")


def spec_name(n: int, k: int, seed: int) -> str:
    return f"synthetic-{n}-{k}-{seed}"


def load_synthetic(spec: str) -> tuple[Network, Profiles]:
    """The feeder and day of a ``synthetic:N:K[:seed]`` spec."""
    return radial_feeder(*parse_spec(spec))


def profiles_csv(spec: str, directory: str | Path | None = None) -> Path:
    """The spec's day as a profile CSV (the shipped file's columns and 6 decimals), written
    once into ``directory`` (default: $DEMPC_CACHE_DIR, else the system temp directory), so
    that anything reading a case's profile file reads the synthetic day. The file name
    carries a digest of the values: a changed generator never reads a stale file."""
    net, prof = load_synthetic(spec)
    directory = Path(
        directory or os.environ.get("DEMPC_CACHE_DIR")
        or Path(tempfile.gettempdir()) / "dempc-synthetic"
    )
    cols = profile_columns(net)
    data = np.column_stack(_profile_table(net, prof))
    digest = hashlib.sha256(",".join(cols).encode() + data.tobytes()).hexdigest()[:12]
    path = directory / f"{net.name}-{digest}.csv"
    if path.is_file():
        return path
    directory.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.stem, suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(cols)
            for ts, row in zip(prof.timestamps, data, strict=True):
                w.writerow([ts, *(f"{v:.6f}" for v in row)])
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide the file from other users
        os.replace(tmp, path)  # atomic: concurrent writers leave one complete file
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _profile_table(net: Network, prof: Profiles) -> list[np.ndarray]:
    """The columns of ``profile_columns(net)`` after the timestamp, in order."""
    out = [prof.price_usd_per_mwh]
    for j in range(net.loads.n):
        out += [prof.load_p_mw[:, j], prof.load_q_mvar[:, j]]
    out += [prof.solar_p_mw[:, s] for s in range(net.solar.n)]
    for d in range(net.demand.n):
        out += [prof.bid_a[:, d], prof.bid_b[:, d], prof.bid_c[:, d]]
    return out


# ----------------------------------------------------------------------------- the feeder


def radial_feeder(
    n_buses: int, n_areas: int, seed: int = 0, settings: FeederSettings | None = None
) -> tuple[Network, Profiles]:
    """A seeded random radial feeder of ``n_buses`` buses in ``n_areas`` connected control
    areas, and its day of 5-minute profiles (see the module docstring)."""
    s = settings or FeederSettings()
    n, k = int(n_buses), int(n_areas)
    name = spec_name(n, k, seed)
    check_size(n, k, int(seed), name)
    tpl = _template()
    # Streams independent of K: the same seed and N give the same feeder for any split.
    streams = np.random.SeedSequence([int(seed), n]).spawn(5)
    rng_tree, rng_load, rng_pv, rng_dc, rng_line = (np.random.default_rng(x) for x in streams)

    parent, trunk = _tree(n, rng_tree, s)
    loads, load_tpl = _loads(n, rng_load, s, tpl)
    solar, pv_tpl = _solar(n, rng_pv, s, tpl)
    demand, dc_mult = _participants(loads, rng_dc, s)
    prof = _day(tpl, loads, load_tpl, solar, pv_tpl, demand, dc_mult)
    # Size the lines for the loads' own daily peaks (the sum over the subtree: no diversity).
    peak_p = np.zeros(n)
    peak_q = np.zeros(n)
    np.add.at(peak_p, loads.bus, prof.load_p_mw.max(axis=0))
    np.add.at(peak_q, loads.bus, prof.load_q_mvar.max(axis=0))
    pv_cap = np.zeros(n)
    np.add.at(pv_cap, solar.bus, solar.p_max_mw)
    branches = _lines(parent, trunk, peak_p, peak_q, pv_cap, rng_line, s, tpl)

    p_peak = float(prof.load_p_mw.sum(axis=1).max())
    gens = _substation(p_peak, tpl.net)
    area = tree_areas(parent, k)
    emax = np.full(n, s.energy_max_pu_h)
    emax[0] = 0.0
    vmin, vmax = np.full(n, 0.9), np.full(n, 1.1)
    vmin[0] = vmax[0] = 1.0  # the substation's tap changer, as lebanon13
    buses = Buses(
        ids=np.arange(n),
        area=area,
        vmin_pu=vmin,
        vmax_pu=vmax,
        gs_mw=np.zeros(n),
        bs_mvar=np.zeros(n),
        energy_min_pu_h=np.zeros(n),
        energy_max_pu_h=emax,
        base_kv=np.full(n, s.base_kv),
    )
    net = Network(
        name=name,
        base_mva=s.base_mva,
        ref_bus=0,
        buses=buses,
        branches=branches,
        gens=gens,
        loads=loads,
        solar=solar,
        demand=demand,
        source=f"{SPEC_PREFIX}{n}:{k}:{seed}",
    )
    validate(net, name)
    return _with_start(net), prof


def _with_start(net: Network) -> Network:
    """The network with the voltages of its power flow at the nominal loads (no PV) as the
    case's VM / VA, the solves' starting point (as a solved MATPOWER case carries). From
    |V| = 1 and zero angles IPOPT spends most of its iterations on a few hundred MW of
    mismatch, its steps cut short by the tiny bus energy-state boxes (300 buses: 101
    iterations instead of 25)."""
    from dataclasses import replace

    from solver.powerflow import solve_power_flow

    n = net.n_bus
    p, q = np.zeros(n), np.zeros(n)
    np.add.at(p, net.loads.bus, -net.loads.p_mw)
    np.add.at(q, net.loads.bus, -net.loads.q_mvar)
    pf = solve_power_flow(net, p, q, np.ones(n), np.zeros(0, dtype=int))
    if not pf.converged:  # not expected: the lines are sized for these loads
        raise CaseError(f"{net.name}: no power flow at the nominal loads")
    vm, va = pf.vm_pu, pf.va_deg - pf.va_deg[net.ref_bus]
    return replace(net, buses=replace(net.buses, vm_pu=vm, va_deg=va))


def _tree(n: int, rng: np.random.Generator, s: FeederSettings) -> tuple[np.ndarray, np.ndarray]:
    """Parent of each bus (-1 at the substation) and which buses are on the trunk."""
    parent = np.full(n, -1, dtype=int)
    children = np.zeros(n, dtype=int)
    trunk_len = max(1, min(n - 1, round(math.sqrt(n - 1))))
    trunk = np.zeros(n, dtype=bool)
    trunk[1 : trunk_len + 1] = True
    parent[1 : trunk_len + 1] = np.arange(trunk_len)
    children[:trunk_len] = 1
    # Buses that can take another child (never the substation: one feeder head).
    open_ = list(range(1, trunk_len + 1))
    where = {b: i for i, b in enumerate(open_)}

    def close(b: int) -> None:
        i = where.pop(b)
        last = open_.pop()
        if last != b:
            open_[i] = last
            where[last] = i

    for v in range(trunk_len + 1, n):
        if rng.random() < s.extend and not trunk[v - 1]:
            p = v - 1
        else:
            p = open_[int(rng.integers(len(open_)))]
        parent[v] = p
        children[p] += 1
        if children[p] >= s.max_children:
            close(p)
        open_.append(v)
        where[v] = len(open_) - 1
    return parent, trunk


def _loads(
    n: int, rng: np.random.Generator, s: FeederSettings, tpl: _Template
) -> tuple[Loads, np.ndarray]:
    """Loads on a share of the non-substation buses, each a resized lebanon13 load."""
    at = np.flatnonzero(rng.random(n - 1) < s.load_share) + 1
    if at.size == 0:
        at = np.array([1 + int(rng.integers(n - 1))])
    t = tpl.net.loads
    which = rng.integers(t.n, size=at.size)
    # Mean-one lognormal around the template, scaled to the density per bus.
    size = np.exp(rng.normal(-s.load_sigma**2 / 2, s.load_sigma, at.size))
    scale = s.load_density_mw / (s.load_share * t.p_mw.mean())
    ratio = np.round(scale * size, 6)
    loads = Loads(
        ids=tuple(f"L{j + 1}" for j in range(at.size)),
        bus=at,
        p_mw=np.round(t.p_mw[which] * ratio, 6),
        q_mvar=np.round(t.q_mvar[which] * ratio, 6),
    )
    return loads, which


def _solar(
    n: int, rng: np.random.Generator, s: FeederSettings, tpl: _Template
) -> tuple[Solar, np.ndarray]:
    at = np.flatnonzero(rng.random(n - 1) < s.pv_share) + 1
    which = rng.integers(tpl.net.solar.n, size=at.size)
    cap = np.round(rng.uniform(*s.pv_mw, size=at.size), 3)
    solar = Solar(ids=tuple(f"PV{j + 1}" for j in range(at.size)), bus=at, p_max_mw=cap)
    return solar, which


def _participants(
    loads: Loads, rng: np.random.Generator, s: FeederSettings
) -> tuple[ControllableDemand, np.ndarray]:
    """Participants on a share of the loads (lebanon13: DCi at load Li), named after it."""
    at = np.flatnonzero(rng.random(loads.n) < s.participant_share)
    mult = rng.uniform(1 - s.bid_b_spread, 1 + s.bid_b_spread, size=at.size)
    p, q = loads.p_mw[at], loads.q_mvar[at]
    demand = ControllableDemand(
        ids=tuple(f"DC{j + 1}" for j in at),
        load=at,
        bus=loads.bus[at],
        vg_max_fraction=np.full(at.size, s.vg_max_fraction),
        tan_phi=np.divide(q, p, out=np.zeros_like(p), where=p != 0),
    )
    return demand, mult


def _day(
    tpl: _Template, loads: Loads, load_tpl: np.ndarray, solar: Solar, pv_tpl: np.ndarray,
    demand: ControllableDemand, dc_mult: np.ndarray,
) -> Profiles:
    """lebanon13's shipped day mapped onto the new loads, PV and participants."""
    src, t = tpl.prof, tpl.net
    ratio = loads.p_mw / t.loads.p_mw[load_tpl]  # each load's size over its template's
    pv_ratio = solar.p_max_mw / t.solar.p_max_mw[pv_tpl]
    # A participant bids its template's DCi (DCi sits at load Li): B scaled by a seeded
    # factor near 1, A by 1 / size (the same marginal cost for the same fraction given up).
    dc_tpl = np.array([int(np.flatnonzero(t.demand.load == i)[0]) for i in load_tpl])[
        demand.load
    ]
    dc_ratio = ratio[demand.load]

    def r6(a: np.ndarray) -> np.ndarray:
        return np.round(a, 6)

    return Profiles(
        timestamps=src.timestamps,
        step_minutes=src.step_minutes,
        load_p_mw=r6(src.load_p_mw[:, load_tpl] * ratio),
        load_q_mvar=r6(src.load_q_mvar[:, load_tpl] * ratio),
        solar_p_mw=r6(src.solar_p_mw[:, pv_tpl] * pv_ratio),
        price_usd_per_mwh=src.price_usd_per_mwh.copy(),
        bid_a=r6(src.bid_a[:, dc_tpl] / dc_ratio),
        bid_b=r6(src.bid_b[:, dc_tpl] * dc_mult),
        bid_c=r6(src.bid_c[:, dc_tpl] * dc_ratio),
    )


def _lines(
    parent: np.ndarray, trunk: np.ndarray, peak_p: np.ndarray, peak_q: np.ndarray,
    pv_cap: np.ndarray, rng: np.random.Generator, s: FeederSettings, tpl: _Template,
) -> Branches:
    """Branch parent(v) -> v for v = 1..N-1 (branch v - 1), sized for its subtree."""
    n = parent.size
    down_p, down_q, down_pv = peak_p.copy(), peak_q.copy(), pv_cap.copy()
    for v in range(n - 1, 0, -1):  # children after parents: a reverse sweep sums subtrees
        down_p[parent[v]] += down_p[v]
        down_q[parent[v]] += down_q[v]
        down_pv[parent[v]] += down_pv[v]
    v = np.arange(1, n)
    # Each branch copies a lebanon13 line: a trunk section on the trunk, else a lateral.
    as_trunk = tpl.trunk[rng.integers(len(tpl.trunk), size=n - 1)]
    as_lateral = tpl.lateral[rng.integers(len(tpl.lateral), size=n - 1)]
    props = np.where(trunk[v][:, None], as_trunk, as_lateral)
    rx, bx, drop = props.T
    margin = rng.uniform(*s.rating_margin, size=n - 1)
    load_mva = np.maximum(np.hypot(down_p[v], down_q[v]), down_pv[v])
    rate = np.maximum(margin * load_mva, s.min_rating_mva)
    z = drop * s.base_mva / rate
    r, x = z * rx / np.hypot(rx, 1.0), z / np.hypot(rx, 1.0)
    # One factor for all impedances: the LinDistFlow drop to the farthest bus within budget.
    step = (r * down_p[v] + x * down_q[v]) / s.base_mva
    depth_drop = np.zeros(n)
    for b in range(1, n):
        depth_drop[b] = depth_drop[parent[b]] + step[b - 1]
    factor = min(1.0, s.drop_budget_pu / max(float(depth_drop.max()), 1e-12))
    r, x = r * factor, x * factor
    return Branches(
        f=parent[1:].copy(),
        t=v,
        r_pu=r,
        x_pu=x,
        b_pu=bx * x,
        rate_a_mva=np.round(rate, 3),
        tap=np.ones(n - 1),
        shift_deg=np.zeros(n - 1),
        angmin_deg=np.full(n - 1, -360.0),
        angmax_deg=np.full(n - 1, 360.0),
    )


def _substation(p_peak_mw: float, template: Network) -> Generators:
    """The price-following import, sized as lebanon13's is for its peak."""
    g = template.gens
    sub = int(np.flatnonzero(g.price_following)[0])
    p13 = 6.0  # lebanon13's feeder peak (its README), MW
    f = p_peak_mw / p13

    def one(v: float) -> np.ndarray:
        return np.array([v], dtype=float)

    return Generators(
        ids=("SUB",),
        bus=np.array([0]),
        pmin_mw=one(g.pmin_mw[sub] * f),
        pmax_mw=one(g.pmax_mw[sub] * f),
        qmin_mvar=one(g.qmin_mvar[sub] * f),
        qmax_mvar=one(g.qmax_mvar[sub] * f),
        c2=one(g.c2[sub] / f),  # the same price impact at the peak: 2 c2 P_peak
        c1=one(g.c1[sub]),
        c0=one(g.c0[sub]),
        ramp_down_mw_per_h=one(g.ramp_down_mw_per_h[sub] * f),
        ramp_up_mw_per_h=one(g.ramp_up_mw_per_h[sub] * f),
        price_following=np.array([True]),
    )


# ----------------------------------------------------------------------------- areas


def tree_areas(parent: np.ndarray, k: int) -> np.ndarray:
    """A split of a tree (``parent[v] < v``, -1 at the root) into k connected areas 1..k
    of balanced size: the smallest largest area (Kundu & Misra's greedy, searched over the
    bound), then the largest area cut at its most even edge until there are k. Area 1
    holds the root; the others are numbered by their top bus. k - 1 tie lines."""
    n = parent.size
    if not 1 <= k <= n:
        raise CaseError(f"cannot split {n} buses into {k} areas")
    children: list[list[int]] = [[] for _ in range(n)]
    for v in range(1, n):
        children[parent[v]].append(v)

    def cuts_for(bound: int) -> np.ndarray:
        """The fewest cut edges (marked at their child bus) leaving every part <= bound."""
        res = np.ones(n, dtype=int)
        cut = np.zeros(n, dtype=bool)
        for v in range(n - 1, -1, -1):
            kids = sorted(children[v], key=lambda c: -res[c])
            w = 1 + sum(int(res[c]) for c in kids)
            for c in kids:
                if w <= bound:
                    break
                cut[c] = True
                w -= int(res[c])
            res[v] = w
        return cut

    lo, hi = -(-n // k), n
    while lo < hi:
        mid = (lo + hi) // 2
        if cuts_for(mid).sum() + 1 <= k:
            hi = mid
        else:
            lo = mid + 1
    # The smallest bound leaves some areas small (the root's remainder); a few looser bounds
    # are tried too and the split with the least spread of sizes kept (ties: the smaller max).
    best: tuple[tuple[int, int], np.ndarray] | None = None
    for bound in np.unique(np.linspace(lo, lo + lo // 4, 16).astype(int)):
        cut = cuts_for(int(bound))
        cut[0] = True  # the root tops area 1
        while cut.sum() < k:
            top = _tops_and_sizes(parent, cut)
            big = max(top, key=lambda t: top[t])
            cut[_even_cut(parent, children, cut, big)] = True
        sizes = list(_tops_and_sizes(parent, cut).values())
        score = (max(sizes) - min(sizes), max(sizes))
        if cut.sum() == k and (best is None or score < best[0]):
            best = (score, cut)
    assert best is not None
    cut = best[1]
    tops = np.flatnonzero(cut)  # ascending: the root first
    area = np.zeros(n, dtype=int)
    label = {int(t): i + 1 for i, t in enumerate(tops)}
    for v in range(n):  # parents first
        area[v] = label[v] if cut[v] else area[parent[v]]
    return area


def _tops_and_sizes(parent: np.ndarray, cut: np.ndarray) -> dict[int, int]:
    n = parent.size
    top = np.zeros(n, dtype=int)
    for v in range(n):
        top[v] = v if cut[v] else top[parent[v]]
    sizes = np.bincount(top, minlength=n)
    return {int(t): int(sizes[t]) for t in np.flatnonzero(cut)}


def _even_cut(
    parent: np.ndarray, children: list[list[int]], cut: np.ndarray, top: int
) -> int:
    """The bus below the edge that splits the part topped by ``top`` most evenly."""
    members = [top]
    for v in members:  # breadth-first within the part
        members += [c for c in children[v] if not cut[c]]
    size = {v: 1 for v in members}
    for v in reversed(members[1:]):
        size[parent[v]] += size[v]
    total = size[top]
    return min(members[1:], key=lambda v: (abs(2 * size[v] - total), v))
