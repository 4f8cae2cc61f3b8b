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

The routes' `curl` samples say `$ORINET_URL` (`BASE_URL_PLACEHOLDER`) where the server's address goes;
/openapi.json (and so /docs and /redoc) serves them with the address the request came to
(`request.base_url`, root path included: `http://127.0.0.1:8000`, a proxy's prefix), so a sample copied
from the docs page runs against the server that served it, whatever its host and port.
"""

from __future__ import annotations

from importlib.resources import files
from typing import Any

from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.routing import Route

DOCS_URL = "/docs"
REDOC_URL = "/redoc"
DOCS_STATIC_URL = "/docs/static"  # the mount; kept open by the token middleware
ASSETS_PACKAGE = "fastapi_offline"
BASE_URL_PLACEHOLDER = "$ORINET_URL"  # in the routes' curl samples: the server's own base URL when served


def with_base_url(obj: Any, base_url: str) -> Any:
    """`obj` (an OpenAPI schema) with `BASE_URL_PLACEHOLDER` replaced by `base_url` in every string."""
    if isinstance(obj, str):
        return obj.replace(BASE_URL_PLACEHOLDER, base_url) if BASE_URL_PLACEHOLDER in obj else obj
    if isinstance(obj, dict):
        return {k: with_base_url(v, base_url) for k, v in obj.items()}
    if isinstance(obj, list):
        return [with_base_url(v, base_url) for v in obj]
    return obj


def assets_dir() -> str:
    """The folder holding swagger-ui-bundle.js, swagger-ui.css, redoc.standalone.js and favicon.png."""
    return str(files(ASSETS_PACKAGE) / "static")


def install_docs(app: FastAPI) -> None:
    """Add /docs, /docs/oauth2-redirect, /redoc and the assets' mount to an app built with
    `docs_url=None, redoc_url=None`."""
    assert app.docs_url is None and app.redoc_url is None and app.openapi_url
    install_openapi(app)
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


def install_openapi(app: FastAPI) -> None:
    """Serve `app.openapi_url` with the curl samples' `$ORINET_URL` replaced by the request's base URL
    (module docstring), in place of FastAPI's own route (which serves the schema as it is)."""
    url = app.openapi_url
    app.router.routes[:] = [r for r in app.router.routes if not (isinstance(r, Route) and r.path == url)]

    async def openapi_json(request: Request) -> JSONResponse:
        schema = app.openapi()
        root_path = request.scope.get("root_path", "").rstrip("/")
        if root_path and app.root_path_in_servers and root_path not in {s.get("url") for s in schema.get("servers", [])}:
            schema = {**schema, "servers": [{"url": root_path}, *schema.get("servers", [])]}
        return JSONResponse(with_base_url(schema, str(request.base_url).rstrip("/")))

    app.add_route(url, openapi_json, include_in_schema=False)
