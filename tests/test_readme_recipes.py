"""The README's per-robot recipes run as written (issue 28): the RCX emulator's and the AsGuard rover's on CAN.

Each recipe is the README's own ```sh block, found by the text just above
it, run command by command by bash in a fresh folder against a live server
on 127.0.0.1 (EVOHIL_SERVER and EVOHIL_OPERATOR_TOKEN in the environment, as
the quick start sets them).  A command ending in ``&`` is started in the
background; what it prints first (the emulator's pty or socket) fills in the
placeholder the README tells the reader to fill in (``PORT``).  The only
other change is the RCX emulator's fixed link, /tmp/tower, moved into the
test's folder so that parallel runs do not share it.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from conftest import OPERATOR_TOKEN

README = Path(__file__).resolve().parent.parent / "README.md"
COMMAND_SECONDS = 240


def sh_block_after(marker: str) -> str:
    """The first ```sh block after the line holding ``marker``."""
    text = README.read_text()
    start = text.index(marker)
    match = re.compile(r"^```sh\n(.*?)^```$", re.S | re.M).search(text, start)
    assert match is not None, f"no sh block after {marker!r}"
    return match.group(1)


def commands_of(block: str) -> list[str]:
    """Logical commands: backslash continuations joined, a heredoc kept with its body."""
    lines, out = block.splitlines(), []
    k = 0
    while k < len(lines):
        command = lines[k]
        while command.endswith("\\"):
            k += 1
            command = command[:-1] + " " + lines[k].strip()
        heredoc = re.search(r"<<'?(\w+)'?", command)
        if heredoc:
            while lines[k].strip() != heredoc.group(1):
                k += 1
                command += "\n" + lines[k]
        if command.strip():
            out.append(command)
        k += 1
    return out


def background(command: str) -> bool:
    return bool(re.search(r"&\s*(#.*)?$", command)) and "&&" not in command


class Recipe:
    """Runs one README block's commands in order in ``folder``; background ones are stopped at the end."""

    def __init__(self, folder: Path, server_url: str) -> None:
        self.folder = folder
        bin_dir = str(Path(sys.executable).parent)  # the venv's: `evohil` is its console script
        self.env = {**os.environ, "PATH": bin_dir + os.pathsep + os.environ.get("PATH", ""), "EVOHIL_SERVER": server_url, "EVOHIL_OPERATOR_TOKEN": OPERATOR_TOKEN}
        self.placeholders: dict[str, str] = {}
        self.started: list[subprocess.Popen] = []
        self.outputs: list[tuple[str, str]] = []

    def run(self, commands: list[str]) -> None:
        for command in commands:
            for placeholder, value in self.placeholders.items():
                command = command.replace(placeholder, value)
            if background(command):
                self._start(command)
                continue
            done = subprocess.run(["bash", "-c", command], cwd=self.folder, env=self.env, capture_output=True, text=True, timeout=COMMAND_SECONDS)
            assert done.returncode == 0, f"{command}\nexit {done.returncode}\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}"
            self.outputs.append((command, done.stdout + done.stderr))

    def _start(self, command: str) -> None:
        line = re.sub(r"&\s*(#.*)?$", "", command).strip()
        log = self.folder / f"background-{len(self.started)}.log"  # a file, not a pipe: a chatty emulator never blocks on it
        with log.open("w") as out:
            process = subprocess.Popen(["bash", "-c", f"exec {line}"], cwd=self.folder, env=self.env, stdout=out, stderr=subprocess.STDOUT)
        self.started.append(process)
        deadline = time.monotonic() + 30
        while not (first := log.read_text().partition("\n")[0] if "\n" in log.read_text() else ""):  # an emulator prints where it listens first
            assert process.poll() is None and time.monotonic() < deadline, f"{line} printed no line in 30 s (exit {process.poll()}): {log.read_text()[-2000:]}"
            time.sleep(0.05)
        port = re.search(r"socket://127\.0\.0\.1:(\d+)", first)
        if port:
            self.placeholders["PORT"] = port.group(1)

    def close(self) -> None:
        for process in self.started:
            process.terminate()
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


@pytest.fixture
def recipe(live_server, tmp_path):
    runner = Recipe(tmp_path, live_server.url)
    yield runner
    runner.close()


def operator_get(url: str, path: str):
    response = httpx.get(f"{url}{path}", headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"}, timeout=10)
    assert response.status_code == 200, response.text
    return response.json()


@pytest.mark.skipif(shutil.which("nqc") is None, reason="nqc is not installed (apt-get install nqc; .ci/run does)")
def test_the_rcx_emulator_recipe_runs_as_written(recipe, live_server, tmp_path):
    block = sh_block_after("**Without a brick: the RCX emulator.**").replace("/tmp/tower", str(tmp_path / "tower"))
    recipe.run(commands_of(block))
    shown = recipe.outputs[-1][1]
    assert "8 done" in shown, shown  # what the README's comment says to expect
    run = operator_get(live_server.url, "/api/v1/runs/1")
    assert run["state"] == "completed" and run["real_trials"] == 8
    trials = operator_get(live_server.url, "/api/v1/runs/1/trials")
    assert {t["robot_class"] for t in trials if t["outcome"] == "completed"} == {"emulated"}
    assert all(t["firmware"].startswith("emulator: evohil sim rcx") for t in trials if t["outcome"] == "completed")


def test_the_asguard_can_recipe_runs_as_written(recipe, live_server):
    recipe.run(commands_of(sh_block_after("### An AsGuard-like rover on CAN")))
    daemon = next(out for command, out in recipe.outputs if "robot run" in command)
    assert "backend connected" in daemon and "'can_interface': 'slcan'" in daemon, daemon[-2000:]
    assert "nothing left for this robot" in daemon, daemon[-2000:]
    shown = recipe.outputs[-1][1]
    assert "completed" in shown and "maxiter" in shown, shown  # `completed (pycma stopped: maxiter 3)`, as the README says
    trials = operator_get(live_server.url, "/api/v1/runs/1/trials")
    done = [t for t in trials if t["outcome"] == "completed"]
    assert len(done) == 12 and {t["robot_class"] for t in done} == {"emulated"}
    assert all(t["firmware"].startswith("emulator: evohil sim asguard") for t in done)
