"""Genome spaces: what a genome is, its one canonical JSON form, and how it is checked.

Pure code.  A robot kind picks a space (and its size) for its genome; the
optimizers say which spaces they can search.  Each space has one canonical
JSON form, used in the API, in the lease a robot gets and, serialised by
:meth:`GenomeSpace.key`, as the text stored in the database and compared to
find a genome measured before:

* :class:`BitStrings` — a string of '0'/'1' (stored as that string);
* :class:`RealVectors` — a list of floats inside a box (stored as compact JSON).

Floats survive the JSON round trip exactly (Python writes the shortest repr
that reads back to the same double), so a stored genome is the genome asked.
"""

from __future__ import annotations

import json
import math
from abc import ABC, abstractmethod
from typing import Any, ClassVar, Sequence


class GenomeError(ValueError):
    """A genome that does not belong to its space.  ``field`` names where, e.g. ``genome[3]``."""

    def __init__(self, message: str, field: str = "genome") -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.reason = message


class GenomeSpace(ABC):
    #: a short name for the representation, shown in the API ("bits", "real-vector")
    representation: ClassVar[str]

    @abstractmethod
    def validate(self, value: Any, field: str = "genome") -> Any:
        """The canonical JSON form of ``value``, or :class:`GenomeError` naming the field that is wrong."""

    @abstractmethod
    def key(self, genome: Any) -> str:
        """The canonical text of a valid genome: stored, and equal for equal genomes."""

    @abstractmethod
    def from_key(self, text: str) -> Any:
        """Inverse of :meth:`key`."""

    @abstractmethod
    def describe(self) -> dict[str, Any]:
        """JSON description for operators and clients."""


class BitStrings(GenomeSpace):
    representation = "bits"

    def __init__(self, length: int) -> None:
        if length < 1:
            raise ValueError("a bit-string genome needs at least one bit")
        self.length = length

    def validate(self, value: Any, field: str = "genome") -> str:
        if not isinstance(value, str):
            raise GenomeError(f"must be a string of '0'/'1', got {type(value).__name__}", field)
        if len(value) != self.length:
            raise GenomeError(f"must have {self.length} bits, got {len(value)}", field)
        bad = sorted(set(value) - {"0", "1"})
        if bad:
            raise GenomeError(f"may contain only '0' and '1', found {bad!r}", field)
        return value

    def key(self, genome: str) -> str:
        return genome

    def from_key(self, text: str) -> str:
        return text

    def describe(self) -> dict[str, Any]:
        return {"representation": self.representation, "bits": self.length}


class RealVectors(GenomeSpace):
    """Vectors of ``dimension`` finite floats, coordinate k in [low[k], high[k]] (both ends allowed)."""

    representation = "real-vector"

    def __init__(self, dimension: int, low: float | Sequence[float] = 0.0, high: float | Sequence[float] = 1.0) -> None:
        if dimension < 1:
            raise ValueError("a real-vector genome needs at least one coordinate")
        self.dimension = dimension
        self.low = _per_coordinate(low, dimension, "low")
        self.high = _per_coordinate(high, dimension, "high")
        if any(not lo < hi for lo, hi in zip(self.low, self.high)):
            raise ValueError("every coordinate needs low < high")

    def validate(self, value: Any, field: str = "genome") -> list[float]:
        if isinstance(value, (str, bytes, dict)) or not isinstance(value, Sequence):
            raise GenomeError(f"must be a list of {self.dimension} numbers, got {type(value).__name__}", field)
        if len(value) != self.dimension:
            raise GenomeError(f"must have {self.dimension} coordinates, got {len(value)}", field)
        out = []
        for k, x in enumerate(value):
            where = f"{field}[{k}]"
            x = finite_number(x, where)
            if not self.low[k] <= x <= self.high[k]:
                raise GenomeError(f"{x!r} is outside [{self.low[k]:g}, {self.high[k]:g}]", where)
            out.append(x)
        return out

    def key(self, genome: Sequence[float]) -> str:
        return json.dumps([float(x) for x in genome], separators=(",", ":"))

    def from_key(self, text: str) -> list[float]:
        return json.loads(text)

    def describe(self) -> dict[str, Any]:
        return {"representation": self.representation, "dimension": self.dimension, "low": self.low, "high": self.high}


def finite_number(x: Any, field: str) -> float:
    """``x`` as a finite float, or :class:`GenomeError` at ``field`` (a bool, a string, NaN, infinity, an int too large for a float)."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise GenomeError(f"must be a number, got {type(x).__name__}", field)
    try:
        x = float(x)
    except OverflowError:
        raise GenomeError("is too large for a float", field) from None
    if not math.isfinite(x):
        raise GenomeError("must be finite, not NaN or infinity", field)
    return x


def _per_coordinate(value: float | Sequence[float], dimension: int, name: str) -> list[float]:
    values = [float(value)] * dimension if isinstance(value, (int, float)) else [float(v) for v in value]
    if len(values) != dimension or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} must be one finite number or one per coordinate ({dimension})")
    return values
