"""Imports run one way: CLI -> API -> service -> kinds -> evolution core.  Nothing lower imports anything higher."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

HIGHER = ("evohil", "server.api", "server.service", "server.store", "server.app", "server.schemas", "robot_clients", "sim_fallback", "fastapi", "sqlalchemy")


def modules_loaded_by(module: str) -> set[str]:
    code = f"import json, sys, {module}; print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return set(json.loads(out))


@pytest.mark.parametrize(
    "module, forbidden",
    [
        ("server.evolution.registry", HIGHER + ("robot_kinds",)),
        # A kind is imported by everything, the server included: no CAN stack, no physics engine.
        ("robot_kinds", HIGHER + ("can", "cantools", "mujoco")),
        # A lab PC's daemon talks CAN; it needs no simulator and no server.
        ("robot_clients.backends.asguard_can", ("server.api", "server.service", "server.store", "fastapi", "sqlalchemy", "mujoco", "sim_fallback")),
        ("robot_clients.daemon", ("server.api", "server.service", "server.store", "fastapi", "sqlalchemy", "evohil.cli")),
        ("robot_clients.backends.sim_function", ("server.api", "server.service", "server.store", "fastapi", "sqlalchemy")),
    ],
)
def test_a_layer_imports_nothing_above_it(module, forbidden):
    loaded = modules_loaded_by(module)
    above = sorted(m for m in loaded if any(m == f or m.startswith(f + ".") for f in forbidden))
    assert above == [], f"{module} pulls in {above}"


def test_the_evolution_core_does_not_import_pycma_until_a_cmaes_run_needs_it():
    assert "cma" not in modules_loaded_by("server.evolution.registry")
