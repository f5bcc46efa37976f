"""Backend registry: backends are chosen by name and imported only when chosen.

The daemon never imports a specific backend, so a lab PC with only a serial
tower needs no CAN stack installed, and the other way round.
"""

from __future__ import annotations

import importlib
from typing import Any

from robot_clients.backend import RobotBackend
from robot_clients.backend_options import BackendOptionError, typed_options

# Adding a backend means its module under robot_clients/backends/ and one line here.
BACKENDS: dict[str, str] = {
    "sim-maze": "robot_clients.backends.sim_maze:SimMazeBackend",
    "sim-function": "robot_clients.backends.sim_function:SimFunctionBackend",
    "rcx": "robot_clients.backends.rcx:RcxBackend",
    "asguard-can": "robot_clients.backends.asguard_can:AsguardCanBackend",
    "sim-biped": "robot_clients.backends.sim_biped:SimBipedBackend",
}


class UnknownBackendError(LookupError):
    pass


def backend_class(name: str) -> type[RobotBackend]:
    try:
        target = BACKENDS[name]
    except KeyError:
        raise UnknownBackendError(f"unknown backend {name!r}; available: {', '.join(sorted(BACKENDS))}") from None
    module_name, _, class_name = target.partition(":")
    return getattr(importlib.import_module(module_name), class_name)


def create_backend(name: str, options: dict[str, Any] | None = None) -> RobotBackend:
    """The backend named, built from ``-o KEY=VALUE`` options (strings are converted by its signature)."""
    cls = backend_class(name)
    kwargs = typed_options(cls, options or {})
    try:
        return cls(**kwargs)
    except ValueError as exc:  # a value of the right type the backend refuses (a negative speed)
        raise BackendOptionError(f"backend {name}: {exc}") from exc


__all__ = ["BACKENDS", "BackendOptionError", "UnknownBackendError", "backend_class", "create_backend"]
