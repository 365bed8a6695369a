"""HTTP metrics: an ASGI middleware timing each request by its route template, and
counting the bids ``POST /v1/bids`` accepted or refused (by the problem's type)."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.metrics import Metrics

BIDS = "/v1/bids"
STREAMS = ("/v1/stream",)  # open for as long as the client listens: not a latency


class Observe:
    """``paths``: the application's path templates (its OpenAPI document's), read at the
    first request; a path that matches none is counted as ``unmatched``, so random URLs
    cannot grow the number of series."""

    def __init__(self, app: ASGIApp, metrics: Metrics, paths: Callable[[], list[str]]
                 ) -> None:
        self.app, self.metrics, self._paths = app, metrics, paths
        self._templates: list[tuple[re.Pattern[str], str]] | None = None
        self._seen: dict[str, str] = {}

    def route(self, path: str) -> str:
        hit = self._seen.get(path)
        if hit is not None:
            return hit
        if self._templates is None:
            self._templates = [(re.compile("^" + re.sub(r"\\\{[^}]+\\\}", "[^/]+",
                                                        re.escape(t)) + "$"), t)
                               for t in self._paths()]
        found = next((t for rx, t in self._templates if rx.match(path)), "unmatched")
        if len(self._seen) < 10000:  # paths with ids: bounded
            self._seen[path] = found
        return found

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500
        bids = scope["method"] == "POST" and scope["path"].rstrip("/") == BIDS
        body: list[bytes] = []

        async def send_(m: Message) -> None:
            nonlocal status
            if m["type"] == "http.response.start":
                status = m["status"]
            elif bids and m["type"] == "http.response.body":
                body.append(m.get("body", b""))
            await send(m)

        try:
            await self.app(scope, receive, send_)
        finally:
            path = self.route(scope["path"])
            if path not in STREAMS:
                self.metrics.http.labels(scope["method"], path, str(status)).observe(
                    time.perf_counter() - t0)
            if bids:
                self._bids(status, b"".join(body))

    def _bids(self, status: int, raw: bytes) -> None:
        try:
            doc: Any = json.loads(raw) if raw else {}
        except ValueError:
            doc = {}
        if 200 <= status < 300:
            n = len(doc.get("bids", [])) if isinstance(doc, dict) else 0
            self.metrics.bids_accepted.inc(max(n, 1))
        else:
            kind = doc.get("type", "") if isinstance(doc, dict) else ""
            reason = str(kind).rsplit("/", 1)[-1] or str(status)
            self.metrics.bids_refused.labels(reason).inc()
