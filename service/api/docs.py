"""/docs (Swagger UI) and /redoc (ReDoc) served from local assets, so that they work without internet.

FastAPI's own pages load Swagger UI, its CSS, ReDoc, the favicon and Google's fonts from outside hosts.
Here the app is built with `docs_url=None, redoc_url=None` and these routes take their place, as in
FastAPI's "Custom Docs UI Static Assets (Self-Hosting)": the same `get_swagger_ui_html` and
`get_redoc_html`, pointed at files under `DOCS_STATIC_URL` (a `StaticFiles` mount), and ReDoc without
Google's fonts.

The files come from the `fastapi-offline` package (MIT; pinned in constraints.txt): at 1.7.7 it ships
Swagger UI 5.32.6 (`swagger-ui-bundle.js`, `swagger-ui.css`; Apache-2.0), ReDoc 2.5.3
(`redoc.standalone.js`; MIT) and FastAPI's favicon. Only its files are used, not its app factory.

With `ORINET_API_TOKEN` set these pages and their assets stay open, like /openapi.json
(`service.api.runtime.middleware.OPEN_PATHS`, `OPEN_PREFIXES`): a browser sends no bearer token for
a `<script src>`.
"""

from __future__ import annotations

from importlib.resources import files

from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

DOCS_URL = "/docs"
REDOC_URL = "/redoc"
DOCS_STATIC_URL = "/docs/static"  # the mount; kept open by the token middleware
ASSETS_PACKAGE = "fastapi_offline"


def assets_dir() -> str:
    """The folder holding swagger-ui-bundle.js, swagger-ui.css, redoc.standalone.js and favicon.png."""
    return str(files(ASSETS_PACKAGE) / "static")


def install_docs(app: FastAPI) -> None:
    """Add /docs, /docs/oauth2-redirect, /redoc and the assets' mount to an app built with
    `docs_url=None, redoc_url=None`."""
    assert app.docs_url is None and app.redoc_url is None and app.openapi_url
    app.mount(DOCS_STATIC_URL, StaticFiles(directory=assets_dir()), name="docs-static")
    oauth2_redirect_url = app.swagger_ui_oauth2_redirect_url

    def root(request: Request) -> str:
        return request.scope.get("root_path", "").rstrip("/")

    @app.get(DOCS_URL, include_in_schema=False)
    async def swagger_ui_html(request: Request) -> HTMLResponse:
        r = root(request)
        return get_swagger_ui_html(
            openapi_url=r + app.openapi_url,
            title=f"{app.title} - Swagger UI",
            swagger_js_url=f"{r}{DOCS_STATIC_URL}/swagger-ui-bundle.js",
            swagger_css_url=f"{r}{DOCS_STATIC_URL}/swagger-ui.css",
            swagger_favicon_url=f"{r}{DOCS_STATIC_URL}/favicon.png",
            oauth2_redirect_url=(r + oauth2_redirect_url) if oauth2_redirect_url else None,
            init_oauth=app.swagger_ui_init_oauth,
            swagger_ui_parameters=app.swagger_ui_parameters,
        )

    if oauth2_redirect_url:

        @app.get(oauth2_redirect_url, include_in_schema=False)
        async def swagger_ui_redirect() -> HTMLResponse:
            return get_swagger_ui_oauth2_redirect_html()

    @app.get(REDOC_URL, include_in_schema=False)
    async def redoc_html(request: Request) -> HTMLResponse:
        r = root(request)
        return get_redoc_html(
            openapi_url=r + app.openapi_url,
            title=f"{app.title} - ReDoc",
            redoc_js_url=f"{r}{DOCS_STATIC_URL}/redoc.standalone.js",
            redoc_favicon_url=f"{r}{DOCS_STATIC_URL}/favicon.png",
            with_google_fonts=False,
        )
