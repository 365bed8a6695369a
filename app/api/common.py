"""Shared pieces of the routers: error responses and ``Location`` headers for the OpenAPI
document, the media type a body must have, whose data a ``participant_id`` query reads,
local times, pagination, and Idempotency-Key replay."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from datetime import datetime
from typing import Any

from fastapi import Depends, Request, params
from fastapi.encoders import jsonable_encoder
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.api.bounds_doc import document_bounds
from app.api.problems import PROBLEM
from app.api.schemas import decode_cursor, encode_cursor
from app.auth import Principal
from app.market.bounds import Bounds
from app.market.errors import Conflict, Forbidden, Invalid, MarketError
from app.models import IdempotencyRecord

_PROBLEM_SCHEMA = {
    "type": "object",
    "properties": {
        "type": {"type": "string"}, "title": {"type": "string"},
        "status": {"type": "integer"}, "detail": {"type": "string"},
        "errors": {"type": "array", "items": {"type": "object", "properties": {
            "pointer": {"type": "string"}, "parameter": {"type": "string"},
            "header": {"type": "string"}, "detail": {"type": "string"}}}},
    },
    "required": ["type", "title", "status", "detail"],
}
_EXAMPLES = {
    400: ("Bad request", "unsupported grant_type 'password'"),
    401: ("Unauthorized", "the access token has expired"),
    403: ("Forbidden", "this needs the operator scope"),
    404: ("Not found", "no bid 17"),
    409: ("Gate closed", "the gate of interval 2026-07-15T15:00:00Z has closed"),
    413: ("Content too large", "the body exceeds 1000000 bytes"),
    415: ("Unsupported media type", "the body must be application/json (or another +json "
          "type), not text/plain"),
    422: ("Invalid request", "/bids/0/p_flex_mw: Input should be greater than or equal to 0"),
    429: ("Too many requests", "more than 600 requests a minute; retry in 12 s"),
}


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for these problem statuses. 413 (the operation takes a
    body) brings 415: content of another media type is refused (``body_media_type``)."""
    out: dict[int | str, dict[str, Any]] = {}
    for c in sorted(set(codes) | ({415} if 413 in codes else set())):
        title, detail = _EXAMPLES[c]
        example = {"type": "https://dempc-market.example/problems/" +
                   title.lower().replace(" ", "-"), "title": title, "status": c,
                   "detail": detail}
        if c == 422:
            example["errors"] = [{"pointer": "/bids/0/p_flex_mw",
                                  "detail": "Input should be greater than or equal to 0"}]
        if c == 409:
            example["errors"] = [{"pointer": "/interval_start", "detail": detail}]
        if c == 415:
            example["errors"] = [{"header": "Content-Type", "detail": "expected application/json "
                                  "(or another +json type)"}]
        out[c] = {"description": title, "content": {PROBLEM: {"schema": _PROBLEM_SCHEMA,
                                                              "example": example}}}
    return out


def located(description: str, example: str, code: int = 201, **response: Any
            ) -> dict[int | str, dict[str, Any]]:
    """The OpenAPI ``responses`` entry of a ``code`` answer that carries ``Location`` (the
    URL of what it created; ``response``: more of the entry, e.g. ``content``)."""
    header = {"description": description, "example": example,
              "schema": {"type": "string", "format": "uri-reference"}}
    return {code: {"headers": {"Location": header}, **response}}


def one_or_batch(one: type[BaseModel], batch: type[BaseModel]) -> dict[str, dict[str, Any]]:
    """``openapi_examples`` of a one-or-batch body: the models' own first examples."""
    def first(model: type[BaseModel]) -> Any:
        return model.model_json_schema(mode="validation")["examples"][0]

    return {"one": {"summary": f"One ({one.__name__})", "value": first(one)},
            "batch": {"summary": f"A batch, all or nothing ({batch.__name__})",
                      "value": first(batch)}}


def tidy_openapi(app: Any) -> None:
    """Have ``app.openapi()`` document every problem response with one component schema,
    ``Problem``, instead of a copy per response (FastAPI puts a model of an extra response
    under the route's own media type, never under application/problem+json, so the routes
    cannot reference a component themselves). A client generated from the document then has
    one Problem model, not one per operation and status. Documents the market's bounds
    (``app.api.bounds_doc``) with this deployment's settings. Also drops ``itemSchema``, which
    FastAPI adds to server-sent-event responses: an OpenAPI 3.2 keyword, not 3.1's."""
    make = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        doc = make()
        market = app.state.market
        document_bounds(doc, Bounds.of(market.settings), market.feeder)
        ref = {"$ref": "#/components/schemas/Problem"}
        for item in doc.get("paths", {}).values():
            for op in item.values():
                if not isinstance(op, dict):
                    continue
                for r in op.get("responses", {}).values():
                    for m in r.get("content", {}).values():
                        m.pop("itemSchema", None)
                    media = r.get("content", {}).get(PROBLEM)
                    if media is not None and media.get("schema") == _PROBLEM_SCHEMA:
                        media["schema"] = dict(ref)
        doc.setdefault("components", {}).setdefault("schemas", {})["Problem"] = {
            "title": "Problem", "description": "RFC 9457 problem details", **_PROBLEM_SCHEMA}
        app.openapi_schema = doc
        return doc

    app.openapi = openapi




class UnsupportedMediaType(MarketError):
    status, title = 415, "Unsupported media type"


JSON_TYPES = "application/json (or another +json type)"
FORM_TYPES = "application/x-www-form-urlencoded or multipart/form-data"


def _readable(media_type: str, form: bool) -> bool:
    """Whether an operation with a JSON body (or a form, ``form``) reads this media type."""
    if form:
        return media_type in ("application/x-www-form-urlencoded", "multipart/form-data")
    kind, _, sub = media_type.partition("/")
    return kind == "application" and (sub == "json" or sub.endswith("+json"))


async def body_media_type(request: Request) -> None:
    """415 for a request whose content the operation cannot read: an operation with a JSON
    body takes application/json or any +json type (any charset), a form operation a form.
    A request without content (no Content-Length, or 0, and no Transfer-Encoding) needs no
    type. A dependency of every router: it reads the matched route's body."""
    field = getattr(request.scope.get("route"), "body_field", None)
    length = request.headers.get("content-length")
    if field is None or (length in (None, "0") and "transfer-encoding" not in request.headers):
        return
    given = request.headers.get("content-type", "").split(";")[0].strip().lower()
    form = isinstance(field.field_info, params.Form)
    if not _readable(given, form):
        accepted = FORM_TYPES if form else JSON_TYPES
        got = f"not {given}" if given else "without a Content-Type"
        raise UnsupportedMediaType(f"the body must be {accepted}, {got}", None,
                                   errors=[{"header": "Content-Type",
                                            "detail": f"expected {accepted}"}])


BODY_MEDIA_TYPE = Depends(body_media_type)


def participant_scope(who: Principal, participant_id: int | None) -> int | None:
    """Whose data a query with a ``participant_id`` parameter reads: for the operator the one
    named (None: everyone's), for a participant its own; a participant naming another is
    403, naming the parameter."""
    if who.is_operator:
        return participant_id
    if participant_id is not None and participant_id != who.participant_id:
        raise Forbidden(f"participant_id {participant_id} is not yours: a participant reads "
                        "only its own data", None,
                        errors=[{"parameter": "participant_id",
                                 "detail": "another participant's"}])
    return who.participant_id


# Every authenticated operation can answer these (422: any bad parameter, path or body).
AUTH_ERRORS = (401, 403, 422, 429)


def local(t: datetime | None, tz: Any) -> datetime | None:
    return None if t is None else t.astimezone(tz)


def page(rows: list[Any], limit: int, convert: Callable[[Any], Any]) -> dict[str, Any]:
    """A page of ``rows`` (ordered by id, at most ``limit``), with the next page's cursor."""
    nxt = encode_cursor(rows[-1].id) if len(rows) == limit else None
    return {"items": [convert(r) for r in rows], "next_cursor": nxt}


def cursor_of(cursor: str | None) -> int:
    try:
        return decode_cursor(cursor)
    except ValueError as exc:
        raise Invalid(str(exc), None, errors=[{"parameter": "cursor", "detail": str(exc)}]
                      ) from None


def idempotent(db: Session, who: Principal, key: str | None, body: Any, status: int,
               now: datetime, produce: Callable[[], Any],
               location: Callable[[Any], str] | None = None) -> JSONResponse:
    """Run ``produce`` once per (client, Idempotency-Key): a retry with the same key and body
    gets the first answer again and stores nothing; the same key with another body is 422.
    ``location``: the ``Location`` header of an answer (from its JSON), on the replay too."""
    def answer(content: Any, code: int, headers: dict[str, str]) -> JSONResponse:
        if location is not None:
            headers = headers | {"Location": location(content)}
        return JSONResponse(content, status_code=code, headers=headers)

    if key is None:
        return answer(jsonable_encoder(produce()), status, {})
    if not 1 <= len(key) <= 255 or not key.isprintable():
        raise Invalid("Idempotency-Key must be 1 to 255 printable characters", None,
                      errors=[{"header": "Idempotency-Key", "detail": "1-255 printable"}])
    fingerprint = hashlib.sha256(json.dumps(jsonable_encoder(body), sort_keys=True)
                                 .encode()).hexdigest()
    old = db.scalar(select(IdempotencyRecord).where(IdempotencyRecord.client_pk == who.client_pk,
                                                    IdempotencyRecord.key == key))
    if old is not None:
        if old.request_hash != fingerprint:
            raise Invalid("this Idempotency-Key was used with another request body", None,
                          errors=[{"header": "Idempotency-Key", "detail": "reused"}])
        return answer(old.response, old.status_code, {"Idempotent-Replayed": "true"})
    # The answer first, then its record, in the request's one transaction: a refused request
    # leaves nothing (no savepoint: SQLite's driver commits at a savepoint's release).
    content = jsonable_encoder(produce())
    db.add(IdempotencyRecord(client_pk=who.client_pk, key=key, request_hash=fingerprint,
                             status_code=status, response=content, created_at=now))
    try:
        db.flush()
    except IntegrityError:
        raise Conflict("a request with this Idempotency-Key is in progress; retry") from None
    return answer(content, status, {})
