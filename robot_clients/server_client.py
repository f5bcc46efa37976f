"""HTTP client for the robot endpoints of the evohil server."""

from __future__ import annotations

from typing import Any

import httpx


class ServerUnavailable(Exception):
    """Transient: connection refused or reset, timeout, 5xx or 429.  Retry later."""


class ServerRejected(Exception):
    """Permanent: the server understood the request and refused it (4xx)."""

    def __init__(self, status_code: int, detail: str) -> None:
        super().__init__(f"HTTP {status_code}: {detail}")
        self.status_code = status_code
        self.detail = detail


def check_server_url(url: str) -> str:
    """The server URL without a trailing slash, or ValueError saying what is wrong with it and what was probably meant.

    A permanent mistake: a daemon must stop on it, not retry forever.
    """
    try:
        parsed = httpx.URL(url)
    except httpx.InvalidURL as exc:
        raise ValueError(f"the server URL {url!r} is not a URL ({exc}); expected e.g. http://127.0.0.1:8000") from exc
    if parsed.scheme not in ("http", "https") or not parsed.host:
        raise ValueError(f"the server URL {url!r} needs http:// or https:// and a host; did you mean http://{url.split('://')[-1]}?")
    root = url.rstrip("/")
    # The clients add /api/v1 themselves: a URL copied from the API docs ends with it, and would double it.
    root = root.removesuffix(API_PREFIX)
    if API_PREFIX + "/" in httpx.URL(root).path:
        raise ValueError(f"the server URL {url!r} names a page of the API; give the server's own address, e.g. {root.split(API_PREFIX)[0]}")
    return root


API_PREFIX = "/api/v1"


def unreachable_message(url: str, exc: httpx.TransportError) -> str:
    """One line a person can act on, for a server that could not be reached."""
    reason = str(exc) or type(exc).__name__
    hint = "is `evohil server` running there? (choose it with --server)"
    if isinstance(exc, httpx.ConnectError) and "ssl" in reason.lower() and url.startswith("https://"):
        hint = f"the server may speak plain HTTP: try http://{url[len('https://'):]}"
    elif isinstance(exc, httpx.TimeoutException):
        hint = "it did not answer in time; is the host right, and is the server busy?"
    return f"cannot reach the server at {url}: {reason}; {hint}"


class ServerClient:
    def __init__(self, base_url: str, token: str, timeout: float = 10.0, transport: httpx.BaseTransport | None = None) -> None:
        self.base_url = check_server_url(base_url)
        self.retry_after_seconds: float | None = None  # the last 204's hint (lease)
        self._http = httpx.Client(
            base_url=self.base_url,
            headers={"Authorization": f"Bearer {token}", "User-Agent": "evohil-robot"},
            timeout=timeout,
            transport=transport,
        )

    def close(self) -> None:
        self._http.close()

    def _post(self, path: str, body: dict[str, Any] | None = None) -> httpx.Response:
        return self._send("POST", path, body if body is not None else {})

    def _send(self, method: str, path: str, body: dict[str, Any] | None = None) -> httpx.Response:
        try:
            response = self._http.request(method, path, json=body)
        except httpx.TransportError as exc:  # connect errors, resets, timeouts
            raise ServerUnavailable(unreachable_message(self.base_url, exc)) from exc
        if response.status_code >= 500 or response.status_code == 429:
            raise ServerUnavailable(f"HTTP {response.status_code} from {self.base_url}")
        if response.status_code >= 400:
            try:
                detail = response.json().get("detail", response.text)
            except ValueError:
                detail = response.text
            raise ServerRejected(response.status_code, str(detail))
        return response

    def lease(self, declaration: dict[str, Any] | None = None) -> dict[str, Any] | None:
        """The next trial, or None; ``declaration`` says what runs it (the backend's name, whether it is a simulator).

        After None, ``retry_after_seconds`` is the server's hint that a trial is
        coming (a run of the robot's kind is being bred: ask again then), or None.
        """
        response = self._post("/api/v1/leases", declaration)
        if response.status_code != 204:
            self.retry_after_seconds = None
            return response.json()
        hint = response.headers.get("Retry-After", "")
        self.retry_after_seconds = float(hint) if hint.isdigit() else None
        return None

    def heartbeat(self, lease_id: int, progress: dict[str, Any] | None) -> dict[str, Any]:
        return self._post(f"/api/v1/leases/{lease_id}/heartbeat", {"progress": progress}).json()

    def post_result(self, lease_id: int, body: dict[str, Any]) -> dict[str, Any]:
        """``body``: fitness, raw, and where the backend read them, battery_start_v and battery_end_v."""
        return self._post(f"/api/v1/leases/{lease_id}/result", body).json()

    def post_failure(self, lease_id: int, reason: str, started: bool = True) -> dict[str, Any]:
        """``started=False``: the robot never began the trial, and the server does not count the attempt (issue 29).

        The field goes out only when it is false, and a server from before it
        (which refuses unknown fields, 422) is asked again without it: the
        failure matters more than the attempt it would have given back.
        """
        path = f"/api/v1/leases/{lease_id}/failure"
        if started:
            return self._post(path, {"reason": reason}).json()
        try:
            return self._post(path, {"reason": reason, "started": False}).json()
        except ServerRejected as exc:
            if exc.status_code != 422 or "started" not in exc.detail:
                raise
            return self._post(path, {"reason": reason}).json()

    def claim_session(self, declaration: dict[str, Any]) -> dict[str, Any] | None:
        """Claim the robot for this daemon's session; None from a server that has no sessions (before issue 14)."""
        try:
            return self._post("/api/v1/sessions", declaration).json()
        except ServerRejected as exc:
            if exc.status_code in (404, 405):
                return None
            raise

    def end_session(self, session_id: str) -> None:
        """Free the robot for another daemon at once (the daemon is shutting down)."""
        self._send("DELETE", f"/api/v1/sessions/{session_id}")
