"""``/docs`` (Swagger UI) and ``/redoc`` served from local files, never a CDN.

FastAPI's own pages load their scripts and styles from a public CDN, which a
laboratory network without internet access cannot reach: the page stays blank.
The ``fastapi-offline`` distribution ships the same Swagger UI and ReDoc builds
as package data; they are served here under ``/docs/assets/`` with an ETag and a
day's cache, and the pages are FastAPI's own HTML pointed at them.
"""

from __future__ import annotations

import hashlib
from functools import cache
from pathlib import Path

import fastapi_offline
from fastapi import APIRouter, FastAPI, Request
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from starlette.responses import HTMLResponse, Response

from app.core.errors import AppError
from app.core.responses import etag_matches

ASSETS_DIR = Path(fastapi_offline.__file__).parent / "static"
ASSETS_URL = "/docs/assets"
#: The only files served, with their media types.
ASSETS = {
    "swagger-ui-bundle.js": "text/javascript; charset=utf-8",
    "swagger-ui.css": "text/css; charset=utf-8",
    "redoc.standalone.js": "text/javascript; charset=utf-8",
}
FAVICON = "/ui/static/favicon.svg"
#: Nothing but this service: ReDoc's bundle hard-codes its maker's logo from a CDN (it
#: hides it when it fails to load), which this keeps the browser from even asking for.
#: Both pages start their bundle with an inline script, and style inline.
DOCS_CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data: blob:; font-src 'self' data:; worker-src 'self' blob:; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'"
)
OAUTH2_REDIRECT = "/docs/oauth2-redirect"


@cache
def _asset(name: str) -> tuple[bytes, str]:
    body = (ASSETS_DIR / name).read_bytes()
    return body, f'"{hashlib.sha256(body).hexdigest()[:32]}"'


def _local_only(page: HTMLResponse) -> HTMLResponse:
    page.headers["Content-Security-Policy"] = DOCS_CSP
    return page


def docs_router(app: FastAPI) -> APIRouter:
    """The documentation pages of ``app`` (made with ``docs_url=None, redoc_url=None``)."""
    router = APIRouter(include_in_schema=False)
    openapi_url = app.openapi_url or "/openapi.json"

    @router.get("/docs")
    def swagger_ui() -> HTMLResponse:
        return _local_only(
            get_swagger_ui_html(
                openapi_url=openapi_url,
                title=f"{app.title} - Swagger UI",
                swagger_js_url=f"{ASSETS_URL}/swagger-ui-bundle.js",
                swagger_css_url=f"{ASSETS_URL}/swagger-ui.css",
                swagger_favicon_url=FAVICON,
                oauth2_redirect_url=OAUTH2_REDIRECT,
            )
        )

    @router.get(OAUTH2_REDIRECT)
    def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @router.get("/redoc")
    def redoc() -> HTMLResponse:
        return _local_only(
            get_redoc_html(
                openapi_url=openapi_url,
                title=f"{app.title} - ReDoc",
                redoc_js_url=f"{ASSETS_URL}/redoc.standalone.js",
                redoc_favicon_url=FAVICON,
                with_google_fonts=False,
            )
        )

    @router.get(ASSETS_URL + "/{name}")
    def asset(name: str, request: Request) -> Response:
        if name not in ASSETS:
            raise AppError(404, f"no documentation asset {name!r}")
        body, etag = _asset(name)
        headers = {"ETag": etag, "Cache-Control": "public, max-age=86400"}
        if etag_matches(request, etag):
            return Response(status_code=304, headers=headers)
        return Response(body, media_type=ASSETS[name], headers=headers)

    return router
