"""Participants: register (at a bus with load), read, disable, rotate credentials."""

from __future__ import annotations

import secrets
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.auth import PARTICIPANT, Principal, create_client, revoke_tokens, rotate_secret
from app.feeder import Feeder
from app.market.audit import audit
from app.market.errors import Invalid, NotFound
from app.models import Client, Participant

KINDS = ("flexible_load",)


def register(db: Session, feeder: Feeder, actor: Principal, name: str, bus: int, kind: str,
             now: datetime) -> tuple[Participant, Client, str]:
    """A new participant with its client credentials; returns the secret (shown once)."""
    if bus not in feeder.bus_ids:
        raise Invalid(f"bus {bus} is not a bus of feeder {feeder.id}", "/bus")
    if bus not in feeder.load_buses:
        raise Invalid(f"bus {bus} has no load to offer as flexible demand (buses with load: "
                      f"{', '.join(map(str, feeder.load_buses))})", "/bus")
    if kind not in KINDS:
        raise Invalid(f"kind must be one of {', '.join(KINDS)}", "/kind")
    p = Participant(feeder_id=feeder.id, name=name, bus=bus, kind=kind, enabled=True,
                    created_at=now)
    db.add(p)
    db.flush()
    client, secret = create_client(db, f"participant-{p.id}-{secrets.token_hex(4)}",
                                   PARTICIPANT, now, participant_id=p.id)
    audit(db, actor, "participant.register", f"participant/{p.id}", now,
          {"name": name, "bus": bus, "client_id": client.client_id})
    return p, client, secret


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


def rotate(db: Session, feeder: Feeder, actor: Principal, participant_id: int,
           now: datetime) -> tuple[Participant, Client, str]:
    p = get(db, feeder, actor, participant_id)
    c = client_of(db, p.id)
    secret = rotate_secret(db, c, now)
    audit(db, actor, "participant.rotate_secret", f"participant/{p.id}", now, None)
    return p, c, secret


def active(db: Session, feeder: Feeder) -> list[Participant]:
    """The market's controllable demand, in a fixed order (by id)."""
    return list(db.scalars(select(Participant).where(
        Participant.feeder_id == feeder.id, Participant.enabled.is_(True)
    ).order_by(Participant.id)))
