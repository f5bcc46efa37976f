"""HTTP client for the operator endpoints, used by the CLI and the demo."""

from __future__ import annotations

from typing import Any

import httpx


class OperatorError(RuntimeError):
    pass


class OperatorClient:
    def __init__(self, base_url: str, token: str, timeout: float = 30.0) -> None:
        self._http = httpx.Client(base_url=base_url.rstrip("/"), headers={"Authorization": f"Bearer {token}"}, timeout=timeout)

    def close(self) -> None:
        self._http.close()

    def _call(self, method: str, path: str, body: Any = None) -> Any:
        response = self._http.request(method, path, json=body)
        if response.status_code >= 400:
            try:
                detail = response.json().get("detail")
            except ValueError:
                detail = response.text
            raise OperatorError(f"{method} {path}: HTTP {response.status_code}: {detail}")
        return response.json()

    def health(self) -> dict:
        return self._call("GET", "/healthz")

    def register_robot(self, name: str, kind: str) -> dict:
        return self._call("POST", "/api/v1/robots", {"name": name, "kind": kind})

    def create_run(self, config: dict) -> dict:
        return self._call("POST", "/api/v1/runs", config)

    def list_runs(self) -> list[dict]:
        return self._call("GET", "/api/v1/runs")

    def run(self, run_id: int) -> dict:
        return self._call("GET", f"/api/v1/runs/{run_id}")

    def generations(self, run_id: int) -> list[dict]:
        return self._call("GET", f"/api/v1/runs/{run_id}/generations")

    def in_flight(self, run_id: int) -> list[dict]:
        return self._call("GET", f"/api/v1/runs/{run_id}/in-flight")

    def individuals(self, run_id: int, generation: int) -> list[dict]:
        return self._call("GET", f"/api/v1/runs/{run_id}/generations/{generation}/individuals")

    def individual(self, run_id: int, individual_id: int) -> dict:
        return self._call("GET", f"/api/v1/runs/{run_id}/individuals/{individual_id}")

    def change_state(self, run_id: int, action: str) -> dict:
        if action not in ("pause", "resume", "cancel"):
            raise ValueError(action)
        return self._call("POST", f"/api/v1/runs/{run_id}/{action}")
