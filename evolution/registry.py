"""Optimizers by name.  Adding one means adding its module and one line here."""

from __future__ import annotations

from evolution.bitstring_ga import BitStringGA
from evolution.cmaes import CMAES
from evolution.gp_bo import GaussianProcessBO
from evolution.optimizer import Optimizer
from evolution.steady_state import SteadyStateFsm

OPTIMIZERS: dict[str, type[Optimizer]] = {cls.name: cls for cls in (BitStringGA, CMAES, GaussianProcessBO, SteadyStateFsm)}


class UnknownOptimizerError(LookupError):
    pass


def optimizer_class(name: str) -> type[Optimizer]:
    try:
        return OPTIMIZERS[name]
    except KeyError:
        raise UnknownOptimizerError(f"unknown optimizer {name!r}; known: {', '.join(sorted(OPTIMIZERS))}") from None
