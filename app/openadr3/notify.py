"""Webhooks: when a run has published, POST an OpenADR 3 notification of each new event to
every subscription that asked for created events and may read it.

Delivery runs on its own threads (a slow or dead callback never delays the market), tries
each callback up to three times, and logs every outcome; the process that published the
run delivers its notifications (so each is sent once when several processes share the
database)."""

from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import httpx
from sqlalchemy.orm import Session, sessionmaker

from app.feeder import Feeder
from app.openadr3.callbacks import refusal
from app.openadr3.schemas import Event, Notification
from app.openadr3.vtn import deliveries

log = logging.getLogger("dempc.openadr3")


class Notifier:
    def __init__(self, factory: sessionmaker[Session], feeder: Feeder, timeout_s: float = 5.0,
                 tries: int = 3, on_delivery: Any = None, private_ok: bool = False) -> None:
        self.factory, self.feeder, self.tries = factory, feeder, tries
        self.private_ok = private_ok
        self.http = httpx.Client(timeout=timeout_s, follow_redirects=False)
        self.pool = ThreadPoolExecutor(4, thread_name_prefix="dempc-webhook")
        self.on_delivery = on_delivery  # called with True/False per notification

    def run_published(self, run_id: int) -> None:
        self.pool.submit(self._deliver, run_id)

    def _deliver(self, run_id: int) -> None:
        try:
            with self.factory() as db:
                todo = deliveries(db, self.feeder, run_id)
        except Exception:
            log.exception("run %d: the webhook deliveries could not be read", run_id)
            return
        for op, ev in todo:
            self.pool.submit(self._post, run_id, op, ev)

    def _post(self, run_id: int, op: dict[str, Any], ev: Event) -> bool:
        note = Notification(id=f"{ev.id}-create", objectType="EVENT", operation="CREATE",
                            object=ev.model_dump(mode="json", exclude_none=True),
                            targets=ev.targets)
        headers = {"Content-Type": "application/json"}
        if op.get("bearerToken"):
            headers["Authorization"] = "Bearer " + op["bearerToken"]
        url = op["callbackUrl"]
        why = refusal(url, self.private_ok)
        if why is not None:
            log.warning("run %d: not calling %s: %s", run_id, url, why,
                        extra={"run_id": run_id, "callback": url, "event": ev.id})
            self._count(False)
            return False
        for k in range(self.tries):
            try:
                r = self.http.post(url, content=note.model_dump_json(exclude_none=True),
                                   headers=headers)
                if 200 <= r.status_code < 300:
                    log.info("run %d: notified %s of %s", run_id, url, ev.id,
                             extra={"run_id": run_id, "callback": url, "event": ev.id})
                    self._count(True)
                    return True
                why = f"HTTP {r.status_code}"
            except httpx.HTTPError as exc:
                why = f"{type(exc).__name__}: {exc}"
            if k + 1 < self.tries:
                time.sleep(0.5 * 2 ** k)
        log.warning("run %d: the callback %s failed %d times (%s)", run_id, url, self.tries,
                    why, extra={"run_id": run_id, "callback": url, "event": ev.id})
        self._count(False)
        return False

    def _count(self, ok: bool) -> None:
        if self.on_delivery is not None:
            self.on_delivery(ok)

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)
        self.http.close()
