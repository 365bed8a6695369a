"""``dempc demo``: the market running by itself on the shipped day, driven by simulated
devices that speak HTTP only.

It starts ``dempc serve --replay`` (a fresh temporary database, the centralized check on),
then separate clients: the seven lebanon13 participants bid the shipped DC1..DC7 profiles
(``p_flex_mw`` = 0.2 x their load's forecast), a 0.25 MW / 0.5 MWh battery bids its wear and
a 0.3 MW generator offers three price steps (both left out with ``paper``: the paper's seven
flexible loads alone; the battery values a stored MWh at the day's mean wholesale price,
DEMPC_STORAGE_VALUE_USD_PER_MWH), an operator feed posts the load, PV and wholesale-price forecasts,
and a field simulator (``solver.plant``) posts the measured state (the batteries' states of
charge included) after each binding interval. It prints one line per cleared interval and a
summary.
"""

from __future__ import annotations

import os
import re
import secrets
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from decimal import Decimal
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from app.clock import INTERVAL, iso
from app.feeder import Feeder, load_feeder
from app.market.inputs import to_empc
from app.settings import DEFAULT_TIMEZONE
from solver.inputs import Profiles
from solver.plant import Plant, PlantSettings
from solver.results import EmpcResult

HORIZON = 5  # intervals ahead the devices post for
# The demo's generator and battery (``dempc demo`` without ``--paper``): registration bodies
# and what each bids every interval.
GENERATOR = {"name": "Hospital CHP", "bus": 4, "kind": "generator", "p_min_mw": 0.0,
             "p_max_mw": 0.3, "q_min_mvar": -0.1, "q_max_mvar": 0.1, "ramp_mw_per_h": 3.6}
GENERATOR_STEPS = [{"mw": 0.1, "usd_per_mwh": 55.0}, {"mw": 0.1, "usd_per_mwh": 70.0},
                   {"mw": 0.1, "usd_per_mwh": 90.0}]
BATTERY = {"name": "Co-op battery", "bus": 9, "kind": "storage", "energy_mwh": 0.5,
           "soc_min_mwh": 0.05, "soc_max_mwh": 0.5, "charge_mw": 0.25, "discharge_mw": 0.25,
           "charge_efficiency": 0.95, "discharge_efficiency": 0.95, "s_max_mva": 0.3,
           "soc_initial_mwh": 0.25}
BATTERY_WEAR_USD_PER_MWH = 2.0


def _parse(t: str) -> datetime:
    return datetime.fromisoformat(t.replace("Z", "+00:00"))


@dataclass
class Service:
    """A ``dempc serve`` subprocess and its base URL."""

    proc: subprocess.Popen
    url: str
    log: list[str] = field(default_factory=list)

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def start_service(env: dict[str, str], args: list[str], timeout_s: float = 120) -> Service:
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", "0", *args],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    svc = Service(proc, "")
    found = threading.Event()

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            svc.log.append(line)
            m = re.search(r"Uvicorn running on (http://[0-9.]+:[0-9]+)", line)
            if m:
                svc.url = m.group(1)
                found.set()

    threading.Thread(target=read, daemon=True).start()
    if not found.wait(timeout_s) or proc.poll() is not None:
        svc.stop()
        raise RuntimeError("the service did not start:\n" + "".join(svc.log[-20:]))
    return svc


class Api:
    """One client's HTTP session: its own token, renewed when it expires."""

    def __init__(self, url: str, client_id: str, secret: str) -> None:
        self.http = httpx.Client(base_url=url, timeout=60)
        self.client_id, self.secret = client_id, secret
        self._token = ""

    def _auth(self) -> dict[str, str]:
        if not self._token:
            r = self.http.post("/v1/auth/token", data={
                "grant_type": "client_credentials", "client_id": self.client_id,
                "client_secret": self.secret})
            r.raise_for_status()
            self._token = r.json()["access_token"]
        return {"Authorization": f"Bearer {self._token}"}

    def call(self, method: str, path: str, headers: dict[str, str] | None = None,
             **kw: Any) -> httpx.Response:
        r = self.http.request(method, path, headers=self._auth() | (headers or {}), **kw)
        if r.status_code == 401:
            self._token = ""
            r = self.http.request(method, path, headers=self._auth() | (headers or {}), **kw)
        return r

    def clock(self) -> tuple[datetime, datetime]:
        c = self.http.get("/v1/clock").json()
        return _parse(c["now"]), _parse(c["next_open_interval"])


class Device(threading.Thread):
    """A simulated device: every poll, it posts for the open intervals it has not yet."""

    def __init__(self, api: Api, post: Callable[[datetime], None], stop: threading.Event,
                 poll_s: float, name: str = "device",
                 out: Callable[[str], None] | None = None) -> None:
        super().__init__(daemon=True)
        self.api, self.post, self.stop_event, self.poll_s = api, post, stop, poll_s
        self.name, self.out = name, out  # where its first error is said at once
        self.done: set[datetime] = set()
        self.errors: list[str] = []

    def run(self) -> None:
        while not self.stop_event.is_set():
            try:
                _, nxt = self.api.clock()
                for k in range(HORIZON):
                    t = nxt + k * INTERVAL
                    if t not in self.done:
                        self.post(t)
                        self.done.add(t)
            except Exception as exc:  # a device that fails says so and keeps trying
                if not self.errors and self.out is not None:
                    self.out(f"  {self.name}: {str(exc)[:300]} (it keeps trying; the clock "
                             "waits up to 30 s an interval for its posts)")
                self.errors.append(str(exc))
            self.stop_event.wait(self.poll_s)


def _row(feeder: Feeder, t: datetime) -> int:
    row = feeder.profile_row(t)
    assert row is not None
    return row


def participant_poster(api: Api, feeder: Feeder, j: int) -> Callable[[datetime], None]:
    """DC j's bids: the shipped profile's A, B, C and 0.2 x its load's forecast."""
    prof = feeder.profiles
    assert prof is not None
    load = int(feeder.net.loads.ids.index(_case_demand(feeder)[j][1]))

    def post(t: datetime) -> None:
        k = _row(feeder, t)
        body = {"interval_start": iso(t), "a_usd_per_mw2h": float(prof.bid_a[k, j]),
                "b_usd_per_mwh": float(prof.bid_b[k, j]), "c_usd_per_h": float(prof.bid_c[k, j]),
                "p_flex_mw": 0.2 * max(float(prof.load_p_mw[k, load]), 0.0)}
        r = api.call("POST", "/v1/bids", json=body, headers={
            "Idempotency-Key": f"bid-{j}-{iso(t)}"})
        if r.status_code not in (201, 409):  # 409: the gate closed before it came
            raise RuntimeError(f"bid: {r.status_code} {r.text[:200]}")
    return post


def device_poster(api: Api, name: str, body: dict[str, Any]) -> Callable[[datetime], None]:
    """A generator's or a battery's bid for each interval: the same ``body`` every time."""

    def post(t: datetime) -> None:
        r = api.call("POST", "/v1/bids", json={"interval_start": iso(t)} | body, headers={
            "Idempotency-Key": f"bid-{name}-{iso(t)}"})
        if r.status_code not in (201, 409):
            raise RuntimeError(f"{name} bid: {r.status_code} {r.text[:200]}")
    return post


def operator_poster(api: Api, feeder: Feeder) -> Callable[[datetime], None]:
    """The operator feed: per-bus load (P, Q) and PV forecasts, the wholesale price."""
    prof = feeder.profiles
    assert prof is not None
    net = feeder.net
    load_buses = sorted({int(net.buses.ids[i]) for i in net.loads.bus})

    def post(t: datetime) -> None:
        k = _row(feeder, t)
        fc = []
        for bus in load_buses:
            at = feeder.loads_at(bus)
            fc.append({"interval_start": iso(t), "bus": bus,
                       "load_p_mw": float(prof.load_p_mw[k, at].sum()),
                       "load_q_mvar": float(prof.load_q_mvar[k, at].sum())})
        for bus in feeder.solar_buses:
            fc.append({"interval_start": iso(t), "bus": bus,
                       "pv_p_mw": float(prof.solar_p_mw[k, feeder.solar_at(bus)].sum())})
        for path, body in (("/v1/forecasts", {"forecasts": fc}), ("/v1/prices/wholesale", {
                "interval_start": iso(t),
                "price_usd_per_mwh": float(prof.price_usd_per_mwh[k])})):
            r = api.call("POST", path, json=body, headers={
                "Idempotency-Key": f"{path}-{iso(t)}"})
            if r.status_code not in (201, 409):
                raise RuntimeError(f"{path}: {r.status_code} {r.text[:200]}")
    return post


class FieldSimulator(threading.Thread):
    """SCADA: after each binding interval has ended, the plant's power flow at the applied
    dispatch (solver.plant, no forecast error) posted as the measured state."""

    def __init__(self, api: Api, feeder: Feeder, stop: threading.Event, poll_s: float) -> None:
        super().__init__(daemon=True)
        self.api, self.feeder, self.stop_event, self.poll_s = api, feeder, stop, poll_s
        assert feeder.profiles is not None
        self.posted: set[int] = set()
        self.errors: list[str] = []

    def run(self) -> None:
        while not self.stop_event.is_set():
            try:
                self._measure_ended()
            except Exception as exc:
                self.errors.append(str(exc))
            self.stop_event.wait(self.poll_s)

    def _measure_ended(self) -> None:
        now, _ = self.api.clock()
        runs = self.api.call("GET", "/v1/runs", params={"status": "succeeded",
                                                        "limit": 20}).json()["items"]
        for r in runs:
            t = _parse(r["interval_start"])
            if r["id"] in self.posted or t + INTERVAL > now:
                continue
            self._post(r, t)
            self.posted.add(r["id"])

    def _post(self, run: dict[str, Any], t: datetime) -> None:
        rec = self.api.call("GET", f"/v1/runs/{run['id']}/inputs").json()["inputs"]
        net, inp = to_empc(self.feeder, rec)
        d = self.api.call("GET", "/v1/dispatch", params={
            "run_id": run["id"], "binding": "true"}).json()["items"][0]
        plan = _plan(net, inp, d, rec)
        prof = self.feeder.profiles
        assert prof is not None
        plant = Plant(net, _with_demand_columns(prof, net.demand.n), PlantSettings(0.0))
        m = plant.measure(_row(self.feeder, t), plan, inp)
        own = set(self.feeder.net.gens.ids)  # the participants' generators are not SCADA's
        stores = [p["participant_id"] for p in rec["participants"]
                  if p.get("kind") == "storage"]
        body = {"interval_start": iso(t),
                "buses": [{"bus": int(b), "energy_state_pu_h": float(x)}
                          for b, x in zip(net.buses.ids, m.x_pu_h, strict=True)],
                "generators": [{"generator": g, "p_mw": float(p)}
                               for g, p in zip(net.gens.ids, m.pg_mw, strict=True) if g in own],
                "storage": [{"participant_id": pid, "soc_mwh": float(x)}
                            for pid, x in zip(stores, m.storage_soc_mwh, strict=True)]}
        r = self.api.call("POST", "/v1/measurements", json=body, headers={
            "Idempotency-Key": f"measurement-{iso(t)}"})
        if r.status_code != 201:
            raise RuntimeError(f"measurement: {r.status_code} {r.text[:200]}")


def _with_demand_columns(prof: Profiles, n_dc: int) -> Profiles:
    from dataclasses import replace

    z = np.zeros((prof.n, n_dc))
    return replace(prof, bid_a=z, bid_b=z, bid_c=z)


def _plan(net: Any, inp: Any, d: dict[str, Any], rec: dict[str, Any]) -> EmpcResult:
    """The binding interval of a run's dispatch as a one-interval plan for the plant (the
    participants' generators and batteries from its per-participant rows)."""
    idx = {int(b): i for i, b in enumerate(net.buses.ids)}
    n, ng, nd = net.n_bus, net.gens.n, net.demand.n
    vm, va, x1 = np.zeros((1, n)), np.zeros((1, n)), np.zeros(n)
    for b in d["buses"]:
        i = idx[b["bus"]]
        vm[0, i], va[0, i], x1[i] = b["vm_pu"], b["va_deg"], b["energy_state_pu_h"]
    gi = {g: j for j, g in enumerate(net.gens.ids)}
    pg, qg = np.zeros((1, ng)), np.zeros((1, ng))
    for g in d["generators"]:
        pg[0, gi[g["generator"]]], qg[0, gi[g["generator"]]] = g["pg_mw"], g["qg_mvar"]
    rows = {r["participant_id"]: r for r in d["participants"]}
    gens = [p["participant_id"] for p in rec["participants"] if p.get("kind") == "generator"]
    for i, pid in zip(net.gens.bidding, gens, strict=True):  # the participants' generators
        pg[0, i], qg[0, i] = rows[pid]["p_mw"], rows[pid]["q_mvar"]
    stores = [rows[p["participant_id"]] for p in rec["participants"]
              if p.get("kind") == "storage"]
    ch = np.array([[r["charge_mw"] for r in stores]]).reshape(1, len(stores))
    dis = np.array([[r["discharge_mw"] for r in stores]]).reshape(1, len(stores))
    q_st = np.array([[r["q_mvar"] for r in stores]]).reshape(1, len(stores))
    soc = np.array([[r["soc_mwh"] for r in stores]]).reshape(1, len(stores))
    soc0 = np.zeros((1, len(stores))) if inp.storage is None else inp.storage.soc0_mwh[None]
    pvg = np.array([[v["p_mw"] for v in d["virtual_generation"]]]).reshape(1, nd)
    z1 = np.zeros(1)
    return EmpcResult(status="optimal", method="dispatch", objective=0.0, iterations=0,
                      solve_seconds=0.0, consensus_violation=0.0, vm_pu=vm, va_deg=va,
                      lmp_usd_per_mwh=np.zeros((1, n)), lmp_q_usd_per_mvarh=np.zeros((1, n)),
                      pg_mw=pg, qg_mvar=qg, pvg_mw=pvg, qvg_mvar=pvg * net.demand.tan_phi,
                      x_pu_h=np.vstack([inp.x0_pu_h, x1]), pf_mw=np.zeros((1, 0)),
                      qf_mvar=np.zeros((1, 0)), pt_mw=np.zeros((1, 0)),
                      qt_mvar=np.zeros((1, 0)), losses_mw=z1, demand_mw=z1,
                      storage_charge_mw=ch, storage_discharge_mw=dis, storage_q_mvar=q_st,
                      storage_soc_mwh=np.vstack([soc0, soc]))


def _case_demand(feeder: Feeder) -> list[tuple[int, str]]:
    """The shipped case's DC1..DC7: (bus number, load id) of each, in order."""
    from solver.cases import load_case

    net = load_case(feeder.id)
    return [(int(net.buses.ids[net.demand.bus[j]]), net.loads.ids[int(net.demand.load[j])])
            for j in range(net.demand.n)]


@dataclass
class Cleared:
    run: dict[str, Any]
    lmp: dict[int, float]  # binding LMP per bus
    vg: dict[int, float]  # binding VG per flexible load
    # binding dispatch rows of the generators and batteries (GET /v1/dispatch's)
    devices: dict[int, dict[str, Any]] = field(default_factory=dict)


def run_demo(intervals: int, start: str, speed: float, day: str = "2026-07-15",
             out: Callable[[str], None] = print, feeder_name: str = "lebanon13",
             hold: bool = False, paper: bool = False) -> dict:
    """Run the demo for ``intervals`` cleared intervals; returns the summary and the
    cleared intervals (``cleared``: run, LMPs, VG, the devices' rows). With ``paper``, the
    paper's seven flexible loads alone (no battery, no generator). With ``hold``, the market
    then goes on (devices and all) until Ctrl-C, for a look at its dashboard."""
    folder = Path(tempfile.mkdtemp(prefix="dempc-demo-"))
    op_id, op_secret = "demo-operator", secrets.token_urlsafe(24)
    env = os.environ | {
        "DATABASE_URL": f"sqlite:///{folder / 'demo.db'}", "DEMPC_FEEDER": feeder_name,
        "DEMPC_OPERATOR_CLIENT_ID": op_id, "DEMPC_OPERATOR_CLIENT_SECRET": op_secret,
        "DEMPC_CENTRALIZED_CHECK": "true", "DEMPC_RATE_LIMIT_PER_MINUTE": "0",
        "DEMPC_REPLAY_WAIT_FOR": "bids,prices,forecasts,measurements"}
    feeder = load_feeder(feeder_name, DEFAULT_TIMEZONE)
    if feeder.profiles is not None and "DEMPC_STORAGE_VALUE_USD_PER_MWH" not in env:
        # The battery values what it holds at the day's mean wholesale price (a 25-minute
        # horizon's own mean would have it sell whenever its bus's price is above it).
        env["DEMPC_STORAGE_VALUE_USD_PER_MWH"] = (
            f"{float(np.mean(feeder.profiles.price_usd_per_mwh)):.2f}")
    svc = start_service(env, ["--replay", day, "--start", start, "--speed", f"{speed:g}"])
    stop = threading.Event()
    devices: list[threading.Thread] = []
    try:
        out(f"dempc demo: {feeder_name}, replay of {day} from {start} at speed {speed:g}")
        out(f"  API docs: {svc.url}/docs    (database {folder / 'demo.db'})")
        out(f"  dashboard: {svc.url}/dashboard    (sign in as {op_id}, client secret "
            f"{op_secret})")
        op = Api(svc.url, op_id, op_secret)
        poll = 0.02 if speed == 0 else min(0.25, max(0.02, 30.0 / max(speed, 1e-9)))
        for j, (bus, _) in enumerate(_case_demand(feeder)):
            r = op.call("POST", "/v1/participants", json={"name": f"DC{j + 1}", "bus": bus})
            r.raise_for_status()
            p = r.json()
            api = Api(svc.url, p["client_id"], p["client_secret"])
            devices.append(Device(api, participant_poster(api, feeder, j), stop, poll,
                                  f"DC{j + 1}", out))
        kinds: dict[int, dict[str, Any]] = {}
        if not paper:
            for reg, body in ((GENERATOR, {"segments": GENERATOR_STEPS}),
                              (BATTERY, {"b_usd_per_mwh": BATTERY_WEAR_USD_PER_MWH})):
                r = op.call("POST", "/v1/participants", json=reg)
                r.raise_for_status()
                p = r.json()
                kinds[p["id"]] = p
                api = Api(svc.url, p["client_id"], p["client_secret"])
                devices.append(Device(api, device_poster(api, reg["name"], body), stop,
                                      poll, reg["name"], out))
        feed = Api(svc.url, op_id, op_secret)
        devices.append(Device(feed, operator_poster(feed, feeder), stop, poll,
                              "operator feed", out))
        devices.append(FieldSimulator(Api(svc.url, op_id, op_secret), feeder, stop, poll))
        for d in devices:
            d.start()
        cleared = _follow(op, feeder, intervals, out)
        days = sorted({_parse(c.run["interval_start"]).astimezone(feeder.tz).date()
                       for c in cleared})
        statements = [op.call("GET", "/v1/settlements", params={"day": d.isoformat()}).json()
                      for d in days]
        payments = sum((Decimal(st["payment_usd"]) for st in statements), Decimal(0))
        by_participant: dict[int, Decimal] = {}
        for st in statements:
            for p in st["participants"]:
                by_participant[p["participant_id"]] = by_participant.get(
                    p["participant_id"], Decimal(0)) + Decimal(p["payment_usd"])
        if hold:  # (Ctrl-C in a terminal stops the service too: the summary is made)
            out(f"  the market goes on: {svc.url}/dashboard (Ctrl-C stops it)")
            try:
                while svc.proc.poll() is None:
                    time.sleep(0.5)
            except KeyboardInterrupt:
                pass
    finally:
        stop.set()
        for d in devices:
            if d.is_alive():
                d.join(timeout=10)
        svc.stop()
    errors = [e for d in devices for e in getattr(d, "errors", [])]
    summary = _summary(cleared) | {"payments_usd": str(payments)} | _device_summary(
        cleared, kinds, by_participant)
    out(f"  {summary['intervals']} intervals cleared, {summary['on_time']} on time, "
        f"{summary['fallbacks']} fallbacks, max deviation {summary['max_deviation']:.1e}, "
        f"VG {summary['virtual_generation_mwh']:.3f} MWh, payments "
        f"${summary['payments_usd']}" + (f", {len(errors)} device errors" if errors else ""))
    for d in summary["devices"]:
        out(f"  {d['name']} ({d['kind']}): " + (
            f"{d['hours']:.2f} h running, {d['energy_mwh']:.3f} MWh" if d["kind"] == "generator"
            else f"{d['cycles']:.2f} cycles, {d['charged_mwh']:.3f} MWh in, "
            f"{d['discharged_mwh']:.3f} MWh out, state of charge {d['soc_min_mwh']:.3f}.."
            f"{d['soc_max_mwh']:.3f} MWh") + f", paid ${d['payment_usd']}")
    return summary | {"cleared": cleared, "errors": errors}


def _follow(op: Api, feeder: Feeder, n: int, out: Callable[[str], None]) -> list[Cleared]:
    """Print each run as it finishes (with its centralized check), until n have cleared."""
    cleared: list[Cleared] = []
    seen: set[int] = set()
    deadline = time.monotonic() + 600 + 60 * n
    while len(cleared) < n and time.monotonic() < deadline:
        runs = op.call("GET", "/v1/runs", params={"limit": 50}).json()["items"]
        for r in sorted(runs, key=lambda r: r["interval_start"]):
            if r["id"] in seen or r["status"] in ("queued", "running"):
                continue
            if r["status"] == "succeeded" and r["price_source"] == "aladin" and \
                    r["centralized_check"] is None:
                continue  # the check follows the publication: wait for it
            seen.add(r["id"])
            c = _cleared(op, r)
            out(_line(feeder, c))
            if r["status"] in ("succeeded", "failed"):
                cleared.append(c)
            if len(cleared) >= n:
                break
        time.sleep(0.05)
    return cleared


def _cleared(op: Api, r: dict[str, Any]) -> Cleared:
    if r["status"] != "succeeded":
        return Cleared(r, {}, {})
    prices = op.call("GET", "/v1/prices", params={"run_id": r["id"], "binding": "true"}
                     ).json()["items"]
    disp = op.call("GET", "/v1/dispatch", params={"run_id": r["id"], "binding": "true"}
                   ).json()["items"][0]
    return Cleared(r, {p["bus"]: p["lmp_usd_per_mwh"] for p in prices},
                   {v["participant_id"]: v["p_mw"] for v in disp["virtual_generation"]},
                   {x["participant_id"]: x for x in disp["participants"]
                    if x["kind"] != "flexible_load"})


def _line(feeder: Feeder, c: Cleared) -> str:
    r = c.run
    t = _parse(r["interval_start"]).astimezone(feeder.tz)
    when = f"{t:%H:%M} {t.tzname()}"
    if r["status"] != "succeeded":
        return f"{when}  {r['status']:<9} {r.get('failure_reason') or ''}"
    check = r.get("centralized_check") or {}
    dev = check.get("relative_deviation")
    timing = "late" if r["late"] else "on time"
    if r["fallback"]:
        timing += f", fallback ({r['attempts'][0]['status']})"
    lmp = list(c.lmp.values())
    dev_text = f"{dev:.1e}" if dev is not None else "   -   "
    kit = "".join(f"G {x['p_mw']:.3f} MW  " if x["kind"] == "generator" else
                  f"B {x['p_mw']:+.3f} MW soc {x['soc_mwh']:.3f}  "
                  for x in c.devices.values())
    return (f"{when}  {r['price_source']:<11} {r['iterations'] or 0:>2} it  dev {dev_text}  "
            f"LMP {min(lmp):.1f}-{max(lmp):.1f} $/MWh  VG {sum(c.vg.values()):.3f} MW  "
            f"{kit}{timing}")


def _summary(cleared: list[Cleared]) -> dict[str, Any]:
    ok = [c for c in cleared if c.run["status"] == "succeeded"]
    devs = [c.run["centralized_check"]["relative_deviation"] for c in ok
            if (c.run.get("centralized_check") or {}).get("relative_deviation") is not None]
    vg_mwh = sum(sum(c.vg.values()) for c in ok) * INTERVAL / timedelta(hours=1)
    return {"intervals": len(cleared), "succeeded": len(ok),
            "on_time": sum(1 for c in ok if not c.run["late"]),
            "fallbacks": sum(1 for c in ok if c.run["fallback"]),
            "max_deviation": max(devs, default=0.0), "virtual_generation_mwh": vg_mwh}


def _device_summary(cleared: list[Cleared], kinds: dict[int, dict[str, Any]],
                    paid: dict[int, Decimal]) -> dict[str, Any]:
    """Per generator: the hours it ran and its energy; per battery: what it charged and
    discharged, its full cycles (discharged over its usable capacity) and its range of
    state of charge; each one's payments."""
    dt_h = INTERVAL / timedelta(hours=1)
    out = []
    for pid, p in kinds.items():
        rows = [c.devices[pid] for c in cleared if pid in c.devices]
        row: dict[str, Any] = {"participant_id": pid, "name": p["name"], "kind": p["kind"],
                               "payment_usd": str(paid.get(pid, Decimal(0)))}
        if p["kind"] == "generator":
            row |= {"hours": sum(dt_h for x in rows if x["p_mw"] > 1e-4),
                    "energy_mwh": sum(x["p_mw"] for x in rows) * dt_h}
        else:
            usable = p["soc_max_mwh"] - p["soc_min_mwh"]
            dis = sum(x["discharge_mw"] for x in rows) * dt_h
            socs = [x["soc_mwh"] for x in rows] or [p["soc_initial_mwh"]]
            row |= {"charged_mwh": sum(x["charge_mw"] for x in rows) * dt_h,
                    "discharged_mwh": dis, "cycles": dis / usable if usable > 0 else 0.0,
                    "soc_min_mwh": min(socs), "soc_max_mwh": max(socs)}
        out.append(row)
    return {"devices": out}
