"""A client generated from the OpenAPI document (openapi-python-client) runs the whole market
flow against a real ``dempc serve``: what the document says is what the service does.

The document (``app.openapi()``) is generated into a package with a name of its own, in a
temporary folder, while ``dempc serve`` starts (a replay of the shipped day at speed 0 with
no market clock: its time stands at 10:55 EDT, so the next open interval is 11:00 EDT and
nothing clears but what the operator asks for). Then, with only that package (its
``Client`` / ``AuthenticatedClient``, its ``api.*`` functions and its models; httpx only
inside it):

- the operator gets a token (client credentials, a form body) and registers a participant;
- the participant gets its own token, bids for the next open interval, posts a standing bid
  (a batch, with an Idempotency-Key: the retry answers the same bid), and a bid for a closed
  interval parses as the 409 problem;
- the operator clears the interval (202; the participant may not: the 403 problem) and reads
  the run until it has succeeded;
- the participant reads its binding and advisory prices, its dispatch (its cleared virtual
  generation, within [0, p_flex_mw] of the bid that applied) and its settlement: the payment
  is LMP x VG x 5/60 h to the cent.

If the generator warns (a piece of the document it could not express), the test fails with
its message: that is a defect of the document.
"""

from __future__ import annotations

import importlib
import json
import math
import os
import pkgutil
import shutil
import subprocess
import sys
import time
import uuid
from decimal import Decimal
from pathlib import Path
from types import ModuleType
from typing import Any
from zoneinfo import ZoneInfo

from market_api import (
    OPERATOR_ID,
    OPERATOR_SECRET,
    STEP,
    T0,
    market_client,
    start_serve,
    stop_serve,
)

EDT = ZoneInfo("America/New_York")
BUS = 6
P_FLEX_MW, P_FLEX_STANDING_MW = 0.05, 0.08
TIMEOUT_S = 30.0


def _generate(spec: dict[str, Any], folder: Path, name: str) -> subprocess.Popen:
    """Start openapi-python-client on ``spec`` into ``folder/name`` (a package)."""
    doc = folder / "openapi.json"
    doc.write_text(json.dumps(spec))
    bindir = Path(sys.executable).parent
    ruff = shutil.which("ruff", path=str(bindir)) or shutil.which("ruff")
    config = folder / "config.json"
    config.write_text(json.dumps({
        "project_name_override": name.replace("_", "-"), "package_name_override": name,
        # Absolute paths: the generator looks its hooks up on PATH (and warns without them).
        "post_hooks": [f"{ruff} check . --fix-only --extend-select=I", f"{ruff} format ."]
        if ruff else []}))
    return subprocess.Popen(
        [sys.executable, "-m", "openapi_python_client", "generate", "--path", str(doc),
         "--output-path", str(folder / "pkg" / name), "--meta", "none", "--config",
         str(config), "--overwrite"],
        cwd=folder, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env=os.environ | {"PATH": f"{bindir}{os.pathsep}{os.environ.get('PATH', '')}"})


class Generated:
    """The generated package: ``op("get_run")`` is the module of that operationId."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.package = importlib.import_module(name)
        self.models = importlib.import_module(f"{name}.models")
        api = importlib.import_module(f"{name}.api")
        self.ops: dict[str, ModuleType] = {}
        for info in pkgutil.walk_packages(api.__path__, f"{name}.api."):
            if not info.ispkg:
                self.ops[info.name.rsplit(".", 1)[1]] = importlib.import_module(info.name)

    def op(self, operation_id: str) -> ModuleType:
        assert operation_id in self.ops, sorted(self.ops)
        return self.ops[operation_id]

    def call(self, operation_id: str, client: Any, want: str, **kw: Any) -> Any:
        """``sync`` of the operation; its answer must parse as model ``want``."""
        got = self.op(operation_id).sync(client=client, **kw)
        assert isinstance(got, getattr(self.models, want)), (operation_id, got)
        return got


def _flow(g: Generated, base_url: str) -> None:
    m = g.models
    anon = g.package.Client(base_url=base_url, timeout=TIMEOUT_S,
                            raise_on_unexpected_status=True)
    assert g.call("check_liveness", anon, "HealthOut").status == "ok"
    clock = g.call("get_clock", anon, "ClockOut")
    t = clock.next_open_interval
    assert (clock.kind, t) == ("stepped", T0), (clock.kind, t)

    def login(client_id: str, secret: str) -> Any:
        tok = g.call("issue_token", anon, "TokenOut", body=m.TokenRequest(
            grant_type="client_credentials", client_id=client_id, client_secret=secret))
        assert tok.token_type == "Bearer" and tok.expires_in > 0
        return g.package.AuthenticatedClient(base_url=base_url, token=tok.access_token,
                                             timeout=TIMEOUT_S,
                                             raise_on_unexpected_status=True), tok

    op, tok = login(OPERATOR_ID, OPERATOR_SECRET)
    assert tok.scope == "operator"
    me = g.call("register_participant", op, "ParticipantCredentials",
                body=m.ParticipantIn(name="Lebanon High School", bus=BUS))
    assert (me.bus, me.enabled, me.kind) == (BUS, True, "flexible_load")
    pc, tok = login(me.client_id, me.client_secret)
    assert tok.scope == "participant"

    # Bids: one for t, a standing one (a batch of one, retried with its Idempotency-Key).
    r = g.op("post_bids").sync_detailed(client=pc, body=m.BidIn(
        interval_start=t, a_usd_per_mw2h=0.0, b_usd_per_mwh=5.0, c_usd_per_h=0.0,
        p_flex_mw=P_FLEX_MW))
    assert r.status_code == 201 and isinstance(r.parsed, m.BidsOut), r.content
    (interval_bid,) = r.parsed.bids
    assert interval_bid.interval_start == t and interval_bid.status == "active"
    standing = m.BidBatchIn(bids=[m.BidIn(standing=True, a_usd_per_mw2h=10.0,
                                          b_usd_per_mwh=8.0, c_usd_per_h=0.0,
                                          p_flex_mw=P_FLEX_STANDING_MW)])
    first = g.call("post_bids", pc, "BidsOut", body=standing, idempotency_key="standing-1")
    again = g.op("post_bids").sync_detailed(client=pc, body=standing,
                                            idempotency_key="standing-1")
    assert again.headers.get("idempotent-replayed") == "true"
    assert [b.id for b in again.parsed.bids] == [b.id for b in first.bids]
    assert first.bids[0].standing is True and first.bids[0].interval_start is None
    late = g.op("post_bids").sync_detailed(client=pc, body=m.BidIn(
        interval_start=t - STEP, a_usd_per_mw2h=0.0, b_usd_per_mwh=5.0, c_usd_per_h=0.0,
        p_flex_mw=P_FLEX_MW))
    assert late.status_code == 409 and late.parsed.status == 409, late.content
    assert late.parsed.type_.endswith("/gate-closed") and "has closed" in late.parsed.detail
    assert [e.pointer for e in late.parsed.errors] == ["/interval_start"]
    mine = g.call("list_bids", pc, "PageBidOut")
    assert sorted(b.id for b in mine.items) == sorted([interval_bid.id, first.bids[0].id])

    # The operator clears t (a participant may not: 403); the run is read until it has
    # succeeded.
    denied = g.op("request_run").sync_detailed(client=pc)
    assert denied.status_code == 403 and denied.parsed.status == 403, denied.content
    r = g.op("request_run").sync_detailed(client=op)
    assert r.status_code == 202 and isinstance(r.parsed, m.RunOut), r.content
    assert r.headers["location"] == f"/v1/runs/{r.parsed.id}"
    run = r.parsed
    assert run.interval_start == t and run.binding_interval == t
    deadline = time.monotonic() + 120
    while run.status not in ("succeeded", "failed") and time.monotonic() < deadline:
        time.sleep(0.05)
        run = g.call("get_run", op, "RunOut", run_id=run.id)
    assert run.status == "succeeded", (run.status, run.failure_reason)
    assert run.advisory_intervals == [t + k * STEP for k in range(1, run.horizon)]
    intervals = [t, *run.advisory_intervals]
    assert g.call("get_run", pc, "RunOut", run_id=run.id).id == run.id
    history = g.call("get_run_history", pc, "RunHistoryOut", run_id=run.id)
    assert history.iterations and all(
        math.isfinite(it["objective"]) for it in history.iterations)

    # Its prices at its bus: t binding, the rest of the horizon advisory, all finite.
    prices = g.call("list_prices", pc, "PagePriceOut", run_id=run.id, bus=BUS).items
    assert [p.interval_start for p in prices] == intervals
    assert [p.binding for p in prices] == [True] + [False] * (run.horizon - 1)
    assert all(math.isfinite(p.lmp_usd_per_mwh) and math.isfinite(p.lmp_q_usd_per_mvarh)
               and p.run_id == run.id and not p.stale for p in prices)
    binding = g.call("list_prices", pc, "PagePriceOut", start=t, end=t + STEP, bus=BUS,
                     binding=True).items
    assert [(p.interval_start, p.lmp_usd_per_mwh) for p in binding] == \
        [(t, prices[0].lmp_usd_per_mwh)]
    lmp = prices[0].lmp_usd_per_mwh

    # Its dispatch: only its own cleared VG, within [0, p_flex_mw] of the bid that applied.
    dispatch = g.call("list_dispatch", pc, "PageDispatchOut", run_id=run.id).items
    assert [d.interval_start for d in dispatch] == intervals
    for d in dispatch:
        assert d.buses == [] and d.generators == []
        (vg,) = d.virtual_generation
        flex = P_FLEX_MW if d.interval_start == t else P_FLEX_STANDING_MW
        assert (vg.participant_id, vg.bus) == (me.id, BUS)
        assert math.isfinite(vg.p_mw) and -1e-9 <= vg.p_mw <= vg.offered_mw + 1e-9
        assert 0 < vg.offered_mw <= flex + 1e-12
        assert vg.lmp_usd_per_mwh == next(p.lmp_usd_per_mwh for p in prices
                                          if p.interval_start == d.interval_start)
    assert [d.binding for d in dispatch] == [True] + [False] * (run.horizon - 1)
    vg_mw = dispatch[0].virtual_generation[0].p_mw
    assert vg_mw > 0.5 * P_FLEX_MW  # B = 5 $/MWh is far below the LMP: most of it clears

    # Its settlement for t's local day: payment = LMP x VG x 5/60 h.
    st = g.call("get_settlements", pc, "StatementOut", day=t.astimezone(EDT).date())
    (own,) = st.participants
    (row,) = own.intervals
    assert (own.participant_id, row.interval_start, row.run_id, row.bid_id) == \
        (me.id, t, run.id, interval_bid.id)
    assert (row.lmp_usd_per_mwh, row.virtual_generation_mw) == (lmp, vg_mw)
    expected = Decimal(repr(lmp)) * Decimal(repr(vg_mw)) * Decimal(5) / Decimal(60)
    assert abs(Decimal(row.payment_usd) - expected) < Decimal("0.005"), (row.payment_usd,
                                                                         expected)
    assert abs(Decimal(own.payment_usd) - expected) <= Decimal("0.005")  # to the cent
    assert Decimal(st.payment_usd) == Decimal(own.payment_usd)
    assert st.start <= t < st.end and st.hours == 24.0


def test_a_generated_client_runs_the_market_flow(tmp_path: Path) -> None:
    (tmp_path / "doc").mkdir()
    with market_client(tmp_path / "doc") as m:
        spec = m.app.openapi()
    name = f"dempc_generated_client_{uuid.uuid4().hex[:8]}"
    gen = _generate(spec, tmp_path, name)
    env = os.environ | {"DATABASE_URL": f"sqlite:///{tmp_path / 'serve.db'}",
                        "DEMPC_OPERATOR_CLIENT_ID": OPERATOR_ID,
                        "DEMPC_OPERATOR_CLIENT_SECRET": OPERATOR_SECRET,
                        "DEMPC_RATE_LIMIT_PER_MINUTE": "100000"}
    env.pop("DEMPC_DATABASE_URL", None)
    proc = None
    root = str(tmp_path / "pkg")
    try:
        proc, base_url, log_lines = start_serve(env, "--replay", T0.astimezone(EDT).date()
                                                .isoformat(), "--start", "11:00",
                                                "--speed", "0", "--no-scheduler")
        out, _ = gen.communicate(timeout=120)
        assert gen.returncode == 0, out
        assert "Warning" not in out and "Error" not in out, out
        assert (tmp_path / "pkg" / name / "client.py").is_file(), out
        sys.path.insert(0, root)
        _flow(Generated(name), base_url)
    finally:
        if gen.poll() is None:
            gen.kill()
            gen.wait()
        if proc is not None:
            stop_serve(proc)
        if root in sys.path:
            sys.path.remove(root)
        for mod in [k for k in sys.modules if k == name or k.startswith(name + ".")]:
            del sys.modules[mod]
