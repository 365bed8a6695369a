"""The API's documentation pages, Swagger UI at /docs (with its OAuth2 redirect page) and
ReDoc at /redoc, loading their scripts and styles from the service's own ``/static``
(``app/web/static/vendor``) instead of a CDN, so that they work on a network with no
internet. The same pages as FastAPI's defaults (which ``create_app`` turns off), and like
them not in the OpenAPI document."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.responses import HTMLResponse

DOCS_URL = "/docs"
OAUTH2_REDIRECT_URL = "/docs/oauth2-redirect"  # FastAPI's default
REDOC_URL = "/redoc"
# ReDoc 2's side menu always shows Redocly's logo from cdn.redoc.ly: the browser is told to
# load images and fonts from this origin only (the image then hides itself, as it does
# when it fails to load). Nothing else is restricted: its scripts compile schemas at run
# time and inject their styles.
REDOC_CSP = "img-src 'self' data:; font-src 'self' data:"

router = APIRouter(include_in_schema=False)


def _root(request: Request) -> str:
    """The path the service is mounted at behind a proxy ("" when at the root)."""
    return request.scope.get("root_path", "").rstrip("/")


def _static(request: Request, path: str) -> str:
    """The same-origin URL of a file under app/web/static (the app's ``/static`` mount)."""
    return _root(request) + str(request.app.url_path_for("static", path=path))


@router.get(DOCS_URL, response_class=HTMLResponse)
async def swagger_ui(request: Request) -> HTMLResponse:
    app = request.app
    return get_swagger_ui_html(
        openapi_url=_root(request) + app.openapi_url,
        title=f"{app.title} - Swagger UI",
        swagger_js_url=_static(request, "vendor/swagger-ui/swagger-ui-bundle.js"),
        swagger_css_url=_static(request, "vendor/swagger-ui/swagger-ui.css"),
        swagger_favicon_url=_static(request, "favicon.svg"),
        oauth2_redirect_url=_root(request) + OAUTH2_REDIRECT_URL,
        init_oauth=app.swagger_ui_init_oauth,
        swagger_ui_parameters=app.swagger_ui_parameters,
    )


@router.get(OAUTH2_REDIRECT_URL, response_class=HTMLResponse)
async def swagger_ui_oauth2_redirect() -> HTMLResponse:
    return get_swagger_ui_oauth2_redirect_html()


@router.get(REDOC_URL, response_class=HTMLResponse)
async def redoc(request: Request) -> HTMLResponse:
    app = request.app
    page = get_redoc_html(
        openapi_url=_root(request) + app.openapi_url,
        title=f"{app.title} - ReDoc",
        redoc_js_url=_static(request, "vendor/redoc/redoc.standalone.js"),
        redoc_favicon_url=_static(request, "favicon.svg"),
        with_google_fonts=False,
    )
    page.headers["Content-Security-Policy"] = REDOC_CSP
    return page
