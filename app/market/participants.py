"""Participants: register (a flexible load at a bus with load; a generator or a battery, with
its ratings, at any bus but the substation's), read, edit, disable and enable; rotate
credentials (a participant's by the operator, or any client's own)."""

from __future__ import annotations

import secrets
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.auth import (
    PARTICIPANT,
    Principal,
    create_client,
    revoke_tokens,
    rotate_secret,
    secret_matches,
)
from app.enums import BaselineMethod, ParticipantKind
from app.feeder import Feeder
from app.market.audit import audit
from app.market.bounds import RATINGS, Bounds, check_ratings
from app.market.errors import Forbidden, Invalid, NotFound
from app.models import Client, Participant


def register(db: Session, feeder: Feeder, actor: Principal, name: str, bus: int, kind: str,
             now: datetime, bounds: Bounds | None = None,
             ratings: dict[str, float | None] | None = None
             ) -> tuple[Participant, Client, str]:
    """A new participant with its client credentials; returns the secret (shown once).
    ``ratings``: a generator's or a battery's (``app.market.bounds.RATINGS``), checked
    against ``bounds`` (required for those kinds) and stored with their defaults."""
    kinds = [k.value for k in ParticipantKind]
    if kind not in kinds:
        raise Invalid(f"kind must be one of {', '.join(kinds)}", "/kind")
    check_bus(feeder, bus, kind)
    given = {k: v for k, v in (ratings or {}).items() if v is not None}
    if given and bounds is None:
        raise ValueError("ratings are checked against the market's bounds")
    r = check_ratings(bounds, feeder, kind, given) if bounds is not None else {}
    p = Participant(feeder_id=feeder.id, name=name, bus=bus, kind=kind, enabled=True,
                    created_at=now, **r)
    db.add(p)
    db.flush()
    client, secret = create_client(db, f"participant-{p.id}-{secrets.token_hex(4)}",
                                   PARTICIPANT, now, participant_id=p.id)
    audit(db, actor, "participant.register", f"participant/{p.id}", now,
          {"name": name, "bus": bus, "kind": kind, "client_id": client.client_id} | r)
    return p, client, secret


def ratings(p: Participant) -> dict[str, float | None]:
    """A participant's ratings of its kind (none for a flexible load)."""
    return {n: getattr(p, n) for n in RATINGS.get(p.kind, ())}


def check_bus(feeder: Feeder, bus: int, kind: str = ParticipantKind.FLEXIBLE_LOAD) -> None:
    """A flexible load's bus is one of the feeder's with load; a generator's or a battery's
    any of its buses but the substation's (Invalid at /bus otherwise)."""
    if bus not in feeder.bus_ids:
        raise Invalid(f"bus {bus} is not a bus of feeder {feeder.id}", "/bus")
    if kind != ParticipantKind.FLEXIBLE_LOAD:
        if bus in feeder.substation_buses:
            raise Invalid(f"bus {bus} is the substation's: a {kind} sits at any other bus",
                          "/bus")
        return
    if bus not in feeder.load_buses:
        raise Invalid(f"bus {bus} has no load to offer as flexible demand (buses with load: "
                      f"{', '.join(map(str, feeder.load_buses))})", "/bus")


def get(db: Session, feeder: Feeder, who: Principal, participant_id: int) -> Participant:
    """A participant sees only itself (another's id is 404, as if it did not exist)."""
    p = db.get(Participant, participant_id)
    if p is None or p.feeder_id != feeder.id or (
        not who.is_operator and who.participant_id != participant_id
    ):
        raise NotFound(f"no participant {participant_id}")
    return p


def client_of(db: Session, participant_id: int) -> Client:
    c = db.scalar(select(Client).where(Client.participant_id == participant_id))
    if c is None:
        raise NotFound(f"participant {participant_id} has no credentials")
    return c


def listing(db: Session, feeder: Feeder, who: Principal, after: int, limit: int,
            enabled: bool | None = None) -> list[Participant]:
    q = select(Participant).where(Participant.feeder_id == feeder.id, Participant.id > after)
    if not who.is_operator:
        q = q.where(Participant.id == who.participant_id)
    if enabled is not None:
        q = q.where(Participant.enabled == enabled)
    return list(db.scalars(q.order_by(Participant.id).limit(limit)))


def edit(db: Session, feeder: Feeder, actor: Principal, participant_id: int, now: datetime,
         name: str | None = None, bus: int | None = None, baseline: str | None = None
         ) -> Participant:
    """Change a participant's name, bus or baseline method (None: left as it is). A run
    takes its participants when it starts, so a new bus counts from the next run that
    starts: a run under way, and the results and settlements of earlier runs, keep the old
    one. A baseline method is a flexible load's (``BaselineMethod``). Audited when something
    changed (each field from and to)."""
    p = get(db, feeder, actor, participant_id)
    if bus is not None:
        check_bus(feeder, bus, p.kind)
    if baseline is not None:
        methods = [m.value for m in BaselineMethod]
        if baseline not in methods:
            raise Invalid(f"baseline must be one of {', '.join(methods)}", "/baseline")
        if p.kind != ParticipantKind.FLEXIBLE_LOAD:
            raise Invalid(f"baseline: a {p.kind} delivers what its meter exports; only a "
                          "flexible load has a baseline", "/baseline")
    changes = {k: {"from": getattr(p, k), "to": v}
               for k, v in (("name", name), ("bus", bus), ("baseline", baseline))
               if v is not None and v != getattr(p, k)}
    for k, change in changes.items():
        setattr(p, k, change["to"])
    if changes:
        audit(db, actor, "participant.edit", f"participant/{p.id}", now, changes)
    return p


def disable(db: Session, feeder: Feeder, actor: Principal, participant_id: int, now: datetime,
            reason: str | None = None) -> Participant:
    """Out of the market from the next run on; every token of its client is revoked."""
    p = get(db, feeder, actor, participant_id)
    if p.enabled:
        p.enabled, p.disabled_at = False, now
        c = client_of(db, p.id)
        c.enabled = False
        revoke_tokens(db, c.id)
        audit(db, actor, "participant.disable", f"participant/{p.id}", now, {"reason": reason})
    return p


def enable(db: Session, feeder: Feeder, actor: Principal, participant_id: int, now: datetime,
           reason: str | None = None) -> Participant:
    """Back in the market from the next run on (enabling an enabled one changes nothing):
    its client may request tokens again with the secret it had (the tokens revoked when it
    was disabled stay revoked)."""
    p = get(db, feeder, actor, participant_id)
    if not p.enabled:
        p.enabled, p.disabled_at = True, None
        client_of(db, p.id).enabled = True
        audit(db, actor, "participant.enable", f"participant/{p.id}", now, {"reason": reason})
    return p


def rotate(db: Session, feeder: Feeder, actor: Principal, participant_id: int,
           now: datetime) -> tuple[Participant, Client, str]:
    p = get(db, feeder, actor, participant_id)
    c = client_of(db, p.id)
    secret = rotate_secret(db, c, now)
    audit(db, actor, "participant.rotate_secret", f"participant/{p.id}", now, None)
    return p, c, secret


def rotate_own(db: Session, who: Principal, current_secret: str, now: datetime,
               new_secret: str | None = None) -> tuple[Client, str]:
    """The caller's own client secret, replaced (by ``new_secret``, at least
    ``MIN_SECRET_LENGTH`` characters, else a generated one) once it has proved that it
    knows the current one (a stolen token alone cannot take the client over). Every token
    of the client, the caller's own included, is revoked. Returns the client and the new
    secret (shown once)."""
    c = db.get(Client, who.client_pk)
    if c is None:
        raise NotFound(f"no client {who.client_id}")
    if not secret_matches(c, current_secret):
        raise Forbidden("current_secret is not this client's secret", "/current_secret")
    try:
        secret = rotate_secret(db, c, now, new_secret)
    except ValueError as exc:  # too short
        raise Invalid(str(exc), "/new_secret") from None
    subject = (f"client/{c.client_id}" if c.participant_id is None
               else f"participant/{c.participant_id}")
    audit(db, who, "client.rotate_own_secret", subject, now,
          {"client_id": c.client_id, "secret": "chosen" if new_secret else "generated"})
    return c, secret


def active(db: Session, feeder: Feeder) -> list[Participant]:
    """The market's enabled participants of every kind, in a fixed order (by id)."""
    return list(db.scalars(select(Participant).where(
        Participant.feeder_id == feeder.id, Participant.enabled.is_(True)
    ).order_by(Participant.id)))
