"""What the market's functions raise when a request cannot be honoured; the API turns each
into an RFC 9457 problem (``status``), naming the field at fault (a JSON pointer)."""

from __future__ import annotations

from typing import Any


class MarketError(Exception):
    status = 400
    title = "Bad request"

    def __init__(self, detail: str, pointer: str | None = None,
                 errors: list[dict[str, str]] | None = None, **extra: Any) -> None:
        super().__init__(detail)
        self.detail = detail
        self.errors = errors or ([{"pointer": pointer, "detail": detail}] if pointer else [])
        self.extra = extra


class Invalid(MarketError):
    status, title = 422, "Invalid request"


class NotFound(MarketError):
    status, title = 404, "Not found"


class Conflict(MarketError):
    status, title = 409, "Conflict"


class GateClosed(Conflict):
    title = "Gate closed"


class Forbidden(MarketError):
    status, title = 403, "Forbidden"
