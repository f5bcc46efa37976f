"""'Did you mean ...?' for a field the request's schema does not have (issue 15).

Pydantic says only that a key is not permitted.  The model the body was
validated against knows which keys are: this walks it along the error's
location (the run config's union tag, nested models, the optimizers' settings
dataclasses, lists) and offers the closest name, or the names there are.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from typing import Annotated, Any, Union, get_args, get_origin

from pydantic import BaseModel, Tag

UNKNOWN_FIELD_ERRORS = ("extra_forbidden", "unexpected_keyword_argument")
LIST_AT_MOST = 12  # fields named in the message when none is close


def _unwrap(annotation: Any) -> tuple[Any, str | None]:
    tag = None
    while get_origin(annotation) is Annotated:
        inner, *metadata = get_args(annotation)
        tag = next((m.tag for m in metadata if isinstance(m, Tag)), tag)
        annotation = inner
    return annotation, tag


def _fields_of(annotation: Any) -> dict[str, Any] | None:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return {name: field.annotation for name, field in annotation.model_fields.items()}
    if isinstance(annotation, type) and dataclasses.is_dataclass(annotation):
        hints = typing.get_type_hints(annotation, include_extras=True)
        return {f.name: hints.get(f.name, Any) for f in dataclasses.fields(annotation) if f.init}
    return None


def field_names_at(annotation: Any, path: list[Any]) -> list[str] | None:
    """The field names a body of ``annotation`` accepts at ``path`` (a validation error's location, "body" left out); None if unknown."""
    annotation, _tag = _unwrap(annotation)
    if get_origin(annotation) in (Union, types.UnionType):
        members = [_unwrap(member) for member in get_args(annotation)]
        for member, tag in members:
            if path and tag is not None and tag == path[0]:  # a tagged union: the location names its member
                return field_names_at(member, path[1:])
        for member, _ in members:
            found = None if member is type(None) else field_names_at(member, path)
            if found is not None:
                return found
        return None
    if get_origin(annotation) in (list, tuple) and path and isinstance(path[0], int):
        return field_names_at(get_args(annotation)[0], path[1:])
    fields = _fields_of(annotation)
    if fields is None:
        return None
    if not path:
        return list(fields)
    return field_names_at(fields[path[0]], path[1:]) if path[0] in fields else None


def unknown_field_message(annotation: Any, location: list[Any]) -> str | None:
    """``unknown field; did you mean 'seed'?`` for an unknown key at ``location`` (its last part), or None when nothing is known."""
    if not location or not isinstance(location[-1], str):
        return None
    known = field_names_at(annotation, list(location[:-1]))
    if not known:
        return None
    close = difflib.get_close_matches(location[-1], known, n=1, cutoff=0.6)
    if close:
        return f"unknown field; did you mean {close[0]!r}?"
    # One level down: {"populaton": 10} meant ga.population_size.
    nested = [f"{name}.{inner}" for name in known for inner in field_names_at(annotation, [*location[:-1], name]) or ()]
    close = difflib.get_close_matches(location[-1], {path.split(".")[1]: path for path in nested}, n=1, cutoff=0.6)
    if close:
        return f"unknown field; did you mean {next(p for p in nested if p.split('.')[1] == close[0])!r}?"
    if len(known) <= LIST_AT_MOST:
        return f"unknown field; the fields here are: {', '.join(known)}"
    return "unknown field"
