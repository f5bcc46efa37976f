"""The wheel carries what the installed commands need: migrations, the NQC bridge, the page, the compiled maze loop.

.ci/check-wheel goes further (installs the wheel outside the repository and
runs the demo and the RCX path from it); this pins the wheel's contents.
"""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def wheel_files(tmp_path_factory) -> set[str]:
    out = tmp_path_factory.mktemp("wheel")
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(out), str(REPO)], capture_output=True, text=True, timeout=600)
    assert built.returncode == 0, built.stderr[-3000:]
    (wheel,) = out.glob("evohil-*.whl")
    return set(zipfile.ZipFile(wheel).namelist())


def test_the_wheel_holds_the_alembic_scripts(wheel_files):
    versions = sorted(REPO.glob("migrations/versions/*.py"))
    assert versions and {f"evohil_migrations/versions/{p.name}" for p in versions} <= wheel_files
    assert {"evohil_migrations/env.py", "evohil_migrations/script.py.mako"} <= wheel_files


def test_the_wheel_holds_the_bridge_the_page_and_the_compiled_loop(wheel_files):
    assert {"evohil_firmware/rcx/bridge.nqc", "evohil_firmware/rcx/README.md", "server/web/index.html", "server/web/dashboard.js", "server/web/dashboard.css",
            "server/web/swagger-init.js", "server/web/redoc-init.js",
            "evohil_firmware/asguard/asguard.dbc", "evohil_firmware/asguard/asguard_can.c", "evohil_firmware/asguard/README.md"} <= wheel_files
    assert any(n.startswith("sim_fallback/maze/_plainstep") and n.endswith(".so") for n in wheel_files)


def test_the_wheel_holds_every_python_package_of_the_tree(wheel_files):
    for top in ("evohil", "robot_kinds", "evolution", "protocols", "server", "robot_clients", "sim_fallback"):
        for init in REPO.glob(f"{top}/**/__init__.py"):
            assert str(init.relative_to(REPO)) in wheel_files, init
