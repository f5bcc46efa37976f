"""Robot kind ``function-nd``: a standard test function in N dimensions standing in for a robot.

It proves the optimizer seam on real-valued genomes without hardware, and
stays the fast check of the CMA-ES path once the AsGuard and biped kinds use
the seam for real.  The sim-function backend evaluates it.

Genome: N floats in [0, 1] (the box CMA-ES searches, as in the AsGuard seed's
eq. 2.2), mapped linearly onto the function's usual domain,
``x_k = low + g_k * (high - low)``.  Fitness: f(x), minimised; the optimum
is f = 0 inside the box for all three functions.

Kind options (``kind_options`` of the run):

* ``function`` — ``sphere`` (x in [-5.12, 5.12]), ``rosenbrock``
  ([-2.048, 2.048], optimum at x = 1), ``rastrigin`` ([-5.12, 5.12]);
* ``dimension`` — N, 1 to 100 (default 10).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from robot_kinds.base import Options, RobotKind
from evolution.direction import Direction
from evolution.genomes import RealVectors
from evolution.surrogate import Distance, ScaledEuclideanDistance

KIND_NAME = "function-nd"
TRIAL_SECONDS_DEFAULT = 1.0  # a simulated trial; the backend's realtime_factor decides how long it takes


@dataclass(frozen=True)
class Domain:
    low: float
    high: float


DOMAINS: dict[str, Domain] = {
    "sphere": Domain(-5.12, 5.12),
    "rosenbrock": Domain(-2.048, 2.048),
    "rastrigin": Domain(-5.12, 5.12),
}
DEFAULT_OPTIONS = {"function": "sphere", "dimension": 10}
# CMA-ES keeps a full covariance: a tell costs O(N^2) and more, and runs under the server's write lock.
MAX_DIMENSION = 100
# No test function here exceeds ~1e8 on its domain at N <= 100; a report beyond this is corrupt.
FITNESS_LIMIT = 1e12


def to_point(genome: list[float], function: str) -> list[float]:
    domain = DOMAINS[function]
    return [domain.low + g * (domain.high - domain.low) for g in genome]


class FunctionND(RobotKind):
    name = KIND_NAME
    description = "a test function (sphere, Rosenbrock, Rastrigin) in N dimensions, minimised; for the sim-function backend"
    trial_seconds_default = TRIAL_SECONDS_DEFAULT
    display_columns = (("coordinate", "k"), ("genome", "genome g_k"), ("x", "x_k"))

    def parse_options(self, raw: Options | None) -> dict[str, Any]:
        options = dict(DEFAULT_OPTIONS, **(raw or {}))
        unknown = sorted(set(options) - set(DEFAULT_OPTIONS))
        if unknown:
            raise ValueError(f"unknown kind_options {unknown} for {KIND_NAME}; known: {sorted(DEFAULT_OPTIONS)}")
        if not isinstance(options["function"], str) or options["function"] not in DOMAINS:
            raise ValueError(f"kind_options.function must be one of {sorted(DOMAINS)}, got {options['function']!r}")
        dimension = options["dimension"]
        if isinstance(dimension, bool) or not isinstance(dimension, int) or not 1 <= dimension <= MAX_DIMENSION:
            raise ValueError(f"kind_options.dimension must be an integer in [1, {MAX_DIMENSION}], got {dimension!r}")
        return options

    def genome_space(self, options: Options) -> RealVectors:
        return RealVectors(options["dimension"], 0.0, 1.0)

    def direction(self, options: Options) -> Direction:
        return Direction.MINIMIZE

    def fitness_range(self, options: Options) -> tuple[float, float]:
        return -FITNESS_LIMIT, FITNESS_LIMIT  # negative only through measurement noise

    def surrogate_distance(self, options: Options) -> Distance:
        return ScaledEuclideanDistance([1.0] * options["dimension"])  # every coordinate spans [0, 1]

    def decode(self, genome: Any, options: Options) -> list[dict[str, Any]]:
        point = to_point(genome, options["function"])
        return [{"coordinate": k, "genome": g, "x": x} for k, (g, x) in enumerate(zip(genome, point))]


KIND = FunctionND()
