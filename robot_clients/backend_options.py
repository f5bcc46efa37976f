"""Backend options: ``-o KEY=VALUE`` strings turned into typed keyword arguments, in one place.

As python-can's ``can/util.py`` normalises bus configuration for every
interface, this reads a backend's ``__init__`` signature and converts each
option to the type its annotation names, so no backend parses strings.  An
unknown option, or a value that does not convert, raises
:class:`BackendOptionError` naming the option and what it accepts.
"""

from __future__ import annotations

import difflib

import inspect
import typing
from typing import Any

_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


class BackendOptionError(ValueError):
    pass


def _convert(name: str, value: Any, annotation: Any) -> Any:
    if not isinstance(value, str):
        return value  # already typed (from Python, not the command line)
    args = typing.get_args(annotation)
    if typing.get_origin(annotation) is typing.Literal:
        if value not in args:
            raise BackendOptionError(f"option {name} must be one of {', '.join(map(str, args))}, not {value!r}")
        return value
    candidates = [a for a in args if a is not type(None)] if args else [annotation]
    for target in candidates:
        if target is bool:
            if value.lower() in _TRUE | _FALSE:
                return value.lower() in _TRUE
            continue
        if target in (int, float):
            try:
                return target(value)
            except ValueError:
                continue
        if target is str:
            return value
    names = " or ".join(getattr(t, "__name__", str(t)) for t in candidates)
    raise BackendOptionError(f"option {name} must be {names}, not {value!r}")


def typed_options(backend_class: type, options: dict[str, Any]) -> dict[str, Any]:
    """Keyword arguments for ``backend_class(**kwargs)`` from string or typed options."""
    signature = inspect.signature(backend_class.__init__)
    parameters = {
        name: p
        for name, p in signature.parameters.items()
        if name != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
    }
    hints = typing.get_type_hints(backend_class.__init__)
    unknown = sorted(set(options) - set(parameters))
    if unknown:
        known = ", ".join(f"{n}={p.default!r}" for n, p in parameters.items()) or "none"
        guesses = [close[0] for name in unknown if (close := difflib.get_close_matches(name, list(parameters), n=1, cutoff=0.5))]
        meant = f" (did you mean {', '.join(guesses)}?)" if guesses else ""
        raise BackendOptionError(f"backend {backend_class.name} has no option {', '.join(unknown)}{meant}; its options (with defaults): {known}")
    return {name: _convert(name, value, hints.get(name, str)) for name, value in options.items()}
