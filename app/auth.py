"""OAuth2 client credentials (RFC 6749 section 4.4, as OpenADR 3 uses them).

Secrets and tokens are 256-bit random strings, shown once and stored as SHA-256 digests:
with that much entropy a fast hash is safe (no dictionary to try), and lookups stay cheap.
Digests are compared in constant time. Tokens are opaque, expire, and are revoked in the
database when a participant is disabled or its secret rotated.

Credentials live on the wall clock, not the market's: a token (or a pages' session) lasts its
ttl of real seconds however fast a replay runs the market (``--speed 60`` moves gates and
runs sixty times faster, not expiry). ``wall_now()`` reads ``wall_clock``, which tests
replace (``monkeypatch.setattr(app.auth, "wall_clock", SetClock(...))``).
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from collections import deque
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from app.clock import Clock, WallClock
from app.models import Client, Participant, Token

OPERATOR, PARTICIPANT = "operator", "participant"
MIN_SECRET_LENGTH = 16  # a secret someone chose (the settings' operator's, a rotation's)

wall_clock: Clock = WallClock()


def wall_now() -> datetime:
    """The time credential lifetimes are counted in (a token's issued_at and expires_at)."""
    return wall_clock.now()


class AuthError(Exception):
    """A failed authentication: ``error`` is the OAuth2 error code."""

    def __init__(self, error: str, detail: str) -> None:
        super().__init__(detail)
        self.error, self.detail = error, detail


@dataclass(frozen=True)
class Principal:
    """Who is calling: a client and its scope (and participant, for a participant)."""

    client_pk: int
    client_id: str
    scope: str
    participant_id: int | None
    expires_at: datetime | None = None  # the token's, on the wall clock

    @property
    def is_operator(self) -> bool:
        return self.scope == OPERATOR


def digest(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def secret_matches(client: Client, secret: str) -> bool:
    return hmac.compare_digest(client.secret_hash, digest(secret))


def new_secret() -> str:
    return secrets.token_urlsafe(32)


def create_client(
    db: Session, client_id: str, scope: str, now: datetime, participant_id: int | None = None,
    secret: str | None = None,
) -> tuple[Client, str]:
    """A new client; returns it and its secret (the only time the secret is seen)."""
    secret = secret or new_secret()
    c = Client(client_id=client_id, secret_hash=digest(secret), scope=scope,
               participant_id=participant_id, enabled=True, created_at=now,
               secret_rotated_at=now)
    db.add(c)
    db.flush()
    return c, secret


def ensure_operator(db: Session, client_id: str, secret: str, now: datetime) -> None:
    """The first operator, from the settings: created, or its secret brought up to date when
    the setting changed since it was last applied (a secret rotated through the API stays
    until DEMPC_OPERATOR_CLIENT_SECRET itself changes). (Processes starting together: the
    one whose insert loses fails with IntegrityError; ``app.runtime.open_market`` tries
    again and finds it.)"""
    c = db.scalar(select(Client).where(Client.client_id == client_id))
    applied = digest(secret)
    if c is None:
        c, _ = create_client(db, client_id, OPERATOR, now, secret=secret)
    elif c.scope != OPERATOR:
        raise ValueError(f"client {client_id!r} exists and is not an operator")
    elif c.settings_secret_hash != applied and not secret_matches(c, secret):
        c.secret_hash, c.secret_rotated_at = applied, now
        revoke_tokens(db, c.id)
    c.settings_secret_hash = applied


def issue_token(db: Session, client_id: str, secret: str, ttl_s: int) -> tuple[str, int, str]:
    """Check the credentials; returns (access token, expires_in seconds, scope). The token
    lasts ``ttl_s`` seconds of wall time."""
    c = db.scalar(select(Client).where(Client.client_id == client_id))
    # Compare against a digest even for an unknown client, so timing tells nothing.
    known = c.secret_hash if c is not None else digest("")
    if not hmac.compare_digest(known, digest(secret)) or c is None:
        raise AuthError("invalid_client", "unknown client_id or wrong client_secret")
    if not c.enabled or not _participant_enabled(db, c):
        raise AuthError("invalid_client", "this client is disabled")
    token, now = secrets.token_urlsafe(32), wall_now()
    db.add(Token(token_hash=digest(token), client_pk=c.id, scope=c.scope, issued_at=now,
                 expires_at=now + timedelta(seconds=ttl_s), revoked=False))
    return token, ttl_s, c.scope


def _participant_enabled(db: Session, c: Client) -> bool:
    if c.participant_id is None:
        return True
    p = db.get(Participant, c.participant_id)
    return p is not None and p.enabled


def authenticate(db: Session, token: str) -> Principal:
    """The principal of a bearer token, or AuthError(invalid_token). One query: the token,
    its client and the client's participant (every request makes it). Expiry is checked on
    the wall clock."""
    row = db.execute(
        select(Token.revoked, Token.expires_at, Client.id, Client.client_id, Client.scope,
               Client.participant_id, Client.enabled, Participant.enabled.label("p_enabled"))
        .join(Client, Client.id == Token.client_pk)
        .outerjoin(Participant, Participant.id == Client.participant_id)
        .where(Token.token_hash == digest(token))).first()
    if row is None or row.revoked:
        raise AuthError("invalid_token", "the access token is not valid")
    if row.expires_at <= wall_now():
        raise AuthError("invalid_token", "the access token has expired")
    if not row.enabled or (row.participant_id is not None and not row.p_enabled):
        raise AuthError("invalid_token", "the client of this token is disabled")
    return Principal(row.id, row.client_id, row.scope, row.participant_id, row.expires_at)


def revoke_tokens(db: Session, client_pk: int) -> None:
    db.execute(update(Token).where(Token.client_pk == client_pk).values(revoked=True))


def rotate_secret(db: Session, client: Client, now: datetime, secret: str | None = None) -> str:
    """A new secret (generated, unless ``secret`` is given: at least ``MIN_SECRET_LENGTH``
    characters, else ValueError); the old one and every token issued with it stop working."""
    if secret is not None and len(secret) < MIN_SECRET_LENGTH:
        raise ValueError(f"a client secret has at least {MIN_SECRET_LENGTH} characters")
    secret = secret or new_secret()
    client.secret_hash, client.secret_rotated_at = digest(secret), now
    revoke_tokens(db, client.id)
    return secret


class PrincipalCache:
    """Tokens recently authenticated in this process, for ``ttl_s`` seconds (never past the
    token's own expiry), so that a burst of requests does not look each one up. The
    routes that revoke tokens clear it; another process sees a revocation within
    ``ttl_s``."""

    def __init__(self, ttl_s: float = 5.0, size: int = 20000) -> None:
        self.ttl_s, self.size = ttl_s, size
        self._items: dict[str, tuple[float, Principal]] = {}
        self._lock = threading.Lock()

    def get(self, token: str) -> Principal | None:
        """The cached principal (None: look it up). Expiry is on the wall clock."""
        key = digest(token)
        with self._lock:
            hit = self._items.get(key)
        if hit is None:
            return None
        until, who = hit
        if time.monotonic() > until or (who.expires_at is not None
                                        and who.expires_at <= wall_now()):
            with self._lock:
                self._items.pop(key, None)
            return None
        return who

    def put(self, token: str, who: Principal) -> None:
        with self._lock:
            if len(self._items) >= self.size:
                self._items.clear()
            self._items[digest(token)] = (time.monotonic() + self.ttl_s, who)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()


class RateLimiter:
    """A sliding one-minute window of requests per client, in this process."""

    def __init__(self, per_minute: int) -> None:
        self.per_minute = per_minute
        self._hits: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def check(self, key: str) -> float | None:
        """None if allowed (and counted), else the seconds until the next is."""
        if self.per_minute <= 0:
            return None
        now = time.monotonic()
        with self._lock:
            q = self._hits.setdefault(key, deque())
            while q and q[0] <= now - 60.0:
                q.popleft()
            if len(q) >= self.per_minute:
                return max(q[0] + 60.0 - now, 0.001)
            q.append(now)
            return None
