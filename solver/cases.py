"""The one case loader: MATPOWER version-2 ``.m`` files and the project's JSON format.

``load_case(spec)`` takes a path to a ``.m`` or ``.json`` file, the name of a shipped case
(``lebanon13``) or a synthetic feeder spec ``synthetic:N:K[:seed]`` (:mod:`solver.synthetic`);
``load_case_with_day(spec)`` also reads the case's day (its profiles).
Every problem raises :class:`CaseError` with the file and the line (MATPOWER) or the field
(JSON); nothing else in the project reads case files. The JSON format itself (its models and
its parser) is :mod:`solver.case_json`; the synthetic feeders are :mod:`solver.synthetic`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from solver.case_json import SHIPPED, parse_case_json, profiles_named
from solver.inputs import Profiles, read_profiles
from solver.mfile import IDX_FUNCTIONS, MCase, read_mfile
from solver.network import (
    Branches,
    Buses,
    CaseError,
    ControllableDemand,
    Generators,
    Loads,
    Network,
    PiecewiseCosts,
    Solar,
    validate,
)
from solver.synthetic import is_synthetic_spec, load_synthetic, profiles_csv


def load_case(spec: str | Path) -> Network:
    """Load a case by shipped name, path (``.m`` MATPOWER, ``.json`` project format) or
    synthetic feeder spec (``synthetic:N:K[:seed]``, e.g. ``synthetic:1000:10:7``)."""
    if is_synthetic_spec(spec):
        return load_synthetic(str(spec))[0]
    shipped = SHIPPED.get(str(spec))
    path = Path(shipped if shipped is not None else spec)
    if not path.is_file():
        names = ", ".join(sorted(SHIPPED))
        raise CaseError(f"{spec}: no such file (shipped cases: {names})")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise CaseError(f"{path}: cannot read: {exc}") from exc
    if path.suffix == ".m":
        net = parse_matpower(text, str(path))
    elif path.suffix == ".json":
        net = parse_case_json(text, str(path))
    else:
        raise CaseError(f"{path}: unknown case format (expected .m or .json)")
    validate(net, str(path))
    return net


# --------------------------------------------------------------------------- MATPOWER

# Minimum columns of each MATPOWER matrix (caseformat.m).
_MIN_COLS = {"bus": 13, "gen": 10, "branch": 11}
# Column names (1-based, as MATPOWER's idx_bus / idx_brch / idx_gen) for messages.
_COLUMN_NAMES = {
    m: {col: name for name, col in IDX_FUNCTIONS[fn] if name not in ("PQ", "PV", "REF", "NONE")}
    for m, fn in (("bus", "idx_bus"), ("branch", "idx_brch"), ("gen", "idx_gen"))
}
# Fields of a case struct: used, or informational and safely ignored (as runopf does).
_USED_FIELDS = {"version", "baseMVA", "bus", "gen", "branch", "gencost"}
_INFO_FIELDS = {"bus_name", "gentype", "genfuel", "areas", "bus_geo", "gen_name",
                "branch_name", "casename", "description", "order"}
# Fields that change MATPOWER's OPF: refused, never ignored.
_OPF_FIELDS = {"A", "l", "u", "N", "fparm", "H", "Cw", "z0", "zl", "zu", "userfcn",
               "reserves", "if"}
_NO_ANGLE_LIMIT = (-360.0, 360.0)
_UNLIMITED_RATE = 1e10  # MATPOWER: RATE_A of 0 or >= 1e10 is no limit


class _Mat:
    """One matrix of the case with the file line of each row, for messages."""

    def __init__(self, mc: MCase, name: str, where: str, min_cols: int) -> None:
        value = mc.fields.get(name)
        self.name, self.where = name, where
        if value is None:
            raise CaseError(f"{where}: no mpc.{name} matrix")
        if not isinstance(value, np.ndarray) or value.ndim != 2:
            raise CaseError(f"{where}:{mc.field_lines.get(name, 1)}: mpc.{name} is not a matrix")
        self.a = value.astype(float)
        lines = mc.row_lines.get(name)
        if lines is None or len(lines) != self.a.shape[0]:
            lines = [mc.field_lines.get(name, 1)] * self.a.shape[0]
        self.lines = lines
        if self.a.shape[0] == 0:
            raise CaseError(f"{where}:{mc.field_lines.get(name, 1)}: mpc.{name} is empty")
        if self.a.shape[1] < min_cols:
            raise CaseError(
                f"{where}:{self.lines[0]}: mpc.{name} has {self.a.shape[1]} columns, at least "
                f"{min_cols} needed"
            )

    def col_name(self, col: int) -> str:
        name = _COLUMN_NAMES.get(self.name, {}).get(col + 1)
        return f"column {col + 1}" + (f" ({name})" if name else "")

    def error(self, row: int, msg: str) -> CaseError:
        return CaseError(f"{self.where}:{self.lines[row]}: mpc.{self.name}: {msg}")

    def column(self, col: int, allow_inf: bool = False, rows: np.ndarray | None = None
               ) -> np.ndarray:
        """Column ``col`` (0-based), checked: no NaN, and no Inf unless it is a limit."""
        values = self.a[:, col]
        check = values if rows is None else values[rows]
        bad = np.isnan(check) if allow_inf else ~np.isfinite(check)
        if np.any(bad):
            k = int(np.flatnonzero(bad)[0])
            k = k if rows is None else int(rows[k])
            what = "NaN" if np.isnan(values[k]) else f"{values[k]:g}"
            kind = "a number (NaN)" if allow_inf else "a finite number (NaN/Inf)"
            raise self.error(k, f"{self.col_name(col)} is {what}, not {kind}")
        return values.copy()

    def integers(self, col: int, what: str, rows: np.ndarray | None = None) -> np.ndarray:
        values = self.column(col, rows=rows)
        check = values if rows is None else values[rows]
        bad = check != np.round(check)
        if np.any(bad):
            k = int(np.flatnonzero(bad)[0])
            k = k if rows is None else int(rows[k])
            raise self.error(k, f"{what} must be an integer, not {values[k]:g}")
        return values.astype(np.int64)


def parse_matpower(text: str, where: str = "<case>") -> Network:
    """A MATPOWER version-2 case as a Network, as MATPOWER's ``loadcase`` and ``ext2int``
    read it (plain ACOPF defaults, see docs/solver.md)."""
    mc = read_mfile(text, where)
    return _matpower_network(mc, where)


def _matpower_network(mc: MCase, where: str) -> Network:
    """The Network of an evaluated MATPOWER case: the struct's fields and matrices checked,
    then what ext2int keeps of them (the buses that are not isolated, the branches and
    generators in service between them, the generators' costs) and notes on what is not
    used."""
    _check_fields(mc, where)
    base_mva = _base_mva(mc.fields, where)
    bus, gen, branch, gencost = _matrices(mc, where)
    notes = _unused_field_notes(mc.fields, where)
    numbers = _bus_numbers(bus, where)
    buses, loads, refs = _read_buses(bus, numbers, where)
    branches = _read_branches(branch, numbers)
    gens, concave_lines = _read_generators(gen, gencost, numbers)
    notes += _concave_cost_notes(concave_lines, where)
    return Network(
        name=Path(where).stem if where != "<case>" else "case",
        base_mva=base_mva,
        ref_bus=int(refs[0]),
        buses=buses,
        branches=branches,
        gens=gens,
        loads=loads,
        solar=_no_solar(),
        demand=_no_demand(),
        source=where,
        ref_buses=refs,
        notes=tuple(notes),
    )


def _check_fields(mc: MCase, where: str) -> None:
    """The case is of format version 2 and has no field that changes MATPOWER's OPF."""
    version = mc.fields.get("version", "2")
    if isinstance(version, np.ndarray) and version.size == 1:
        version = f"{float(version.reshape(-1)[0]):g}"
    if version != "2":
        raise CaseError(f"{where}: MATPOWER case format version {version!r}; only '2' is read")
    refused = sorted(_OPF_FIELDS & set(mc.fields))
    if refused:
        f = refused[0]
        raise CaseError(
            f"{where}:{mc.field_lines.get(f, 1)}: mpc.{f}: user-defined OPF constraints, costs "
            "or reserves are not modelled"
        )


def _base_mva(fields: dict[str, Any], where: str) -> float:
    """mpc.baseMVA, a positive finite number."""
    base = fields.get("baseMVA")
    if not isinstance(base, np.ndarray) or base.size != 1:
        raise CaseError(f"{where}: no numeric mpc.baseMVA")
    base_mva = float(base.reshape(-1)[0])
    if not (math.isfinite(base_mva) and base_mva > 0):
        raise CaseError(f"{where}: mpc.baseMVA must be a positive finite number")
    return base_mva


def _matrices(mc: MCase, where: str) -> tuple[_Mat, _Mat, _Mat, _Mat]:
    """mpc.bus, mpc.gen, mpc.branch and mpc.gencost, each with its minimum columns."""
    bus = _Mat(mc, "bus", where, _MIN_COLS["bus"])
    gen = _Mat(mc, "gen", where, _MIN_COLS["gen"])
    branch = _Mat(mc, "branch", where, _MIN_COLS["branch"])
    if "gencost" not in mc.fields:
        raise CaseError(
            f"{where}: no mpc.gencost: a power-flow case without generator costs, which an "
            "optimal power flow cannot use (MATPOWER's runopf cannot run it either)"
        )
    return bus, gen, branch, _Mat(mc, "gencost", where, 4)


def _unused_field_notes(fields: dict[str, Any], where: str) -> list[str]:
    """A note for each field of the case that is neither used nor informational."""
    notes = []
    for f in sorted(set(fields) - _USED_FIELDS - _INFO_FIELDS):
        if f == "dcline":
            rows = np.shape(fields[f])[0] if isinstance(fields[f], np.ndarray) else None
            count = f" ({rows} DC lines)" if rows is not None else ""
            notes.append(
                f"{where}: mpc.dcline{count} is not modelled, as in MATPOWER's runopf without "
                "toggle_dcline"
            )
        else:
            notes.append(f"{where}: mpc.{f} is not used")
    return notes


@dataclass(frozen=True)
class _BusNumbers:
    """The rows of mpc.bus by number: every number the case has, and the position in the
    Network of each bus kept (ext2int removes isolated buses, type 4)."""

    ids: np.ndarray  # the bus number of each row
    types: np.ndarray  # the bus type of each row
    kept: np.ndarray  # the rows of the buses that are not isolated
    known: frozenset[int]  # every bus number of the case
    position: dict[int, int]  # bus number -> position in the Network, for kept buses

    def at(self, m: _Mat, row: int, value: float, what: str) -> int | None:
        """The position of the bus that row ``row`` of ``m`` names (``value``), None for an
        isolated bus; an unknown bus is an error."""
        if not math.isfinite(value) or value != int(value) or int(value) not in self.known:
            raise m.error(row, f"{what} refers to unknown bus {value:g}")
        return self.position.get(int(value))


def _bus_numbers(bus: _Mat, where: str) -> _BusNumbers:
    """The bus numbers (positive, each once) and types of mpc.bus, and the buses kept."""
    ids = bus.integers(0, "the bus number")
    for k in np.flatnonzero(ids <= 0)[:1]:
        raise bus.error(int(k), "bus number must be a positive integer")
    seen: set[int] = set()
    for k, i in enumerate(ids):
        if int(i) in seen:
            raise bus.error(k, f"bus {i} appears twice")
        seen.add(int(i))
    btype = bus.integers(1, "the bus type")
    for k in np.flatnonzero(~np.isin(btype, (1, 2, 3, 4)))[:1]:
        raise bus.error(int(k), f"bus type {btype[k]} is not 1 (PQ), 2 (PV), 3 (ref) or 4 "
                                "(isolated)")
    kept = np.flatnonzero(btype != 4)
    if kept.size == 0:
        raise CaseError(f"{where}: every bus is isolated (type 4)")
    return _BusNumbers(
        ids=ids,
        types=btype,
        kept=kept,
        known=frozenset(seen),
        position={int(ids[k]): j for j, k in enumerate(kept)},
    )


def _read_buses(bus: _Mat, numbers: _BusNumbers, where: str) -> tuple[Buses, Loads, np.ndarray]:
    """The kept buses, their loads and the positions of the reference buses (type 3)."""
    b = numbers.kept
    cols = {c: bus.column(c, rows=b) for c in (2, 3, 4, 5, 7, 8, 9)}
    area = bus.integers(6, "the area", rows=b)
    vmax, vmin = (bus.column(c, allow_inf=True, rows=b) for c in (11, 12))
    refs = np.flatnonzero(numbers.types[b] == 3)
    if refs.size == 0:
        raise CaseError(f"{where}: no reference bus (bus type 3) in mpc.bus")
    buses = Buses(
        ids=numbers.ids[b].astype(int),
        area=area[b].astype(int),
        vmin_pu=vmin[b],
        vmax_pu=vmax[b],
        gs_mw=cols[4][b],
        bs_mvar=cols[5][b],
        energy_min_pu_h=np.zeros(b.size),
        energy_max_pu_h=np.zeros(b.size),
        base_kv=cols[9][b],
        va_deg=cols[8][b],
        vm_pu=cols[7][b],
    )
    return buses, _loads(buses, cols[2][b], cols[3][b]), refs


def _loads(buses: Buses, pd: np.ndarray, qd: np.ndarray) -> Loads:
    """A load at each bus with a non-zero PD or QD, named after the bus number."""
    load_bus = np.flatnonzero((pd != 0) | (qd != 0))
    return Loads(
        ids=tuple(f"bus{buses.ids[i]}" for i in load_bus),
        bus=load_bus,
        p_mw=pd[load_bus].copy(),
        q_mvar=qd[load_bus].copy(),
    )


def _read_branches(branch: _Mat, numbers: _BusNumbers) -> Branches:
    """The branches in service (status non-zero) between buses that are not isolated."""
    a = branch.a
    branch.column(10)  # the status: a number
    f_idx, t_idx, keep_br = [], [], []
    for k in range(a.shape[0]):
        fi = numbers.at(branch, k, a[k, 0], "branch 'from'")
        ti = numbers.at(branch, k, a[k, 1], "branch 'to'")
        if a[k, 10] != 0 and fi is not None and ti is not None:
            f_idx.append(fi)
            t_idx.append(ti)
            keep_br.append(k)
    kb = np.array(keep_br, dtype=int)
    r, x, bc, tap, shift = (branch.column(c, rows=kb)[kb] for c in (2, 3, 4, 8, 9))
    rate = np.abs(branch.column(5, allow_inf=True, rows=kb)[kb])
    rate[rate >= _UNLIMITED_RATE] = 0.0
    tap[tap == 0] = 1.0
    for j in np.flatnonzero((r == 0) & (x == 0))[:1]:
        raise branch.error(int(kb[j]), "branch has zero impedance")
    if a.shape[1] >= 13:
        angmin, angmax = _angle_limits(branch.column(11, allow_inf=True, rows=kb)[kb],
                                       branch.column(12, allow_inf=True, rows=kb)[kb])
    else:
        angmin, angmax = np.full(kb.size, -360.0), np.full(kb.size, 360.0)
    return Branches(
        f=np.array(f_idx, dtype=int),
        t=np.array(t_idx, dtype=int),
        r_pu=r,
        x_pu=x,
        b_pu=bc,
        rate_a_mva=rate,
        tap=tap,
        shift_deg=shift,
        angmin_deg=angmin,
        angmax_deg=angmax,
    )


def _read_generators(gen: _Mat, gencost: _Mat, numbers: _BusNumbers
                     ) -> tuple[Generators, list[int]]:
    """The generators in service at buses that are not isolated, with their costs, and the
    file lines of their piecewise-linear costs that are not convex."""
    gk, g_bus = _generators_in_service(gen, numbers)
    costs = _generator_costs(gencost, gk, gen.a.shape[0])
    qmax, qmin, pmax, pmin = (gen.column(c, allow_inf=True, rows=gk)[gk] for c in (3, 4, 8, 9))
    if gen.a.shape[1] >= 19:
        ramp30 = np.abs(gen.column(18, allow_inf=True, rows=gk)[gk])
    else:
        ramp30 = np.zeros(gk.size)
    ramp = np.where((ramp30 > 0) & np.isfinite(ramp30), 2.0 * ramp30, np.inf)
    poly, qpoly = costs.poly, costs.qpoly
    gens = Generators(
        ids=tuple(f"gen{k + 1}" for k in gk),
        bus=np.array(g_bus, dtype=int),
        pmin_mw=pmin,
        pmax_mw=pmax,
        qmin_mvar=qmin,
        qmax_mvar=qmax,
        c2=poly[:, 2].copy(),
        c1=poly[:, 1].copy(),
        c0=poly[:, 0].copy(),
        ramp_down_mw_per_h=-ramp,
        ramp_up_mw_per_h=ramp,
        price_following=np.zeros(gk.size, dtype=bool),
        qc2=qpoly[:, 2].copy() if qpoly is not None else None,
        qc1=qpoly[:, 1].copy() if qpoly is not None else None,
        qc0=qpoly[:, 0].copy() if qpoly is not None else None,
        pwl=costs.pwl,
    )
    return gens, costs.concave_lines


def _generators_in_service(gen: _Mat, numbers: _BusNumbers) -> tuple[np.ndarray, list[int]]:
    """The rows of mpc.gen in service (status > 0) at buses that are not isolated, and the
    position of each one's bus."""
    status = gen.column(7)
    g_keep, g_bus = [], []
    for k in range(gen.a.shape[0]):
        bi = numbers.at(gen, k, gen.a[k, 0], "generator")
        if status[k] > 0 and bi is not None:
            g_keep.append(k)
            g_bus.append(bi)
    return np.array(g_keep, dtype=int), g_bus


@dataclass(frozen=True)
class _GenCosts:
    """The costs of the generators kept, in their order."""

    poly: np.ndarray  # (n, 3): c0, c1, c2 of the P cost (zeros for a piecewise-linear one)
    qpoly: np.ndarray | None  # (n, 3): the same of the Q cost; None without reactive costs
    pwl: PiecewiseCosts | None  # the piecewise-linear P and Q costs
    concave_lines: list[int]  # file line of each piecewise-linear cost that is not convex


def _generator_costs(gencost: _Mat, gk: np.ndarray, ng_all: int) -> _GenCosts:
    """The mpc.gencost rows of the generators kept (rows ``gk`` of the ``ng_all`` in mpc.gen):
    one row per generator, then one more per generator for reactive power costs."""
    if gencost.a.shape[0] not in (ng_all, 2 * ng_all):
        raise gencost.error(0, f"{gencost.a.shape[0]} rows for {ng_all} generators (one per "
                               "generator, or two with reactive power costs)")
    p_costs = [_read_cost(gencost, int(k), "P") for k in gk]
    reactive = gencost.a.shape[0] == 2 * ng_all
    q_costs = [_read_cost(gencost, ng_all + int(k), "Q") for k in gk] if reactive else []
    poly = np.array([c if isinstance(c, np.ndarray) else np.zeros(3) for c in p_costs])
    qpoly = np.array([c if isinstance(c, np.ndarray) else np.zeros(3) for c in q_costs])
    concave = [gencost.lines[int(k)] for k, c in zip(np.r_[gk, ng_all + gk], p_costs + q_costs,
                                                      strict=False)
               if isinstance(c, tuple) and np.any(np.diff(c[0]) < -1e-9 * np.abs(c[0][1:]))]
    return _GenCosts(
        poly=poly.reshape(-1, 3),
        qpoly=qpoly.reshape(-1, 3) if reactive else None,
        pwl=_pwl_terms(p_costs, q_costs),
        concave_lines=concave,
    )


def _concave_cost_notes(lines: list[int], where: str) -> list[str]:
    """A note on the piecewise-linear costs that are not convex (at file ``lines``), if any."""
    if not lines:
        return []
    return [
        f"{where}:{lines[0]}: {len(lines)} piecewise-linear costs are not convex; each "
        "is read as MATPOWER's OPF does, as the largest of its segments' lines"
    ]


def _angle_limits(angmin: np.ndarray, angmax: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Branch angle-difference limits as MATPOWER's makeAang reads ANGMIN / ANGMAX: a branch is
    limited where a limit is non-zero and inside +-360 degrees, or exactly one of them is zero
    (then 0 is a limit); beyond +-360 a side is unlimited. Unlimited branches get -360 / 360."""
    lo_set, hi_set = angmin != 0, angmax != 0
    limited = (lo_set & (angmin > -360)) | (hi_set & (angmax < 360)) | (lo_set ^ hi_set)
    lo = np.where(angmin < -360, -np.inf, angmin)
    hi = np.where(angmax > 360, np.inf, angmax)
    return (np.where(limited, lo, _NO_ANGLE_LIMIT[0]), np.where(limited, hi, _NO_ANGLE_LIMIT[1]))


def _read_cost(gc: _Mat, row: int, what: str) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """One gencost row: polynomial (c0, c1, c2) or piecewise-linear (slopes, intercepts)."""
    r = gc.a[row]
    for c in (0, 3):
        if not math.isfinite(r[c]) or r[c] != int(r[c]):
            raise gc.error(row, f"{gc.col_name(c)} must be an integer, not {r[c]:g}")
    model, ncost = int(r[0]), int(r[3])
    if model not in (1, 2):
        raise gc.error(row, f"unknown cost model {model} (1 = piecewise linear, 2 = polynomial)")
    need = 4 + (2 * ncost if model == 1 else ncost)
    if ncost < (2 if model == 1 else 0) or gc.a.shape[1] < need:
        raise gc.error(row, f"NCOST = {ncost} for cost model {model} needs {need} columns, "
                            f"the matrix has {gc.a.shape[1]}")
    params = r[4:need]
    if not np.all(np.isfinite(params)):
        raise gc.error(row, f"the {what} cost's parameters must be finite numbers")
    if model == 2:
        coeffs = params[::-1]  # c0, c1, c2, ...
        if np.any(coeffs[3:] != 0):
            raise gc.error(row, f"{what} cost polynomials above degree 2 are not supported")
        out = np.zeros(3)
        out[: min(3, ncost)] = coeffs[:3]
        if out[2] < 0:
            raise gc.error(row, f"the {what} cost's quadratic coefficient is negative (a "
                                "concave cost)")
        return out
    xs, ys = params[0::2], params[1::2]
    if np.any(np.diff(xs) <= 0):
        raise gc.error(row, f"the {what} cost's breakpoints must increase: {xs.tolist()}")
    slope = np.diff(ys) / np.diff(xs)
    return slope, ys[:-1] - slope * xs[:-1]


def _pwl_terms(p_costs: list, q_costs: list) -> PiecewiseCosts | None:
    gen, reactive, term, slope, intercept = [], [], [], [], []
    for q, costs in ((False, p_costs), (True, q_costs)):
        for g, c in enumerate(costs):
            if isinstance(c, tuple):
                term += [len(gen)] * c[0].size
                gen.append(g)
                reactive.append(q)
                slope.append(c[0])
                intercept.append(c[1])
    if not gen:
        return None
    return PiecewiseCosts(
        gen=np.array(gen, dtype=int),
        reactive=np.array(reactive, dtype=bool),
        term=np.array(term, dtype=int),
        slope=np.concatenate(slope),
        intercept=np.concatenate(intercept),
    )


def _no_solar() -> Solar:
    return Solar(ids=(), bus=np.zeros(0, dtype=int), p_max_mw=np.zeros(0))


def _no_demand() -> ControllableDemand:
    z = np.zeros(0)
    return ControllableDemand(
        ids=(), load=z.astype(int), bus=z.astype(int), vg_max_fraction=z, tan_phi=z
    )


def case_profiles_path(spec: str | Path) -> Path | None:
    """The default profile file a JSON case names, if any. For a synthetic spec, its day
    written once as a CSV (``solver.synthetic.profiles_csv``: $DEMPC_CACHE_DIR or the temp
    directory), so every reader of a case's profile file gets the synthetic day."""
    if is_synthetic_spec(spec):
        return profiles_csv(str(spec))
    shipped = SHIPPED.get(str(spec))
    path = Path(shipped if shipped is not None else spec)
    if path.suffix != ".json" or not path.is_file():
        return None
    return profiles_named(path)


def load_case_with_day(spec: str | Path, profiles: str | Path | None = None
                       ) -> tuple[Network, Profiles | None]:
    """A case and its day, the one way every reader loads them: the network of ``spec``
    (``load_case``) and the profiles of the file ``profiles`` if given, else the case's own
    day (a synthetic spec's generated profiles, or the file its JSON names: CaseError if
    that file is missing or bad), else None (the case has no day)."""
    if profiles is None and is_synthetic_spec(spec):
        return load_synthetic(str(spec))
    net = load_case(spec)
    path = profiles if profiles is not None else case_profiles_path(spec)
    return net, (read_profiles(path, net) if path is not None else None)
