"""`evohil run watch` / `run show --watch` (issue 28, item 7) against a live server and a simulated robot whose trials take time."""

from __future__ import annotations

import os
import re
import subprocess
import sys

from conftest import OPERATOR_TOKEN
from evohil.operator_client import OperatorClient
from test_robot_daemon import make_daemon


def watch(url: str, *args: str) -> subprocess.Popen:
    env = {**os.environ, "EVOHIL_OPERATOR_TOKEN": OPERATOR_TOKEN}
    return subprocess.Popen([sys.executable, "-m", "evohil", "run", *args, "--interval", "0.1", "--server", url], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)


def test_watch_draws_a_line_per_change_and_stops_by_itself_when_the_run_ends(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    run = op.create_run({"ga": {"population_size": 3, "generations": 2}, "seed": 3, "noise": "off", "max_real_trials": 6})
    watcher = watch(live_server.url, "watch", str(run["id"]))
    # 50 s trials at 250x: 0.2 s each, so the watch (every 0.1 s) sees the trials come in one by one.
    make_daemon(live_server.url, token, tmp_path / "outbox", realtime_factor=250).run(exit_when_idle=True)
    out, err = watcher.communicate(timeout=60)  # it ends by itself: the run is over
    assert watcher.returncode == 0, err
    lines = out.splitlines()
    assert len(lines) >= 3 and len(lines) == len(set(lines)), out  # a line per change, none twice
    assert lines[0].startswith(f"run {run['id']} running: [") and "/6 real trials, generation 1 of 2" in lines[0]
    done = [int(m.group(1)) for line in lines if (m := re.search(r"\] (\d+)/6 real trials", line))]
    assert done == sorted(done) and done[-1] == 6
    final = op.run(run["id"])
    assert lines[-1] == (
        f"run {run['id']} completed: [{'#' * 24}] 6/6 real trials, generation 2 of 2, best {final['best']['fitness']:.4g} counts; {final['end_reason']}"
    )
    assert any("left" in line for line in lines[1:-1]), out  # a time left, from the trial rate, while it ran


def test_run_show_watch_of_a_finished_run_prints_one_line_and_ends(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    run = op.create_run({"ga": {"population_size": 2, "generations": 1}, "noise": "off"})
    make_daemon(live_server.url, token, tmp_path / "outbox").run(exit_when_idle=True)
    watcher = watch(live_server.url, "show", str(run["id"]), "--watch")
    out, err = watcher.communicate(timeout=60)
    # No budget: the bar counts individuals of the 2 x 1 the GA plans.
    assert watcher.returncode == 0 and out.splitlines() == [
        f"run {run['id']} completed: [{'#' * 24}] 2/2 individuals, generation 1 of 1, best {op.run(run['id'])['best']['fitness']:.4g} counts; "
        f"{op.run(run['id'])['end_reason']}"
    ], (out, err)


def test_on_a_terminal_the_watch_redraws_one_line_in_place(live_server, tmp_path):
    import pty

    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    run = op.create_run({"ga": {"population_size": 2, "generations": 2}, "noise": "off"})
    controller, terminal = pty.openpty()
    env = {**os.environ, "EVOHIL_OPERATOR_TOKEN": OPERATOR_TOKEN}
    watcher = subprocess.Popen([sys.executable, "-m", "evohil", "run", "watch", str(run["id"]), "--interval", "0.1", "--server", live_server.url],
                               stdout=terminal, stderr=subprocess.PIPE, env=env)
    os.close(terminal)
    make_daemon(live_server.url, token, tmp_path / "outbox", realtime_factor=250).run(exit_when_idle=True)
    assert watcher.wait(timeout=60) == 0, watcher.stderr.read()
    shown = b""
    while True:
        try:
            chunk = os.read(controller, 65536)
        except OSError:  # the terminal's other end closed: everything was read
            break
        if not chunk:
            break
        shown += chunk
    os.close(controller)
    text = shown.decode()
    draws = text.split("\r\x1b[K")
    assert draws[0] == "" and len(draws) >= 3, text  # each look redraws the same line
    assert text.count("\n") == 1 and text.endswith("\r\n") and f"run {run['id']} completed: " in draws[-1]
