"""The OAuth2 token endpoint (client credentials, as OpenADR 3)."""

from __future__ import annotations

import base64
import binascii
from typing import Annotated

from fastapi import APIRouter, Form, Header, Request
from fastapi.responses import JSONResponse

from app.api.common import errors
from app.api.deps import MarketDep
from app.api.problems import problem, unauthorized
from app.api.schemas import TokenOut, TokenRequest
from app.auth import AuthError, issue_token
from app.db import transaction

router = APIRouter(tags=["auth"])


@router.post(
    "/auth/token", response_model=TokenOut, operation_id="issue_token",
    summary="Exchange client credentials for a token",
    description="`grant_type=client_credentials` with `client_id` and `client_secret` as "
    "form fields (or HTTP Basic). The token is sent as `Authorization: Bearer ...` and "
    "expires after `expires_in` seconds.",
    responses=errors(400, 401, 413, 422, 429),
)
def token(
    request: Request,
    market: MarketDep,
    form: Annotated[TokenRequest, Form()],
    authorization: Annotated[str | None, Header(include_in_schema=False)] = None,
) -> JSONResponse:
    grant_type, client_id, client_secret = form.grant_type, form.client_id, form.client_secret
    if grant_type != "client_credentials":
        return problem(400, "Bad request", f"unsupported grant_type {grant_type!r}; use "
                       "client_credentials", "unsupported-grant-type",
                       error="unsupported_grant_type")
    if authorization and authorization.lower().startswith("basic ") and not client_id:
        try:
            raw = base64.b64decode(authorization[6:].strip(), validate=True).decode()
            client_id, _, client_secret = raw.partition(":")
        except (binascii.Error, UnicodeDecodeError):
            return unauthorized("invalid_client", "malformed HTTP Basic credentials")
    if not client_id or not client_secret:
        return problem(400, "Bad request", "client_id and client_secret are required",
                       "invalid-request", error="invalid_request",
                       errors=[{"pointer": "/client_id" if not client_id else "/client_secret",
                                "detail": "required"}])
    # Keyed on the caller's address, so no one can use up another client's token requests.
    wait = market.limiter.check("token:" + (request.client.host if request.client else ""))
    if wait is not None:
        return problem(429, "Too many requests", "too many token requests; retry later",
                       headers={"Retry-After": str(int(wait) + 1)})
    if "\x00" in client_id:  # no client's id has one, and PostgreSQL text cannot hold it:
        # the lookup would fail there (a 500), not find nothing.
        return unauthorized("invalid_client", "unknown client_id or wrong client_secret")
    try:
        with transaction(market.factory) as db:
            access, ttl, scope = issue_token(db, client_id, client_secret, market.clock.now(),
                                             market.settings.token_ttl_seconds)
    except AuthError as exc:
        return unauthorized(exc.error, exc.detail)
    return JSONResponse(TokenOut(access_token=access, expires_in=ttl, scope=scope).model_dump(),
                        headers={"Cache-Control": "no-store"})
