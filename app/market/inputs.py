"""The inputs of a run, from the database, and back to the solver's ``EmpcInputs``.

``resolve`` decides every number a run uses and where it came from (docs/market.md):
- load (P, Q) and PV per bus and interval: the operator's latest posted value; else the
  participant's own for its bus; else the shipped profile; else the last value posted for an
  earlier interval (persistence); else the case's nominal value;
- the wholesale price: posted; else the shipped profile; else persistence; else the case's;
- each participant's bid: the one for the interval active when the run started; else its
  standing bid then; else no offer.
  A flexible load may give up at most min(p_flex_mw, its share of the bus's forecast load),
  the share in proportion to the offers of the participants at that bus; a generator
  without an offer is off, a battery without one idle;
- the measured state at the start of t: the latest measurement carried forward through the
  binding plans of the runs since; without one, the last run's plan; else zero (a battery:
  its ``soc_initial_mwh``);
- what a MWh left in a battery at the horizon's end is worth: DEMPC_STORAGE_VALUE_USD_PER_MWH,
  else the mean wholesale price of the horizon (a target is a floor besides: what is above
  it keeps its value, so a battery with a standing target does not sell its energy for less).
The record is plain JSON, stored with the run, so ``to_empc`` (a rerun) rebuilds exactly the
same problem.
"""

from __future__ import annotations

from dataclasses import replace
from datetime import datetime
from typing import Any, NamedTuple

import numpy as np
from sqlalchemy import or_, select
from sqlalchemy.orm import Session

from app.clock import DT_H, INTERVAL, intervals, iso
from app.enums import ParticipantKind, RunStatus
from app.feeder import Feeder
from app.market.bids import MAX_STEPS, bid_for, step_dicts, steps_of, taken
from app.market.participants import ratings
from app.models import (
    Bid,
    BusResult,
    DeviceResult,
    Forecast,
    GeneratorResult,
    Measurement,
    Participant,
    Run,
    WholesalePrice,
)
from solver.inputs import EmpcInputs, GeneratorOffers, StorageInputs
from solver.network import Network, Storage

FLEX, GEN, STORE = (ParticipantKind.FLEXIBLE_LOAD, ParticipantKind.GENERATOR,
                    ParticipantKind.STORAGE)


def kind_of(rec: dict[str, Any]) -> ParticipantKind:
    """A record's participant's (or bid's) kind (records before generators and batteries
    have none: a flexible load)."""
    return ParticipantKind(rec.get("kind", FLEX))


class SolverKey(NamedTuple):
    """What a compiled solver is built for: the flexible loads' buses, in order, and the bid
    steps each may have (0: quadratic bids only); the generators and batteries with their
    ratings, in order, and the steps a generator's offer may have. A run with another key
    rebuilds it."""

    buses: tuple[int, ...]
    steps: int = 0
    devices: tuple[tuple[Any, ...], ...] = ()
    gen_steps: int = 0


def _parse(t: str) -> datetime:
    return datetime.fromisoformat(t.replace("Z", "+00:00"))


def _latest_forecast(db: Session, feeder: Feeder, bus: int, quantity: str, t: datetime,
                     as_of: datetime, operator: bool | None, before: bool = False,
                     participants: list[int] | None = None) -> Forecast | None:
    """The latest value posted (by the operator, by one of ``participants``, or either)."""
    q = select(Forecast).where(Forecast.feeder_id == feeder.id, Forecast.bus == bus,
                               Forecast.quantity == quantity, Forecast.created_at <= as_of)
    q = q.where(Forecast.interval_start < t) if before else q.where(Forecast.interval_start == t)
    if operator is True:
        q = q.where(Forecast.participant_id.is_(None))
    elif operator is False:
        q = q.where(Forecast.participant_id.in_(participants or []))
    else:
        q = q.where(or_(Forecast.participant_id.is_(None),
                        Forecast.participant_id.in_(participants or [])))
    return db.scalar(q.order_by(Forecast.interval_start.desc(), Forecast.id.desc()).limit(1))


def _profile_value(feeder: Feeder, bus: int, quantity: str, t: datetime) -> float | None:
    row = feeder.profile_row(t)
    if row is None:
        return None
    prof = feeder.profiles
    assert prof is not None
    if quantity == "pv_p_mw":
        return float(prof.solar_p_mw[row, feeder.solar_at(bus)].sum())
    arr = prof.load_p_mw if quantity == "load_p_mw" else prof.load_q_mvar
    return float(arr[row, feeder.loads_at(bus)].sum())


def _nominal(feeder: Feeder, bus: int, quantity: str) -> float:
    net = feeder.net
    if quantity == "pv_p_mw":
        return float(net.solar.p_max_mw[feeder.solar_at(bus)].sum())
    arr = net.loads.p_mw if quantity == "load_p_mw" else net.loads.q_mvar
    return float(arr[feeder.loads_at(bus)].sum())


def _forecast(db: Session, feeder: Feeder, bus: int, quantity: str, t: datetime,
              as_of: datetime, participants: list[int]) -> dict[str, Any]:
    rec = {"interval_start": iso(t), "bus": bus, "quantity": quantity}
    for operator, source in ((True, "posted"), (False, "participant")):
        f = _latest_forecast(db, feeder, bus, quantity, t, as_of, operator,
                             participants=participants)
        if f is not None:
            return rec | {"value": f.value, "source": source, "forecast_id": f.id}
    v = _profile_value(feeder, bus, quantity, t)
    if v is not None:
        return rec | {"value": v, "source": "profile", "forecast_id": None}
    f = _latest_forecast(db, feeder, bus, quantity, t, as_of, None, before=True,
                         participants=participants)
    if f is not None:
        return rec | {"value": f.value, "source": "persisted", "forecast_id": f.id}
    return rec | {"value": _nominal(feeder, bus, quantity), "source": "case", "forecast_id": None}


def _price(db: Session, feeder: Feeder, t: datetime, as_of: datetime) -> dict[str, Any]:
    rec: dict[str, Any] = {"interval_start": iso(t)}
    base = select(WholesalePrice).where(WholesalePrice.feeder_id == feeder.id,
                                        WholesalePrice.created_at <= as_of)
    order = (WholesalePrice.interval_start.desc(), WholesalePrice.id.desc())
    w = db.scalar(base.where(WholesalePrice.interval_start == t).order_by(*order).limit(1))
    if w is not None:
        return rec | {"price_usd_per_mwh": w.price_usd_per_mwh, "source": "posted",
                      "price_id": w.id}
    row = feeder.profile_row(t)
    if row is not None and feeder.profiles is not None:
        return rec | {"price_usd_per_mwh": float(feeder.profiles.price_usd_per_mwh[row]),
                      "source": "profile", "price_id": None}
    w = db.scalar(base.where(WholesalePrice.interval_start < t).order_by(*order).limit(1))
    if w is not None:
        return rec | {"price_usd_per_mwh": w.price_usd_per_mwh, "source": "persisted",
                      "price_id": w.id}
    g = feeder.net.gens
    c1 = float(g.c1[g.price_following][0]) if g.price_following.any() else 0.0
    return rec | {"price_usd_per_mwh": c1, "source": "case", "price_id": None}


def _bids(db: Session, participants: list[Participant], t: datetime, as_of: datetime,
          bus_load_mw: dict[int, float]) -> list[dict[str, Any]]:
    recs = []
    for p in participants:
        b = bid_for(db, p.id, t, as_of)
        rec: dict[str, Any] = {"interval_start": iso(t), "participant_id": p.id, "bus": p.bus}
        if p.kind != FLEX:
            recs.append(_device_bid(rec | {"kind": p.kind}, p, b))
        elif b is None:
            recs.append(rec | {"bid_id": None, "source": "none", "a_usd_per_mw2h": 0.0,
                               "b_usd_per_mwh": 0.0, "c_usd_per_h": 0.0, "p_flex_mw": 0.0,
                               "segments": None})
        else:
            steps = steps_of(b)
            recs.append(rec | {
                "bid_id": b.id, "source": _source(b), "a_usd_per_mw2h": b.a_usd_per_mw2h,
                "b_usd_per_mwh": b.b_usd_per_mwh, "c_usd_per_h": b.c_usd_per_h,
                "p_flex_mw": b.p_flex_mw if steps is None else sum(x.mw for x in steps),
                "segments": None if steps is None else step_dicts(steps)})
    # Flexible loads at one bus share its forecast load in proportion to their offers.
    flex = of_kind(recs, FLEX)
    for bus in {r["bus"] for r in flex}:
        at = [r for r in flex if r["bus"] == bus]
        total = sum(r["p_flex_mw"] for r in at)
        load = max(bus_load_mw.get(bus, 0.0), 0.0)
        for r in at:
            share = load * r["p_flex_mw"] / total if total > 0 else 0.0
            r["offered_mw"] = min(r["p_flex_mw"], share)
            if r["segments"] is not None:  # the cheapest steps, as far as the offer goes
                r["offered_segments"] = offered_steps(r["segments"], r["offered_mw"])
    return recs


def _source(b: Bid) -> str:
    """Where a run's bid came from: the interval's own, or the standing bid."""
    return "standing" if b.interval_start is None else "interval"


def _device_bid(rec: dict[str, Any], p: Participant, b: Bid | None) -> dict[str, Any]:
    """A generator's offer (what it may produce: its rating, the bid's derate, its steps'
    MW) or a battery's bid (its wear and target); without a bid, none (off, idle)."""
    if b is None:
        rec |= {"bid_id": None, "source": "none", "b_usd_per_mwh": 0.0}
        if p.kind == GEN:
            return rec | {"a_usd_per_mw2h": 0.0, "c_usd_per_h": 0.0, "p_max_mw": None,
                          "segments": None, "offered_mw": 0.0}
        return rec | {"soc_target_mwh": None}
    rec |= {"bid_id": b.id, "source": _source(b), "b_usd_per_mwh": b.b_usd_per_mwh}
    if p.kind == STORE:
        return rec | {"soc_target_mwh": b.soc_target_mwh}
    assert p.p_max_mw is not None
    cap = p.p_max_mw if b.p_max_mw is None else min(b.p_max_mw, p.p_max_mw)
    steps = steps_of(b)
    rec |= {"a_usd_per_mw2h": b.a_usd_per_mw2h, "c_usd_per_h": b.c_usd_per_h,
            "p_max_mw": b.p_max_mw, "segments": None if steps is None else step_dicts(steps)}
    if steps is None:
        return rec | {"offered_mw": cap}
    rec["offered_mw"] = min(cap, sum(x.mw for x in steps))
    return rec | {"offered_segments": offered_steps(rec["segments"], rec["offered_mw"])}


def offered_steps(steps: list[dict[str, float]], offered_mw: float) -> list[dict[str, float]]:
    """A step bid's steps cut to ``offered_mw`` (its share of the bus's load), cheapest
    first: what the solver may clear of each."""
    cut = taken([float(x["mw"]) for x in steps], float(offered_mw))
    return [{"mw": mw, "usd_per_mwh": float(x["usd_per_mwh"])}
            for mw, x in zip(cut, steps, strict=True)]


def bid_steps(rec: dict[str, Any], kind: ParticipantKind = FLEX) -> int:
    """K, the steps per participant of ``kind`` (flexible loads' bids, generators' offers)
    the run's solver has: ``MAX_STEPS`` if any such bid of the record has steps, else 0 (for
    flexible loads: the paper's model)."""
    return MAX_STEPS if any(b.get("segments") for b in rec["bids"]
                            if kind_of(b) == kind) else 0


def steps_ahead(db: Session, participants: list[Participant], now: datetime
                ) -> tuple[int, int]:
    """The bid steps (of flexible loads, of generators) the next runs' solvers will have,
    from the active step bids standing or for intervals from now on: what to compile ahead."""
    kinds = {p.id: p.kind for p in participants}
    stepped = set(db.scalars(select(Bid.participant_id).where(
        Bid.participant_id.in_(list(kinds)), Bid.segments.is_not(None),
        Bid.withdrawn_at.is_(None), Bid.replaced_by.is_(None),
        or_(Bid.interval_start.is_(None), Bid.interval_start >= now - INTERVAL))))
    return (MAX_STEPS if any(kinds[i] == FLEX for i in stepped) else 0,
            MAX_STEPS if any(kinds[i] == GEN for i in stepped) else 0)


def roster(participants: list[Participant]) -> list[dict[str, Any]]:
    """The record's participants: id, bus, name, kind, and a device's ratings."""
    out = []
    for p in participants:
        r = {"participant_id": p.id, "bus": p.bus, "name": p.name, "kind": p.kind}
        out.append(r | ({"ratings": ratings(p)} if p.kind != FLEX else {}))
    return out


def solver_key(parts: list[dict[str, Any]], steps: int = 0, gen_steps: int = 0) -> SolverKey:
    """The compiled solver a roster (``roster``) needs."""
    devices = tuple((str(kind_of(p)), int(p["bus"]), *sorted(p["ratings"].items()))
                    for p in parts if kind_of(p) != FLEX)
    return SolverKey(tuple(int(p["bus"]) for p in parts if kind_of(p) == FLEX), steps,
                     devices, gen_steps)


def of_kind(parts: list[dict[str, Any]], kind: ParticipantKind) -> list[dict[str, Any]]:
    """The records (participants or bids) of one kind, in their order."""
    return [p for p in parts if kind_of(p) == kind]


def network_of(feeder: Feeder, parts: list[dict[str, Any]], steps: int = 0,
               gen_steps: int = 0) -> Network:
    """The feeder's network with the roster's resources: one controllable demand per
    flexible load, one dispatchable generator per generator participant, one battery per
    storage participant (each kind in the roster's order)."""
    net = feeder.with_participants([p["bus"] for p in of_kind(parts, FLEX)], steps=steps)
    gens = of_kind(parts, GEN)
    if gens:
        net = net.with_bid_generators(
            np.array([net.bus_index(g["bus"]) for g in gens]),
            _rating_column(gens, "q_min_mvar", 0.0), _rating_column(gens, "q_max_mvar", 0.0),
            _rating_column(gens, "s_max_mva", np.inf),
            _rating_column(gens, "ramp_mw_per_h", np.inf),
            **({"segments": gen_steps} if gen_steps else {}))
    st = of_kind(parts, STORE)
    if st:
        names = ("soc_min_mwh", "soc_max_mwh", "charge_mw", "discharge_mw",
                 "charge_efficiency", "discharge_efficiency")
        net = replace(net, storage=Storage(
            bus=np.array([net.bus_index(x["bus"]) for x in st]),
            s_max_mva=_rating_column(st, "s_max_mva", np.inf),
            **{n: _rating_column(st, n, np.nan) for n in names}))
    return net


def _rating_column(parts: list[dict[str, Any]], name: str, absent: float) -> np.ndarray:
    """One rating of each device of a roster, ``absent`` where it has none."""
    return np.array([absent if p["ratings"][name] is None else p["ratings"][name]
                     for p in parts], float)


def _state(db: Session, feeder: Feeder, participants: list[Participant], t: datetime,
           as_of: datetime) -> dict[str, Any]:
    """The bus energy state at the start of t and the last applied generator set-points; the
    batteries' states of charge and the participant generators' last set-points."""
    buses, gens = feeder.bus_ids, list(feeder.net.gens.ids)
    prev = t - INTERVAL
    m = db.scalar(select(Measurement).where(
        Measurement.feeder_id == feeder.id, Measurement.interval_start <= prev,
        Measurement.created_at <= as_of,
    ).order_by(Measurement.interval_start.desc(), Measurement.id.desc()).limit(1))
    runs_q = select(Run).where(Run.feeder_id == feeder.id, Run.status == RunStatus.SUCCEEDED,
                               Run.interval_start <= prev)
    stores = [p for p in participants if p.kind == STORE]
    if m is not None:
        x = {b: float(m.energy_state_pu_h[str(b)]) for b in buses}
        pg: dict[str, float | None] = {g: float(m.generator_p_mw[g]) for g in gens}
        soc = _storage_measured(db, stores, m)
        known, source = m.interval_start, "measured"
        carried = []
        for r in db.scalars(runs_q.where(Run.interval_start > m.interval_start)
                            .order_by(Run.interval_start)):
            x0 = {int(k): v for k, v in r.inputs["state"]["energy_state_pu_h"].items()}
            x1 = _binding_state(db, r)
            for b in buses:
                x[b] += x1[b] - x0[b]
            pg = _binding_pg(db, r)
            soc = _storage_carried(db, stores, soc, r)
            known = r.interval_start
            carried.append(r.id)
        if carried:
            source = "measured_carried_forward"
        rec = {"source": source, "measurement_id": m.id, "carried_through_run_ids": carried}
    else:
        r = db.scalar(runs_q.order_by(Run.interval_start.desc()).limit(1))
        if r is None:
            return {"source": "initial", "measurement_id": None, "carried_through_run_ids": [],
                    "energy_state_pu_h": {str(b): 0.0 for b in buses},
                    "generator_p_mw": {g: None for g in gens}} | _devices(
                        {str(p.id): {"soc_mwh": p.soc_initial_mwh, "source": "initial"}
                         for p in stores}, {})
        x, pg, known = _binding_state(db, r), _binding_pg(db, r), r.interval_start
        soc = _storage_carried(db, stores, None, r)
        rec = {"source": "previous_plan", "measurement_id": None,
               "carried_through_run_ids": [r.id]}
    if known < prev:  # no set-point of t - 1 is known: no ramp limit on the first interval
        pg = {g: None for g in gens}
    generators = _participant_pg(db, feeder, prev) if any(
        p.kind == GEN for p in participants) else {}
    return rec | {"energy_state_pu_h": {str(b): x[b] for b in buses},
                  "generator_p_mw": pg} | _devices(soc, generators)


def _devices(soc: dict[str, Any], generators: dict[str, float]) -> dict[str, Any]:
    """The state's batteries and participant generators, where there are any (a record
    without either is as it was before they existed)."""
    return ({"storage": soc} if soc else {}) | (
        {"participant_p_mw": generators} if generators else {})


def _storage_measured(db: Session, stores: list[Participant], m: Measurement
                      ) -> dict[str, dict[str, Any]]:
    """Each battery's state of charge at the end of measurement m's interval, {id:
    {"soc_mwh", "source"}}: measured, else where the binding plans had it then."""
    out: dict[str, dict[str, Any]] = {}
    for p in stores:
        v = (m.storage_soc_mwh or {}).get(str(p.id))
        out[str(p.id)] = ({"soc_mwh": float(v), "source": "measured"} if v is not None else
                          _planned_soc(db, p, m.interval_start))
    return out


def _storage_carried(db: Session, stores: list[Participant],
                     so_far: dict[str, dict[str, Any]] | None, r: Run
                     ) -> dict[str, dict[str, Any]]:
    """Each battery's state of charge carried through run r's binding plan: the state so
    far plus what r's plan changed; a battery without a state so far (or only its initial
    one) takes r's plan; one r did not plan keeps its state (else its initial one)."""
    planned = {d.participant_id: d.soc_mwh for d in db.scalars(select(DeviceResult).where(
        DeviceResult.run_id == r.id, DeviceResult.interval_start == r.interval_start,
        DeviceResult.soc_mwh.is_not(None)))}
    was = (r.inputs or {}).get("state", {}).get("storage", {})
    out: dict[str, dict[str, Any]] = {}
    for p in stores:
        key = str(p.id)
        now = None if so_far is None else so_far.get(key)
        if p.id not in planned:
            out[key] = now or {"soc_mwh": p.soc_initial_mwh, "source": "initial"}
            continue
        start = was.get(key, {}).get("soc_mwh")
        if now is not None and start is not None and now["source"] != "initial":
            out[key] = {"soc_mwh": now["soc_mwh"] + planned[p.id] - start,
                        "source": "measured_carried_forward"
                        if now["source"].startswith("measured") else "previous_plan"}
        else:
            out[key] = {"soc_mwh": planned[p.id], "source": "previous_plan"}
    return out


def _planned_soc(db: Session, p: Participant, until: datetime) -> dict[str, Any]:
    """A battery a measurement does not have: where the binding plans had it at the end of
    interval ``until`` (the latest binding plan up to then), else its initial state."""
    d = db.scalar(select(DeviceResult).join(Run, Run.id == DeviceResult.run_id).where(
        DeviceResult.participant_id == p.id, DeviceResult.binding.is_(True),
        DeviceResult.interval_start <= until, Run.status == RunStatus.SUCCEEDED,
        DeviceResult.soc_mwh.is_not(None)).order_by(DeviceResult.interval_start.desc())
        .limit(1))
    if d is None:
        return {"soc_mwh": p.soc_initial_mwh, "source": "initial"}
    return {"soc_mwh": d.soc_mwh, "source": "previous_plan"}


def _participant_pg(db: Session, feeder: Feeder, prev: datetime) -> dict[str, float]:
    """The participant generators' set-points in t - 1 (the run that cleared it), for their
    ramp limits; none: no limit in t."""
    r = db.scalar(select(Run).where(Run.feeder_id == feeder.id,
                                    Run.status == RunStatus.SUCCEEDED,
                                    Run.interval_start == prev))
    if r is None:
        return {}
    return {str(d.participant_id): d.p_mw for d in db.scalars(select(DeviceResult).where(
        DeviceResult.run_id == r.id, DeviceResult.interval_start == prev,
        DeviceResult.kind == GEN))}


def _binding_state(db: Session, r: Run) -> dict[int, float]:
    rows = db.scalars(select(BusResult).where(BusResult.run_id == r.id,
                                              BusResult.interval_start == r.interval_start))
    return {row.bus: row.energy_state_pu_h for row in rows}


def _binding_pg(db: Session, r: Run) -> dict[str, float | None]:
    rows = db.scalars(select(GeneratorResult).where(
        GeneratorResult.run_id == r.id, GeneratorResult.interval_start == r.interval_start))
    return {row.generator: row.pg_mw for row in rows}


def resolve(db: Session, feeder: Feeder, participants: list[Participant], t: datetime, T: int,
            as_of: datetime, storage_value_usd_per_mwh: float | None = None
            ) -> dict[str, Any]:
    """Every input of the run that clears t (intervals t .. t+T-1), with its provenance."""
    ts = intervals(t, T)
    load_buses = sorted({int(feeder.net.buses.ids[i]) for i in feeder.net.loads.bus})
    forecasts, bids = [], []
    # A bus's forecasts by participants: those of the enabled flexible loads at that bus now
    # (a disabled one's are not used, nor those a moved one posted for its former bus).
    def at(bus: int) -> list[int]:
        return [p.id for p in participants if p.bus == bus and p.kind == FLEX]

    for k in ts:
        load_p: dict[int, float] = {}
        for bus in load_buses:
            for q in ("load_p_mw", "load_q_mvar"):
                rec = _forecast(db, feeder, bus, q, k, as_of, at(bus))
                forecasts.append(rec)
                if q == "load_p_mw":
                    load_p[bus] = rec["value"]
        for bus in feeder.solar_buses:
            forecasts.append(_forecast(db, feeder, bus, "pv_p_mw", k, as_of, at(bus)))
        bids.extend(_bids(db, participants, k, as_of, load_p))
    prices = [_price(db, feeder, k, as_of) for k in ts]
    out = {
        "intervals": [iso(k) for k in ts],
        "dt_h": DT_H,
        "as_of": iso(as_of),
        "participants": roster(participants),
        "forecasts": forecasts,
        "wholesale_prices": prices,
        "bids": bids,
        "state": _state(db, feeder, participants, t, as_of),
    }
    if any(p.kind == STORE for p in participants):
        value = storage_value_usd_per_mwh
        out["storage_value"] = {
            "usd_per_mwh": float(np.mean([p["price_usd_per_mwh"] for p in prices]))
            if value is None else float(value),
            "source": "mean_wholesale_price" if value is None else "setting"}
    return out


def to_empc(feeder: Feeder, rec: dict[str, Any]) -> tuple[Network, EmpcInputs]:
    """The network (the participants' resources of every kind) and the solver's inputs of a
    run's record."""
    K, KG = bid_steps(rec), bid_steps(rec, GEN)
    parts = rec["participants"]
    net = network_of(feeder, parts, K, KG)
    ts = [_parse(s) for s in rec["intervals"]]
    pos = {t: k for k, t in enumerate(ts)}
    T, nl, ns, nd = len(ts), net.loads.n, net.solar.n, net.demand.n
    load_p, load_q, solar = np.zeros((T, nl)), np.zeros((T, nl)), np.zeros((T, ns))
    nom = net.loads.p_mw
    for f in rec["forecasts"]:
        k, bus, v = pos[_parse(f["interval_start"])], f["bus"], f["value"]
        if f["quantity"] == "pv_p_mw":
            at = feeder.solar_at(bus)
            cap = net.solar.p_max_mw[at]
            w = cap / cap.sum() if cap.sum() > 0 else np.full(at.size, 1 / at.size)
            solar[k, at] = v * w
        else:
            at = feeder.loads_at(bus)
            w = nom[at] / nom[at].sum() if nom[at].sum() > 0 else np.full(at.size, 1 / at.size)
            (load_p if f["quantity"] == "load_p_mw" else load_q)[k, at] = v * w
    price = np.array([p["price_usd_per_mwh"] for p in rec["wholesale_prices"]], float)
    col = {p["participant_id"]: j for j, p in enumerate(of_kind(parts, FLEX))}
    bid = {n: np.zeros((T, nd)) for n in ("a", "b", "c", "cap")}
    seg_mw, seg_price = np.zeros((T, nd, K)), np.zeros((T, nd, K))
    for b in rec["bids"]:
        if kind_of(b) != FLEX:
            continue
        k, j = pos[_parse(b["interval_start"])], col[b["participant_id"]]
        if b.get("segments"):  # steps only: the quadratic part offers nothing
            for i, x in enumerate(b["offered_segments"]):
                seg_mw[k, j, i], seg_price[k, j, i] = x["mw"], x["usd_per_mwh"]
            continue
        bid["a"][k, j] = b["a_usd_per_mw2h"]
        bid["b"][k, j] = b["b_usd_per_mwh"]
        bid["c"][k, j] = b["c_usd_per_h"]
        bid["cap"][k, j] = b["offered_mw"]
    st = rec["state"]
    x0 = np.array([st["energy_state_pu_h"][str(int(b))] for b in net.buses.ids], float)
    gens = of_kind(parts, GEN)
    pg = np.array([np.nan if st["generator_p_mw"].get(g) is None else st["generator_p_mw"][g]
                   for g in net.gens.ids], float)
    for i, p in zip(net.gens.bidding, gens, strict=True):  # the participants' generators
        last = st.get("participant_p_mw", {}).get(str(p["participant_id"]))
        pg[i] = np.nan if last is None else last
    inp = EmpcInputs(dt_h=rec["dt_h"], load_p_mw=load_p, load_q_mvar=load_q,
                     solar_p_mw=solar, price_usd_per_mwh=price, bid_a=bid["a"],
                     bid_b=bid["b"], bid_c=bid["c"], x0_pu_h=x0, pg_prev_mw=pg,
                     vg_max_mw=bid["cap"], seg_mw=seg_mw if K else None,
                     seg_price_usd_per_mwh=seg_price if K else None,
                     gen_offers=_generator_offers(rec, gens, pos, KG) if gens else None,
                     storage=_storage_inputs(rec, pos) if of_kind(parts, STORE) else None)
    return net, inp


def _generator_offers(rec: dict[str, Any], gens: list[dict[str, Any]],
                      pos: dict[datetime, int], KG: int) -> GeneratorOffers:
    T, m = len(pos), len(gens)
    col = {p["participant_id"]: j for j, p in enumerate(gens)}
    on = np.zeros((T, m), bool)
    f = {n: np.zeros((T, m)) for n in ("a", "b", "c", "p_min", "p_max")}
    seg_mw, seg_price = np.zeros((T, m, KG)), np.zeros((T, m, KG))
    for b in rec["bids"]:
        if kind_of(b) != GEN or b["source"] == "none":
            continue
        k, j = pos[_parse(b["interval_start"])], col[b["participant_id"]]
        on[k, j] = True
        f["p_min"][k, j] = gens[j]["ratings"]["p_min_mw"]
        f["p_max"][k, j] = b["offered_mw"]
        if b.get("segments"):
            for i, x in enumerate(b["offered_segments"]):
                seg_mw[k, j, i], seg_price[k, j, i] = x["mw"], x["usd_per_mwh"]
            continue
        f["a"][k, j], f["b"][k, j] = b["a_usd_per_mw2h"], b["b_usd_per_mwh"]
        f["c"][k, j] = b["c_usd_per_h"]
    steps = {"seg_mw": seg_mw, "seg_price_usd_per_mwh": seg_price} if KG else {}
    return GeneratorOffers(on=on, a_usd_per_mw2h=f["a"], b_usd_per_mwh=f["b"],
                           c_usd_per_h=f["c"], p_min_mw=f["p_min"], p_max_mw=f["p_max"],
                           **steps)


def _storage_inputs(rec: dict[str, Any], pos: dict[datetime, int]) -> StorageInputs:
    """The batteries' measured states, wear, targets and availability (a battery without a
    bid in an interval is idle there); what is left at the end is worth the record's value,
    its targets floors besides (what is above a target keeps its value)."""
    stores = of_kind(rec["participants"], STORE)
    T, n = len(pos), len(stores)
    col = {p["participant_id"]: j for j, p in enumerate(stores)}
    wear, target = np.zeros((T, n)), np.full((T, n), np.nan)
    available = np.zeros((T, n), bool)
    for b in rec["bids"]:
        if kind_of(b) != STORE or b["source"] == "none":
            continue
        k, j = pos[_parse(b["interval_start"])], col[b["participant_id"]]
        available[k, j] = True
        wear[k, j] = b["b_usd_per_mwh"]
        if b.get("soc_target_mwh") is not None:
            target[k, j] = b["soc_target_mwh"]
    state = rec["state"]["storage"]
    value = rec["storage_value"]["usd_per_mwh"]
    return StorageInputs(
        soc0_mwh=np.array([state[str(p["participant_id"])]["soc_mwh"] for p in stores], float),
        wear_usd_per_mwh=wear, soc_target_mwh=target, available=available,
        value_usd_per_mwh=np.full(n, value))
