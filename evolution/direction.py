"""Whether a run maximises or minimises its fitness: data on the run, as Optuna's ``StudyDirection`` is.

Every place that compares fitness values (the run's best, the curves, the
surrogate's sampling order, ``target_fitness``, the optimizers) asks the
run's direction instead of assuming "larger is better".
"""

from __future__ import annotations

import enum
from typing import Iterable, Sequence

import numpy as np


class Direction(str, enum.Enum):
    MAXIMIZE = "maximize"
    MINIMIZE = "minimize"

    @property
    def sign(self) -> float:
        """+1 or -1: ``sign * fitness`` is larger for a better individual."""
        return 1.0 if self is Direction.MAXIMIZE else -1.0

    def reaches(self, fitness: float, target: float) -> bool:
        """Has ``fitness`` reached ``target`` (the target counts as reached)?"""
        return fitness >= target if self is Direction.MAXIMIZE else fitness <= target

    def best(self, values: Iterable[float]) -> float | None:
        values = list(values)
        if not values:
            return None
        return max(values) if self is Direction.MAXIMIZE else min(values)

    def scores(self, fitness: Sequence[float]) -> np.ndarray:
        """Fitness turned so that larger is better, for code written for maximising."""
        return self.sign * np.asarray(fitness, dtype=float)
