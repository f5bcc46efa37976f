"""The RCX path gives exactly the figures recorded before the optimizer seam (tests/golden/).

Recorded with tests/golden_runs.py on the code before the refactor: the
seed-1 demo's run, and the surrogate bench's three variants for seeds 0 and
1.  Every generation's max / mean / min, the best individual, the real-trial
count and a digest of every individual (genome, fitness, source) must match.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest
from sqlalchemy import select

from golden_runs import GOLDEN_CONFIGS, GOLDEN_DIR, finish_golden, run_golden
from server.store.db import Database
from server.store.migrate import upgrade
from server.store.models import Robot, Run


@pytest.mark.parametrize("name", sorted(GOLDEN_CONFIGS))
def test_the_rcx_run_reproduces_its_golden_figures(name):
    assert run_golden(GOLDEN_CONFIGS[name]) == json.loads((GOLDEN_DIR / f"{name}.json").read_text())


@pytest.mark.e2e
def test_the_demo_reproduces_the_golden_generation_table_and_best(tmp_path):
    """`evohil demo` itself: a server process and two robot daemons measuring in parallel.

    With seeded start poses (an ideal operator places each robot afresh), as the
    golden figures were recorded: a trial's count then depends on its genome and
    seed alone, whichever daemon measures it.  The default demo keeps each
    robot's pose between trials, which makes the order the two daemons take
    trials in matter.
    """
    out = tmp_path / "demo.json"
    done = subprocess.run(
        [sys.executable, "-m", "evohil", "demo", "--noise", "off", "--start-pose", "seeded", "--json", str(out)], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stdout + done.stderr
    figures, golden = json.loads(out.read_text()), json.loads((GOLDEN_DIR / "demo-seed1-subprocess.json").read_text())
    keys = ("generation", "max", "mean", "min", "real_trials")
    assert [{k: g[k] for k in keys} for g in figures["generations"]] == [{k: g[k] for k in keys} for g in golden["generations"]]
    assert figures["best"] == golden["best"] and figures["real_trials"] == golden["real_trials"] == 200
    assert figures["reference"]["hand_designed_mean"] == golden["reference"]["hand_designed_mean"]


def test_a_run_in_progress_before_the_optimizer_seam_carries_on_after_the_migration(tmp_path):
    """A lab upgrades mid-run: demo-seed1's run, stopped by the old code half-way through
    generation 7 (schema 0002), is migrated and finished by this code, and ends exactly as
    the run that never stopped."""
    db_file = tmp_path / "lab.db"
    shutil.copy(GOLDEN_DIR / "legacy-0002-demo-seed1-midrun.sqlite", db_file)
    url = f"sqlite:///{db_file}"
    upgrade(url)
    db = Database(url)
    with db.read() as s:
        run_id, robot_id = s.scalar(select(Run.id)), s.scalar(select(Robot.id))
    figures = finish_golden(db, run_id, robot_id)
    db.dispose()
    assert figures == json.loads((GOLDEN_DIR / "demo-seed1.json").read_text())
