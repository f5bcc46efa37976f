"""Every operation in the OpenAPI document says what it does: a summary, and a description for /docs."""

from __future__ import annotations

from pathlib import Path

from server.app import create_app
from server.settings import Settings


def test_every_operation_has_a_summary_and_a_description(tmp_path: Path):
    app = create_app(Settings(database_url=f"sqlite:///{tmp_path / 'openapi.db'}", operator_token="x" * 32))
    undocumented = [
        f"{method.upper()} {path}"
        for path, operations in app.openapi()["paths"].items()
        for method, operation in operations.items()
        if not (operation.get("summary") or "").strip() or not (operation.get("description") or "").strip()
    ]
    assert not undocumented, f"operations without a summary or a description: {', '.join(undocumented)}"


def test_operation_ids_are_unique(tmp_path: Path):
    """Client generators name their methods by operationId; two routes named alike (runs' and robots' archive) would collide."""
    app = create_app(Settings(database_url=f"sqlite:///{tmp_path / 'openapi.db'}", operator_token="x" * 32))
    ids = [operation["operationId"] for operations in app.openapi()["paths"].values() for operation in operations.values()]
    assert len(ids) == len(set(ids)), sorted(i for i in ids if ids.count(i) > 1)
