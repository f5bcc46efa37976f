"""Imports run one way: CLI -> API -> service -> kinds -> evolution core; daemon and simulators -> protocols -> kinds.  Nothing lower imports anything higher.

Two checks.  The static one reads every module's imports from its syntax
tree, those inside functions too (a lazy import escapes sys.modules until
the function runs).  The runtime one imports a module in a fresh interpreter
and looks at everything that import loaded, third-party packages included.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

HIGHER = ("evohil", "server.api", "server.service", "server.store", "server.app", "server.schemas", "robot_clients", "sim_fallback", "fastapi", "sqlalchemy")
# All of the server but the evolution core beneath the kinds (and the package that holds it).
SERVER = ("server.api", "server.service", "server.store", "server.app", "server.schemas", "server.settings", "server.metrics", "server.events", "server.version")


def modules_loaded_by(module: str) -> set[str]:
    code = f"import json, sys, {module}; print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return set(json.loads(out))


@pytest.mark.parametrize(
    "module, forbidden",
    [
        ("evolution.registry", HIGHER + ("robot_kinds", "server", "pydantic")),
        # A kind is imported by everything, the server included: no CAN stack, no physics engine.
        ("robot_kinds", HIGHER + ("can", "cantools", "mujoco")),
        # A lab PC's daemon talks CAN; it needs no simulator and no server.
        ("robot_clients.backends.asguard_can", ("server.api", "server.service", "server.store", "fastapi", "sqlalchemy", "mujoco", "sim_fallback")),
        ("robot_clients.daemon", ("server.api", "server.service", "server.store", "fastapi", "sqlalchemy", "evohil.cli")),
        ("robot_clients.backends.sim_function", ("server.api", "server.service", "server.store", "fastapi", "sqlalchemy")),
        ("robot_clients.backends.sim_biped", (*SERVER, "evohil", "fastapi", "sqlalchemy")),
        # The wire contracts: beneath the daemon and the simulators, no CAN bus opened by importing them, no physics.
        ("protocols.asguard.contract", (*SERVER, "evohil", "robot_clients", "sim_fallback", "fastapi", "sqlalchemy", "mujoco")),
        ("protocols.rcx.bridge_map", (*SERVER, "evohil", "robot_clients", "sim_fallback", "fastapi", "sqlalchemy")),
        ("protocols.rcx.rcxfile", (*SERVER, "evohil", "robot_kinds", "robot_clients", "sim_fallback")),
        # The simulators speak the protocols, not the daemon's code.
        ("sim_fallback.asguard.board", (*SERVER, "evohil", "robot_clients", "fastapi", "sqlalchemy")),
        ("sim_fallback.rcx.server", (*SERVER, "evohil", "robot_clients", "fastapi", "sqlalchemy")),
        ("sim_fallback.biped.trial", (*SERVER, "evohil", "robot_clients", "fastapi", "sqlalchemy")),
        # The server does not import the CLI's package (the version is server.version's) nor the daemon.
        ("server.app", ("evohil", "robot_clients", "sim_fallback", "protocols")),
        # An operator's client prints the server's refusals in its words without loading its web framework.
        ("evohil.operator_client", ("fastapi", "starlette", "sqlalchemy")),
        ("server.api.field_errors", ("fastapi", "starlette", "sqlalchemy")),
    ],
)
def test_a_layer_imports_nothing_above_it(module, forbidden):
    loaded = modules_loaded_by(module)
    above = sorted(m for m in loaded if any(m == f or m.startswith(f + ".") for f in forbidden))
    assert above == [], f"{module} pulls in {above}"


def test_the_evolution_core_does_not_import_pycma_until_a_cmaes_run_needs_it():
    assert "cma" not in modules_loaded_by("evolution.registry")


# -- static: every import statement of every module ------------------------------------

# The pure evolution core, beneath everything: numpy, pycma and annotated-types, no I/O, no web framework, no pydantic.
CORE = ("evolution",)
WEB_AND_DB = ("fastapi", "starlette", "sqlalchemy")
# (a package's folder, what none of its modules may import, what they may all the same)
LAYERS = [
    ("evolution", ("server", "robot_kinds", "protocols", "robot_clients", "sim_fallback", "evohil", "pydantic", *WEB_AND_DB), ()),
    ("robot_kinds", ("server", "protocols", "robot_clients", "sim_fallback", "evohil", *WEB_AND_DB), CORE),
    # The wire contracts, beneath the daemon and the simulators alike.
    ("protocols", ("server", "robot_clients", "sim_fallback", "evohil", *WEB_AND_DB), ()),
    ("robot_clients", ("server", "evohil", *WEB_AND_DB), ()),
    ("sim_fallback", ("server", "robot_clients", "evohil", *WEB_AND_DB), ()),
    # The server (its app included) serves the daemons over HTTP and is started by the CLI; it imports neither.
    ("server", ("evohil", "robot_clients", "sim_fallback", "protocols"), ()),
    # What the operator client imports to print the server's refusals.
    ("server/api/field_errors.py", ("fastapi", "starlette"), ()),
]


def _within(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _allowed(name: str, allowed: tuple[str, ...]) -> bool:
    """In an allowed package, or a parent package that importing one runs anyway."""
    return _within(name, allowed) or any(p.startswith(name + ".") for p in allowed)


def imports_of(path: Path, root: Path) -> list[tuple[int, str]]:
    """(line, module) for every import in the file, at any depth; ``from a import b`` gives ``a.b`` (b may be a module)."""
    package = list(path.relative_to(root).with_suffix("").parts[:-1])
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = ".".join([*package[: len(package) - node.level + 1], *([node.module] if node.module else [])]) if node.level else node.module
            found += [(node.lineno, f"{base}.{alias.name}") for alias in node.names]
    return found


def layer_violations(target: Path, root: Path, forbidden: tuple[str, ...], allowed: tuple[str, ...] = ()) -> list[str]:
    """``path:line imports name`` for each import of a module under ``target`` (a folder or one file) that its layer forbids."""
    files = [target] if target.is_file() else sorted(target.rglob("*.py"))
    return [
        f"{path.relative_to(root)}:{line} imports {name}"
        for path in files
        for line, name in imports_of(path, root)
        if _within(name, forbidden) and not _allowed(name, allowed)
    ]


@pytest.mark.parametrize("folder, forbidden, allowed", LAYERS, ids=[folder for folder, _, _ in LAYERS])
def test_no_module_imports_a_layer_above_it_not_even_inside_a_function(folder, forbidden, allowed):
    assert (REPO / folder).exists()
    assert layer_violations(REPO / folder, REPO, forbidden, allowed) == []


def test_the_check_finds_an_import_planted_in_a_function(tmp_path):
    clients = tmp_path / "robot_clients"
    (clients / "backends").mkdir(parents=True)
    (clients / "__init__.py").write_text("")
    (clients / "backends" / "planted.py").write_text(
        "from robot_kinds import KINDS\n\n\ndef run_trial():\n    from server.api import errors\n    from ..daemon import main\n"
    )
    kinds = tmp_path / "robot_kinds"
    kinds.mkdir()
    (kinds / "planted.py").write_text("from evolution.genomes import GenomeSpace\nimport server.service.runs\n")
    assert layer_violations(clients, tmp_path, ("server",)) == ["robot_clients/backends/planted.py:5 imports server.api.errors"]
    assert layer_violations(clients, tmp_path, ("robot_clients.daemon",)) == ["robot_clients/backends/planted.py:6 imports robot_clients.daemon.main"]
    assert layer_violations(kinds, tmp_path, ("server",), CORE) == ["robot_kinds/planted.py:2 imports server.service.runs"]


# -- the run service's shape (issue 25) ------------------------------------------------

SERVICE = REPO / "server" / "service"
QUEUE_MODULES = ("queue.py", "results.py", "expiry.py")
# What the queue may use of the run service: its two hooks, and the shared vocabulary of run_rows (reading a run, the event log).
QUEUE_HOOKS = {"telling.result_landed", "telling.handle_failed_trial"}
RUN_SERVICE_POLICIES = ("runs", "batches", "sampling_plan", "remeasurements", "calibration", "racing", "telling")


@pytest.mark.parametrize("path", sorted(SERVICE.glob("*.py")), ids=lambda p: p.name)
def test_no_module_of_the_service_layer_exceeds_400_lines(path):
    assert len(path.read_text().splitlines()) <= 400


@pytest.mark.parametrize("name", QUEUE_MODULES)
def test_the_queue_calls_the_run_service_through_its_two_hooks_only(name):
    tree = ast.parse((SERVICE / name).read_text())
    used = {
        f"{node.value.id}.{node.attr}"
        for node in ast.walk(tree)
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in RUN_SERVICE_POLICIES
    }
    imported = {f"{node.module}.{alias.name}" for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module
                for alias in node.names if node.module.split(".")[-1] in RUN_SERVICE_POLICIES}
    assert used <= QUEUE_HOOKS and not imported, f"{name} uses {sorted(used - QUEUE_HOOKS)} {sorted(imported)}"
