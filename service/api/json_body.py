"""A route's JSON body validated by the route itself, straight from its bytes, with FastAPI's own errors.

FastAPI parses a declared body parameter with ``json.loads``, then validates the dict through its model field, as
part of solving the route's dependencies on every request; on the busiest route (``POST /v1/deletion-requests``)
that solving was about a quarter of the event loop's work per request. ``await json_body(request, Model)``
validates the bytes with pydantic's JSON parser in one call (``model_validate_json``) and raises the
``RequestValidationError`` FastAPI would raise, so the answer is the same problem detail:

* no body: ``missing`` at ``("body",)``;
* a body that is not JSON: ``json_invalid`` at ``("body", <character position>)``, with ``json``'s reason (not
  UTF-8, or nested too deeply for the parser: a 400 too, not the ``RecursionError`` ``json.loads`` raises);
* each invalid field at ``("body", <field>, ...)``, its message in JSON's words where pydantic's JSON mode has
  its own ("Input should be a valid array", where the dict's validation says "list").

A body refused as a whole (not JSON, not an object, or JSON that only ``json.loads`` reads, such as ``NaN``)
takes FastAPI's path (``json.loads``, then validation of the value), so nothing FastAPI accepts is refused and its
errors read the same. A ``Content-Type`` that is missing or not JSON (``application/json``, ``application/*+json``)
makes the body raw bytes, as in FastAPI's strict default, which the model refuses.

:func:`declares_json_body` marks an endpoint so that the OpenAPI document (:func:`service.api.app.create_app`)
declares the body as FastAPI would for a body parameter: :func:`openapi_request_body`.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any, TypeVar

from fastapi import Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError
from pydantic.json_schema import models_json_schema

__all__ = ["declares_json_body", "json_body", "openapi_request_body"]

M = TypeVar("M", bound=BaseModel)
F = TypeVar("F", bound=Callable[..., Any])

_ATTRIBUTE = "json_body_model"


def _is_json(content_type: str | None) -> bool:
    # FastAPI's strict default: no Content-Type is not JSON either.
    if not content_type:
        return False
    media = content_type.partition(";")[0].strip().lower()
    main, _, sub = media.partition("/")
    return main == "application" and (sub == "json" or sub.endswith("+json"))


def _in_body(errors: list[Any]) -> list[dict[str, Any]]:
    return [{**e, "loc": ("body", *e["loc"])} for e in errors]


async def json_body(request: Request, model: type[M]) -> M:
    """``request``'s body as ``model``; ``RequestValidationError`` as FastAPI raises it when it is not one."""
    raw = await request.body()
    if not raw:
        raise RequestValidationError([{"type": "missing", "loc": ("body",), "msg": "Field required", "input": None}])
    if not _is_json(request.headers.get("content-type")):
        return _validated(model, raw, raw)
    try:
        return model.model_validate_json(raw)
    except ValidationError as exc:
        errors = exc.errors(include_url=False)
        if all(e["loc"] for e in errors):  # only fields are refused
            raise RequestValidationError(_in_body(errors), body=raw) from None
    # The body as a whole is refused (not JSON, not an object, or JSON only json.loads reads): FastAPI's path, for
    # its error's position and wording.
    try:
        parsed = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise _not_json(exc.msg, exc.pos, raw) from None
    except UnicodeDecodeError as exc:
        raise _not_json(f"it is not UTF-8 ({exc.reason})", exc.start, raw) from None
    except RecursionError:
        raise _not_json("it nests arrays and objects too deeply", None, raw) from None
    return _validated(model, parsed, raw)


def _not_json(reason: str, pos: int | None, raw: bytes) -> RequestValidationError:
    """FastAPI's error for a body that is not JSON (``pos`` None: no one character is at fault)."""
    loc = ("body",) if pos is None else ("body", pos)
    return RequestValidationError([{"type": "json_invalid", "loc": loc, "msg": "JSON decode error", "input": {},
                                    "ctx": {"error": reason}}], body=raw)


def _validated(model: type[M], value: Any, raw: bytes) -> M:
    try:
        return model.model_validate(value, from_attributes=True)  # as FastAPI validates a body field
    except ValidationError as exc:
        raise RequestValidationError(_in_body(exc.errors(include_url=False)), body=raw) from None


def declares_json_body(model: type[BaseModel]) -> Callable[[F], F]:
    """Mark an endpoint that reads ``model`` with :func:`json_body`, for its OpenAPI operation."""

    def mark(endpoint: F) -> F:
        setattr(endpoint, _ATTRIBUTE, model)
        return endpoint

    return mark


def openapi_request_body(endpoint: Callable[..., Any], schemas: dict[str, Any]) -> dict[str, Any] | None:
    """The ``requestBody`` of a marked endpoint's operation, its model's schemas added to ``schemas`` (the
    document's components); None for an endpoint not marked."""
    model = getattr(endpoint, _ATTRIBUTE, None)
    if model is None:
        return None
    refs, definitions = models_json_schema([(model, "validation")], ref_template="#/components/schemas/{model}")
    # Without null values, as FastAPI writes its document (a field defaulting to None shows no default).
    schemas.update(jsonable_encoder(definitions.get("$defs", {}), exclude_none=True))
    return {"required": True, "content": {"application/json": {"schema": refs[(model, "validation")]}}}
