"""One error model for every 4xx: the status each domain error maps to, the body, and what OpenAPI declares.

Every refusal, whether it comes from a domain rule, request validation, a
route that does not exist or a body over the size limit, answers
``{"code": ..., "detail": ..., "errors": [...]}`` (``schemas.ErrorResponse``),
so a client reads one shape and can always print ``detail``.
"""

from __future__ import annotations

import json
from typing import Any, Callable

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.exception_handlers import http_exception_handler
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from robot_kinds import UnknownKindError
from server.api.field_errors import field_sentence
from server.api.suggest import UNKNOWN_FIELD_ERRORS, unknown_field_message
from evolution.genomes import GenomeError
from evolution.registry import OPTIMIZERS, UnknownOptimizerError
from server.schemas import ErrorResponse
from server.service import errors
from server.store.states import IllegalTransition

ERROR_CODES: dict[int, str] = {
    401: "unauthenticated",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "body_too_large",
    422: "invalid_input",
}

# What each status means on this API, as OpenAPI states it.
ERROR_MEANINGS: dict[int, str] = {
    401: "no bearer token, or one that matches no one",
    403: "a valid token that may not do this: a robot's token on an operator endpoint, the operator's as a robot, another robot's lease",
    404: "the run, individual, lease or robot kind does not exist",
    409: "well-formed, but the current state forbids it: a stale or ended lease, a run that is finished, a name already taken",
    413: "the request body is over the server's limit (EVOHIL_MAX_BODY_BYTES)",
    422: "a value that is malformed or out of range; errors names each field at fault",
}

# Every domain error maps to one status here and nowhere else.
ERROR_STATUS: dict[type[Exception], int] = {
    errors.Unauthenticated: 401,
    errors.Forbidden: 403,
    errors.NotFound: 404,
    errors.Conflict: 409,
    IllegalTransition: 409,
    errors.InvalidInput: 422,
    UnknownKindError: 422,
    UnknownOptimizerError: 422,
}


def error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """The OpenAPI ``responses`` of a route for the error statuses it can answer."""
    return {status: {"model": ErrorResponse, "description": ERROR_MEANINGS[status]} for status in statuses}


# What any operation can answer, whatever its route: declared once, on the app.
ANY_REQUEST = {
    # uvicorn's HTTP parser answers it before the app sees the request, so in
    # plain text: a request line or headers over its limit (about 64 KiB).
    400: {
        "description": "the HTTP server could not parse the request (a URL or headers over about 64 KiB): plain text, from uvicorn, before the API sees it",
        "content": {"text/plain": {"schema": {"type": "string"}}},
    },
    # The body limit is met before routing: a GET or a bodiless POST with a big body gets it too.
    **error_responses(413),
}


def error_body(status: int, detail: str, field_errors: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    return {"code": ERROR_CODES[status], "detail": detail, "errors": field_errors or []}


class AsciiJSONResponse(JSONResponse):
    """JSON with every non-ASCII character escaped.

    A refusal may quote what the client sent (an unknown option's name), and
    a lone surrogate in it (JSON allows "\\ud800") cannot be encoded as
    UTF-8: the refusal itself would fail with a 500.
    """

    def render(self, content: Any) -> bytes:
        return json.dumps(content, ensure_ascii=True, allow_nan=False, separators=(",", ":")).encode("ascii")


def error_response(status: int, detail: str, field_errors: list[dict[str, Any]] | None = None) -> JSONResponse:
    headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
    return AsciiJSONResponse(status_code=status, content=error_body(status, detail, field_errors), headers=headers)


def refusals_are_json(document: dict[str, Any]) -> dict[str, Any]:
    """Every declared refusal is ``ErrorResponse`` in JSON, also on a route whose answer is not.

    FastAPI documents a route's extra responses in the route's own media type,
    so /metrics (plain text) claimed its 413 was plain text too.
    """
    schema = {"$ref": "#/components/schemas/ErrorResponse"}
    for operations in document["paths"].values():
        for operation in operations.values():
            for status, response in operation["responses"].items():
                if int(status) in ERROR_MEANINGS:
                    response["content"] = {"application/json": {"schema": schema}}
    return document


def _suggest_known_fields(request: Request, field_errors: list[dict[str, Any]]) -> None:
    """An unknown key in a body gets the closest known name (or the names there are), from the model it was validated against."""
    route = request.scope.get("route")
    body_field = getattr(route, "body_field", None)
    if body_field is None:
        return
    settings_of = {cls.settings_field: name for name, cls in OPTIMIZERS.items()}
    for error in field_errors:
        if error["type"] not in UNKNOWN_FIELD_ERRORS or error["loc"][:1] != ["body"]:
            continue
        loc = error["loc"]
        if len(loc) == 3 and loc[1] in OPTIMIZERS and loc[2] in settings_of:  # {"optimizer": "bitstring-ga", "cmaes": {...}}
            error["msg"] = f"unknown field for optimizer {loc[1]}; {loc[2]} settings go with \"optimizer\": \"{settings_of[loc[2]]}\""
            continue
        message = unknown_field_message(body_field.field_info.annotation, loc[1:])
        if message is not None:
            error["msg"] = message


def _sentence(field_errors: list[dict[str, Any]]) -> str:
    return "; ".join(field_sentence(e) for e in field_errors)


def install_error_handlers(app: FastAPI, refusal_before_validation: Callable[[Request], Exception | None]) -> None:
    """Map every refusal to the one error model.

    ``refusal_before_validation`` is asked when a request fails validation:
    an endpoint that checks its token inside its transaction (the robots')
    still answers a bad token's 401 or 403 before a bad body's 422.
    """

    def domain_error(request: Request, exc: Exception) -> JSONResponse:
        status = next(code for cls, code in ERROR_STATUS.items() if isinstance(exc, cls))
        # A KeyError's str() is its repr: the message is its argument.
        return error_response(status, exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc))

    for cls in ERROR_STATUS:
        app.add_exception_handler(cls, domain_error)

    def invalid_genome(request: Request, exc: GenomeError) -> JSONResponse:
        # "genome[3]" becomes loc ["body", "genome", 3], as a validation error would name it.
        loc: list[str | int] = ["body"]
        for part in exc.field.replace("]", "").replace("[", ".").split("."):
            loc.append(int(part) if part.isdigit() else part)
        field_errors = [{"loc": loc, "msg": exc.reason, "type": "genome"}]
        return error_response(422, _sentence(field_errors), field_errors)

    app.add_exception_handler(GenomeError, invalid_genome)

    def invalid_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        refusal = refusal_before_validation(request)
        if refusal is not None:
            return domain_error(request, refusal)
        # Not FastAPI's default, which echoes the input back: a NaN in it
        # cannot be encoded as JSON (the client would get a 500).
        field_errors = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")} for e in exc.errors()]
        _suggest_known_fields(request, field_errors)
        return error_response(422, _sentence(field_errors), field_errors)

    app.add_exception_handler(RequestValidationError, invalid_request)

    async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code == 400:
            # FastAPI's 400 for a body it cannot decode: a malformed body, as invalid JSON's 422 is.
            field_errors = [{"loc": ["body"], "msg": "cannot be read as JSON: not UTF-8, or nested too deeply", "type": "json_invalid"}]
            return error_response(422, _sentence(field_errors), field_errors)
        # Starlette's own refusals: a path no route has (404), a method a path does not take (405).
        sentences = {404: f"no such path: {request.url.path}", 405: f"{request.method} is not allowed on {request.url.path}"}
        if exc.status_code not in sentences:
            return await http_exception_handler(request, exc)  # none is raised in this app
        response = error_response(exc.status_code, sentences[exc.status_code])
        response.headers.update(exc.headers or {})
        return response

    app.add_exception_handler(StarletteHTTPException, http_error)
