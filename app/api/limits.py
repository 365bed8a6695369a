"""ASGI middlewares that guard the service: ``BodyLimits`` keeps bodies above the size
limit (413, before they are read in full) and JSON nested deeper than the depth limit (422:
Python's parser would recurse until it fails) from the JSON parser; ``Admission`` lets a
bounded number of requests in at once."""

from __future__ import annotations

import asyncio
import json
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.problems import PROBLEM, TYPES


def json_depth(body: bytes, limit: int) -> int:
    """The nesting depth of a JSON text, counted without parsing (stops past ``limit``)."""
    depth = best = 0
    in_str = esc = False
    for ch in body.decode("utf-8", errors="replace"):
        if in_str:
            if esc:
                esc = False
            elif ch == "\\":
                esc = True
            elif ch == '"':
                in_str = False
        elif ch == '"':
            in_str = True
        elif ch in "[{":
            depth += 1
            best = max(best, depth)
            if best > limit:
                return best
        elif ch in "]}":
            depth -= 1
    return best


class BodyLimits:
    def __init__(self, app: ASGIApp, max_bytes: int, max_depth: int) -> None:
        self.app, self.max_bytes, self.max_depth = app, max_bytes, max_depth

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS"):
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            await self._problem(send, 413, "Content too large",
                                f"the body has {int(length)} bytes; at most {self.max_bytes}")
            return
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._problem(send, 413, "Content too large",
                                    f"the body exceeds {self.max_bytes} bytes")
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        ctype = headers.get(b"content-type", b"").split(b";")[0].strip().lower()
        if ctype.endswith(b"json") and json_depth(body, self.max_depth) > self.max_depth:
            await self._problem(send, 422, "Invalid request",
                                f"JSON nested deeper than {self.max_depth} levels",
                                errors=[{"pointer": "/", "detail": "nested too deeply"}])
            return
        sent = False

        async def replay() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    @staticmethod
    async def _problem(send: Send, status: int, title: str, detail: str,
                       **extra: Any) -> None:
        body = json.dumps({"type": TYPES + title.lower().replace(" ", "-"), "title": title,
                           "status": status, "detail": detail} | extra).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", PROBLEM.encode()),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


class Admission:
    """At most ``limit`` requests handled at once; the others wait here, holding nothing.

    A request holds its database session from its dependencies until its answer is
    serialized (on a worker thread, after the endpoint returns), so with more requests in
    flight than connections in the pool, requests holding connections could wait for
    threads while the threads wait for connections (seen at 100 clients: 30 s stalls, then
    500s). The pool has a connection for each admitted request. Event streams hold no
    session between reads and are not counted, nor are the health and metrics probes."""

    EXEMPT = ("/v1/stream", "/healthz", "/metrics")

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit
        self._sem: asyncio.Semaphore | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"].rstrip("/") in self.EXEMPT:
            await self.app(scope, receive, send)
            return
        if self._sem is None:
            self._sem = asyncio.Semaphore(self.limit)
        async with self._sem:
            await self.app(scope, receive, send)
