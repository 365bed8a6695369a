"""The one case loader: MATPOWER version-2 ``.m`` files and the project's JSON format.

``load_case(spec)`` takes a path to a ``.m`` or ``.json`` file, or the name of a shipped case
(``lebanon13``). Every problem raises :class:`CaseError` with the file and the line (MATPOWER)
or the field (JSON); nothing else in the project reads case files.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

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

DATA_DIR = Path(__file__).parent / "data"
SHIPPED = {"lebanon13": DATA_DIR / "lebanon13" / "lebanon13.json"}


def shipped_case_path(name: str) -> Path | None:
    return SHIPPED.get(name)


def load_case(spec: str | Path) -> Network:
    """Load a case by shipped name or path (``.m`` MATPOWER, ``.json`` project format)."""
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
_MATRIX_START = re.compile(r"^\s*mpc\.(\w+)\s*=\s*\[(.*)$")
_SCALAR = re.compile(r"^\s*mpc\.(\w+)\s*=\s*'?([^';]*)'?\s*;")


def _read_matrices(text: str, where: str) -> tuple[dict[str, list[tuple[int, list[float]]]], dict]:
    """Matrices as rows of (line number, values) and scalars, from MATPOWER ``.m`` text."""
    matrices: dict[str, list[tuple[int, list[float]]]] = {}
    scalars: dict[str, str] = {}
    current: str | None = None
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("%", 1)[0]
        if current is None:
            m = _MATRIX_START.match(line)
            if m:
                current = m.group(1)
                matrices[current] = []
                line = m.group(2)
            else:
                s = _SCALAR.match(line)
                if s:
                    scalars[s.group(1)] = s.group(2).strip()
                continue
        end = "]" in line
        body = line.split("]", 1)[0]
        if current in ("bus_name",) or "{" in body or "'" in body:
            if end:
                current = None
            continue
        for chunk in body.split(";"):
            tokens = chunk.replace(",", " ").split()
            if not tokens:
                continue
            try:
                values = [float(tok) for tok in tokens]
            except ValueError:
                raise CaseError(
                    f"{where}:{lineno}: mpc.{current}: not a number in {chunk.strip()!r}"
                ) from None
            if not all(math.isfinite(v) for v in values):
                raise CaseError(f"{where}:{lineno}: mpc.{current}: not a finite number (NaN/Inf)")
            matrices[current].append((lineno, values))
        if end:
            current = None
    if current is not None:
        raise CaseError(f"{where}: mpc.{current} is not closed with ']'")
    return matrices, scalars


def _matrix(mats: dict, name: str, where: str, min_cols: int) -> tuple[np.ndarray, list[int]]:
    rows = mats.get(name)
    if not rows:
        raise CaseError(f"{where}: no mpc.{name} matrix")
    width = len(rows[0][1])
    for lineno, vals in rows:
        if len(vals) != width:
            raise CaseError(
                f"{where}:{lineno}: mpc.{name} row has {len(vals)} columns, "
                f"the first row has {width}"
            )
    if width < min_cols:
        raise CaseError(
            f"{where}:{rows[0][0]}: mpc.{name} has {width} columns, at least {min_cols} needed"
        )
    return np.array([v for _, v in rows], dtype=float), [ln for ln, _ in rows]


def parse_matpower(text: str, where: str = "<case>") -> Network:
    """A MATPOWER version-2 case as a Network (plain ACOPF defaults, see README)."""
    mats, scalars = _read_matrices(text, where)
    version = scalars.get("version", "2")
    if version != "2":
        raise CaseError(f"{where}: MATPOWER case format version {version!r}; only '2' is read")
    try:
        base_mva = float(scalars["baseMVA"])
    except (KeyError, ValueError):
        raise CaseError(f"{where}: no numeric mpc.baseMVA") from None
    if not (math.isfinite(base_mva) and base_mva > 0):
        raise CaseError(f"{where}: mpc.baseMVA must be a positive finite number")
    bus, bus_lines = _matrix(mats, "bus", where, _MIN_COLS["bus"])
    gen, gen_lines = _matrix(mats, "gen", where, _MIN_COLS["gen"])
    branch, br_lines = _matrix(mats, "branch", where, _MIN_COLS["branch"])
    gencost, gc_lines = _matrix(mats, "gencost", where, 4)

    ids = bus[:, 0].astype(int)
    if np.any(bus[:, 0] != ids) or np.any(ids <= 0):
        k = int(np.flatnonzero((bus[:, 0] != ids) | (ids <= 0))[0])
        raise CaseError(f"{where}:{bus_lines[k]}: bus number must be a positive integer")
    seen: dict[int, int] = {}
    for k, i in enumerate(ids):
        if i in seen:
            raise CaseError(f"{where}:{bus_lines[k]}: bus {i} appears twice")
        seen[i] = k
    keep_bus = bus[:, 1] != 4  # type 4 = isolated
    kept_ids = ids[keep_bus]
    index = {int(i): k for k, i in enumerate(kept_ids)}

    def bus_idx(value: float, lineno: int, what: str) -> int | None:
        i = int(value)
        if i not in seen:
            raise CaseError(f"{where}:{lineno}: {what} refers to unknown bus {value:g}")
        return index.get(i)

    b = bus[keep_bus]
    refs = np.flatnonzero(b[:, 1] == 3)
    if refs.size == 0:
        raise CaseError(f"{where}: no reference bus (bus type 3) in mpc.bus")
    buses = Buses(
        ids=kept_ids,
        area=b[:, 6].astype(int),
        vmin_pu=b[:, 12].copy(),
        vmax_pu=b[:, 11].copy(),
        gs_mw=b[:, 4].copy(),
        bs_mvar=b[:, 5].copy(),
        energy_min_pu_h=np.zeros(len(b)),
        energy_max_pu_h=np.zeros(len(b)),
        base_kv=b[:, 9].copy(),
    )

    # Branches: out-of-service (status 0) and those touching isolated buses dropped.
    f_idx, t_idx, keep_br = [], [], []
    for k, row in enumerate(branch):
        fi = bus_idx(row[0], br_lines[k], "branch 'from'")
        ti = bus_idx(row[1], br_lines[k], "branch 'to'")
        if row[10] > 0 and fi is not None and ti is not None:
            f_idx.append(fi)
            t_idx.append(ti)
            keep_br.append(k)
    br = branch[keep_br]
    has_ang = branch.shape[1] >= 13
    tap = br[:, 8].copy()
    tap[tap == 0] = 1.0
    zero_z = np.flatnonzero((br[:, 2] == 0) & (br[:, 3] == 0))
    if zero_z.size:
        raise CaseError(f"{where}:{br_lines[keep_br[zero_z[0]]]}: branch has zero impedance")
    branches = Branches(
        f=np.array(f_idx, dtype=int),
        t=np.array(t_idx, dtype=int),
        r_pu=br[:, 2].copy(),
        x_pu=br[:, 3].copy(),
        b_pu=br[:, 4].copy(),
        rate_a_mva=br[:, 5].copy(),
        tap=tap,
        shift_deg=br[:, 9].copy(),
        angmin_deg=br[:, 11].copy() if has_ang else np.full(len(br), -360.0),
        angmax_deg=br[:, 12].copy() if has_ang else np.full(len(br), 360.0),
    )

    # Generators and their costs (first ng gencost rows are the P costs).
    ng_all = len(gen)
    if len(gencost) not in (ng_all, 2 * ng_all):
        raise CaseError(
            f"{where}:{gc_lines[0]}: mpc.gencost has {len(gencost)} rows for {ng_all} generators"
        )
    if len(gencost) == 2 * ng_all:
        raise CaseError(f"{where}:{gc_lines[ng_all]}: reactive power costs are not supported")
    g_keep, g_bus, coeffs = [], [], []
    for k, row in enumerate(gen):
        bi = bus_idx(row[0], gen_lines[k], "generator")
        cost = gencost[k]
        model, ncost = int(cost[0]), int(cost[3])
        if model == 1:
            raise CaseError(
                f"{where}:{gc_lines[k]}: piecewise-linear generator costs (model 1) are not "
                "supported; give polynomial costs (model 2)"
            )
        if model != 2:
            raise CaseError(f"{where}:{gc_lines[k]}: unknown cost model {cost[0]:g}")
        if ncost < 1 or len(cost) < 4 + ncost:
            raise CaseError(
                f"{where}:{gc_lines[k]}: gencost NCOST={ncost} needs {4 + ncost} columns, "
                f"row has {len(cost)}"
            )
        poly = cost[4 : 4 + ncost][::-1]  # c0, c1, c2, ...
        if np.any(poly[3:] != 0):
            raise CaseError(
                f"{where}:{gc_lines[k]}: polynomial costs above degree 2 are not supported"
            )
        c = np.zeros(3)
        c[: min(3, ncost)] = poly[:3]
        if row[7] > 0 and bi is not None:
            g_keep.append(k)
            g_bus.append(bi)
            coeffs.append(c)
    g = gen[g_keep]
    coeffs_arr = np.array(coeffs).reshape(-1, 3)
    ramp30 = g[:, 18] if gen.shape[1] >= 19 else np.zeros(len(g))
    ramp = np.where(ramp30 > 0, 2.0 * ramp30, np.inf)  # MW per 30 min -> MW/h
    gens = Generators(
        ids=tuple(f"gen{k + 1}" for k in g_keep),
        bus=np.array(g_bus, dtype=int),
        pmin_mw=g[:, 9].copy(),
        pmax_mw=g[:, 8].copy(),
        qmin_mvar=g[:, 4].copy(),
        qmax_mvar=g[:, 3].copy(),
        c2=coeffs_arr[:, 2].copy(),
        c1=coeffs_arr[:, 1].copy(),
        c0=coeffs_arr[:, 0].copy(),
        ramp_down_mw_per_h=-ramp,
        ramp_up_mw_per_h=ramp,
        price_following=np.zeros(len(g), dtype=bool),
    )

    has_load = (b[:, 2] != 0) | (b[:, 3] != 0)
    load_bus = np.flatnonzero(has_load)
    loads = Loads(
        ids=tuple(f"bus{kept_ids[i]}" for i in load_bus),
        bus=load_bus,
        p_mw=b[load_bus, 2].copy(),
        q_mvar=b[load_bus, 3].copy(),
    )
    name = Path(where).stem if where != "<case>" else "case"
    return Network(
        name=name,
        base_mva=base_mva,
        ref_bus=int(refs[0]),
        buses=buses,
        branches=branches,
        gens=gens,
        loads=loads,
        solar=_no_solar(),
        demand=_no_demand(),
        source=where,
    )


def _no_solar() -> Solar:
    return Solar(ids=(), bus=np.zeros(0, dtype=int), p_max_mw=np.zeros(0))


def _no_demand() -> ControllableDemand:
    z = np.zeros(0)
    return ControllableDemand(
        ids=(), load=z.astype(int), bus=z.astype(int), vg_max_fraction=z, tan_phi=z
    )


# --------------------------------------------------------------------------- project JSON


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, populate_by_name=True)


class BusIn(_Strict):
    id: int
    area: int = 1
    type: Literal["ref", "pq"] = "pq"
    vmin_pu: float = Field(0.9, gt=0)
    vmax_pu: float = Field(1.1, gt=0)
    gs_mw: float = 0.0
    bs_mvar: float = 0.0
    base_kv: float = Field(0.0, ge=0)
    energy_min_pu_h: float = 0.0
    energy_max_pu_h: float = 0.0
    name: str = ""


class BranchIn(_Strict):
    from_bus: int = Field(alias="from")
    to_bus: int = Field(alias="to")
    r_pu: float
    x_pu: float
    b_pu: float = 0.0
    rate_a_mva: float = Field(0.0, ge=0, description="0 = no limit")
    tap: float = Field(1.0, gt=0)
    shift_deg: float = 0.0
    angmin_deg: float = -360.0
    angmax_deg: float = 360.0
    in_service: bool = True
    name: str = ""


class GeneratorIn(_Strict):
    id: str
    bus: int
    pmin_mw: float
    pmax_mw: float
    qmin_mvar: float
    qmax_mvar: float
    c2: float = Field(0.0, ge=0, description="$/MW^2h")
    c1: float = Field(0.0, description="$/MWh; replaced by the wholesale price if price_following")
    c0: float = Field(0.0, description="$/h")
    ramp_up_mw_per_h: float | None = Field(None, gt=0, description="null = no limit")
    ramp_down_mw_per_h: float | None = Field(None, gt=0, description="null = no limit")
    price_following: bool = False


class LoadIn(_Strict):
    id: str
    bus: int
    p_mw: float
    q_mvar: float


class SolarIn(_Strict):
    id: str
    bus: int
    p_max_mw: float = Field(ge=0)


class DemandIn(_Strict):
    id: str
    load: str = Field(description="id of the load whose demand the participant can give up")
    vg_max_fraction: float = Field(0.2, ge=0, le=1)


class CaseIn(_Strict):
    """The project's case format (``docs/case.schema.json`` is generated from this model)."""

    format: Literal["dempc-case"] = "dempc-case"
    version: Literal[1] = 1
    name: str
    description: str = ""
    base_mva: float = Field(gt=0)
    buses: Annotated[list[BusIn], Field(min_length=1)]
    branches: list[BranchIn]
    generators: Annotated[list[GeneratorIn], Field(min_length=1)]
    loads: list[LoadIn] = []
    solar: list[SolarIn] = []
    controllable_demand: list[DemandIn] = []
    profiles: str | None = Field(None, description="default profile CSV, relative to this file")

    @field_validator("buses")
    @classmethod
    def _one_ref(cls, buses: list[BusIn]) -> list[BusIn]:
        if sum(b.type == "ref" for b in buses) != 1:
            raise ValueError("exactly one bus must have type 'ref'")
        return buses


def _loc(loc: tuple) -> str:
    if not loc:
        return "(top level)"
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def parse_case_json(text: str, where: str = "<case>") -> Network:
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CaseError(f"{where}:{exc.lineno}: invalid JSON: {exc.msg}") from None
    except RecursionError:
        raise CaseError(f"{where}: invalid JSON: nested too deeply") from None
    try:
        case = CaseIn.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        raise CaseError(f"{where}: {_loc(err['loc'])}: {err['msg']}") from None
    try:
        return _case_to_network(case, where)
    except OverflowError:
        raise CaseError(f"{where}: an integer field (bus id or area) is out of range") from None


def _case_to_network(case: CaseIn, where: str) -> Network:
    index: dict[int, int] = {}
    for k, b in enumerate(case.buses):
        if b.id in index:
            raise CaseError(f"{where}: buses[{k}].id: bus {b.id} appears twice")
        index[b.id] = k

    def idx(bus: int, field: str) -> int:
        if bus not in index:
            raise CaseError(f"{where}: {field}: unknown bus {bus}")
        return index[bus]

    bs = case.buses
    buses = Buses(
        ids=np.array([b.id for b in bs], dtype=int),
        area=np.array([b.area for b in bs], dtype=int),
        vmin_pu=np.array([b.vmin_pu for b in bs]),
        vmax_pu=np.array([b.vmax_pu for b in bs]),
        gs_mw=np.array([b.gs_mw for b in bs]),
        bs_mvar=np.array([b.bs_mvar for b in bs]),
        energy_min_pu_h=np.array([b.energy_min_pu_h for b in bs]),
        energy_max_pu_h=np.array([b.energy_max_pu_h for b in bs]),
        base_kv=np.array([b.base_kv for b in bs]),
    )
    for k, b in enumerate(bs):
        if b.energy_min_pu_h > b.energy_max_pu_h:
            raise CaseError(f"{where}: buses[{k}]: energy_min_pu_h > energy_max_pu_h")
    live = [(k, br) for k, br in enumerate(case.branches) if br.in_service]
    branches = Branches(
        f=np.array([idx(br.from_bus, f"branches[{k}].from") for k, br in live], dtype=int),
        t=np.array([idx(br.to_bus, f"branches[{k}].to") for k, br in live], dtype=int),
        r_pu=np.array([br.r_pu for _, br in live]),
        x_pu=np.array([br.x_pu for _, br in live]),
        b_pu=np.array([br.b_pu for _, br in live]),
        rate_a_mva=np.array([br.rate_a_mva for _, br in live]),
        tap=np.array([br.tap for _, br in live]),
        shift_deg=np.array([br.shift_deg for _, br in live]),
        angmin_deg=np.array([br.angmin_deg for _, br in live]),
        angmax_deg=np.array([br.angmax_deg for _, br in live]),
    )
    _unique([g.id for g in case.generators], "generators", where)
    gs = case.generators
    inf = float("inf")
    gens = Generators(
        ids=tuple(g.id for g in gs),
        bus=np.array([idx(g.bus, f"generators[{k}].bus") for k, g in enumerate(gs)], dtype=int),
        pmin_mw=np.array([g.pmin_mw for g in gs]),
        pmax_mw=np.array([g.pmax_mw for g in gs]),
        qmin_mvar=np.array([g.qmin_mvar for g in gs]),
        qmax_mvar=np.array([g.qmax_mvar for g in gs]),
        c2=np.array([g.c2 for g in gs]),
        c1=np.array([g.c1 for g in gs]),
        c0=np.array([g.c0 for g in gs]),
        ramp_down_mw_per_h=np.array(
            [-(g.ramp_down_mw_per_h if g.ramp_down_mw_per_h else inf) for g in gs]
        ),
        ramp_up_mw_per_h=np.array([g.ramp_up_mw_per_h if g.ramp_up_mw_per_h else inf for g in gs]),
        price_following=np.array([g.price_following for g in gs], dtype=bool),
    )
    _unique([ld.id for ld in case.loads], "loads", where)
    ls = case.loads
    loads = Loads(
        ids=tuple(ld.id for ld in ls),
        bus=np.array([idx(ld.bus, f"loads[{k}].bus") for k, ld in enumerate(ls)], dtype=int),
        p_mw=np.array([ld.p_mw for ld in ls]),
        q_mvar=np.array([ld.q_mvar for ld in ls]),
    )
    _unique([s.id for s in case.solar], "solar", where)
    solar = Solar(
        ids=tuple(s.id for s in case.solar),
        bus=np.array(
            [idx(s.bus, f"solar[{k}].bus") for k, s in enumerate(case.solar)], dtype=int
        ),
        p_max_mw=np.array([s.p_max_mw for s in case.solar]),
    )
    _unique([d.id for d in case.controllable_demand], "controllable_demand", where)
    load_index = {ld.id: k for k, ld in enumerate(ls)}
    d_load = []
    for k, d in enumerate(case.controllable_demand):
        if d.load not in load_index:
            raise CaseError(f"{where}: controllable_demand[{k}].load: unknown load {d.load!r}")
        d_load.append(load_index[d.load])
    d_load_arr = np.array(d_load, dtype=int)
    p, q = loads.p_mw[d_load_arr], loads.q_mvar[d_load_arr]
    demand = ControllableDemand(
        ids=tuple(d.id for d in case.controllable_demand),
        load=d_load_arr,
        bus=loads.bus[d_load_arr],
        vg_max_fraction=np.array([d.vg_max_fraction for d in case.controllable_demand]),
        tan_phi=np.divide(q, p, out=np.zeros_like(p), where=p != 0),
    )
    return Network(
        name=case.name,
        base_mva=case.base_mva,
        ref_bus=next(k for k, b in enumerate(bs) if b.type == "ref"),
        buses=buses,
        branches=branches,
        gens=gens,
        loads=loads,
        solar=solar,
        demand=demand,
        source=where,
    )


def _unique(ids: list[str], field: str, where: str) -> None:
    seen: set[str] = set()
    for k, i in enumerate(ids):
        if i in seen:
            raise CaseError(f"{where}: {field}[{k}].id: {i!r} appears twice")
        seen.add(i)


def case_profiles_path(spec: str | Path) -> Path | None:
    """The default profile file a JSON case names, if any."""
    shipped = SHIPPED.get(str(spec))
    path = Path(shipped if shipped is not None else spec)
    if path.suffix != ".json" or not path.is_file():
        return None
    try:
        rel = json.loads(path.read_text(encoding="utf-8")).get("profiles")
    except (OSError, json.JSONDecodeError, AttributeError):
        return None
    return (path.parent / rel) if rel else None
