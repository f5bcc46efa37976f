"""Robot kinds: what each kind's genome, fitness and display look like; checking a genome against a kind."""

from __future__ import annotations

import json

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Query

from robot_kinds import KINDS, get_kind
from server import schemas
from server.api.deps import require_operator
from server.api.errors import error_responses
from server.service.errors import InvalidInput

KindName = Annotated[schemas.KnownKind, Path(description="a robot kind's name")]

router = APIRouter(prefix="/api/v1/kinds", tags=["kinds"], dependencies=[Depends(require_operator)], responses=error_responses(401, 403))


def _view(name: str, raw_options: dict) -> schemas.KindView:
    kind = get_kind(name)
    try:
        options = kind.parse_options(raw_options)
    except ValueError as exc:
        raise InvalidInput(str(exc)) from exc
    return schemas.KindView(kind_options=options, **kind.describe(options))


@router.get("", response_model=list[schemas.KindView], summary="Robot kinds, with their default options")
def list_kinds() -> list[schemas.KindView]:
    """Operator token only. Every kind the server knows, by name: its genome space, fitness range and direction, default trial length,
    start-pose policies and display columns, as its default options make them.
    """
    return [_view(name, {}) for name in sorted(KINDS)]


@router.get("/{name}", response_model=schemas.KindView, summary="One robot kind", responses=error_responses(422))
def show_kind(name: KindName, kind_options: str = Query("{}", max_length=10_000, description="the kind's options as JSON, e.g. {\"dimension\": 7}")) -> schemas.KindView:
    """Operator token only. The kind as kind_options make it (its defaults when none are given): a run's options can change its genome space
    and fitness range. 422 for a name that is not a known kind, or kind_options that are not a JSON object or that the kind refuses.
    """
    if len(kind_options) > 10_000:
        raise InvalidInput("kind_options is longer than 10,000 characters")
    try:
        raw = json.loads(kind_options)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise InvalidInput(f"kind_options is not a JSON object: {type(exc).__name__}") from exc
    if not isinstance(raw, dict):
        raise InvalidInput("kind_options must be a JSON object")
    return _view(name, raw)


@router.post("/{name}/decode", response_model=schemas.GenomeDecoded, summary="Check a genome against a kind and decode it", responses=error_responses(422))
def decode_genome(name: KindName, body: schemas.GenomeCheck) -> schemas.GenomeDecoded:
    """A malformed genome gets 422 naming the field that is wrong (``genome[3]: must be finite``)."""
    kind = get_kind(name)
    try:
        options = kind.parse_options(body.kind_options)
    except ValueError as exc:
        raise InvalidInput(str(exc)) from exc
    genome = kind.validate_genome(body.genome, options)
    return schemas.GenomeDecoded(kind=kind.name, genome=genome, key=kind.genome_space(options).key(genome), decoded=kind.decode(genome, options))
