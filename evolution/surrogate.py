"""Locally weighted regression fitness model of the seed (rcx-tactile-wall-following-ga-lwr.txt, section 3).

Pure code: numpy and the standard library only, no I/O.  The model is trained
on real trials only and predicts the fitness of genomes that were not tried.

Formulas (n real samples x_i with measured fitness f_i, query q):

    K(d)      = 1 / (1 + d^2)                                    seed eq. 3
    f^(q)     = sum_i K(d(q, x_i)) f_i / sum_i K(d(q, x_i))       seed eq. 1

The distance d is pluggable: Hamming distance for bit strings (seed eq. 2),
or a scaled Euclidean distance for real vectors (CMA-ES genomes).

Expected modelling error (seed eq. 4, estimated "by cross-validation over
the current set of training examples"), by leave-one-out:

    r_j       = f_j - f^_{-j}(x_j),
    f^_{-j}(x_j) = sum_{i != j} K(d_ij) f_i / sum_{i != j} K(d_ij)

Only sample j itself (by index) is left out; other samples of the same
genome stay in, because they are repeat measurements of it (distance 0,
weight 1).  The squared residuals are spread over genome space with the same
kernel,

    e^2(q)    = sum_j K(d(q, x_j)) r_j^2 / sum_j K(d(q, x_j)),   e(q) = sqrt(e^2(q)),

so e is in fitness units and f^ + e is the seed's "sum of expected fitness
and modelling error" used to pick the individuals that get real trials.

No-residual rule: K(d) > 0 for every finite d, so with n >= 2 every sample has
a residual.  With n == 1 there is none, and e = +inf: the model has no
evidence about its own error, so every query should be measured.  With n == 0
there is no model and predict() raises ValueError.

Reproducibility: the leave-one-out sums sum_{i != j} K(d_ij) f_i and
sum_{i != j} K(d_ij) are folded strictly in sample order i = 0, 1, ..., n-1
(elementwise adds, never np.sum's pairwise summation), and each term
K(d_ij) f_i is computed elementwise, so adding samples in any batches gives
bit-for-bit the same state as from_samples() on all of them: a restarted
server that rebuilds the model from the stored trials continues the same
search.  Adding m samples to n costs O(m (n + m)).

predict() accumulates the kernel sums in float32 on fitness values centred on
their mean and scaled to unit peak deviation (relative error ~1e-6 of the
fitness spread), chunked so the query x sample blocks stay in cache.  It is
a pure function of the stored samples, so it too is reproducible on one
machine (BLAS may round differently on another).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Sequence

import numpy as np

# Elements per block of a query x sample (or sample x sample) matrix: the
# distance, kernel and product blocks then fit in one core's L2 cache.
_BLOCK_ELEMENTS = 1 << 17
_SAMPLES_PER_BLOCK = 16384
_FOLD_BLOCK_ELEMENTS = 1 << 18


class Distance(ABC):
    """How genomes are compared: encode once, then distances between encoded rows."""

    @abstractmethod
    def encode(self, genomes: Sequence) -> np.ndarray:
        """Validate genomes and return them as a 2-D array, one row per genome."""

    @abstractmethod
    def pairwise(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Distances between encoded rows, shape (len(a), len(b)); symmetric and exact per pair."""

    def kernel(self, d: np.ndarray, dtype: type = np.float64) -> np.ndarray:
        """Seed eq. 3 on a distance block, computed in ``dtype`` (float32 in predict)."""
        k = d.astype(dtype)
        k *= k
        k += 1.0
        return np.divide(1.0, k, out=k)


def _genome_list(genomes: Sequence, what: str) -> list:
    if isinstance(genomes, (str, bytes)):
        raise ValueError(f"{what} must be a sequence of genomes, not a single genome string")
    return list(genomes)


class HammingDistance(Distance):
    """Seed eq. 2 on '0'/'1' strings, bit-packed into uint64 words: XOR, then popcount.

    The kernel of these integer distances is computed (cast, square, add,
    divide) rather than looked up: a 65-entry table with np.take measured twice
    as slow, numpy's gather not being vectorised.  The distances are exact
    integers, so the values are the ones a table would hold.
    """

    def __init__(self, genome_bits: int) -> None:
        if genome_bits < 1:
            raise ValueError("genome_bits must be at least 1")
        self.genome_bits = genome_bits
        self.words = -(-genome_bits // 64)
        self._count_dtype = np.uint8 if genome_bits <= 255 else np.uint32

    def encode(self, genomes: Sequence[str]) -> np.ndarray:
        genomes = _genome_list(genomes, "genomes")
        for index, genome in enumerate(genomes):
            if not isinstance(genome, str):
                raise ValueError(f"genome {index} is a {type(genome).__name__}, expected a string of '0'/'1'")
            if len(genome) != self.genome_bits:
                raise ValueError(f"genome {index} has {len(genome)} characters, expected {self.genome_bits}")
        if not genomes:
            return np.zeros((0, self.words), dtype=np.uint64)
        try:
            raw = "".join(genomes).encode("ascii")
        except UnicodeEncodeError as exc:
            raise ValueError(f"genomes may contain only '0' and '1' (found {exc.object[exc.start]!r})") from None
        # Characters below '0' wrap around to large values, so one test catches all.
        bits = (np.frombuffer(raw, dtype=np.uint8) - np.uint8(ord("0"))).reshape(len(genomes), self.genome_bits)
        bad_rows = np.flatnonzero((bits > 1).any(axis=1))
        if bad_rows.size:
            raise ValueError(f"genome {bad_rows[0]} contains characters other than '0' and '1'")
        padded = np.zeros((len(genomes), self.words * 64), dtype=np.uint8)
        padded[:, : self.genome_bits] = bits
        # Byte order inside a word is irrelevant: XOR + popcount only count differing bits.
        return np.packbits(padded, axis=1).view(np.uint64)

    def pairwise(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        if self.words == 1:
            return np.bitwise_count(a[:, :1] ^ b[:, 0])
        counts = np.bitwise_count(a[:, None, :] ^ b[None, :, :])
        return counts.sum(axis=2, dtype=self._count_dtype)


class ScaledEuclideanDistance(Distance):
    """Euclidean distance on real vectors, coordinate k divided by scales[k].

    The scale is what "one unit apart" means for that coordinate: the search
    range, or CMA-ES's sigma times the coordinate's standard deviation.
    Keep scaled distances far below 1e18: beyond that the float32 kernel of
    predict() underflows to 0 and f^ becomes NaN.
    """

    def __init__(self, scales: Sequence[float]) -> None:
        s = np.asarray(scales, dtype=float)
        if s.ndim != 1 or s.size == 0:
            raise ValueError("scales must be a non-empty 1-D sequence, one per coordinate")
        if not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise ValueError("scales must be finite and positive")
        self.scales = s

    def encode(self, genomes: Sequence[Sequence[float]]) -> np.ndarray:
        genomes = _genome_list(genomes, "genomes")
        if not genomes:
            return np.zeros((0, self.scales.size))
        for index, genome in enumerate(genomes):
            if np.ndim(genome) != 1 or len(genome) != self.scales.size:
                raise ValueError(f"genome {index} must be a vector of {self.scales.size} numbers")
        x = np.asarray(genomes, dtype=float)
        bad_rows = np.flatnonzero(~np.isfinite(x).all(axis=1))
        if bad_rows.size:
            raise ValueError(f"genome {bad_rows[0]} has a NaN or infinite coordinate")
        return x / self.scales

    def pairwise(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        # Coordinate by coordinate, elementwise: each pair's distance is then the
        # same bits whatever block it is computed in (see the module docstring).
        squared = np.zeros((a.shape[0], b.shape[0]))
        for k in range(a.shape[1]):
            squared += np.square(a[:, k, None] - b[None, :, k])
        return np.sqrt(squared)


class PredictedFitness(np.ndarray):
    """Fitness values the model made up.  add_real_samples() refuses them.

    A plain ndarray subclass: slices and arithmetic (f^ + e) keep the mark, so
    passing predictions back as training data fails instead of silently
    teaching the model its own guesses.
    """


@dataclass(frozen=True)
class SurrogatePrediction:
    """One row per query: f^ (seed eq. 1), e (LOO error, fitness units), distance to the nearest real sample."""

    mean: np.ndarray
    error: np.ndarray
    nearest_distance: np.ndarray  # 0: this genome already has a real measurement

    @property
    def acquisition(self) -> np.ndarray:
        """The seed's sampling criterion: expected fitness plus expected modelling error."""
        return self.mean + self.error


def _validate_fitness(fitness: Sequence[float], count: int) -> np.ndarray:
    if isinstance(fitness, (SurrogatePrediction, PredictedFitness)):
        raise TypeError("add_real_samples takes measured fitness of real trials, not the surrogate's predictions")
    f = np.array(fitness, dtype=float)
    if f.ndim != 1:
        raise ValueError("fitness must be a 1-D sequence of numbers, one per genome")
    if f.size != count:
        raise ValueError(f"got {count} genomes but {f.size} fitness values")
    if not np.all(np.isfinite(f)):
        raise ValueError("fitness values must be finite (no NaN or inf)")
    return f


def _fold_loo_terms(
    distance: Distance,
    encoded: np.ndarray,
    fitness: np.ndarray,
    weighted: np.ndarray,
    weight: np.ndarray,
    rows: tuple[int, int],
    cols: tuple[int, int],
) -> None:
    """Add K(d_ij) f_i and K(d_ij) of samples i in rows to the sums of samples j in cols, i in order.

    Both branches are a strict left-to-right fold continued from the current
    sums, so they give the same bits (np.sum would add pairwise, in an order
    that depends on the block shapes).  Row by row is fastest for wide blocks,
    np.add.accumulate for narrow ones (many old samples, a few new).
    """
    (r_start, r_stop), (c_start, c_stop) = rows, cols
    width = c_stop - c_start
    if r_stop <= r_start or width <= 0:
        return
    rows_per_block = max(1, _FOLD_BLOCK_ELEMENTS // width)
    col_encoded = encoded[c_start:c_stop]
    for r0 in range(r_start, r_stop, rows_per_block):
        r1 = min(r0 + rows_per_block, r_stop)
        kernel = distance.kernel(distance.pairwise(encoded[r0:r1], col_encoded))
        # Leave one out: sample j never counts itself (repeats of its genome do).
        own = np.arange(max(r0, c_start), min(r1, c_stop))
        kernel[own - r0, own - c_start] = 0.0
        for sums, terms in ((weighted[c_start:c_stop], kernel * fitness[r0:r1, None]), (weight[c_start:c_stop], kernel)):
            if width >= r1 - r0:
                for row in terms:
                    sums += row
            else:
                sums[:] = np.add.accumulate(np.vstack([sums, terms]), axis=0)[-1]


class LWRSurrogate:
    """Seed eq. 1 over the real samples, with incremental leave-one-out error estimates."""

    def __init__(self, distance: Distance) -> None:
        self.distance = distance
        self._genomes: list = []
        self._encoded: np.ndarray = distance.encode([])
        self._fitness = np.zeros(0)
        self._loo_weighted_fitness = np.zeros(0)  # sum_{i != j} K(d_ij) f_i
        self._loo_weight = np.zeros(0)  # sum_{i != j} K(d_ij)
        self._prediction_columns: tuple[np.ndarray, float, float] | None = None

    @classmethod
    def from_samples(cls, distance: Distance, genomes: Sequence, fitness: Sequence[float]) -> "LWRSurrogate":
        """Rebuild the model from stored real trials; bit-for-bit the state of any incremental build."""
        model = cls(distance)
        model.add_real_samples(genomes, fitness)
        return model

    def __len__(self) -> int:
        return self._fitness.size

    def real_samples(self) -> tuple[list, np.ndarray]:
        """The training data, in the order it was added (what from_samples needs)."""
        return list(self._genomes), self._fitness.copy()

    def add_real_samples(self, genomes: Sequence, fitness: Sequence[float]) -> None:
        """Add measured fitness values of real trials; the only way the model learns."""
        genomes = _genome_list(genomes, "genomes")
        new_encoded = self.distance.encode(genomes)
        new_fitness = _validate_fitness(fitness, new_encoded.shape[0])
        old, added = len(self), new_fitness.size
        if added == 0:
            return
        encoded = np.concatenate([self._encoded, new_encoded])
        fitness_all = np.concatenate([self._fitness, new_fitness])
        weighted = np.concatenate([self._loo_weighted_fitness, np.zeros(added)])
        weight = np.concatenate([self._loo_weight, np.zeros(added)])
        total = old + added
        # Fold order i = 0..n-1 for every j: first the old samples' terms into the
        # new sums, then the new samples' terms into all sums.
        _fold_loo_terms(self.distance, encoded, fitness_all, weighted, weight, rows=(0, old), cols=(old, total))
        _fold_loo_terms(self.distance, encoded, fitness_all, weighted, weight, rows=(old, total), cols=(0, total))
        self._genomes.extend(g if isinstance(g, str) else np.array(g, dtype=float) for g in genomes)
        self._encoded, self._fitness = encoded, fitness_all
        self._loo_weighted_fitness, self._loo_weight = weighted, weight
        self._prediction_columns = None

    def loo_residuals(self) -> np.ndarray:
        """r_j = f_j - f^_{-j}(x_j); NaN for a sample with no other sample (n == 1)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            residual = self._fitness - self._loo_weighted_fitness / self._loo_weight
        return np.where(self._loo_weight > 0, residual, np.nan)

    def _columns(self) -> tuple[np.ndarray, float, float]:
        """float32 (3, n): scaled centred fitness, scaled r^2, 1 -- one matmul gives all three kernel sums."""
        if self._prediction_columns is None:
            centre = float(self._fitness.mean())
            spread = float(np.max(np.abs(self._fitness - centre)))
            scale = spread if spread > 0 else 1.0
            residual = np.nan_to_num(self.loo_residuals(), nan=0.0)
            columns = np.stack([(self._fitness - centre) / scale, np.square(residual / scale), np.ones(len(self))])
            self._prediction_columns = (np.ascontiguousarray(columns, dtype=np.float32), centre, scale)
        return self._prediction_columns

    def predict(self, queries: Sequence) -> SurrogatePrediction:
        if len(self) == 0:
            raise ValueError("the model has no real samples yet: nothing to predict from")
        encoded = self.distance.encode(queries)
        columns, centre, scale = self._columns()
        sums, nearest = self._kernel_sums(encoded, columns)
        mean = centre + scale * (sums[:, 0] / sums[:, 2])
        if len(self) >= 2:
            error = scale * np.sqrt(sums[:, 1] / sums[:, 2])
        else:
            error = np.full(encoded.shape[0], np.inf)  # no residual exists: error unknown
        for array in (mean, error, nearest):
            array.flags.writeable = False
        return SurrogatePrediction(mean.view(PredictedFitness), error.view(PredictedFitness), nearest)

    def _kernel_sums(self, queries: np.ndarray, columns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(self)
        samples_per_block = min(n, _SAMPLES_PER_BLOCK)
        queries_per_block = max(1, _BLOCK_ELEMENTS // samples_per_block)
        sums = np.zeros((queries.shape[0], 3))
        nearest = np.full(queries.shape[0], np.inf)
        for q0 in range(0, queries.shape[0], queries_per_block):
            q = queries[q0 : q0 + queries_per_block]
            for s0 in range(0, n, samples_per_block):
                s1 = s0 + samples_per_block
                d = self.distance.pairwise(q, self._encoded[s0:s1])
                # (3, s) @ (s, q) measured faster in OpenBLAS than (q, s) @ (s, 3).
                sums[q0 : q0 + q.shape[0]] += (columns[:, s0:s1] @ self.distance.kernel(d, np.float32).T).T
                np.minimum(nearest[q0 : q0 + q.shape[0]], d.min(axis=1), out=nearest[q0 : q0 + q.shape[0]])
        return sums, nearest


def _check_pair(a: Sequence[float], b: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.ndim != 1 or y.ndim != 1 or x.size != y.size:
        raise ValueError("need two 1-D sequences of the same length")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("values must be finite")
    return x, y


def kendall_tau(a: Sequence[float], b: Sequence[float]) -> float:
    """Kendall's tau-b: (concordant - discordant) / sqrt(pairs untied in a * pairs untied in b).

    NaN means "no rank information": fewer than 2 values, or all of a (or b) tied.
    """
    x, y = _check_pair(a, b)
    if x.size < 2:
        return float("nan")
    sx = np.sign(x[:, None] - x[None, :])
    sy = np.sign(y[:, None] - y[None, :])
    # Over all ordered pairs every unordered pair counts twice, which cancels.
    denominator = np.sqrt(np.abs(sx).sum() * np.abs(sy).sum())
    return float((sx * sy).sum() / denominator) if denominator > 0 else float("nan")
