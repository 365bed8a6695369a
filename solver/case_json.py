"""The project's JSON case format (``"format": "dempc-case"``): its pydantic models
(``CaseIn``; ``solver/data/case.schema.json`` is generated from it), ``parse_case_json`` (a
document to a :class:`~solver.network.Network`, every problem a :class:`CaseError` naming the
field), ``read_case_json`` (a file, validated), ``profiles_named`` (the profile CSV a case
file names) and the shipped cases, all in this format (``SHIPPED``).

``solver.cases.load_case`` is the front door (MATPOWER files, shipped names and synthetic
specs too); :mod:`solver.synthetic` reads its lebanon13 template here directly.
"""

from __future__ import annotations

import json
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
    """The project's case format (``solver/data/case.schema.json`` is generated from this model)."""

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


def read_case_json(path: Path) -> Network:
    """The JSON case file at ``path``, parsed and validated (as ``load_case`` reads it)."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise CaseError(f"{path}: cannot read: {exc}") from exc
    net = parse_case_json(text, str(path))
    validate(net, str(path))
    return net


def profiles_named(path: Path) -> Path | None:
    """The default profile file the JSON case file at ``path`` names (relative to it), or
    None: it names none or cannot be read."""
    try:
        rel = json.loads(path.read_text(encoding="utf-8")).get("profiles")
    except (OSError, json.JSONDecodeError, AttributeError):
        return None
    return (path.parent / rel) if rel else None
