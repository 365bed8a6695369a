"""The API's documentation pages (Swagger UI at /docs, ReDoc at /redoc) work with no
internet: they load their scripts, styles and favicon from the service itself (the files
vendored in ``app/web/static/vendor``, checked against the SHA-256 their README records),
over HTTP through the TestClient and in a real browser (Debian's Chromium driven by
Playwright, as in ``test_browser.py``; skipped when Chromium is not installed) in which every
request that leaves the machine is recorded and refused.
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from html.parser import HTMLParser
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest
from market_api import REPO, live_market, market_client

VENDOR = REPO / "app" / "web" / "static" / "vendor"
CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
SHOTS = Path(os.environ.get("DEMPC_SCREENSHOT_DIR", REPO / "build" / "screenshots"))
LOCAL_HOSTS = {"127.0.0.1", "localhost"}
REDOCLY_LOGO = "https://cdn.redoc.ly/redoc/logo-mini.svg"  # in redoc.standalone.js
# What each page's assets must be served as, by file extension.
CONTENT_TYPES = {".js": ("text/javascript", "application/javascript"), ".css": ("text/css",),
                 ".svg": ("image/svg+xml",), ".png": ("image/png",)}
# The vendored files each page loads, so that their checksums are checked where they are used.
PAGE_ASSETS = {"/docs": {"/static/vendor/swagger-ui/swagger-ui-bundle.js",
                         "/static/vendor/swagger-ui/swagger-ui.css"},
               "/redoc": {"/static/vendor/redoc/redoc.standalone.js"}}


class _Assets(HTMLParser):
    """The URLs of a page's ``<script src>`` and ``<link href>``."""

    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        url = a.get("src") if tag == "script" else a.get("href") if tag == "link" else None
        if url:
            self.urls.append(url)


def assets(html: str) -> list[str]:
    parser = _Assets()
    parser.feed(html)
    return parser.urls


def recorded_sha256(package: str) -> dict[str, str]:
    """{file name: SHA-256} as the vendor README lists them (``sha256sum`` lines)."""
    text = (VENDOR / package / "README.md").read_text()
    return {name: digest for digest, name in
            re.findall(r"^\s+([0-9a-f]{64})\s+(\S+)\s*$", text, flags=re.MULTILINE)}


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# -- over HTTP ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    with market_client(tmp_path_factory.mktemp("docs")) as m:
        yield m


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_page_loads_only_same_origin_assets(client: Any, page: str) -> None:
    r = client.client.get(page)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/html")
    html = r.text
    assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}", html, flags=re.IGNORECASE), \
        "the page names another host"
    assert "fonts.googleapis" not in html
    urls = assets(html)
    assert PAGE_ASSETS[page] <= set(urls), urls
    assert "/static/favicon.svg" in urls  # not FastAPI's default, a remote favicon
    for url in urls:
        parts = urlsplit(url)
        assert not parts.scheme and not parts.netloc and url.startswith("/"), url
        a = client.client.get(url)
        assert a.status_code == 200, url
        assert a.headers["content-type"].split(";")[0] in CONTENT_TYPES[Path(parts.path).suffix], \
            (url, a.headers["content-type"])
        if url in PAGE_ASSETS[page]:  # what is served is what was vendored
            package, name = parts.path.split("/")[-2:]
            assert sha256(a.content) == recorded_sha256(package)[name], url
    # The pages are not API operations: out of the OpenAPI document, as FastAPI's own are.
    assert not {page, "/docs/oauth2-redirect"} & set(client.app.openapi()["paths"])
    if page == "/redoc":  # its side menu's remote logo is not loaded
        assert "img-src 'self' data:" in r.headers["content-security-policy"]
    if page == "/docs":  # Swagger UI's OAuth2 redirect page, where its config points
        assert "oauth2RedirectUrl: window.location.origin + '/docs/oauth2-redirect'" in html
        r = client.client.get("/docs/oauth2-redirect")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        assert "oauth2" in r.text and not re.search(r"https?://", r.text)


@pytest.mark.parametrize("package", ["swagger-ui", "redoc"])
def test_vendored_files_match_recorded_checksums(package: str) -> None:
    folder = VENDOR / package
    recorded = recorded_sha256(package)
    files = {p.name for p in folder.iterdir()} - {"README.md"}
    assert files == set(recorded), "every vendored file (and only those) has its checksum"
    assert "LICENSE" in files
    assert all(p.is_file() for p in folder.iterdir())  # package-data: web/static/vendor/*/*
    for name, digest in recorded.items():
        assert sha256((folder / name).read_bytes()) == digest, name


# -- in a browser ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    playwright_api = pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian's chromium is not installed (.ci/run installs it: apt-get install "
                    "chromium chromium-driver)")
    SHOTS.mkdir(parents=True, exist_ok=True)
    with playwright_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Any]]:
    with live_market(tmp_path_factory.mktemp("docs-live")) as (url, m):
        yield url, m


def _host(url: str) -> str | None:
    """The host a request goes to (a ``blob:`` URL's is its origin's; ``data:`` has none)."""
    if url.startswith("blob:"):
        url = url[len("blob:"):]
    return urlsplit(url).hostname


@dataclass
class Opened:
    page: Any
    requests: list[str]  # every request the page made
    blocked: list[str]  # those the page's Content-Security-Policy stopped in the browser
    errors: list[str]  # uncaught script errors

    def offsite(self) -> list[str]:
        """The requests to another host that left the browser (refused here, as a network
        with no internet would)."""
        return [r for r in self.requests if _host(r) not in LOCAL_HOSTS | {None}
                and r not in self.blocked]


def _open(browser: Any, url: str, ready: str, name: str) -> Opened:
    """Open ``url`` in a fresh context that records every request and refuses those off the
    machine, and wait until ``ready`` is shown."""
    context = browser.new_context(viewport={"width": 1280, "height": 900})

    def route(r: Any) -> None:
        host = _host(r.request.url)
        if host is None or host in LOCAL_HOSTS:
            r.continue_()
        else:
            r.abort("internetdisconnected")

    context.route("**/*", route)
    page = context.new_page()
    page.set_default_timeout(30_000)
    opened = Opened(page, [], [], [])
    page.on("request", lambda r: opened.requests.append(r.url))
    page.on("requestfailed", lambda r: opened.blocked.append(r.url)
            if "csp" in (r.failure or "").lower() else None)
    page.on("pageerror", lambda e: opened.errors.append(str(e)))
    page.goto(url)
    try:
        page.wait_for_selector(ready, state="visible")
    except Exception as e:  # (Playwright's TimeoutError) say what the page asked for
        raise AssertionError(f"{ready!r} not shown; the page requested {opened.requests}, "
                             f"script errors {opened.errors}") from e
    finally:
        page.screenshot(path=str(SHOTS / f"docs-{name}.png"))
    page.wait_for_load_state("networkidle")
    return opened


def test_swagger_ui_renders_from_the_service_alone(browser: Any,
                                                   served: tuple[str, Any]) -> None:
    url, m = served
    o = _open(browser, url + "/docs", ".swagger-ui .opblock", "swagger")
    try:
        assert all(_host(r) in LOCAL_HOSTS for r in o.requests), o.requests
        assert url + "/openapi.json" in o.requests
        operations = sum(len(ops) for ops in m.app.openapi()["paths"].values())
        assert o.page.locator(".swagger-ui .opblock").count() == operations
        assert "dempc-market" in o.page.locator(".swagger-ui .info .title").inner_text()
        assert not o.errors, o.errors
    finally:
        o.page.context.close()


def test_redoc_renders_from_the_service_alone(browser: Any, served: tuple[str, Any]) -> None:
    url, m = served
    o = _open(browser, url + "/redoc", ".api-info h1:has-text('dempc-market')", "redoc")
    try:
        assert not o.offsite(), o.offsite()
        # The one request ReDoc 2 makes off the machine, its side menu's logo, is stopped
        # by the page's policy before it leaves the browser.
        assert set(o.blocked) <= {REDOCLY_LOGO}, o.blocked
        assert url + "/openapi.json" in o.requests
        # Every operation has its section (one operation under two tags is shown twice).
        shown = o.page.locator("[data-section-id^='operation/']").evaluate_all(
            "els => els.map(e => e.dataset.sectionId)")
        assert set(shown) == {"operation/" + op["operationId"] for ops in
                              m.app.openapi()["paths"].values() for op in ops.values()}
        assert not o.errors, o.errors
    finally:
        o.page.context.close()
