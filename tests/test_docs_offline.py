"""/docs (Swagger UI) and /redoc (ReDoc) work without internet: their HTML names no outside host, and
every asset it names (scripts, CSS, favicon, the OpenAPI document) is served by the service itself.

Over a real uvicorn (`tests/server.py`). With `ORINET_API_TOKEN` set, the pages and their assets stay
open, like /openapi.json: a browser loading a `<script src>` sends no bearer token.
"""

from __future__ import annotations

import re
from html.parser import HTMLParser
from urllib.parse import urljoin, urlsplit

import httpx
import pytest

from service.api.settings import Settings
from tests.server import running_server

TOKEN = "docs-t0ken"
URL_ATTRS = ("src", "href", "spec-url")  # spec-url: ReDoc's <redoc spec-url=...>
SWAGGER_CONFIG_URL = re.compile(r"""\burl:\s*['"]([^'"]+)['"]""")  # SwaggerUIBundle({url: '/openapi.json'})
ANY_URL = re.compile(r"""(?:https?:)?//[A-Za-z0-9.-]+""")

# What each kind of asset must be: (content-type fragment, minimum bytes).
EXPECT = {
    ".js": ("javascript", 100_000),
    ".css": ("text/css", 10_000),
    ".png": ("image/png", 500),
    ".ico": ("image/", 300),
    ".json": ("application/json", 5_000),
}


class _Urls(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []
        self.scripts: list[str] = []
        self._in_script = False

    def handle_starttag(self, tag, attrs):
        self.urls += [v for k, v in attrs if k in URL_ATTRS and v]
        self._in_script = tag == "script"

    def handle_endtag(self, tag):
        self._in_script = False

    def handle_data(self, data):
        if self._in_script:
            self.scripts.append(data)


def page_urls(html: str) -> list[str]:
    p = _Urls()
    p.feed(html)
    inline = [u for s in p.scripts for u in SWAGGER_CONFIG_URL.findall(s)]
    return p.urls + inline


def check_page(c: httpx.Client, base: str, path: str, want: set[str]) -> None:
    r = c.get(path)
    assert r.status_code == 200, (path, r.status_code)
    assert r.headers["content-type"].startswith("text/html"), r.headers["content-type"]
    urls = page_urls(r.text)
    own = urlsplit(base)
    resolved = []
    for u in urls:
        full = urlsplit(urljoin(base + path, u))
        assert full.scheme in ("http", "https") and full.hostname == "127.0.0.1" and full.port == own.port, (
            f"{path} names an outside URL: {u!r}")
        resolved.append(full.path + (f"?{full.query}" if full.query else ""))
    # No absolute URL anywhere in the page, not even in inline script or a comment.
    assert not ANY_URL.findall(r.text.replace(base, "")), (path, ANY_URL.findall(r.text))
    kinds = {("." + p.rsplit(".", 1)[-1]) if "." in p.rsplit("/", 1)[-1] else "" for p in resolved}
    assert want <= kinds, (path, resolved)
    for asset in resolved:
        a = c.get(asset)
        assert a.status_code == 200, (asset, a.status_code)
        ctype, min_bytes = EXPECT[next(k for k in EXPECT if asset.split("?")[0].endswith(k))]
        assert ctype in a.headers["content-type"], (asset, a.headers["content-type"])
        assert len(a.content) >= min_bytes, (asset, len(a.content))


@pytest.mark.parametrize("token", [None, TOKEN], ids=["open", "token-set"])
def test_docs_and_redoc_name_only_local_assets(token):
    with running_server(Settings(api_token=token)) as s, httpx.Client(base_url=s.url, timeout=10) as c:
        check_page(c, s.url, "/docs", {".js", ".css", ".png", ".json"})
        check_page(c, s.url, "/redoc", {".js", ".png", ".json"})
        if token:  # the pages and assets are open, the API is not
            assert c.get("/sessions").status_code == 401
            assert c.get("/docs/oauth2-redirect").status_code == 200


def test_the_open_static_mount_serves_only_its_files():
    """The assets' mount is open with a token set: it must not be a way past the guard."""
    import http.client

    with running_server(Settings(api_token=TOKEN)) as s, httpx.Client(base_url=s.url, timeout=10) as c:
        js = next(u for u in page_urls(c.get("/docs").text) if u.endswith(".js"))
        assert js.startswith("/"), js
        folder = js.rsplit("/", 1)[0]
        assert c.get(f"{folder}/no-such-file.js").status_code == 404
        for raw in (f"{folder}/../../sessions", f"{folder}/%2e%2e/%2e%2e/sessions", f"{folder}/..%2f..%2fsessions"):
            conn = http.client.HTTPConnection("127.0.0.1", s.port, timeout=10)
            try:
                conn.request("GET", raw)  # sent as is: no client-side dot-segment removal
                r = conn.getresponse()
                body = r.read()
            finally:
                conn.close()
            assert r.status in (401, 404), (raw, r.status, body[:200])
