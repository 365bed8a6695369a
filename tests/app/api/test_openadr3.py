"""The OpenADR 3.1 VTN view, driven by a client no one here wrote: the PyPI package
``openadr3`` (python-oa3). It discovers and uses our token endpoint, lists programs,
events, VENs and resources, posts reports and subscriptions; its models (the coerced ones
and the raw, camelCase ones) parse every object we return. A subscription's webhook
reaches a receiver this test runs on 127.0.0.1.

The prices in the events are checked against ``GET /v1/prices`` (USD/kWh = $/MWh / 1000);
a VEN sees only its own bus's events, its own VEN, resource, reports and subscriptions."""

from __future__ import annotations

import json
import threading
import time
from datetime import timedelta
from decimal import Decimal
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import httpx
import openadr3
import pytest
from market_api import STEP, T0, bid, live_market
from openadr3.entities import raw
from sqlalchemy import select

from app.clock import iso
from app.models import MeterReading

RAW = {"PROGRAM": raw.RawProgram, "EVENT": raw.RawEvent, "VEN": raw.RawVen,
       "RESOURCE": raw.RawResource, "REPORT": raw.RawReport,
       "SUBSCRIPTION": raw.RawSubscription}
MARKET_INTERVAL = "x-DEMPC_MARKET_INTERVAL"


class Receiver:
    """A webhook endpoint: records each POST's headers and JSON body."""

    def __init__(self) -> None:
        self.calls: list[tuple[dict[str, str], Any]] = []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 (http.server's name)
                n = int(self.headers.get("Content-Length", "0"))
                outer.calls.append((dict(self.headers), json.loads(self.rfile.read(n))))
                self.send_response(204)
                self.end_headers()

            def log_message(self, *args: Any) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/notify"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def wait(self, n: int, timeout_s: float = 30.0) -> list[tuple[dict[str, str], Any]]:
        deadline = time.monotonic() + timeout_s
        while len(self.calls) < n and time.monotonic() < deadline:
            time.sleep(0.05)
        return list(self.calls)

    def close(self) -> None:
        self.server.shutdown()


def validated(obj: dict[str, Any]) -> openadr3.OpenADRBase:
    """python-oa3's coerced model of ``obj``, after its raw model also parsed it."""
    RAW[obj["objectType"]].model_validate(obj)
    for key in ("targets",):  # OpenADR 3.1: targets are a list of strings
        assert obj.get(key) is None or all(isinstance(t, str) for t in obj[key])
    return openadr3.coerce(obj)


def ven_client(base: str, participant: dict[str, Any]) -> openadr3.OpenADRClient:
    c = openadr3.create_ven_client(base + "/openadr3", token="none")
    c.fetch_token(participant["client_id"], participant["client_secret"])  # /auth/server
    return c


def prices_of(m, bus: int, run_id: int) -> dict[str, float]:
    r = m.client.get("/v1/prices", headers=m.operator(), params={
        "start": iso(T0), "end": iso(T0 + 6 * STEP), "bus": bus, "run_id": run_id})
    assert r.status_code == 200, r.text
    return {p["interval_start"]: p["lmp_usd_per_mwh"] for p in r.json()["items"]}


@pytest.fixture
def market(tmp_path):
    # The test's webhook receiver is on 127.0.0.1: a private address, refused by default.
    with live_market(tmp_path, method="centralized", webhook_private_networks=True) as (
            base, m):
        yield base, m


def test_a_ven_reads_its_prices_posts_usage_and_is_notified(market):
    base, m = market
    a, b = m.register(bus=3, name="bakery"), m.register(bus=6, name="school")
    for p in (a, b):
        assert m.client.post("/v1/bids", json=bid(T0), headers=m.login(p)).status_code == 201
    hook = Receiver()
    try:
        ven_a, ven_b = ven_client(base, a), ven_client(base, b)

        # Discovery and the program.
        info = ven_a.get_auth_server().json()
        assert info["tokenURL"] == base + "/openadr3/auth/token"
        [program] = ven_a.programs()
        validated(program._raw)
        assert program.id == "lebanon13"
        price = next(d for d in program.payload_descriptors if d.payload_type == "PRICE")
        assert (price.units, price.currency) == ("KWH", "USD")
        assert program.interval_period.duration.in_seconds() == 300
        assert ven_a.program("lebanon13").program_name == program.program_name
        assert ven_a.get_program_by_id("nope").status_code == 404

        # A subscription to created events, with the bearer token the VEN checks.
        sub = ven_a.create_subscription({
            "clientName": "bakery-ven", "programID": "lebanon13",
            "objectOperations": [{"objects": ["EVENT"], "operations": ["CREATE"],
                                  "callbackUrl": hook.url, "bearerToken": "ven-a-secret"}]})
        assert sub.status_code == 201, sub.text
        sub_obj = validated(sub.json())
        assert [s.id for s in ven_a.subscriptions()] == [sub_obj.id]
        assert ven_b.subscriptions() == []  # another VEN's subscriptions are not its own
        assert ven_b.get_subscription_by_id(sub_obj.id).status_code == 404

        # A run clears T0 .. T0+4; its events are published per bus.
        run = m.clear()
        assert run["status"] == "succeeded"
        events = ven_a.events()
        assert [e.id for e in events] == [f"run-{run['id']}-bus-3"]
        ev = events[0]
        validated(ev._raw)
        assert ev.program_id == "lebanon13" and ev.targets == ["bus-3"]
        lmp = prices_of(m, 3, run["id"])
        intervals = ev.resolved_intervals()
        assert len(intervals) == run["horizon"] == 5
        for k, iv in enumerate(intervals):
            start = iv.interval_period.start
            assert start == iv.interval_period.period[1] - timedelta(minutes=5)
            assert iso(start) == iso(T0 + k * STEP)
            kinds = {p.type: p.values for p in iv.payloads}
            assert kinds[MARKET_INTERVAL] == ["BINDING" if k == 0 else "ADVISORY"]
            [usd_per_kwh] = kinds["PRICE"]
            assert isinstance(usd_per_kwh, Decimal)
            assert float(usd_per_kwh) * 1000 == pytest.approx(lmp[iso(T0 + k * STEP)],
                                                              rel=1e-12)

        # Only its own bus: another bus's event is not found, nor listed by target.
        assert ven_a.get_event_by_id(f"run-{run['id']}-bus-6").status_code == 404
        assert ven_a.events(targets=["bus-6"]) == []
        assert [e.targets for e in ven_b.events()] == [["bus-6"]]
        assert ven_a.event(ev.id).intervals[0].payloads == ev.intervals[0].payloads

        # Its VEN and resource, none of the other's.
        [me] = ven_a.vens()
        validated(me._raw)
        assert me.ven_name == "bakery" and me.client_id == a["client_id"]
        assert me.targets == ["bus-3"]
        assert ven_a.get_ven_by_id(f"ven-{b['id']}").status_code == 404
        [res] = ven_a.resources()
        validated(res._raw)
        assert res.ven_id == me.id and ven_a.resource(res.id).resource_name == res.resource_name

        # The webhook: one notification, of its bus's event, with its bearer token.
        [(headers, note)] = hook.wait(1)
        assert headers["Authorization"] == "Bearer ven-a-secret"
        assert openadr3.is_notification(note)
        n = openadr3.coerce_notification(note)
        assert (n.object_type, n.operation) == ("EVENT", "CREATE")
        assert n.object.id == ev.id and n.targets == ["bus-3"]
        validated(note["object"])

        # A report of measured usage, after the interval has ended.
        m.clock.set(T0 + STEP + timedelta(seconds=20))
        body = {
            "eventID": ev.id, "clientName": "bakery-ven", "reportName": "metered",
            "payloadDescriptors": [{"objectType": "REPORT_PAYLOAD_DESCRIPTOR",
                                    "payloadType": "USAGE", "readingType": "DIRECT_READ",
                                    "units": "KWH"}],
            "resources": [{"resourceName": res.resource_name,
                           "intervalPeriod": {"start": iso(T0), "duration": "PT5M"},
                           "intervals": [{"id": 0, "payloads": [{"type": "USAGE",
                                                                 "values": [41.5]}]}]}],
        }
        r = ven_a.create_report(body)
        assert r.status_code == 201, r.text
        rep = validated(r.json())
        assert rep.event_id == ev.id and rep.resources[0].intervals[0].payloads[0].values == [
            Decimal("41.5")]
        assert [x.id for x in ven_a.reports()] == [rep.id]
        assert ven_b.reports() == [] and ven_b.get_report_by_id(rep.id).status_code == 404
        with m.app.state.market.factory() as db:
            [u] = db.scalars(select(MeterReading)).all()
        assert (u.participant_id, u.interval_start, u.import_kwh, u.export_kwh, u.source,
                u.version, u.report_id) == (a["id"], T0, 41.5, 0.0, "usage_report", 1,
                                            int(rep.id.removeprefix("report-")))

        # Reports that cannot be measurements are refused, naming the field.
        future = json.loads(json.dumps(body))
        future["resources"][0]["intervalPeriod"]["start"] = iso(T0 + STEP)
        r = ven_a.create_report(future)
        assert r.status_code == 422
        assert r.json()["errors"][0]["pointer"] == "/resources/0/intervals/0/intervalPeriod/start"
        other = json.loads(json.dumps(body)) | {"eventID": f"run-{run['id']}-bus-6"}
        r = ven_a.create_report(other)
        assert (r.status_code, r.json()["errors"][0]["pointer"]) == (422, "/eventID")
        theirs = json.loads(json.dumps(body))
        theirs["resources"][0]["resourceName"] = f"flexible-load-{b['id']}"
        r = ven_a.create_report(theirs)
        assert (r.status_code, r.json()["errors"][0]["pointer"]) == (
            422, "/resources/0/resourceName")
        r = ven_a.create_report(body | {"typo": 1})
        assert (r.status_code, r.json()["errors"][0]["pointer"]) == (422, "/typo")

        # The subscription replaced (targets narrowed to another bus: no more for this
        # VEN), then ended; the next run notifies no one.
        put = ven_a.update_subscription(sub_obj.id, sub.json() | {"targets": ["bus-6"]})
        assert put.status_code == 200 and put.json()["targets"] == ["bus-6"]
        assert ven_a.delete_subscription(sub_obj.id).status_code == 200
        assert ven_a.subscriptions() == []
        m.clock.set(T0 + STEP - timedelta(seconds=90))
        assert m.client.post("/v1/bids", json=bid(T0 + STEP), headers=m.login(a)
                             ).status_code == 201
        second = m.clear()
        assert second["status"] == "succeeded"
        assert [e.id for e in ven_a.events()] == [f"run-{second['id']}-bus-3", ev.id]
        time.sleep(1.0)
        assert len(hook.calls) == 1
    finally:
        hook.close()


def test_the_operator_sees_every_bus_and_cannot_post_reports(market):
    base, m = market
    a = m.register(bus=3)
    assert m.client.post("/v1/bids", json=bid(T0), headers=m.login(a)).status_code == 201
    run = m.clear()
    token = openadr3.fetch_token(base + "/openadr3", "operator",
                                 "operator-secret-for-tests-0001")
    bl = openadr3.create_bl_client(base + "/openadr3", token)
    events = bl.events()
    assert len(events) == 13 and {e.targets[0] for e in events} == {
        f"bus-{k}" for k in range(13)}
    for e in events:
        validated(e._raw)
    assert [e.id for e in bl.events(targets=["bus-3", "bus-4"])] == [
        f"run-{run['id']}-bus-3", f"run-{run['id']}-bus-4"]
    assert len(bl.events(limit=5, skip=10)) == 3
    [v] = bl.vens()
    assert v.id == f"ven-{a['id']}"
    r = bl.create_report({"eventID": events[0].id, "clientName": "op", "resources": []})
    assert r.status_code == 403
    assert r.headers["content-type"].startswith("application/problem+json")
    assert bl.get_events(limit=51).status_code == 422
    assert httpx.get(base + "/openadr3/events").status_code == 401


def test_callbacks_into_private_networks_are_refused_by_default(tmp_path):
    with live_market(tmp_path, method="centralized") as (base, m):
        a = m.register(bus=3)
        ven = ven_client(base, a)
        for url in ("http://127.0.0.1:9/notify", "http://10.1.2.3/notify",
                    "http://[::1]/notify", "http://169.254.169.254/latest",
                    "http://localhost/notify", "https://no-such-host.invalid/notify"):
            r = ven.create_subscription({"clientName": "v", "objectOperations": [
                {"objects": ["EVENT"], "operations": ["CREATE"], "callbackUrl": url}]})
            assert r.status_code == 422, (url, r.text)
            assert r.json()["errors"][0]["pointer"] == "/objectOperations/0/callbackUrl"
        assert ven.subscriptions() == []


def test_a_callback_host_is_checked_again_at_delivery():
    from app.openadr3.callbacks import refusal

    assert refusal("http://93.184.216.34/notify", private_ok=False) is None  # a public IP
    assert "private network" in refusal("http://192.168.0.10/x", private_ok=False)
    assert refusal("http://192.168.0.10/x", private_ok=True) is None
    assert "does not resolve" in refusal("http://no-such-host.invalid/", private_ok=True)
