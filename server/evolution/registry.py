"""Optimizers by name.  Adding one means adding its module and one line here."""

from __future__ import annotations

from server.evolution.bitstring_ga import BitStringGA
from server.evolution.cmaes import CMAES
from server.evolution.optimizer import Optimizer
from server.evolution.steady_state import SteadyStateFsm

OPTIMIZERS: dict[str, type[Optimizer]] = {cls.name: cls for cls in (BitStringGA, CMAES, SteadyStateFsm)}


class UnknownOptimizerError(LookupError):
    pass


def optimizer_class(name: str) -> type[Optimizer]:
    try:
        return OPTIMIZERS[name]
    except KeyError:
        raise UnknownOptimizerError(f"unknown optimizer {name!r}; known: {', '.join(sorted(OPTIMIZERS))}") from None
