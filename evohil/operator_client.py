"""HTTP client for the operator endpoints, used by the CLI and the demo."""

from __future__ import annotations

from typing import Any

import httpx

from robot_clients.server_client import check_server_url, unreachable_message


class OperatorError(RuntimeError):
    pass


class OperatorClient:
    def __init__(self, base_url: str, token: str, timeout: float = 30.0) -> None:
        try:
            self.base_url = check_server_url(base_url)
        except ValueError as exc:
            raise OperatorError(str(exc)) from exc
        self._http = httpx.Client(base_url=self.base_url, headers={"Authorization": f"Bearer {token}"}, timeout=timeout)

    def close(self) -> None:
        self._http.close()

    def _call(self, method: str, path: str, body: Any = None) -> Any:
        return self._call_with_response(method, path, body)[0]

    def _call_with_response(self, method: str, path: str, body: Any = None) -> tuple[Any, httpx.Response]:
        try:
            response = self._http.request(method, path, json=body)
        except httpx.TransportError as exc:
            raise OperatorError(unreachable_message(self.base_url, exc)) from exc
        if response.status_code >= 400:
            raise OperatorError(f"{method} {path}: HTTP {response.status_code}: {format_error(response)}")
        return response.json(), response

    def health(self) -> dict:
        return self._call("GET", "/healthz")

    def register_robot(self, name: str, kind: str, robot_class: str = "hardware") -> dict:
        body = {"name": name, "kind": kind}
        if robot_class != "hardware":  # the default is left out: a server from before robot classes refuses the field
            body["robot_class"] = robot_class
        return self._call("POST", "/api/v1/robots", body)

    def list_robots(self, archived: str = "exclude") -> list[dict]:
        """archived: exclude (the default list), include or only the archived robots."""
        return self._call("GET", f"/api/v1/robots?archived={archived}")

    def archive_robot(self, name: str, archived: bool = True) -> dict:
        return self._call("POST", f"/api/v1/robots/{name}/{'archive' if archived else 'unarchive'}")

    def revoke_robot(self, name: str) -> dict:
        return self._call("POST", f"/api/v1/robots/{name}/revoke")

    def robot_placed(self, name: str, lease_id: int | None = None) -> dict:
        """Start-pose policy operator: the robot is in its start pose, its daemon may start the trial (that lease's, if given)."""
        return self._call("POST", f"/api/v1/robots/{name}/placed", {"lease_id": lease_id} if lease_id is not None else None)

    def rotate_token(self, name: str) -> dict:
        return self._call("POST", f"/api/v1/robots/{name}/rotate-token")

    def create_run(self, config: dict) -> dict:
        return self._call("POST", "/api/v1/runs", config)

    def list_runs(self, archived: str = "exclude") -> list[dict]:
        """archived: exclude (the default list), include or only the archived runs."""
        return self._call("GET", f"/api/v1/runs?archived={archived}")

    def archive_run(self, run_id: int, archived: bool = True) -> dict:
        return self._call("POST", f"/api/v1/runs/{run_id}/{'archive' if archived else 'unarchive'}")

    def run(self, run_id: int) -> dict:
        return self._call("GET", f"/api/v1/runs/{run_id}")

    def generations(self, run_id: int) -> list[dict]:
        return self._call("GET", f"/api/v1/runs/{run_id}/generations")

    def pose_card(self, run_id: int) -> dict:
        return self._call("GET", f"/api/v1/runs/{run_id}/pose-card")

    def in_flight(self, run_id: int) -> list[dict]:
        return self._call("GET", f"/api/v1/runs/{run_id}/in-flight")

    def individuals(self, run_id: int, generation: int) -> list[dict]:
        """Every individual of a generation, following the server's pages (Link: rel="next")."""
        found: list[dict] = []
        url: str | None = f"/api/v1/runs/{run_id}/generations/{generation}/individuals"
        while url is not None:
            page, response = self._call_with_response("GET", url)
            found.extend(page)
            url = response.links.get("next", {}).get("url")
        return found

    def trials(self, run_id: int, raw: bool = False) -> list[dict]:
        """Every attempt at the run's trials with its provenance, following the server's pages."""
        found: list[dict] = []
        url: str | None = f"/api/v1/runs/{run_id}/trials?limit=1000" + ("&raw=true" if raw else "")
        while url is not None:
            page, response = self._call_with_response("GET", url)
            found.extend(page)
            url = response.links.get("next", {}).get("url")
        return found

    def export_text(self, path: str, query: dict | None = None) -> str:
        """A download as the server writes it (GET /api/v1/runs/{id}/export/...): a table as CSV or JSON, an NQC program."""
        try:
            response = self._http.get(path, params=query or {})
        except httpx.TransportError as exc:
            raise OperatorError(unreachable_message(self.base_url, exc)) from exc
        if response.status_code >= 400:
            raise OperatorError(f"GET {path}: HTTP {response.status_code}: {format_error(response)}")
        return response.text

    def individual(self, run_id: int, individual_id: int) -> dict:
        return self._call("GET", f"/api/v1/runs/{run_id}/individuals/{individual_id}")

    def remeasure(self, run_id: int, trials: int, individual_id: int | None = None) -> dict:
        body = {"trials": trials} if individual_id is None else {"trials": trials, "individual_id": individual_id}
        return self._call("POST", f"/api/v1/runs/{run_id}/remeasure", body)

    def withdraw_remeasurements(self, run_id: int) -> dict:
        return self._call("DELETE", f"/api/v1/runs/{run_id}/remeasure")

    def change_state(self, run_id: int, action: str) -> dict:
        if action not in ("pause", "resume", "cancel"):
            raise ValueError(action)
        return self._call("POST", f"/api/v1/runs/{run_id}/{action}")


def format_error(response: httpx.Response) -> str:
    """The server's error (schemas.ErrorResponse): a 422's fields one per line, anything else its sentence."""
    from server.api.field_errors import field_sentence  # the server's own wording, without its web framework

    try:
        body = response.json()
        detail, field_errors = body["detail"], body.get("errors") or []
    except (ValueError, KeyError, TypeError):
        return response.text  # not this server's error model: a proxy's page, say
    if len(field_errors) > 1:
        return "\n  " + "\n  ".join(field_sentence(e) for e in field_errors)
    return str(detail)
