"""The settings dataclasses' field types: JSON types without coercion, and limits written once, on the field.

* ``Count``, ``Number`` and ``Flag`` are int, float and bool that the API
  does not coerce: ``"12"`` and ``true`` are not numbers, ``12.5`` is not a
  count, ``1`` is not a flag.  (Pydantic's ``Strict``, per field: strict mode
  for a whole dataclass would want an instance, not a JSON object.)
* A field annotated ``Annotated[Count, Interval(ge=2, le=10_000)]``
  (annotated-types, the vocabulary pydantic reads) has that limit in the
  API's schema, where a client can read it, and in :func:`check_bounds`,
  which the dataclass calls so that the core refuses the same values when it
  is built directly.  Limits that relate two fields (elitism below the
  population) stay in ``__post_init__``.

Metadata only, no I/O: pydantic reads it at the API edge, and nothing in the
core validates through pydantic.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any

from annotated_types import Interval, MinLen
from pydantic import Strict

Count = typing.Annotated[int, Strict()]
Number = typing.Annotated[float, Strict()]
Flag = typing.Annotated[bool, Strict()]


def _limits(hint: Any) -> list[Interval | MinLen]:
    if typing.get_origin(hint) is typing.Annotated:
        return [m for m in hint.__metadata__ if isinstance(m, (Interval, MinLen))]
    if typing.get_origin(hint) in (typing.Union, types.UnionType):  # an optional limited field: int | None
        return [i for arg in typing.get_args(hint) for i in _limits(arg)]
    return []


def describe(interval: Interval) -> str:
    """``in [2, 10000]``, ``in (1, 10]``, ``at least 1``: the interval as the refusal states it."""
    low = f"[{interval.ge:g}" if interval.ge is not None else f"({interval.gt:g}" if interval.gt is not None else None
    high = f"{interval.le:g}]" if interval.le is not None else f"{interval.lt:g})" if interval.lt is not None else None
    if low and high:
        return f"in {low}, {high}"
    if low:
        return f"at least {interval.ge:g}" if interval.ge is not None else f"greater than {interval.gt:g}"
    return f"at most {interval.le:g}" if interval.le is not None else f"less than {interval.lt:g}"


def _inside(value: float, interval: Interval) -> bool:
    # Written so that NaN is outside every interval.
    return all(
        (
            interval.ge is None or value >= interval.ge,
            interval.gt is None or value > interval.gt,
            interval.le is None or value <= interval.le,
            interval.lt is None or value < interval.lt,
        )
    )


def check_bounds(settings: Any) -> None:
    """Raise ``ValueError("population_size must be in [2, 10000]")`` for the first field outside its annotated limit."""
    hints = typing.get_type_hints(type(settings), include_extras=True)
    for field in dataclasses.fields(settings):
        value = getattr(settings, field.name)
        if value is None or isinstance(value, bool):
            continue
        for limit in _limits(hints[field.name]):
            if isinstance(limit, MinLen) and len(value) < limit.min_length:
                raise ValueError(f"{field.name}, when given, needs at least {limit.min_length}")
            if isinstance(limit, Interval) and isinstance(value, (int, float)) and not _inside(value, limit):
                raise ValueError(f"{field.name} must be {describe(limit)}")
