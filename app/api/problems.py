"""RFC 9457 problem details (``application/problem+json``) for every error the API returns.

Each problem has ``type``, ``title``, ``status``, ``detail``; a request that failed
validation adds ``errors``: one ``{pointer, detail}`` per fault, the pointer a JSON pointer
into the body (``/bids/2/p_flex_mw``), or ``{parameter}`` / ``{header}`` for query and
header values."""

from __future__ import annotations

import logging
import math
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.auth import AuthError
from app.market.errors import MarketError

log = logging.getLogger("dempc.api")
PROBLEM = "application/problem+json"
UNION_TAGS = ("One", "Batch")  # app.api.schemas' discriminator tags
TYPES = "https://dempc-market.example/problems/"


def problem(status: int, title: str, detail: str, kind: str | None = None,
            headers: dict[str, str] | None = None, **extra: Any) -> JSONResponse:
    body = {"type": TYPES + (kind or title.lower().replace(" ", "-")), "title": title,
            "status": status, "detail": detail} | {k: v for k, v in extra.items()
                                                   if v is not None}
    return JSONResponse(body, status_code=status, media_type=PROBLEM, headers=headers)


def _pointer(loc: tuple[Any, ...]) -> dict[str, str]:
    where, *rest = loc or ("body",)
    path = "".join("/" + str(p).replace("~", "~0").replace("/", "~1") for p in rest)
    if where == "body":
        return {"pointer": path or "/"}
    if where == "header":
        return {"header": str(rest[0]) if rest else ""}
    return {"parameter": str(rest[0]) if rest else str(where)}  # query, path


def _message(err: dict[str, Any]) -> str:
    msg = str(err.get("msg", "invalid"))
    if err.get("type") == "finite_number":
        return "must be a finite number (NaN and infinities are refused)"
    if err.get("type") == "float_type" and isinstance(err.get("input"), str):
        return f"must be a finite JSON number, not the string {err['input'][:40]!r}"
    if err.get("type") == "json_invalid":
        ctx = err.get("ctx") or {}
        return f"malformed JSON: {ctx.get('error', msg)}"
    return msg.removeprefix("Value error, ")


def install(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = []
        for e in exc.errors():
            loc = tuple(e.get("loc", ()))
            if e.get("type") == "json_invalid":  # loc holds a character offset, not a field
                errors.append({"pointer": "/", "detail": _message(e) + f" (at character "
                               f"{loc[-1] if len(loc) > 1 else 0})"})
                continue
            # The shape of a one-or-batch body is named by its tag: not a field.
            loc = tuple(p for p in loc if p not in UNION_TAGS)
            errors.append(_pointer(loc) | {"detail": _message(e)})
        seen, unique = set(), []
        for e in errors:
            k = tuple(sorted(e.items()))
            if k not in seen:
                seen.add(k)
                unique.append(e)
        first = unique[0] if unique else {"detail": "invalid request"}
        where = first.get("pointer") or first.get("parameter") or ""
        return problem(422, "Invalid request", f"{where}: {first['detail']}".lstrip(": "),
                       "invalid-request", errors=unique)

    @app.exception_handler(MarketError)
    async def _market(request: Request, exc: MarketError) -> JSONResponse:
        headers = None
        if "retry_after_seconds" in exc.extra:
            headers = {"Retry-After": str(max(1, math.ceil(exc.extra["retry_after_seconds"])))}
        return problem(exc.status, exc.title, exc.detail, None, headers=headers,
                       errors=exc.errors or None, **exc.extra)

    @app.exception_handler(AuthError)
    async def _auth(request: Request, exc: AuthError) -> JSONResponse:
        return unauthorized(exc.error, exc.detail)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 400 and exc.__cause__ is not None:  # a body no parser reads
            return problem(422, "Invalid request", "the body is not JSON this service can "
                           f"read: {type(exc.__cause__).__name__}", "invalid-request",
                           errors=[{"pointer": "/", "detail": "unreadable body"}])
        titles = {404: "Not found", 405: "Method not allowed", 413: "Content too large",
                  415: "Unsupported media type", 429: "Too many requests"}
        return problem(exc.status_code, titles.get(exc.status_code, "Error"), str(exc.detail),
                       headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _crash(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem(500, "Internal error", "the server failed; the error is logged")


def unauthorized(error: str, detail: str) -> JSONResponse:
    """401 with the Bearer challenge (RFC 6750)."""
    challenge = f'Bearer realm="dempc-market", error="{error}", error_description="{detail}"'
    if error == "invalid_request":  # no credentials at all: no error code (RFC 6750 3.1)
        challenge = 'Bearer realm="dempc-market"'
    elif error == "invalid_client":
        challenge = 'Basic realm="dempc-market"'
    return problem(401, "Unauthorized", detail, error.replace("_", "-"),
                   headers={"WWW-Authenticate": challenge}, error=error)
