"""Bayesian optimization with a Gaussian process, as an :class:`~evolution.optimizer.Optimizer` (issue 27).

Pure code: no I/O.  scikit-learn's ``GaussianProcessRegressor`` is the
model (no GPU, no PyTorch: about 200 MB with SciPy, against several GB for
BoTorch); this module adds only what the seam and noisy robot trials need:

* **The model.**  A Matérn 5/2 kernel with one length scale per coordinate
  (ARD), times a constant, plus a white-noise term whose level is fitted:
  a robot's trial-to-trial variation is learned, not assumed away.  Inputs
  are the genome box scaled to [0, 1]; outputs are standardised.  The
  hyperparameters are fitted by scikit-learn's L-BFGS-B with restarts from
  a generator seeded by the run seed and the number of values told, so a
  fit is a function of the data alone.
* **The acquisition: noisy expected improvement, plug-in form** (Picheny et
  al. 2013, "A benchmark of kriging-based infill criteria for noisy
  optimization"): expected improvement of the latent function (the noise
  term removed from the predictive variance) over the best *posterior mean*
  among the measured genomes, not over the best single noisy value, which
  a lucky trial inflates.
* **Batch asks for several robots.**  Every candidate is its own batch
  (``steady_state``, as the FSM optimizer): it is told the moment its result
  is in, and ``ask(n)`` gives up to ``n``.  Candidates still out are
  "kriging believers" (Ginsbourger et al. 2010): the model is conditioned on
  its own posterior mean there, with the hyperparameters kept, so the next
  candidate goes elsewhere.
* **The first candidates** are a Latin hypercube of ``initial_samples``
  (default 2 (N + 1)), asked in full on the first ask, as the FSM optimizer
  asks its initial population.
* **Maximising the acquisition** scores uniformly random points of the box
  and Gaussian steps around the best posterior means, then steps around the
  best of those, all from ``SeedSequence([seed, 0xB0, number])``.  No
  gradient optimiser: the scores and so the choice are the same on replay.

**State and replay.**  The state is the settings, the seed, every tell in
order and the candidates out.  The model is fitted when it is next needed
(``prepare``, ``ask``, ``recommended``), as a function of the told values
alone, so ``from_state_dict`` and a replayed tell fit nothing, and every
future ask equals the original's.  A fit takes 0.05-1 s for 200 trials on a
lab PC (``slow_tell``): the conductor of issue 25 runs it in ``prepare``
after the tell, outside the write lock, and never inside a robot's request.

**Given up** candidates (every trial failed) are left out of the model.
``N + 2`` given up in a row end the run as failed: this kind's trials fail
whatever the genome.
"""

from __future__ import annotations

import contextlib
import math
import warnings
from dataclasses import dataclass
from typing import Annotated, Any, Iterator, Sequence

import numpy as np
from annotated_types import Interval

from evolution.direction import Direction
from evolution.fields import Count, Number, check_bounds, restore
from evolution.genomes import GenomeSpace, RealVectors
from evolution.optimizer import Candidate, Evaluation, Optimizer, StopReason, check_tells

OPERATOR_DESIGN = "latin-hypercube"
OPERATOR_ACQUISITION = "noisy-ei"
OPERATOR_RANDOM = "random"  # fewer than two measured values: nothing to model yet


@dataclass(frozen=True)
class GPBOConfig:
    """Gaussian-process Bayesian optimization settings (run config key ``gp_bo``).

    This dataclass is the only definition: the API validates run configs against it.
    """

    __pydantic_config__ = {"use_attribute_docstrings": True, "extra": "forbid"}

    max_evaluations: Annotated[Count, Interval(ge=2, le=5_000)] = 200
    """stop once this many candidates have been told (the initial design included); a GP's fit grows as the cube of it"""
    initial_samples: Annotated[Count, Interval(ge=2, le=1_000)] | None = None
    """candidates of the Latin-hypercube design asked before the model; default 2 (N + 1) for N coordinates"""
    exploration: Annotated[Number, Interval(ge=0.0, le=10.0)] = 0.01
    """expected improvement's xi, in standard deviations of the told values: larger explores more"""
    random_candidates: Annotated[Count, Interval(ge=16, le=100_000)] = 2048
    """uniformly random points scored per candidate asked"""
    local_candidates: Annotated[Count, Interval(ge=0, le=100_000)] = 1024
    """points scored around the best posterior means, and again around the best point found, per candidate asked"""
    hyperparameter_restarts: Annotated[Count, Interval(ge=0, le=50)] = 2
    """extra starts of the kernel's hyperparameter fit, beyond the first"""

    def __post_init__(self) -> None:
        check_bounds(self)
        if self.initial_samples is not None and self.initial_samples > self.max_evaluations:
            raise ValueError("initial_samples must not exceed max_evaluations")


class GaussianProcessBO(Optimizer):
    name = "gp-bo"
    settings_field = "gp_bo"
    settings_type = GPBOConfig
    spaces = (RealVectors,)
    steady_state = True
    slow_tell = True

    def __init__(self, settings: GPBOConfig, space: GenomeSpace, direction: Direction, seed: int) -> None:
        super().__init__(settings, space, direction, seed)
        real: RealVectors = space  # type: ignore[assignment]
        self._low, self._span = np.asarray(real.low, dtype=float), np.asarray(real.high, dtype=float) - np.asarray(real.low, dtype=float)
        self.n_initial = settings.initial_samples or 2 * (space.dimension + 1)
        self._design = _latin_hypercube(self.n_initial, space.dimension, np.random.default_rng(np.random.SeedSequence([seed & 0xFFFFFFFF, 0xB0])))
        self._told: list[tuple[int, list[float], float | None]] = []  # (number, genome, fitness) in tell order
        self._out: dict[int, list[float]] = {}  # number -> genome, in ask order
        self._model: _Model | None = None  # fitted on demand (_current_model): a replayed tell fits nothing
        self._model_told = 0  # how many tells self._model has seen
        self._kernel: tuple[int, Any] | None = None  # (values it was fitted on, the fitted kernel)
        self._chosen: dict[tuple, tuple[np.ndarray, str]] = {}  # what a point depended on -> the point: prepare's choices, until the next tell
        self._stop: StopReason | None = None

    # -- the seam ------------------------------------------------------------------------
    @property
    def generation(self) -> int:
        """Candidates told, in design sizes: the design is generation 0."""
        return len(self._told) // self.n_initial

    def ask(self, n: int) -> list[Candidate]:
        if self._stop is not None:
            return []
        left = self.settings.max_evaluations - self._next_number
        if self._next_number < self.n_initial:  # the whole design at once: its points do not depend on each other
            wanted = min(self.n_initial - self._next_number, left)
        else:
            wanted = min(n, left)
        asked = []
        for _ in range(max(wanted, 0)):
            number = self._next_number
            unit, operator = self._next_point(number)
            genome = self._genome(unit)
            asked.append(Candidate(number, genome, operator, number // self.n_initial, number % self.n_initial, batch=number))
            self._out[number] = genome
            self._next_number += 1
        return asked

    def tell(self, results: Sequence[Evaluation]) -> None:
        check_tells(results, set(self._out))
        for r in results:
            self._told.append((r.number, self._out.pop(r.number), None if r.fitness is None else float(r.fitness)))
        self._chosen.clear()  # every point chosen ahead depended on the values told before this
        self._stop = self._stop_reason()

    def prepare(self, ahead: int = 1) -> None:
        """Fit the model, and choose the candidates an ask of ``ahead`` would give now: the conductor's ask then only takes them.

        Each is chosen with the ones before it believed out, as ``ask``
        chooses them, so they are the points ``ask`` gives.  They are taken
        out of ``_out`` again before returning: nothing is asked.
        """
        self._current_model()
        if self._stop is not None or self._next_number < self.n_initial:  # the design's points are chosen already
            return
        pretended = []
        try:
            for number in range(self._next_number, min(self._next_number + max(ahead, 1), self.settings.max_evaluations)):
                unit, _ = self._next_point(number)
                self._out[number] = self._genome(unit)
                pretended.append(number)
        finally:
            for number in pretended:
                del self._out[number]

    def stop(self) -> StopReason | None:
        return self._stop

    def state_dict(self) -> dict[str, Any]:
        return {
            **self._common_state(),
            "dimension": self.space.dimension,
            "told": [[number, list(genome), value] for number, genome, value in self._told],
            "out": [[number, list(genome)] for number, genome in self._out.items()],
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any], space: GenomeSpace) -> "GaussianProcessBO":
        if space.dimension != state["dimension"]:
            raise ValueError(f"state is for {state['dimension']}-D genomes, the space has {space.dimension}")
        optimizer = cls(restore(GPBOConfig, state["settings"]), space, Direction(state["direction"]), state["seed"])
        optimizer._told = [(int(number), list(genome), value) for number, genome, value in state["told"]]
        optimizer._out = {int(number): list(genome) for number, genome in state["out"]}
        optimizer._next_number = state["next_number"]
        optimizer._stop = optimizer._stop_reason()
        return optimizer

    # -- what it would report ------------------------------------------------------------
    def recommended(self) -> tuple[int, list[float], float] | None:
        """The measured candidate with the best posterior mean: (number, genome, that mean), in fitness units.

        Under noise this, not the best single value, is what the model believes best.
        """
        measured = [(number, genome) for number, genome, value in self._told if value is not None]
        model = self._current_model()
        if model is None or not measured:
            return None
        means = model.mean(self._unit(np.asarray([g for _, g in measured])))
        best = int(np.argmin(means))
        return measured[best][0], list(measured[best][1]), float(-self.direction.sign * means[best])

    # -- inside ------------------------------------------------------------------------
    def _unit(self, genomes: np.ndarray) -> np.ndarray:
        return (genomes - self._low) / np.where(self._span > 0, self._span, 1.0)

    def _measured(self) -> tuple[np.ndarray, np.ndarray]:
        rows = [(genome, value) for _, genome, value in self._told if value is not None]
        x = self._unit(np.asarray([g for g, _ in rows], dtype=float).reshape(len(rows), self.space.dimension))
        y = -self.direction.sign * np.asarray([v for _, v in rows], dtype=float)  # the model minimises
        return x, y

    def _current_model(self) -> "_Model | None":
        """The model of every value told so far, fitted now if a tell came since the last fit."""
        if self._model_told != len(self._told):
            self._model, self._model_told = self._fit(), len(self._told)
        return self._model

    def _fit(self) -> "_Model | None":
        x, y = self._measured()
        if len(y) < 2:
            return None
        # The hyperparameters are fitted on the first m values at the schedule's last point m,
        # then the model is conditioned on all of them: a function of the told values alone.
        refit = _refit_point(len(y))
        if self._kernel is None or self._kernel[0] != refit:
            seed = np.random.SeedSequence([self.seed & 0xFFFFFFFF, 0xB0, 1, refit])
            self._kernel = (refit, _Model.fit(x[:refit], y[:refit], self.settings.hyperparameter_restarts, seed).kernel)
        return _Model.fit(x, y, 0, None, kernel=self._kernel[1])

    def _next_point(self, number: int) -> tuple[np.ndarray, str]:
        if number < self.n_initial:
            return self._design[number], OPERATOR_DESIGN
        # A point is a function of its number, the values told and the candidates out: chosen once.
        depends_on = (number, len(self._told), tuple(self._out))
        if depends_on not in self._chosen:
            self._chosen[depends_on] = self._choose_point(number)
        return self._chosen[depends_on]

    def _genome(self, unit: np.ndarray) -> list[float]:
        return self.space.validate([float(v) for v in np.clip(self._low + unit * self._span, self.space.low, self.space.high)])

    def _choose_point(self, number: int) -> tuple[np.ndarray, str]:
        rng = np.random.default_rng(np.random.SeedSequence([self.seed & 0xFFFFFFFF, 0xB0, 2, number]))
        fitted = self._current_model()
        if fitted is None:
            return rng.uniform(0.0, 1.0, self.space.dimension), OPERATOR_RANDOM
        x, _ = self._measured()
        # Candidates out (this ask's earlier ones included) are believed at the posterior mean.
        out = self._unit(np.asarray(list(self._out.values()), dtype=float).reshape(len(self._out), self.space.dimension))
        model = fitted.believing(out) if len(out) else fitted
        incumbent = float(np.min(model.mean(x)))
        xi = self.settings.exploration
        pool = [rng.uniform(0.0, 1.0, (self.settings.random_candidates, self.space.dimension))]
        if self.settings.local_candidates:
            best_seen = x[np.argsort(model.mean(x))[:5]]
            around = best_seen[rng.integers(0, len(best_seen), self.settings.local_candidates)]
            pool.append(np.clip(around + rng.normal(0.0, 0.05, around.shape), 0.0, 1.0))
        points = np.vstack(pool)
        scores = model.expected_improvement(points, incumbent, xi)
        best = points[int(np.argmax(scores))]
        if self.settings.local_candidates:  # a finer look around the winner
            finer = np.clip(best + rng.normal(0.0, 0.01, (self.settings.local_candidates, self.space.dimension)), 0.0, 1.0)
            finer_scores = model.expected_improvement(finer, incumbent, xi)
            if finer_scores.max() > scores.max():
                best = finer[int(np.argmax(finer_scores))]
        return best, OPERATOR_ACQUISITION

    def _stop_reason(self) -> StopReason | None:
        in_a_row = self.space.dimension + 2
        recent = [value for _, _, value in self._told[-in_a_row:]]
        if len(recent) == in_a_row and all(v is None for v in recent):
            return StopReason(f"the last {in_a_row} candidates were all given up: every trial failed", failed=True)
        if len(self._told) >= self.settings.max_evaluations:
            return StopReason(f"max_evaluations {self.settings.max_evaluations} reached")
        return None


class _Model:
    """A fitted GP on standardised values: posterior means, latent standard deviations, expected improvement."""

    def __init__(self, regressor: Any, offset: float, scale: float, noise_level: float) -> None:
        self._gp, self._offset, self._scale, self._noise = regressor, offset, scale, noise_level

    @property
    def kernel(self) -> Any:
        return self._gp.kernel_

    @classmethod
    def fit(cls, x: np.ndarray, y: np.ndarray, restarts: int, seed: np.random.SeedSequence | None, kernel: Any = None) -> "_Model":
        """Fit the hyperparameters (from ``seed``), or with ``kernel`` keep them and only condition on the data."""
        from sklearn.gaussian_process import GaussianProcessRegressor  # imported here: only gp-bo runs need it
        from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

        offset, scale = float(np.mean(y)), float(np.std(y)) or 1.0
        if kernel is None:
            initial = (ConstantKernel(1.0, (1e-2, 1e2)) * Matern([0.3] * x.shape[1], (1e-2, 1e2), nu=2.5)
                       + WhiteKernel(1e-2, (1e-6, 1.0)))
            regressor = GaussianProcessRegressor(initial, n_restarts_optimizer=restarts, random_state=int(seed.generate_state(1)[0]))
        else:
            regressor = GaussianProcessRegressor(kernel, optimizer=None)
        with _quiet_convergence():
            regressor.fit(x, (y - offset) / scale)
        return cls(regressor, offset, scale, float(regressor.kernel_.k2.noise_level))

    def believing(self, points: np.ndarray) -> "_Model":
        """The same hyperparameters, conditioned also on its own mean at ``points`` (kriging believer)."""
        from sklearn.gaussian_process import GaussianProcessRegressor

        x = np.vstack([self._gp.X_train_, points])
        y = np.concatenate([self._gp.y_train_, self._gp.predict(points)])
        regressor = GaussianProcessRegressor(self._gp.kernel_, optimizer=None).fit(x, y)
        return _Model(regressor, self._offset, self._scale, self._noise)

    def mean(self, points: np.ndarray) -> np.ndarray:
        return self._offset + self._scale * self._gp.predict(points)

    def expected_improvement(self, points: np.ndarray, incumbent: float, xi: float) -> np.ndarray:
        """EI below ``incumbent`` (in the values' units) of the latent function: the white noise is not improvement."""
        from scipy.special import ndtr

        mean, std = self._gp.predict(points, return_std=True)
        latent_sd = np.sqrt(np.maximum(std**2 - self._noise, 1e-12))
        improvement = (incumbent - self._offset) / self._scale - mean - xi
        z = improvement / latent_sd
        return improvement * ndtr(z) + latent_sd * np.exp(-0.5 * z**2) / math.sqrt(2 * math.pi)


def _refit_point(measured: int) -> int:
    """The last point m <= ``measured`` of the schedule 2, 3, ..., m + max(1, m // 10): each value up to 10, then every tenth more.

    Fitting the hyperparameters is most of a tell's time (L-BFGS-B with
    restarts, each step a Cholesky factorisation); conditioning on new values
    with them kept is one factorisation.  45 fits in 200 values.
    """
    point = 2
    while (following := point + max(1, point // 10)) <= measured:
        point = following
    return point


def _latin_hypercube(count: int, dimension: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` points in [0, 1]^dimension, one in each of ``count`` slices of every coordinate."""
    slices = np.stack([rng.permutation(count) for _ in range(dimension)], axis=1)
    return (slices + rng.uniform(0.0, 1.0, (count, dimension))) / count


@contextlib.contextmanager
def _quiet_convergence() -> Iterator[None]:
    """scikit-learn warns when a length scale ends at its bound; on a handful of noisy trials that is expected."""
    from sklearn.exceptions import ConvergenceWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        yield
