"""docker-compose.yml is valid Compose (CI cannot run Docker here, so this is as far as it goes: `docker-compose config`)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

COMPOSE = shutil.which("docker-compose")
FILE = Path(__file__).resolve().parents[1] / "docker-compose.yml"
pytestmark = pytest.mark.skipif(COMPOSE is None, reason="docker-compose is not installed (apt-get install docker-compose; .ci/run does)")


def compose(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "EVOHIL_OPERATOR_TOKEN": "evo_compose-check"}
    return subprocess.run([COMPOSE, "-f", str(FILE), *args], capture_output=True, text=True, env=env, timeout=60)


def test_the_compose_file_is_valid_with_every_profile():
    assert compose("config", "-q").returncode == 0
    profiles = ("--profile", "sqlite", "--profile", "asguard", "--profile", "biped")
    listed = compose(*profiles, "config", "--services")
    assert listed.returncode == 0, listed.stderr
    assert set(listed.stdout.split()) == {"postgres", "migrate", "server-1", "server-2", "bootstrap", "sim-robot-1", "sim-robot-2", "server-sqlite", "sim-rover", "sim-biped"}


def test_the_default_stack_runs_two_servers_on_postgresql_and_needs_no_pasted_robot_token():
    import yaml

    config = yaml.safe_load(compose("config").stdout)
    services = config["services"]
    for server in ("server-1", "server-2"):
        assert services[server]["environment"]["EVOHIL_DATABASE_URL"].startswith("postgresql+psycopg://")
    robots = [name for name, s in services.items() if "robot" in (s.get("command") or []) and "run" in s["command"]]
    assert robots and all("--token-file" in services[r]["command"] and "EVOHIL_ROBOT_TOKEN" not in (services[r].get("environment") or {}) for r in robots)


def test_the_compose_file_refuses_to_start_without_an_operator_token():
    env = {k: v for k, v in os.environ.items() if k != "EVOHIL_OPERATOR_TOKEN"}
    result = subprocess.run([COMPOSE, "-f", str(FILE), "config", "-q"], capture_output=True, text=True, env=env, timeout=60)
    assert result.returncode != 0 and "EVOHIL_OPERATOR_TOKEN" in result.stderr
