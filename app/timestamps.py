"""``Time``, the date-time of every request and response body (the API's, ``app.api.schemas``,
and OpenADR's, ``app.openadr3.schemas``): an ISO 8601 string with a UTC offset, read as UTC,
its year within ``MIN_YEAR`` .. ``MAX_YEAR``."""

from __future__ import annotations

import re
from datetime import datetime
from typing import Annotated, Any

from pydantic import AfterValidator, BeforeValidator

from app.clock import to_utc

_ISO = re.compile(r"^\d{4}-\d{2}-\d{2}[T ]\d{2}:\d{2}")
MIN_YEAR, MAX_YEAR = 1900, 9000  # far from datetime's limits, so no shift can overflow


def _iso_text(v: Any) -> Any:
    if isinstance(v, datetime):
        return v
    if not isinstance(v, str) or not _ISO.match(v):
        raise ValueError("expected an ISO 8601 date-time string, e.g. 2026-07-15T15:00:00Z")
    return v


def _aware(v: datetime) -> datetime:
    if v.tzinfo is None:
        raise ValueError("the time needs a UTC offset (Z or +HH:MM)")
    if not MIN_YEAR <= v.year <= MAX_YEAR:
        raise ValueError(f"the year must be within {MIN_YEAR}..{MAX_YEAR}")
    return to_utc(v)


Time = Annotated[datetime, BeforeValidator(_iso_text), AfterValidator(_aware)]
