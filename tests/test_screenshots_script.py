"""scripts/screenshots.py, which makes the README's pictures of the page, works as the README says (short runs here)."""

from __future__ import annotations

import struct
import subprocess
import sys
from pathlib import Path

import pytest

from browser import CHROMIUM

pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium; .ci/run does)")

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "screenshots.py"


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path.name} is not a PNG"
    return struct.unpack(">II", data[16:24])


def test_the_script_draws_each_view_of_real_runs(tmp_path):
    # Three views of two kinds; tests/test_dashboard_views.py clicks through every view.
    views = "overview,events,cmaes"
    made = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--out", str(tmp_path), "--only", views], capture_output=True, text=True, timeout=300)
    assert made.returncode == 0, made.stderr[-3000:]
    names = ["dashboard.png", "dashboard-events.png", "dashboard-cmaes.png"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names)
    for name in names:
        width, height = png_size(tmp_path / name)
        assert 1360 <= width <= 1400 and height >= 900, (name, width, height)  # the window, less a scroll bar when the page is taller
        assert f"wrote {tmp_path / name}" in made.stdout
    # The overview of a run on the whole page is taller than the window; the event log is shown as one window.
    assert png_size(tmp_path / "dashboard.png")[1] > 900 and png_size(tmp_path / "dashboard-events.png")[1] == 900


def test_an_unknown_view_is_named_with_the_choices():
    refused = subprocess.run([sys.executable, str(SCRIPT), "--only", "overveiw"], capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and "unknown view(s) overveiw; choose from overview, individuals" in refused.stderr
