"""How a 422's field errors (``schemas.FieldError``) read as sentences.

Shared by the server's error handlers (:mod:`server.api.errors`) and the
operator client (``evohil.operator_client``), so it imports no FastAPI: a
client that only prints the server's refusals loads no web framework.
"""

from __future__ import annotations

from typing import Any

from evolution.registry import OPTIMIZERS


def field_sentence(error: dict[str, Any]) -> str:
    """``ga.elitism: elitism must be in [0, population_size)``: the field without the request part and the run config's union tag."""
    parts = [str(part) for part in error.get("loc", ())]
    if parts[:1] == ["body"] and parts[1:2] and parts[1] in OPTIMIZERS:
        del parts[1]  # the tag of the run config's union, which the client never wrote (cmaes.cmaes.sigma0)
    if parts[:1] and parts[0] in ("body", "query", "path"):
        del parts[0]
    if error.get("type") == "json_invalid" and len(parts) == 1 and parts[0].isdigit():
        return f"body: {error.get('msg', '')} at character {parts[0]}"  # the location is a position, not a field
    return f"{'.'.join(parts) or 'body'}: {str(error.get('msg', '')).removeprefix('Value error, ')}"
