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
