"""The dashboard and the portal in a real browser: Debian's Chromium (/usr/bin/chromium)
driven by Playwright for Python, against the service over real HTTP on the stepped replay
clock (``--replay --speed 0``: the scheduler moves the clock gate to gate once the devices
have bid).

The market of this module: three participants; the operator clears 11:00 EDT, the service
is then "down" for two intervals (the scheduler records them missed), and the scheduler
clears the following intervals as the participants bid, one of them on an infeasible load
forecast (it falls back to the previous plan). ALADIN runs are checked against the
centralized solve.

Screenshots go to ``build/screenshots/`` (or ``$DEMPC_SCREENSHOT_DIR``): look at them.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo

import httpx
import pytest
from market_api import (
    OPERATOR_ID,
    OPERATOR_SECRET,
    REPO,
    STEP,
    T0,
    MarketClient,
    bid,
    live_market,
)

from app.clock import iso
from app.scheduler import Scheduler

CHROMIUM = "/usr/bin/chromium"
playwright_api = pytest.importorskip("playwright.sync_api")
if not Path(CHROMIUM).exists():
    pytest.skip("Debian's chromium is not installed (.ci/run installs it: apt-get install "
                "chromium chromium-driver)", allow_module_level=True)

# As root and on a machine with no network: no sandbox, no GPU, no calls home.
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
SHOTS = Path(os.environ.get("DEMPC_SCREENSHOT_DIR", REPO / "build" / "screenshots"))
DESKTOP, PHONE = {"width": 1280, "height": 900}, {"width": 390, "height": 844}
# (A name with markup in it is shown as text, never as markup.)
PEOPLE = ((2, "Dartmouth dorm"), (6, "Lebanon High School"), (10, "Co-op <b>market</b> & deli"))


def _t(s: str) -> datetime:
    return datetime.fromisoformat(s.replace("Z", "+00:00"))


@dataclass
class Live:
    url: str
    m: MarketClient
    participants: list[dict[str, Any]]
    headers: list[dict[str, str]]
    scheduler: Scheduler

    def api(self, path: str, headers: dict[str, str] | None = None, **params: Any) -> Any:
        r = self.m.client.get(path, params=params, headers=headers or self.m.operator())
        assert r.status_code == 200, r.text
        return r.json()

    def step(self, infeasible: bool = False) -> dict[str, Any]:
        """The devices bid for the next open interval; the scheduler clears it. Returns the
        run once published (and, for ALADIN, checked against the centralized solve)."""
        t = self.api("/v1/clock")["next_open_interval"]
        if infeasible:  # 20 MW at bus 6: more than the substation can import
            r = self.m.client.post("/v1/forecasts", headers=self.m.operator(), json={
                "interval_start": t, "bus": 6, "load_p_mw": 20.0, "load_q_mvar": 10.0})
            assert r.status_code == 201, r.text
        for h in self.headers:
            r = self.m.client.post("/v1/bids", json=bid(_t(t), p_flex_mw=0.15), headers=h)
            assert r.status_code == 201, r.text
        return self.wait_for(t)

    def wait_for(self, t: str, timeout_s: float = 300) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            runs = self.api("/v1/runs", start=t, end=iso(_t(t) + STEP))["items"]
            if runs and runs[0]["status"] in ("succeeded", "failed") and (
                    runs[0]["price_source"] != "aladin" or runs[0]["centralized_check"]):
                return runs[0]
            time.sleep(0.1)
        raise AssertionError(f"no run published for {t}")


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    tmp = tmp_path_factory.mktemp("browser")
    with live_market(tmp, centralized_check=True) as (url, m):
        ps = [m.register(bus=b, name=n) for b, n in PEOPLE]
        hs = [m.login(p) for p in ps]
        for h in hs:
            assert m.client.post("/v1/bids", json=bid(T0), headers=h).status_code == 201
        first = m.clear()  # the operator clears 11:00 by hand
        assert first["status"] == "succeeded"
        # The service is down for two intervals; the scheduler then records them missed.
        m.clock.advance(3 * STEP)
        sched = Scheduler(m.app.state.market, wait_for=("bids",), ready_timeout_s=900)
        sched.start()
        live = Live(url, m, ps, hs, sched)
        try:
            live.step()
            fallback = live.step(infeasible=True)
            assert fallback["price_source"] == "previous_plan", fallback
            live.step()
            yield live
        finally:
            sched.stop()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    SHOTS.mkdir(parents=True, exist_ok=True)
    with playwright_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        yield b
        b.close()


class Page:
    """A browser tab of its own (own cookies) that records every script error and every
    request, so a test can check that none failed and nothing left the machine."""

    def __init__(self, browser: Any, live: Live, viewport: dict[str, int]) -> None:
        self.live = live
        self.context = browser.new_context(viewport=viewport)
        self.page = self.context.new_page()
        self.page.set_default_timeout(30_000)
        self.errors: list[str] = []
        self.requests: list[str] = []
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        # (An answer of 4xx is logged as "Failed to load resource": the tests check those.)
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error"
                     and not m.text.startswith("Failed to load resource") else None)
        self.page.on("request", lambda r: self.requests.append(r.url))

    def sign_in(self, client_id: str, secret: str) -> None:
        self.page.goto(self.live.url + "/login")
        self.page.fill("#client_id", client_id)
        self.page.fill("#client_secret", secret)
        self.page.click("#sign-in")

    def shot(self, name: str, full: bool = True) -> Path:
        path = SHOTS / name
        self.page.screenshot(path=str(path), full_page=full)
        return path

    def close(self) -> None:
        assert not self.errors, self.errors
        off = [u for u in self.requests if not u.startswith(self.live.url)
               and not u.startswith("data:")]
        assert not off, f"requests off the machine: {off}"
        self.context.close()


@pytest.fixture
def tab(browser: Any, live: Live) -> Iterator[Page]:
    t = Page(browser, live, DESKTOP)
    yield t
    t.close()


def _dashboard(tab: Page) -> Any:
    tab.sign_in(OPERATOR_ID, OPERATOR_SECRET)
    tab.page.wait_for_url("**/dashboard")
    tab.page.wait_for_selector("#participants-table tbody tr")
    return tab.page


def test_wrong_credentials_show_an_error_not_a_blank_page(tab: Page) -> None:
    tab.sign_in(OPERATOR_ID, "not-the-operator-secret")
    err = tab.page.locator("#login-error")
    assert err.is_visible()
    assert "Wrong client ID or client secret" in err.inner_text()
    assert tab.page.url.endswith("/login")
    assert tab.page.get_attribute("#client_id", "aria-invalid") == "true"
    assert tab.page.input_value("#client_id") == OPERATOR_ID  # kept, the secret is not
    assert tab.page.input_value("#client_secret") == ""
    assert not any(c["name"] == "dempc_session" for c in tab.context.cookies())
    tab.shot("login-wrong-credentials.png")


def test_the_session_cookie_is_http_only_and_same_site_strict(tab: Page, live: Live) -> None:
    _dashboard(tab)
    (c,) = [c for c in tab.context.cookies() if c["name"] == "dempc_session"]
    assert c["httpOnly"] and c["sameSite"] == "Strict" and c["path"] == "/"
    assert not c["secure"]  # served over plain HTTP here; over TLS it is Secure
    assert tab.page.evaluate("document.cookie").find("dempc_session") < 0  # no script sees it
    # The pages' own API calls use it; a state-changing one without the CSRF header is 403.
    r = tab.page.request.post(live.url + "/v1/market/suspend", data={"reason": "csrf test"})
    assert r.status == 403 and r.json()["errors"][0]["header"] == "X-CSRF-Token"
    assert live.api("/v1/market")["suspended"] is False


def test_the_dashboard_shows_the_feeder_coloured_by_lmp_with_voltage_on_hover(
        tab: Page, live: Live) -> None:
    page = _dashboard(tab)
    feeder = live.api("/v1/feeder")
    assert page.locator("#oneline .bus").count() == len(feeder["buses"]) == 13
    assert page.locator("#oneline .branch").count() == len(feeder["branches"])
    assert page.locator("#oneline .branch.tie").count() == 1
    assert page.locator("#oneline [data-area]").count() == 2
    assert page.locator("#oneline .participant").count() == 3
    assert page.locator("#participants-table b, #oneline b").count() == 0
    assert PEOPLE[2][1] in page.inner_text("#participants-table")
    assert page.locator("#oneline .participant", has_text=PEOPLE[2][1]).count() == 1
    # The colours are the binding interval's LMPs (the newest run's), and differ by bus.
    newest = live.api("/v1/runs", status="succeeded", limit=1)["items"][0]
    prices = {p["bus"]: p["lmp_usd_per_mwh"] for p in live.api(
        "/v1/prices", run_id=newest["id"], binding="true")["items"]}
    page.wait_for_function("id => document.querySelector('#diagram-interval')"
                           ".textContent.includes('run ' + id)", arg=newest["id"])
    fills = set()
    for b in (0, 6, 12):
        g = page.locator(f'#oneline .bus[data-bus="{b}"]')
        assert float(g.get_attribute("data-lmp")) == pytest.approx(prices[b], abs=1e-9)
        fills.add(g.locator("circle").get_attribute("fill"))
    assert len(fills) == 3 and "#ccc" not in fills
    # |V| on hover, as the run's dispatch has it.
    disp = live.api("/v1/dispatch", run_id=newest["id"], binding="true")["items"][0]
    vm6 = next(b["vm_pu"] for b in disp["buses"] if b["bus"] == 6)
    page.hover('#oneline .bus[data-bus="6"] circle')
    tip = page.locator("#bus-tip")
    assert tip.is_visible()
    text = tip.inner_text()
    assert f"|V| {vm6:.4f} pu" in text and f"LMP {prices[6]:.2f} $/MWh" in text
    assert "Lebanon High School" in text
    tab.shot("dashboard-bus-hover.png", full=False)
    # The day's charts: uPlot drew them (a canvas each, a legend with every series).
    for chart, series in (("chart-lmp", 14), ("chart-power", 4), ("chart-vg", 4)):
        assert page.locator(f"#{chart} canvas").count() == 1
        assert page.locator(f"#{chart} .u-legend .u-series").count() == series + 1
    # The last run, as the API has it.
    last = live.api("/v1/runs", limit=1)["items"][0]
    assert page.inner_text("#last-run-id") == f"#{last['id']}"
    assert page.inner_text("#last-run-source") == last["price_source"]
    tab.shot("dashboard-1280.png")


def test_the_runs_list_marks_missed_and_fallback_runs(tab: Page, live: Live) -> None:
    page = _dashboard(tab)
    runs = live.api("/v1/runs")["items"]
    missed = [r for r in runs if r["status"] == "missed"]
    fallback = [r for r in runs if r["fallback"]]
    assert len(missed) == 2 and len(fallback) == 1
    rows = page.locator("#runs-table tbody tr")
    assert rows.count() == len(runs)
    for r in missed:
        row = page.locator(f'#runs-table tr[data-key="{r["id"]}"]')
        assert "missed" in row.get_attribute("class")
        assert row.locator(".badge.missed").count() == 1
    row = page.locator(f'#runs-table tr[data-key="{fallback[0]["id"]}"]')
    assert "fallback" in row.get_attribute("class")
    assert row.locator(".badge.fallback").count() == 1
    assert "previous_plan" in row.inner_text()


def test_the_page_changes_after_the_next_run_without_a_reload(tab: Page, live: Live) -> None:
    page = _dashboard(tab)
    before = int(page.inner_text("#last-run-id").lstrip("#"))
    page.evaluate("window.__same_page = true")  # gone if the page were reloaded
    run = live.step()
    assert run["id"] > before
    page.wait_for_function("id => document.querySelector('#last-run-id').textContent === "
                           "'#' + id", arg=run["id"], timeout=60_000)
    assert page.evaluate("window.__same_page") is True
    assert page.locator(f'#runs-table tr[data-key="{run["id"]}"]').count() == 1
    assert f"run {run['id']}" in page.inner_text("#diagram-interval")
    assert "Run " in page.inner_text("#live")  # announced to screen readers
    page.wait_for_function("() => !document.querySelector('#last-run').textContent"
                           ".includes('not checked')")
    tab.shot("dashboard-after-next-run.png")


def test_a_runs_convergence_opens_with_its_iterations(tab: Page, live: Live) -> None:
    page = _dashboard(tab)
    run = next(r for r in live.api("/v1/runs")["items"] if r["price_source"] == "aladin"
               and r["centralized_check"])
    history = live.api(f"/v1/runs/{run['id']}/history")["iterations"]
    page.click(f'.convergence-button[data-run="{run["id"]}"]')
    panel = page.locator("#convergence")
    panel.wait_for(state="visible")
    page.wait_for_function("n => document.querySelectorAll('#convergence-table tbody tr')"
                           ".length === n", arg=len(history))
    assert page.inner_text("#convergence-run") == f"#{run['id']}"
    assert page.locator("#chart-convergence canvas").count() == 1
    ref = run["centralized_check"]["objective_usd_per_h"]
    last = page.locator("#convergence-table tbody tr").last.locator("td")
    assert float(last.nth(1).inner_text()) == pytest.approx(history[-1]["objective"], abs=1e-6)
    gap = abs(history[-1]["objective"] - ref) / abs(ref)
    assert float(last.nth(2).inner_text()) == pytest.approx(gap, rel=0.06)
    assert float(last.nth(3).inner_text()) == pytest.approx(
        history[-1]["consensus_violation"], rel=0.06)
    assert page.evaluate("document.activeElement.id") == "convergence-title"
    panel.screenshot(path=str(SHOTS / "run-convergence.png"))


def _portal(tab: Page, who: dict[str, Any]) -> Any:
    tab.sign_in(who["client_id"], who["client_secret"])
    tab.page.wait_for_url("**/portal")
    tab.page.wait_for_selector("#prices-table tbody tr")
    return tab.page


def test_a_participant_posts_a_bid_through_the_form_and_sees_it(tab: Page, live: Live) -> None:
    me = live.participants[1]
    page = _portal(tab, me)
    assert me["name"] in page.inner_text("#portal-title")
    # Bad input: the API's problem names the field, and the form marks it.
    page.fill("#bid-p", "-1")
    page.click("#bid-submit")
    page.wait_for_selector("#bid-result.bad")
    assert "Most you give up" in page.inner_text("#bid-result")
    assert page.get_attribute("#bid-p", "aria-invalid") == "true"
    tab.shot("portal-bid-refused.png", full=False)
    # A good one, for the second open interval.
    interval = page.locator("#bid-interval option").nth(2).get_attribute("value")
    page.select_option("#bid-interval", interval)
    page.fill("#bid-a", "12.5")
    page.fill("#bid-b", "41")
    page.fill("#bid-p", "0.27")
    page.click("#bid-submit")
    page.wait_for_selector("#bid-result.ok")
    stored = max(live.api("/v1/bids", headers=live.headers[1], limit=1000)["items"],
                 key=lambda b: b["id"])
    assert (stored["interval_start"], stored["a_usd_per_mw2h"], stored["b_usd_per_mwh"],
            stored["p_flex_mw"]) == (interval, 12.5, 41.0, 0.27)
    assert f"Bid #{stored['id']} accepted" in page.inner_text("#bid-result")
    row = page.locator(f'#bids-table tr[data-key="{stored["id"]}"]')
    assert row.count() == 1 and "0.270" in row.inner_text() and "12.50" in row.inner_text()
    assert page.get_attribute("#bid-p", "aria-invalid") is None
    # Its prices, cleared virtual generation and settlement are the API's.
    st = live.api("/v1/settlements", headers=live.headers[1], day="2026-07-15")
    assert page.inner_text("#settle-payment") == f"${float(st['payment_usd']):.2f}"
    prices = live.api("/v1/prices", headers=live.headers[1], bus=6)["items"]
    assert page.locator("#prices-table tbody tr").count() == len(prices)
    assert page.locator("#prices-table .badge.binding").count() == sum(
        p["binding"] for p in prices)
    assert page.locator("#vg-table tbody tr").count() >= 1
    tab.shot("portal-1280.png")


def test_the_portal_follows_the_next_run_without_a_reload(tab: Page, live: Live) -> None:
    page = _portal(tab, live.participants[1])
    page.evaluate("window.__same_page = true")
    run = live.step()
    binding = f"{_local(run['interval_start'])}"
    page.wait_for_function(  # the new binding interval heads the prices and VG tables
        "t => [...document.querySelectorAll('#prices-table tr.current td, #vg-table tr.current"
        " td')].filter(td => td.textContent.startsWith(t)).length === 2", arg=binding,
        timeout=60_000)
    assert page.evaluate("window.__same_page") is True
    vg = live.api("/v1/dispatch", headers=live.headers[1], run_id=run["id"], binding="true")
    mine = vg["items"][0]["virtual_generation"][0]["p_mw"]
    row = page.locator("#vg-table tr.current td")
    assert float(row.nth(1).inner_text()) == pytest.approx(mine, abs=5e-5)


def _local(t: str) -> str:
    """HH:MM of an interval's start in the feeder's time, as the pages show it."""
    return _t(t).astimezone(ZoneInfo("America/New_York")).strftime("%H:%M")


def test_a_participant_cannot_reach_another_participants_data(tab: Page, live: Live) -> None:
    me, other = live.participants[1], live.participants[0]
    page = _portal(tab, me)
    text = page.inner_text("body")
    assert other["name"] not in text and PEOPLE[2][1] not in text
    page.goto(live.url + "/dashboard")  # the operator's page: back to the portal
    assert page.url.endswith("/portal")
    req = page.request  # the session's cookie, as the page's scripts would send it
    assert req.get(live.url + "/v1/overview").status == 403
    assert req.get(live.url + f"/v1/participants/{other['id']}").status in (403, 404)
    assert [p["participant_id"] for p in req.get(live.url + "/v1/feeder").json()[
        "participants"]] == [me["id"]]
    # Naming another participant in a query is 403 (not one's own data with 200).
    assert req.get(live.url + "/v1/bids", params={"participant_id": other["id"]}).status == 403
    assert req.get(live.url + "/v1/settlements", params={
        "day": "2026-07-15", "participant_id": other["id"]}).status == 403
    st = req.get(live.url + "/v1/settlements", params={"day": "2026-07-15"}).json()
    assert [p["participant_id"] for p in st["participants"]] in ([me["id"]], [])
    vg = req.get(live.url + "/v1/dispatch").json()["items"]
    assert all(v["participant_id"] == me["id"] for i in vg for v in i["virtual_generation"])


def test_keyboard_alone_signs_in_and_reaches_buses_and_a_runs_convergence(
        tab: Page, live: Live) -> None:
    page = tab.page
    page.goto(live.url + "/login")
    # autofocus: Chromium focuses the candidate at its next rendering update, which
    # can come after the load event goto waits for; without the attribute this times out
    page.wait_for_function("() => document.activeElement.id === 'client_id'", timeout=5000)
    page.keyboard.type(OPERATOR_ID)
    page.keyboard.press("Tab")
    page.keyboard.type(OPERATOR_SECRET)
    page.keyboard.press("Enter")
    page.wait_for_url("**/dashboard")
    page.wait_for_selector("#runs-table .convergence-button")
    page.keyboard.press("Tab")
    assert page.evaluate("document.activeElement.className") == "skip"
    seen: list[str] = []
    for _ in range(40):  # Tab on until a bus of the diagram has the focus
        page.keyboard.press("Tab")
        seen.append(page.evaluate("document.activeElement.id || document.activeElement"
                                  ".getAttribute('class') || document.activeElement.tagName"))
        if page.evaluate("document.activeElement.classList.contains('bus')"):
            break
    else:
        raise AssertionError(f"no bus reached by Tab: {seen}")
    assert "sign-out" in seen  # the header's button came first
    assert page.locator("#bus-tip").is_visible()
    assert "|V|" in page.inner_text("#bus-tip")
    bus = page.evaluate("document.activeElement.dataset.bus")
    assert f"Bus {bus} " in page.inner_text("#bus-tip")
    tab.shot("dashboard-keyboard-focus.png", full=False)
    for _ in range(80):  # on to the first run's Convergence button, and Enter
        page.keyboard.press("Tab")
        if page.evaluate("document.activeElement.classList.contains('convergence-button')"):
            break
    else:
        raise AssertionError("no Convergence button reached by Tab")
    run = page.evaluate("document.activeElement.dataset.run")
    page.keyboard.press("Enter")
    page.locator("#convergence").wait_for(state="visible")
    page.wait_for_function("() => document.activeElement.id === 'convergence-title'")
    assert page.inner_text("#convergence-run") == f"#{run}"


def test_a_phone_width_fits_both_pages(browser: Any, live: Live) -> None:
    for who, name in ((None, "dashboard-390.png"),
                      (live.participants[1], "portal-390.png")):
        t = Page(browser, live, PHONE)
        try:
            if who is None:
                _dashboard(t)
            else:
                _portal(t, who)
            _fits_the_phone(t, name)
        finally:
            t.close()


def _fits_the_phone(t: Any, name: str) -> None:
    """The page is no wider than the phone, nor is any of its charts; a screenshot."""
    t.page.wait_for_timeout(300)  # the charts follow the width
    page = t.page
    assert page.evaluate("document.documentElement.scrollWidth") <= PHONE["width"]
    for chart in page.locator(".chart canvas").all():
        box = chart.bounding_box()
        assert box is not None and box["x"] >= 0
        assert box["x"] + box["width"] <= PHONE["width"] + 1
    t.shot(name)


def test_signing_out_ends_the_session(tab: Page, live: Live) -> None:
    page = _dashboard(tab)
    (cookie,) = [c for c in tab.context.cookies() if c["name"] == "dempc_session"]
    page.click("#sign-out")
    page.wait_for_url("**/login?signed_out=1")
    assert "signed out" in page.inner_text("#login-notice")
    page.goto(live.url + "/dashboard")
    assert "/login" in page.url
    # The old cookie no longer opens anything, and bearer tokens still work.
    r = httpx.get(live.url + "/v1/runs", cookies={"dempc_session": cookie["value"]})
    assert r.status_code == 401
    assert live.api("/v1/runs", limit=1)["items"]


def test_the_dashboard_shows_a_banner_while_the_market_is_degraded(
        browser: Any, tmp_path: Path) -> None:
    """A market of its own (centralized): three runs in a row fall back to the previous plan
    (an infeasible forecast each), and the dashboard shows the banner with the reason; the
    next good run takes it away, without a reload."""
    with live_market(tmp_path, method="centralized", rate_limit_per_minute=0) as (url, m):
        m.register(bus=2, name="Dartmouth dorm")  # a row in the participants' table
        assert m.clear()["price_source"] == "centralized"
        for k in range(1, 4):
            r = m.client.post("/v1/forecasts", headers=m.operator(), json={
                "interval_start": iso(T0 + k * STEP), "bus": 6, "load_p_mw": 20.0,
                "load_q_mvar": 10.0})
            assert r.status_code == 201, r.text
        t = Page(browser, Live(url, m, [], [], Scheduler(m.app.state.market)), DESKTOP)
        try:
            page = _dashboard(t)
            banner = page.locator("#market-degraded")
            assert not banner.is_visible()  # healthy: nothing shown
            for _ in range(2):
                m.clock.advance(STEP)
                assert m.clear()["price_source"] == "previous_plan"
            page.wait_for_function("() => document.body.dataset.lastRun === '3'")
            assert not banner.is_visible()  # two in a row: not yet
            m.clock.advance(STEP)
            assert m.clear()["price_source"] == "previous_plan"
            banner.wait_for(state="visible", timeout=60_000)
            text = banner.inner_text()
            assert "Market degraded" in text and "3 runs in a row" in text
            assert "prices from previous_plan" in text
            assert banner.get_attribute("role") == "alert"
            t.shot("dashboard-degraded.png", full=False)
            page.evaluate("window.__same_page = true")
            m.clock.advance(STEP)
            assert m.clear()["price_source"] == "centralized"
            banner.wait_for(state="hidden", timeout=60_000)
            assert page.evaluate("window.__same_page") is True
            assert page.inner_text("#market-degraded-reason") == ""
        finally:
            t.close()


# ---------------------------------------------------------------- generators and batteries
#
# A market of their own (the scheduler of the module's market waits for every participant's
# bid): a flexible load, a battery and a generator. The battery and the generator post their
# bids through the portal's form (standing: the battery's wear, the generator's quadratic
# offer); the operator then clears three intervals.

BATTERY = {"name": "Co-op battery", "bus": 9, "kind": "storage", "energy_mwh": 0.5,
           "charge_mw": 0.25, "discharge_mw": 0.25, "charge_efficiency": 0.95,
           "discharge_efficiency": 0.95, "soc_min_mwh": 0.05}
GENERATOR = {"name": "Hospital CHP", "bus": 4, "kind": "generator", "p_max_mw": 0.3,
             "q_min_mvar": -0.1, "q_max_mvar": 0.1}
DAY = {"start": "2026-07-15T04:00:00Z", "end": "2026-07-16T04:00:00Z"}  # 2026-07-15, EDT


@dataclass
class Devices:
    live: Live
    battery: dict[str, Any]
    generator: dict[str, Any]

    def headers(self, who: dict[str, Any]) -> dict[str, str]:
        return self.live.m.login(who)

    def binding(self, who: dict[str, Any]) -> list[dict[str, Any]]:
        """Its own rows of the day's binding dispatch, as GET /v1/dispatch has them."""
        items = self.live.api("/v1/dispatch", headers=self.headers(who), binding="true",
                              limit=1000, **DAY)["items"]
        return [p | {"interval_start": i["interval_start"]} for i in items
                for p in i["participants"] if p["participant_id"] == who["id"]]


def _post_through_the_form(tab: Page, who: dict[str, Any], fields: dict[str, str]) -> None:
    """Its standing bid, through its portal's form (before any run: no prices yet)."""
    tab.sign_in(who["client_id"], who["client_secret"])
    tab.page.wait_for_url("**/portal")
    page = tab.page
    page.wait_for_selector("#bid-interval[data-filled]")
    page.select_option("#bid-interval", "standing")
    for selector, value in fields.items():
        page.fill(selector, value)
    page.click("#bid-submit")
    page.wait_for_selector("#bid-result.ok")


@pytest.fixture(scope="module")
def devices(tmp_path_factory: pytest.TempPathFactory, browser: Any) -> Iterator[Devices]:
    tmp = tmp_path_factory.mktemp("devices")
    with live_market(tmp) as (url, m):
        load = m.register(bus=2, name="Dartmouth dorm")
        assert m.client.post("/v1/bids", json=bid(None), headers=m.login(load)).status_code == 201
        made = []
        for body in (BATTERY, GENERATOR):
            r = m.client.post("/v1/participants", json=body, headers=m.operator())
            assert r.status_code == 201, r.text
            made.append(r.json())
        live = Live(url, m, [load, *made], [], Scheduler(m.app.state.market))
        d = Devices(live, *made)
        for who, fields in ((d.battery, {"#bid-b": "4"}),
                            (d.generator, {"#bid-a": "30", "#bid-b": "20", "#bid-c": "0"})):
            t = Page(browser, live, DESKTOP)
            try:
                _post_through_the_form(t, who, fields)
            finally:
                t.close()
        (wear,) = live.api("/v1/bids", headers=d.headers(d.battery))["items"]
        assert (wear["standing"], wear["b_usd_per_mwh"], wear["soc_target_mwh"]) == (
            True, 4.0, None)
        (offer,) = live.api("/v1/bids", headers=d.headers(d.generator))["items"]
        assert (offer["standing"], offer["a_usd_per_mw2h"], offer["b_usd_per_mwh"],
                offer["c_usd_per_h"], offer["p_flex_mw"]) == (True, 30.0, 20.0, 0.0, None)
        for k in range(3):  # 11:00, 11:05 and 11:10 EDT
            if k:
                m.clock.advance(STEP)
            assert m.clear()["status"] == "succeeded"
        yield d


def _cleared(d: Devices) -> int:
    """How many binding intervals the runs have cleared (every run succeeded)."""
    return sum(r["status"] == "succeeded" for r in d.live.api("/v1/runs")["items"])


def test_a_batterys_portal_charts_its_state_of_charge_per_binding_interval(
        browser: Any, devices: Devices) -> None:
    d = devices
    t = Page(browser, d.live, DESKTOP)
    try:
        page = _portal(t, d.battery)
        assert "battery" in page.inner_text("#portal-title")
        # Its ratings; a form of its kind's fields (its wear, a target), none of a load's.
        ratings = page.inner_text("#ratings")
        assert "0.5 MWh" in ratings and "0.05 MWh" in ratings and "0.95" in ratings
        assert page.locator("#bid-b").count() == 1 and page.locator("#bid-soc-target").count() == 1
        assert page.locator("#bid-p, #bid-a, #bid-c").count() == 0
        assert page.locator("#bid-form label[for='bid-soc-target']").count() == 1
        # A target outside its state-of-charge limits: refused, the field marked.
        page.fill("#bid-soc-target", "0.9")
        page.click("#bid-submit")
        page.wait_for_selector("#bid-result.bad")
        assert "State of charge at the end" in page.inner_text("#bid-result")
        assert page.get_attribute("#bid-soc-target", "aria-invalid") == "true"
        assert "bid-soc-target-hint" in page.get_attribute("#bid-soc-target", "aria-describedby")
        page.fill("#bid-soc-target", "")
        # The state-of-charge chart: one point per binding interval cleared, the last one's
        # value the dispatch's.
        rows = d.binding(d.battery)
        n = _cleared(d)
        assert len(rows) == n >= 3
        page.wait_for_function("n => document.querySelector('#chart-soc').dataset.points "
                               "=== String(n)", arg=n)
        chart = page.locator("#chart-soc")
        assert chart.locator("canvas").count() == 1
        legend = chart.locator(".u-legend .u-series")
        assert legend.count() == 6  # time, the SOC, its two limits, charge and discharge
        assert "least" in legend.nth(2).inner_text() and "most" in legend.nth(3).inner_text()
        assert float(chart.get_attribute("data-soc-min-mwh")) == 0.05
        assert float(chart.get_attribute("data-soc-max-mwh")) == 0.5
        last = rows[-1]
        assert chart.get_attribute("data-last-interval") == last["interval_start"]
        assert float(chart.get_attribute("data-last-soc-mwh")) == pytest.approx(
            last["soc_mwh"], abs=5e-4)
        assert page.inner_text("#soc-last") == f"{last['soc_mwh']:.3f} MWh"
        assert page.locator("#storage-table tbody tr").count() == n
        newest = page.locator("#storage-table tbody tr").first.locator("td")
        assert float(newest.nth(5).inner_text()) == pytest.approx(last["soc_mwh"], abs=5e-5)
        assert float(newest.nth(2).inner_text()) == pytest.approx(last["discharge_mw"],
                                                                  abs=5e-5)
        # Its statement: energy out (discharged) and in (charged), per interval and the day's.
        st = d.live.api("/v1/settlements", headers=d.headers(d.battery), day="2026-07-15")
        (mine,) = st["participants"]
        assert mine["kind"] == "storage"
        assert page.inner_text("#settle-energy-out") == f"{float(mine['energy_out_mwh']):.4f} MWh"
        assert page.inner_text("#settle-energy-in") == f"{float(mine['energy_in_mwh']):.4f} MWh"
        head = page.locator("#settlements-table thead").inner_text()
        assert "Out (discharged), MWh" in head and "In (charged), MWh" in head
        row = page.locator("#settlements-table tbody tr").first.locator("td")
        assert float(row.nth(2).inner_text()) == pytest.approx(
            mine["intervals"][-1]["p_out_mw"] * 5 / 60, abs=5e-5)
        assert float(row.nth(3).inner_text()) == pytest.approx(
            mine["intervals"][-1]["p_in_mw"] * 5 / 60, abs=5e-5)
        t.shot("portal-battery-1280.png")
    finally:
        t.close()


def test_a_generators_portal_shows_its_output_next_to_its_lmp(
        browser: Any, devices: Devices) -> None:
    d = devices
    t = Page(browser, d.live, DESKTOP)
    try:
        page = _portal(t, d.generator)
        assert "generator" in page.inner_text("#portal-title")
        assert "0.3 MW" in page.inner_text("#ratings")
        assert page.locator("#bid-p, #bid-soc-target").count() == 0
        rows = d.binding(d.generator)
        n = _cleared(d)
        assert len(rows) == n >= 3
        page.wait_for_function("n => document.querySelector('#chart-output').dataset.points "
                               "=== String(n)", arg=n)
        assert page.locator("#chart-output canvas").count() == 1
        last = rows[-1]
        assert last["p_mw"] > 0.01  # it produced: its offer is below the feeder's prices
        assert page.inner_text("#output-last-p") == f"{last['p_mw']:.3f} MW"
        assert page.inner_text("#output-last-q") == f"{last['q_mvar']:.3f} Mvar"
        table = page.locator("#output-table tbody tr")
        assert table.count() == n
        newest = table.first.locator("td")
        assert newest.nth(0).inner_text().startswith(_local(last["interval_start"]))
        assert float(newest.nth(1).inner_text()) == pytest.approx(last["p_mw"], abs=5e-5)
        assert float(newest.nth(4).inner_text()) == pytest.approx(last["lmp_usd_per_mwh"],
                                                                  abs=5e-3)
        (offer,) = [b for b in d.live.api("/v1/bids", headers=d.headers(d.generator))["items"]
                    if b["standing"]]
        assert "standing" in page.locator(f'#bids-table tr[data-key="{offer["id"]}"]').inner_text()
        st = d.live.api("/v1/settlements", headers=d.headers(d.generator), day="2026-07-15")
        assert page.inner_text("#settle-energy-out") == \
            f"{float(st['participants'][0]['energy_out_mwh']):.4f} MWh"
        t.shot("portal-generator-1280.png")
    finally:
        t.close()


def test_a_generators_step_offer_through_the_form(browser: Any, devices: Devices) -> None:
    d = devices
    t = Page(browser, d.live, DESKTOP)
    try:
        page = _portal(t, d.generator)
        assert page.locator("#steps-fields").is_hidden()
        # A derate above its rating: refused, the field named and marked.
        page.fill("#bid-pmax", "5")
        page.click("#bid-submit")
        page.wait_for_selector("#bid-result.bad")
        assert "Derate" in page.inner_text("#bid-result")
        assert page.get_attribute("#bid-pmax", "aria-invalid") == "true"
        assert page.evaluate("document.activeElement.id") == "bid-pmax"
        page.fill("#bid-pmax", "")
        # Steps, chosen by keyboard: prices that do not increase are refused at the step.
        page.focus("#offer-quadratic")
        page.keyboard.press("ArrowDown")
        assert page.is_checked("#offer-steps")
        assert page.locator("#quadratic-fields").is_hidden()
        interval = page.locator("#bid-interval option").nth(2).get_attribute("value")
        page.select_option("#bid-interval", interval)
        for k, (mw, usd) in enumerate((("0.1", "30"), ("0.15", "25"))):
            page.fill(f"#bid-step-{k}-mw", mw)
            page.fill(f"#bid-step-{k}-usd", usd)
        page.click("#bid-submit")
        page.wait_for_selector("#bid-result.bad")
        assert page.get_attribute("#bid-step-1-usd", "aria-invalid") == "true"
        assert "Step 2, $/MWh" in page.inner_text("#bid-result")
        assert page.get_attribute("#bid-pmax", "aria-invalid") is None
        page.fill("#bid-step-1-usd", "55")
        page.click("#add-step")  # a fourth row (an empty one is no step)
        assert page.evaluate("document.activeElement.id") == "bid-step-3-mw"
        page.click("#bid-submit")
        page.wait_for_selector("#bid-result.ok")
        stored = max(d.live.api("/v1/bids", headers=d.headers(d.generator))["items"],
                     key=lambda b: b["id"])
        assert stored["interval_start"] == interval and stored["a_usd_per_mw2h"] is None
        assert stored["segments"] == [{"mw": 0.1, "usd_per_mwh": 30.0},
                                      {"mw": 0.15, "usd_per_mwh": 55.0}]
        row = page.locator(f'#bids-table tr[data-key="{stored["id"]}"]')
        assert "0.100 MW at 30.00, 0.150 MW at 55.00" in row.inner_text()
        t.shot("portal-generator-steps.png", full=False)
    finally:
        t.close()


def test_the_dashboard_lists_each_kind_and_follows_the_devices_dispatch(
        browser: Any, devices: Devices) -> None:
    d = devices
    t = Page(browser, d.live, DESKTOP)
    try:
        page = _dashboard(t)
        kinds = {r.get_attribute("data-key"): r.get_attribute("data-kind")
                 for r in page.locator("#participants-table tbody tr").all()}
        assert kinds == {str(d.live.participants[0]["id"]): "flexible_load",
                         str(d.battery["id"]): "storage", str(d.generator["id"]): "generator"}
        text = page.inner_text("#participants-table")
        assert "flexible load" in text and "battery" in text and "generator" in text
        page.wait_for_selector("#devices-table tbody tr")
        rows = page.locator("#devices-table tbody tr")
        assert rows.count() == 2
        bat = page.locator(f'#devices-table tr[data-key="{d.battery["id"]}"]')
        gen = page.locator(f'#devices-table tr[data-key="{d.generator["id"]}"]')
        assert bat.get_attribute("data-kind") == "storage" and "battery" in bat.inner_text()
        assert gen.get_attribute("data-kind") == "generator" and "generator" in gen.inner_text()
        assert "Co-op battery" in bat.inner_text() and "Hospital CHP" in gen.inner_text()

        def check() -> int:
            n = _cleared(d)
            page.wait_for_function(
                "n => [...document.querySelectorAll('#devices-table tbody tr')].every("
                "r => r.dataset.points === String(n)) && document.querySelector("
                "'#chart-device-soc').dataset.points === String(n)", arg=n, timeout=60_000)
            soc = d.binding(d.battery)[-1]["soc_mwh"]
            assert float(bat.get_attribute("data-last-soc-mwh")) == pytest.approx(soc, abs=5e-4)
            assert f"{soc:.3f}" in bat.inner_text()
            p = d.binding(d.generator)[-1]["p_mw"]
            assert float(gen.get_attribute("data-last-p-mw")) == pytest.approx(p, abs=5e-4)
            return n

        before = check()
        for chart, series in (("chart-device-soc", 1), ("chart-device-output", 2)):
            assert page.locator(f"#{chart} canvas").count() == 1
            assert page.locator(f"#{chart} .u-legend .u-series").count() == series + 1
        t.shot("dashboard-devices-1280.png")
        # The next run: the panel follows it, without a reload.
        page.evaluate("window.__same_page = true")
        d.live.m.clock.advance(STEP)
        assert d.live.m.clear()["status"] == "succeeded"
        assert check() == before + 1
        assert page.evaluate("window.__same_page") is True
    finally:
        t.close()


def test_a_phone_width_fits_the_battery_and_generator_pages(
        browser: Any, devices: Devices) -> None:
    d = devices
    for who, name in ((d.battery, "portal-battery-390.png"),
                      (d.generator, "portal-generator-390.png"),
                      (None, "dashboard-devices-390.png")):
        t = Page(browser, d.live, PHONE)
        try:
            if who is None:
                _dashboard(t)
                t.page.wait_for_selector("#chart-device-soc canvas")
            else:
                _portal(t, who)
                t.page.wait_for_selector("#chart-soc canvas, #chart-output canvas")
            _fits_the_phone(t, name)
        finally:
            t.close()
