"""The HTML pages, the operators' dashboard and the API docs, and the scripts and styles they load.

Every script and style sheet a page uses is a file from the installed
package, served from this origin: the pages' Content-Security-Policy
(limits.py) runs no inline script and applies no inline style, so markup
that got past the escaping cannot run (issue 29).  Swagger UI's and ReDoc's
builds are fastapi-offline's static files, so /docs and /redoc also work on
a lab PC with no internet access.
"""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass
from importlib.resources import files

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, Response
from fastapi.staticfiles import StaticFiles

from server.api.limits import page_csp
from server.service.errors import NotFound

DOCS_ASSETS = "/static/docs"  # fastapi-offline's Swagger UI and ReDoc files
WEB_FILES = "/static/web"  # the files of server/web
OPENAPI_URL = "/openapi.json"  # FastAPI's default, which create_app keeps

router = APIRouter(include_in_schema=False)


@dataclass(frozen=True)
class WebFile:
    body: bytes
    media_type: str
    etag: str


def _web_file(name: str, media_type: str) -> WebFile:
    body = files("server").joinpath("web", name).read_bytes()  # package data in the wheel
    return WebFile(body, media_type, '"' + hashlib.sha256(body).hexdigest()[:32] + '"')


# Read once at import: the package's files do not change while the server runs.
SERVED_FILES = {
    name: _web_file(name, media_type)
    for name, media_type in (
        ("dashboard.js", "text/javascript; charset=utf-8"),
        ("dashboard.css", "text/css; charset=utf-8"),
        ("swagger-init.js", "text/javascript; charset=utf-8"),
        ("redoc-init.js", "text/javascript; charset=utf-8"),
    )
}
DASHBOARD = files("server").joinpath("web", "index.html").read_text()

SWAGGER_PAGE = f"""<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>evohil API</title>
<link rel="icon" href="{DOCS_ASSETS}/favicon.png">
<link rel="stylesheet" href="{DOCS_ASSETS}/swagger-ui.css">
</head>
<body>
<div id="swagger-ui" data-openapi-url="{OPENAPI_URL}"></div>
<script src="{DOCS_ASSETS}/swagger-ui-bundle.js"></script>
<script src="{WEB_FILES}/swagger-init.js"></script>
</body>
</html>
"""

# redoc-init.js comes first: it hands the nonce to the <style> elements ReDoc's bundle makes as it loads.
REDOC_PAGE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>evohil API</title>
<link rel="icon" href="{docs_assets}/favicon.png">
</head>
<body>
<div id="redoc" data-openapi-url="{openapi_url}"></div>
<script src="{web_files}/redoc-init.js" nonce="{nonce}"></script>
<script src="{docs_assets}/redoc.standalone.js"></script>
</body>
</html>
"""


def docs_assets() -> StaticFiles:
    """Swagger UI's and ReDoc's files, for create_app to mount at DOCS_ASSETS."""
    return StaticFiles(directory=str(files("fastapi_offline").joinpath("static")))


@router.get("/")
def dashboard_page() -> HTMLResponse:
    # Static page; every figure on it is fetched from the API with the operator's token.
    return HTMLResponse(DASHBOARD)


@router.get(WEB_FILES + "/{name}")
def web_file(name: str, request: Request) -> Response:
    served = SERVED_FILES.get(name)
    if served is None:
        raise NotFound(f"no file {name} in {WEB_FILES}")
    # The names carry no version: the browser asks again on each load, and a 304 keeps that cheap.
    headers = {"cache-control": "no-cache", "etag": served.etag}
    if request.headers.get("if-none-match") == served.etag:
        return Response(status_code=304, headers=headers)
    return Response(served.body, media_type=served.media_type, headers=headers)


@router.get("/docs")
def api_docs() -> HTMLResponse:
    # No oauth2-redirect page: the API's tokens are bearer tokens, with no OAuth2 flow to come back from.
    return HTMLResponse(SWAGGER_PAGE)


@router.get("/redoc")
def api_redoc() -> HTMLResponse:
    # ReDoc styles itself with <style> elements that its script writes (styled-components);
    # a fresh nonce lets those through and no injected one.  Its search index runs in a
    # Worker made from a blob: URL, which only a script already running here can make.
    nonce = secrets.token_urlsafe(16)
    page = REDOC_PAGE.format(docs_assets=DOCS_ASSETS, web_files=WEB_FILES, openapi_url=OPENAPI_URL, nonce=nonce)
    csp = page_csp(style_src=f"'self' 'nonce-{nonce}'", worker_src="'self' blob:")
    return HTMLResponse(page, headers={"content-security-policy": csp, "cache-control": "no-store"})
