"""The inputs of a run, from the database, and back to the solver's ``EmpcInputs``.

``resolve`` decides every number a run uses and where it came from (docs/market.md):
- load (P, Q) and PV per bus and interval: the operator's latest posted value; else the
  participant's own for its bus; else the shipped profile; else the last value posted for an
  earlier interval (persistence); else the case's nominal value;
- the wholesale price: posted; else the shipped profile; else persistence; else the case's;
- each participant's bid: the one for the interval active when the run started; else its
  standing bid then; else no offer.
  It may give up at most min(p_flex_mw, its share of the bus's forecast load), the share in
  proportion to the offers of the participants at that bus;
- the measured state at the start of t: the latest measurement carried forward through the
  binding plans of the runs since; without one, the last run's plan; else zero.
The record is plain JSON, stored with the run, so ``to_empc`` (a rerun) rebuilds exactly the
same problem.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import or_, select
from sqlalchemy.orm import Session

from app.clock import DT_H, INTERVAL, intervals, iso
from app.enums import RunStatus
from app.feeder import Feeder
from app.market.bids import MAX_STEPS, bid_for, steps_of, taken
from app.models import (
    BusResult,
    Forecast,
    GeneratorResult,
    Measurement,
    Participant,
    Run,
    WholesalePrice,
)
from solver.inputs import EmpcInputs
from solver.network import Network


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
        if b is None:
            rec |= {"bid_id": None, "source": "none", "a_usd_per_mw2h": 0.0,
                    "b_usd_per_mwh": 0.0, "c_usd_per_h": 0.0, "p_flex_mw": 0.0,
                    "segments": None}
        else:
            steps = steps_of(b)
            rec |= {"bid_id": b.id, "source": "standing" if b.interval_start is None
                    else "interval", "a_usd_per_mw2h": b.a_usd_per_mw2h,
                    "b_usd_per_mwh": b.b_usd_per_mwh, "c_usd_per_h": b.c_usd_per_h,
                    "p_flex_mw": b.p_flex_mw if steps is None else sum(x.mw for x in steps),
                    "segments": None if steps is None else [
                        {"mw": x.mw, "usd_per_mwh": x.usd_per_mwh} for x in steps]}
        recs.append(rec)
    # Participants at one bus share its forecast load in proportion to their offers.
    for bus in {r["bus"] for r in recs}:
        at = [r for r in recs if r["bus"] == bus]
        total = sum(r["p_flex_mw"] for r in at)
        load = max(bus_load_mw.get(bus, 0.0), 0.0)
        for r in at:
            share = load * r["p_flex_mw"] / total if total > 0 else 0.0
            r["offered_mw"] = min(r["p_flex_mw"], share)
            if r["segments"] is not None:  # the cheapest steps, as far as the offer goes
                r["offered_segments"] = offered_steps(r["segments"], r["offered_mw"])
    return recs


def offered_steps(steps: list[dict[str, float]], offered_mw: float) -> list[dict[str, float]]:
    """A step bid's steps cut to ``offered_mw`` (its share of the bus's load), cheapest
    first: what the solver may clear of each."""
    cut = taken([float(x["mw"]) for x in steps], float(offered_mw))
    return [{"mw": mw, "usd_per_mwh": float(x["usd_per_mwh"])}
            for mw, x in zip(cut, steps, strict=True)]


def bid_steps(rec: dict[str, Any]) -> int:
    """K, the steps per participant the run's solver has: ``MAX_STEPS`` if any bid of the
    record is a step bid, else 0 (the paper's model)."""
    return MAX_STEPS if any(b.get("segments") for b in rec["bids"]) else 0


def _state(db: Session, feeder: Feeder, t: datetime, as_of: datetime) -> dict[str, Any]:
    """The bus energy state at the start of t and the last applied generator set-points."""
    buses, gens = feeder.bus_ids, list(feeder.net.gens.ids)
    prev = t - INTERVAL
    m = db.scalar(select(Measurement).where(
        Measurement.feeder_id == feeder.id, Measurement.interval_start <= prev,
        Measurement.created_at <= as_of,
    ).order_by(Measurement.interval_start.desc(), Measurement.id.desc()).limit(1))
    runs_q = select(Run).where(Run.feeder_id == feeder.id, Run.status == RunStatus.SUCCEEDED,
                               Run.interval_start <= prev)
    if m is not None:
        x = {b: float(m.energy_state_pu_h[str(b)]) for b in buses}
        pg: dict[str, float | None] = {g: float(m.generator_p_mw[g]) for g in gens}
        known, source = m.interval_start, "measured"
        carried = []
        for r in db.scalars(runs_q.where(Run.interval_start > m.interval_start)
                            .order_by(Run.interval_start)):
            x0 = {int(k): v for k, v in r.inputs["state"]["energy_state_pu_h"].items()}
            x1 = _binding_state(db, r)
            for b in buses:
                x[b] += x1[b] - x0[b]
            pg = _binding_pg(db, r)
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
                    "generator_p_mw": {g: None for g in gens}}
        x, pg, known = _binding_state(db, r), _binding_pg(db, r), r.interval_start
        rec = {"source": "previous_plan", "measurement_id": None,
               "carried_through_run_ids": [r.id]}
    if known < prev:  # no set-point of t - 1 is known: no ramp limit on the first interval
        pg = {g: None for g in gens}
    return rec | {"energy_state_pu_h": {str(b): x[b] for b in buses}, "generator_p_mw": pg}


def _binding_state(db: Session, r: Run) -> dict[int, float]:
    rows = db.scalars(select(BusResult).where(BusResult.run_id == r.id,
                                              BusResult.interval_start == r.interval_start))
    return {row.bus: row.energy_state_pu_h for row in rows}


def _binding_pg(db: Session, r: Run) -> dict[str, float | None]:
    rows = db.scalars(select(GeneratorResult).where(
        GeneratorResult.run_id == r.id, GeneratorResult.interval_start == r.interval_start))
    return {row.generator: row.pg_mw for row in rows}


def resolve(db: Session, feeder: Feeder, participants: list[Participant], t: datetime, T: int,
            as_of: datetime) -> dict[str, Any]:
    """Every input of the run that clears t (intervals t .. t+T-1), with its provenance."""
    ts = intervals(t, T)
    load_buses = sorted({int(feeder.net.buses.ids[i]) for i in feeder.net.loads.bus})
    forecasts, bids = [], []
    # A bus's forecasts by participants: those of the enabled participants at that bus now
    # (a disabled one's are not used, nor those a moved one posted for its former bus).
    def at(bus: int) -> list[int]:
        return [p.id for p in participants if p.bus == bus]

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
    return {
        "intervals": [iso(k) for k in ts],
        "dt_h": DT_H,
        "as_of": iso(as_of),
        "participants": [{"participant_id": p.id, "bus": p.bus, "name": p.name}
                         for p in participants],
        "forecasts": forecasts,
        "wholesale_prices": [_price(db, feeder, k, as_of) for k in ts],
        "bids": bids,
        "state": _state(db, feeder, t, as_of),
    }


def to_empc(feeder: Feeder, rec: dict[str, Any]) -> tuple[Network, EmpcInputs]:
    """The network (one controllable-demand resource per participant) and the solver's
    inputs of a run's record."""
    K = bid_steps(rec)
    net = feeder.with_participants([p["bus"] for p in rec["participants"]], steps=K)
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
    col = {p["participant_id"]: j for j, p in enumerate(rec["participants"])}
    bid = {n: np.zeros((T, nd)) for n in ("a", "b", "c", "cap")}
    seg_mw, seg_price = np.zeros((T, nd, K)), np.zeros((T, nd, K))
    for b in rec["bids"]:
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
    pg = np.array([np.nan if st["generator_p_mw"].get(g) is None else st["generator_p_mw"][g]
                   for g in net.gens.ids], float)
    inp = EmpcInputs(dt_h=rec["dt_h"], load_p_mw=load_p, load_q_mvar=load_q,
                     solar_p_mw=solar, price_usd_per_mwh=price, bid_a=bid["a"],
                     bid_b=bid["b"], bid_c=bid["c"], x0_pu_h=x0, pg_prev_mw=pg,
                     vg_max_mw=bid["cap"], seg_mw=seg_mw if K else None,
                     seg_price_usd_per_mwh=seg_price if K else None)
    return net, inp
