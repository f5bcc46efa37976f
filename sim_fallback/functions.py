"""The standard test functions behind robot kind ``function-nd`` (the sim-function backend evaluates them).

Each is minimised with f = 0 at its optimum: sphere and Rastrigin at x = 0,
Rosenbrock at x = (1, ..., 1).  Same formulas as pycma's ``cma.ff``.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np


def sphere(x: np.ndarray) -> float:
    return float(np.sum(x * x))


def rosenbrock(x: np.ndarray) -> float:
    return float(np.sum(100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1.0 - x[:-1]) ** 2))


def rastrigin(x: np.ndarray) -> float:
    return float(10.0 * x.size + np.sum(x * x - 10.0 * np.cos(2.0 * np.pi * x)))


FUNCTIONS: dict[str, Callable[[np.ndarray], float]] = {"sphere": sphere, "rosenbrock": rosenbrock, "rastrigin": rastrigin}


def evaluate(function: str, point: Sequence[float]) -> float:
    return FUNCTIONS[function](np.asarray(point, dtype=float))
