"""Signing in to the pages: client credentials exchanged for a session cookie.

The session is an ordinary access token (``app.auth``: stored as its digest, expiring on
the wall clock, revoked with its client's secret) carried in the ``dempc_session`` cookie:
HttpOnly (no script reads it), SameSite=Strict (no other site's page sends it), Secure when
served over TLS. Because a browser sends the cookie by itself, every state-changing request
made with it must also carry the session's CSRF token (the synchronizer-token pattern): in
the ``X-CSRF-Token`` header for the API, in a ``csrf_token`` form field for the pages' forms.
That token is a digest of the session's secret token, so only a page of the session can
know it. The login form, posted before there is a session, is protected the same way by a
random token held in a cookie of its own (double submit).
"""

from __future__ import annotations

import hmac
import secrets

from sqlalchemy import update
from sqlalchemy.orm import Session

from app.auth import Principal, digest, issue_token
from app.models import Token

SESSION_COOKIE = "dempc_session"
LOGIN_CSRF_COOKIE = "dempc_login_csrf"
CSRF_HEADER = "X-CSRF-Token"
CSRF_FIELD = "csrf_token"
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


def csrf_token(session_token: str) -> str:
    """The CSRF token of a session (a digest of its secret token; it reveals nothing)."""
    return digest("csrf:" + session_token)


def csrf_ok(session_token: str, sent: str | None) -> bool:
    return bool(sent) and hmac.compare_digest(csrf_token(session_token), sent or "")


def new_login_csrf() -> str:
    return secrets.token_urlsafe(24)


def sign_in(db: Session, client_id: str, client_secret: str, ttl_s: int) -> tuple[str, str]:
    """Check the credentials (AuthError if wrong); returns (session token, scope). The
    session lasts ``ttl_s`` seconds of wall time (``app.auth.wall_now``), whatever the
    market's clock does."""
    token, _, scope = issue_token(db, client_id, client_secret, ttl_s)
    return token, scope


def sign_out(db: Session, session_token: str) -> None:
    """End the session: its token is revoked (other sessions and tokens keep working)."""
    db.execute(update(Token).where(Token.token_hash == digest(session_token))
               .values(revoked=True))


def landing(who: Principal) -> str:
    """Where a signed-in client's pages are."""
    return "/dashboard" if who.is_operator else "/portal"
