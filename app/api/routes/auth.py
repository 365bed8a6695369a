"""The OAuth2 token endpoint (client credentials, as OpenADR 3), and a client's rotation of
its own secret."""

from __future__ import annotations

import base64
import binascii
from typing import Annotated

from fastapi import APIRouter, Form, Header, Request, Response
from fastapi.responses import JSONResponse

from app.api.common import AUTH_ERRORS, errors
from app.api.deps import DbDep, MarketDep, PrincipalDep
from app.api.problems import problem, unauthorized
from app.api.schemas import ClientSecretOut, SecretRotationIn, TokenOut, TokenRequest
from app.auth import AuthError, issue_token
from app.db import transaction
from app.market import participants as svc

router = APIRouter(tags=["auth"])


@router.post(
    "/auth/token", response_model=TokenOut, operation_id="issue_token",
    summary="Exchange client credentials for a token",
    description="`grant_type=client_credentials` with `client_id` and `client_secret` as "
    "form fields (or HTTP Basic). The token is sent as `Authorization: Bearer ...` and "
    "expires after `expires_in` seconds of wall time (a replay's faster market clock does "
    "not shorten it).",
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
            access, ttl, scope = issue_token(db, client_id, client_secret,
                                             market.settings.token_ttl_seconds)
    except AuthError as exc:
        return unauthorized(exc.error, exc.detail)
    return JSONResponse(TokenOut(access_token=access, expires_in=ttl, scope=scope).model_dump(),
                        headers={"Cache-Control": "no-store"})


@router.post(
    "/auth/secret", response_model=ClientSecretOut, operation_id="rotate_own_secret",
    summary="Rotate the caller's own client secret",
    description="The operator or a participant replaces its own client secret, proving it "
    "knows the current one (`current_secret`; wrong: 403). The new secret is generated "
    "unless `new_secret` is given, and shown only in this answer. The old secret stops "
    "working at once, and every token of the client is revoked, this request's own and "
    "the pages' sessions included: request a new token with the new secret. The operator "
    "named by `DEMPC_OPERATOR_CLIENT_ID` gets `DEMPC_OPERATOR_CLIENT_SECRET` back at the "
    "service's next start: set that to the new secret (choose it with `new_secret`). The "
    "rotation goes to the audit log (never the secret).",
    responses=errors(*AUTH_ERRORS, 413),
)
def rotate_own_secret(body: SecretRotationIn, response: Response, db: DbDep, market: MarketDep,
                      who: PrincipalDep) -> ClientSecretOut:
    client, secret = svc.rotate_own(db, who, body.current_secret, market.clock.now(),
                                    body.new_secret)
    market.principals.clear()  # its tokens: refused from now on in this process
    response.headers["Cache-Control"] = "no-store"
    return ClientSecretOut(client_id=client.client_id, scope=client.scope,
                           client_secret=secret)
