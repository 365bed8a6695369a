"""The pages: sign in and out, the operator's dashboard, the participant's portal.

Handlers only translate HTTP: credentials go to ``app.sessions``, and the pages'
scripts read and write through the same ``/v1`` API as every other client (signed in by
the session cookie, with the CSRF header on what they post). Pages are HTML with no
inline script (the Content-Security-Policy forbids it), so what a script needs to know
(the feeder, the participant, the CSRF token) is in ``data-`` attributes and a meta tag.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any
from urllib.parse import quote

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import RedirectResponse, Response
from fastapi.templating import Jinja2Templates

from app.api.deps import cached_principal
from app.auth import AuthError, Principal
from app.db import transaction
from app.models import Participant
from app.runtime import Market
from app.sessions import (
    CSRF_FIELD,
    LOGIN_CSRF_COOKIE,
    SESSION_COOKIE,
    csrf_ok,
    csrf_token,
    landing,
    new_login_csrf,
    sign_in,
    sign_out,
)

HERE = Path(__file__).resolve().parent
STATIC = HERE / "static"
templates = Jinja2Templates(directory=HERE / "templates")
router = APIRouter(include_in_schema=False)

SECURITY_HEADERS = {
    # Everything from this origin, nothing inline, nothing from elsewhere, no framing.
    "Content-Security-Policy": "default-src 'self'; script-src 'self'; style-src 'self'; "
    "img-src 'self' data:; connect-src 'self'; object-src 'none'; base-uri 'none'; "
    "form-action 'self'; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "same-origin",
    "Cache-Control": "no-store",
}


def _market(request: Request) -> Market:
    return request.app.state.market


def _page(request: Request, name: str, status: int = 200, **context: Any) -> Response:
    m = _market(request)
    resp = templates.TemplateResponse(request, name, {
        "feeder_id": m.feeder.id, "timezone": str(m.feeder.tz), **context},
        status_code=status)
    resp.headers.update(SECURITY_HEADERS)
    return resp


def _secure(request: Request) -> bool:
    return request.url.scheme == "https"


def _session(request: Request) -> tuple[str, Principal] | None:
    """The session's token and principal, or None (no cookie, or no longer valid)."""
    token = request.cookies.get(SESSION_COOKIE)
    if not token:
        return None
    try:
        return token, cached_principal(_market(request), token)
    except AuthError:
        return None


def _redirect(to: str) -> RedirectResponse:
    r = RedirectResponse(to, status_code=303)
    r.headers.update(SECURITY_HEADERS)
    return r


def _safe_next(target: str | None) -> str | None:
    """A same-site path to go on to after signing in (never another site's address)."""
    if target and target.startswith("/") and not target.startswith("//") and \
            "\\" not in target and target.split("?")[0] in ("/dashboard", "/portal"):
        return target
    return None


def _login_form(request: Request, status: int = 200, error: str | None = None,
                client_id: str = "", notice: str | None = None) -> Response:
    csrf = new_login_csrf()
    resp = _page(request, "login.html", status, csrf=csrf, error=error, client_id=client_id,
                 notice=notice, next=_safe_next(request.query_params.get("next")) or "")
    resp.set_cookie(LOGIN_CSRF_COOKIE, csrf, max_age=3600, path="/login", httponly=True,
                    samesite="strict", secure=_secure(request))
    return resp


@router.get("/")
def home(request: Request) -> Response:
    s = _session(request)
    return _redirect(landing(s[1]) if s else "/login")


@router.get("/login")
def login_page(request: Request) -> Response:
    s = _session(request)
    if s is not None:
        return _redirect(landing(s[1]))
    notice = "You have signed out." if request.query_params.get("signed_out") else None
    return _login_form(request, notice=notice)


@router.post("/login")
async def login(request: Request) -> Response:
    m = _market(request)
    form = await request.form()
    client_id = str(form.get("client_id") or "").strip()
    secret = str(form.get("client_secret") or "")
    cookie = request.cookies.get(LOGIN_CSRF_COOKIE) or ""
    sent = str(form.get(CSRF_FIELD) or "")
    if not cookie or not sent or cookie != sent:
        return _login_form(request, 403, "This sign-in form has expired or did not come "
                           "from this site. Please try again.", client_id)
    if not client_id or not secret:
        return _login_form(request, 422, "Enter your client ID and client secret.", client_id)
    wait = m.limiter.check("token:" + (request.client.host if request.client else ""))
    if wait is not None:
        return _login_form(request, 429, f"Too many sign-in attempts; try again in "
                           f"{int(wait) + 1} s.", client_id)
    if "\x00" in client_id:
        return _login_form(request, 401, "Wrong client ID or client secret.", client_id)

    def check() -> tuple[str, str]:
        with transaction(m.factory) as db:
            return sign_in(db, client_id, secret, m.settings.session_ttl_seconds)

    try:
        token, scope = await run_in_threadpool(check)
    except AuthError as exc:
        text = "This client is disabled." if "disabled" in exc.detail else \
            "Wrong client ID or client secret."
        return _login_form(request, 401, text, client_id)
    to = _safe_next(str(form.get("next") or "")) or (
        "/dashboard" if scope == "operator" else "/portal")
    resp = _redirect(to)
    resp.set_cookie(SESSION_COOKIE, token, max_age=m.settings.session_ttl_seconds, path="/",
                    httponly=True, samesite="strict", secure=_secure(request))
    resp.delete_cookie(LOGIN_CSRF_COOKIE, path="/login")
    return resp


@router.post("/logout")
async def logout(request: Request) -> Response:
    m = _market(request)
    token = request.cookies.get(SESSION_COOKIE)
    form = await request.form()
    if token:
        if not csrf_ok(token, str(form.get(CSRF_FIELD) or "")):
            resp = _page(request, "error.html", 403, title="Not signed out",
                         message="The sign-out form did not come from this session.")
            return resp

        def end() -> None:
            with transaction(m.factory) as db:
                sign_out(db, token)
            m.principals.clear()

        await run_in_threadpool(end)
    resp = _redirect("/login?signed_out=1")
    resp.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="strict",
                       secure=_secure(request))
    return resp


def _signed_in(request: Request, path: str, operator: bool
               ) -> tuple[str, Principal] | Response:
    """The session of this page's kind of client, or where to go instead: the sign-in page
    (no session), or the other kind's own page."""
    s = _session(request)
    if s is None:
        return _redirect("/login?next=" + quote(path))
    if s[1].is_operator != operator:
        return _redirect(landing(s[1]))
    return s


@router.get("/dashboard")
def dashboard(request: Request) -> Response:
    s = _signed_in(request, "/dashboard", operator=True)
    if isinstance(s, Response):
        return s
    token, who = s
    return _page(request, "dashboard.html", csrf=csrf_token(token), who=who,
                 script="dashboard.js")


KIND_LABELS = {"flexible_load": "flexible load", "generator": "generator", "storage": "battery"}
# The ratings a generator's or a battery's page shows (label, unit, column); a flexible load
# has none.
RATINGS = {
    "generator": (("Least output", "MW", "p_min_mw"), ("Most output", "MW", "p_max_mw"),
                  ("Least reactive power", "Mvar", "q_min_mvar"),
                  ("Most reactive power", "Mvar", "q_max_mvar"),
                  ("Ramp limit", "MW/h", "ramp_mw_per_h"), ("Inverter rating", "MVA", "s_max_mva")),
    "storage": (("Capacity", "MWh", "energy_mwh"), ("Least state of charge", "MWh", "soc_min_mwh"),
                ("Most state of charge", "MWh", "soc_max_mwh"),
                ("Most charging", "MW", "charge_mw"), ("Most discharging", "MW", "discharge_mw"),
                ("Charging efficiency", "", "charge_efficiency"),
                ("Discharging efficiency", "", "discharge_efficiency"),
                ("Initial state of charge", "MWh", "soc_initial_mwh"),
                ("Inverter rating", "MVA", "s_max_mva")),
}


def _ratings(p: Participant) -> list[dict[str, Any]]:
    """Its kind's ratings, in the page's order (a null one: none, e.g. no ramp limit)."""
    return [{"label": label, "unit": unit, "field": field, "value": getattr(p, field)}
            for label, unit, field in RATINGS.get(p.kind, ())]


@router.get("/portal")
def portal(request: Request) -> Response:
    s = _signed_in(request, "/portal", operator=False)
    if isinstance(s, Response):
        return s
    token, who = s
    m = _market(request)
    with m.factory() as db:
        p = db.get(Participant, who.participant_id)
        assert p is not None
        ratings = _ratings(p)
        participant = {"id": p.id, "name": p.name, "bus": p.bus, "kind": p.kind,
                       "kind_label": KIND_LABELS.get(p.kind, p.kind), "ratings": ratings,
                       "rating": {r["field"]: r["value"] for r in ratings}}
    return _page(request, "portal.html", csrf=csrf_token(token), who=who,
                 participant=participant, script="portal.js")
