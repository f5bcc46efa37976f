"""Limits every request meets before a router sees it, and the headers every response carries."""

from __future__ import annotations

import json
import re
from typing import Any, Callable

from server.api.errors import error_body

# Every HTML page (the dashboard, /docs, /redoc): scripts, styles and fetches from this
# server's own files and API only, nothing inline, so markup that got past the escaping
# cannot run (issue 29).  data: images: Swagger UI's style sheet draws its icons with them.
PAGE_POLICY = {
    "default-src": "'self'",
    "script-src": "'self'",
    "style-src": "'self'",
    "img-src": "'self' data:",
    "connect-src": "'self'",
    "frame-ancestors": "'none'",
    "base-uri": "'none'",
    "form-action": "'none'",
    "object-src": "'none'",
}


def page_csp(**sources: str) -> str:
    """The pages' policy as a header value; ``style_src="'self' 'nonce-…'"`` replaces or adds one directive's sources."""
    policy = {**PAGE_POLICY, **{directive.replace("_", "-"): value for directive, value in sources.items()}}
    return "; ".join(f"{directive} {value}" for directive, value in policy.items())


PAGE_CSP = page_csp()
SECURITY_HEADERS = [
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
]


class BodySizeLimit:
    """ASGI middleware: a request body over ``max_bytes`` gets 413 and never reaches the app.

    Checked on the declared Content-Length and, for a chunked body, on the
    bytes as they arrive (buffered here, at most ``max_bytes``), so a robot
    or a client cannot make one request hold the write lock over megabytes
    of JSON.
    """

    def __init__(self, app: Callable, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > self.max_bytes):
            await self._refuse(send)
            return
        if declared is not None:
            await self.app(scope, receive, send)  # the server reads no more than a declared length
            return
        # A chunked body: read it here, up to the limit, and hand the app the bytes read.
        messages, received = [], 0
        while True:
            message = await receive()
            messages.append(message)
            if message["type"] != "http.request":
                break
            received += len(message.get("body", b""))
            if received > self.max_bytes:
                await self._refuse(send)
                return
            if not message.get("more_body", False):
                break

        async def replay() -> dict[str, Any]:
            return messages.pop(0) if messages else await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, send: Callable) -> None:
        body = json.dumps(error_body(413, f"request body larger than {self.max_bytes} bytes")).encode()
        await send({"type": "http.response.start", "status": 413, "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


class SecurityHeaders:
    """ASGI middleware: no sniffing, no framing, no referrer on every response; PAGE_CSP on every HTML one.

    The policy goes by the response's content type, not its path, so a page
    added later, or an HTML error page, cannot go out without it.  A page that
    sends a policy of its own (/redoc's, with its nonce) keeps it.
    """

    def __init__(self, app: Callable) -> None:
        self.app = app

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def with_headers(message: dict) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", [])) + SECURITY_HEADERS
                names = {name.lower(): value for name, value in headers}
                if names.get(b"content-type", b"").lower().startswith(b"text/html") and b"content-security-policy" not in names:
                    headers.append((b"content-security-policy", PAGE_CSP.encode()))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, with_headers)


class AllowedMethods:
    """ASGI middleware: ``OPTIONS`` answers with every method a path takes, and a 405's ``Allow`` names them all.

    Starlette answers both from the first route whose path matches, so
    ``/api/v1/robots`` (GET and POST, two routes) claimed ``Allow: POST``.
    The methods come from the app's OpenAPI document, the public list of
    its operations; a path that is not in it keeps Starlette's answer.
    """

    def __init__(self, app: Callable) -> None:
        self.app = app
        self._paths: list[tuple[re.Pattern, list[str]]] | None = None

    def _allowed(self, scope: dict) -> list[str]:
        if self._paths is None:
            self._paths = []
            for template, operations in scope["app"].openapi()["paths"].items():
                pattern = re.compile("^" + re.sub(r"\\{[^}]+\\}", "[^/]+", re.escape(template)) + "$")
                self._paths.append((pattern, sorted({m.upper() for m in operations} | {"OPTIONS"})))
        return next((methods for pattern, methods in self._paths if pattern.match(scope["path"])), [])

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http" or "app" not in scope:
            await self.app(scope, receive, send)
            return
        if scope["method"] == "OPTIONS" and (allowed := self._allowed(scope)):
            await send({"type": "http.response.start", "status": 204, "headers": [(b"allow", ", ".join(allowed).encode())]})
            await send({"type": "http.response.body", "body": b""})
            return

        async def fix_allow(message: dict) -> None:
            # Only a 405 looks the path up: the robots' hot path pays nothing for this.
            if message["type"] == "http.response.start" and message["status"] == 405 and (allowed := self._allowed(scope)):
                headers = [(k, v) for k, v in message.get("headers", []) if k.lower() != b"allow"]
                message = {**message, "headers": [*headers, (b"allow", ", ".join(allowed).encode())]}
            await send(message)

        await self.app(scope, receive, fix_allow)
