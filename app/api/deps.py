"""Dependencies: the market, a database session (one transaction per request), the caller."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.openapi.models import OAuthFlowClientCredentials, OAuthFlows
from fastapi.security import OAuth2
from sqlalchemy.orm import Session

from app.auth import AuthError, Principal, authenticate
from app.market.errors import Forbidden, MarketError
from app.runtime import Market
from app.sessions import CSRF_HEADER, SAFE_METHODS, SESSION_COOKIE, csrf_ok

oauth2 = OAuth2(
    flows=OAuthFlows(clientCredentials=OAuthFlowClientCredentials(
        tokenUrl="/v1/auth/token",
        scopes={"operator": "run the market", "participant": "bid and read one's own"})),
    scheme_name="client_credentials", auto_error=False,
    description="OAuth2 client credentials (as OpenADR 3): POST /v1/auth/token",
)


class TooManyRequests(MarketError):
    status, title = 429, "Too many requests"


async def get_market(request: Request) -> Market:  # async: no worker thread for it
    return request.app.state.market


MarketDep = Annotated[Market, Depends(get_market)]


def get_db(market: MarketDep) -> Iterator[Session]:
    with market.factory() as db, db.begin():
        yield db


# scope="function": the transaction commits before the response is sent, so a client that
# got 201 finds its data (the default scope would commit after the response).
DbDep = Annotated[Session, Depends(get_db, scope="function")]


def lookup_principal(market: Market, token: str) -> Principal:
    """The principal of a token, from the database (AuthError if it is not valid)."""
    with market.factory() as db:
        return authenticate(db, token)


def cached_principal(market: Market, token: str) -> Principal:
    """The principal of a token seen in the last seconds, else looked up and remembered
    (AuthError if it is not valid)."""
    who = market.principals.get(token)
    if who is None:
        who = lookup_principal(market, token)
        market.principals.put(token, who)
    return who


def caller_token(request: Request, authorization: str | None) -> str:
    """The caller's access token: the bearer token, else the pages' session cookie (then a
    state-changing request must carry the session's CSRF token, ``app.sessions``)."""
    if not authorization:
        session = request.cookies.get(SESSION_COOKIE)
        if not session:
            raise AuthError("invalid_request", "send Authorization: Bearer <access_token>")
        if request.method not in SAFE_METHODS and not csrf_ok(
                session, request.headers.get(CSRF_HEADER)):
            raise Forbidden(f"a request signed in by the session cookie needs the session's "
                            f"{CSRF_HEADER} header", None,
                            errors=[{"header": CSRF_HEADER, "detail": "missing or wrong"}])
        return session
    scheme, _, token = authorization.partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token:
        raise AuthError("invalid_request", "the Authorization header must be Bearer <token>")
    return token


async def get_principal(request: Request, market: MarketDep,
                        authorization: Annotated[str | None, Depends(oauth2)]) -> Principal:
    """The caller (async: a token seen in the last seconds costs no thread and no query)."""
    token = caller_token(request, authorization)
    request.state.token = token  # the event stream checks it again while it lasts
    who = market.principals.get(token)  # a hit costs no thread
    if who is None:
        who = await run_in_threadpool(cached_principal, market, token)
    wait = market.limiter.check(who.client_id)
    if wait is not None:
        raise TooManyRequests(f"more than {market.settings.rate_limit_per_minute} requests a "
                              f"minute; retry in {wait:.0f} s", None,
                              retry_after_seconds=round(wait, 1))
    return who


PrincipalDep = Annotated[Principal, Depends(get_principal)]


def get_operator(who: PrincipalDep) -> Principal:
    if not who.is_operator:
        raise Forbidden("this needs the operator scope")
    return who


OperatorDep = Annotated[Principal, Depends(get_operator)]
