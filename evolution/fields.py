"""The settings dataclasses' field types: JSON types without coercion, and limits written once, on the field.

* ``Count``, ``Number`` and ``Flag`` are int, float and bool that nothing
  coerces: ``"12"`` and ``true`` are not numbers, ``12.5`` is not a count,
  ``1`` is not a flag.  :func:`check_bounds` checks it plainly; the API's
  schema reads the same marker (``Exact``) as pydantic's strict mode, per
  field (strict mode for a whole dataclass would want an instance, not a
  JSON object), without this module importing pydantic.
* A field annotated ``Annotated[Count, Interval(ge=2, le=10_000)]``
  (annotated-types, the vocabulary pydantic reads) has that limit in the
  API's schema, where a client can read it, and in :func:`check_bounds`,
  which the dataclass calls so that the core refuses the same values when it
  is built directly.  Limits that relate two fields (elitism below the
  population) stay in ``__post_init__``.

Metadata only, no I/O and no pydantic: pydantic reads it at the API edge,
and nothing in the core validates through pydantic.
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from annotated_types import Interval, MinLen


class Exact:
    """Field metadata: a value of exactly these JSON types, never coerced (a bool is not a number)."""

    def __init__(self, *types: type, what: str) -> None:
        self.types, self.what = types, what

    def accepts(self, value: Any) -> bool:
        return isinstance(value, self.types) and (bool in self.types or not isinstance(value, bool))

    def __get_pydantic_core_schema__(self, source: Any, handler: Any) -> Any:
        # pydantic's hook for metadata it does not know: the type's own schema in strict mode, as pydantic.Strict() gives.
        schema = handler(source)
        schema["strict"] = True
        return schema

    def __repr__(self) -> str:
        return f"Exact({', '.join(t.__name__ for t in self.types)})"


Count = typing.Annotated[int, Exact(int, what="a whole number")]
Number = typing.Annotated[float, Exact(int, float, what="a number")]
Flag = typing.Annotated[bool, Exact(bool, what="true or false")]


def _limits(hint: Any) -> list[Interval | MinLen | Exact]:
    if typing.get_origin(hint) is typing.Annotated:
        return [m for m in hint.__metadata__ if isinstance(m, (Interval, MinLen, Exact))]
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


@functools.cache
def _field_limits(cls: type) -> tuple[tuple[str, tuple[Interval | MinLen | Exact, ...]], ...]:
    # Once per class: resolving the annotations costs about 0.3 ms, and settings are built per result.
    hints = typing.get_type_hints(cls, include_extras=True)
    return tuple((f.name, tuple(_limits(hints[f.name]))) for f in dataclasses.fields(cls) if _limits(hints[f.name]))


def check_bounds(settings: Any) -> None:
    """Raise ``ValueError("population_size must be in [2, 10000]")`` for the first field outside its annotated limit.

    A limited field must hold a number (a bool is not one), or for a length
    limit a sequence; None passes, as the optional fields' default.
    """
    for name, limits in _field_limits(type(settings)):
        value = getattr(settings, name)
        if value is None:
            continue
        for limit in limits:
            if isinstance(limit, Exact):
                if not limit.accepts(value):
                    raise ValueError(f"{name} must be {limit.what}, not {value!r}")
            elif isinstance(limit, MinLen):
                if not isinstance(value, (list, tuple)) or len(value) < limit.min_length:
                    raise ValueError(f"{name}, when given, needs at least {limit.min_length}")
            elif isinstance(value, bool) or not isinstance(value, (int, float)) or not _inside(value, limit):
                raise ValueError(f"{name} must be a number {describe(limit)}")


Settings = TypeVar("Settings")


def restore(cls: type[Settings], stored: Mapping[str, Any]) -> Settings:
    """A settings object as its run stored it, not checked again.

    Its limits were checked when the run was created.  A limit tightened
    since (issue 12 added upper bounds) must not make a stored run
    unreadable; a field added since takes its default.
    """
    names = {f.name for f in dataclasses.fields(cls)}
    if unknown := set(stored) - names:
        raise TypeError(f"stored {cls.__name__} has unknown fields {sorted(unknown)}")
    restored = cls.__new__(cls)
    for field in dataclasses.fields(cls):
        if field.name in stored:
            value = stored[field.name]
        elif field.default is not dataclasses.MISSING:
            value = field.default
        elif field.default_factory is not dataclasses.MISSING:
            value = field.default_factory()
        else:
            raise TypeError(f"stored {cls.__name__} lacks {field.name}")
        object.__setattr__(restored, field.name, value)  # frozen dataclasses too
    return restored
