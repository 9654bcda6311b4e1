"""Path and query parameters that cannot be stored as text are refused before any route sees them.

A ``%00`` in a URL decodes to a NUL character, which PostgreSQL text cannot hold: a lookup by such an ID made the
driver raise (a 500) instead of answering "no such resource". Every path and query parameter of the API names
something kept in the database (an ID, a filter), so :class:`UrlTextMiddleware` answers a request whose decoded
path or query holds a NUL with a 422 validation problem naming the parameter (``location: ["path",
"dataset_id"]``), before routing. Unpaired surrogates cannot arrive this way: URLs are decoded as UTF-8 with
replacement. The check costs one substring test per request; naming the parameter (matching the routes) is done
only for a request that fails it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any
from urllib.parse import parse_qsl

from starlette.routing import BaseRoute
from starlette.types import ASGIApp, Receive, Scope, Send

from service.api.schemas import unstorable
from service.problems import validation_problem

__all__ = ["UrlTextMiddleware"]


class UrlTextMiddleware:
    """422 for a request whose decoded path or query string holds a NUL character (``routes``: the app's routes
    with their full paths, to name the path parameter)."""

    def __init__(self, app: ASGIApp, *, routes: Sequence[BaseRoute]) -> None:
        self.app = app
        self.routes = list(routes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and ("\x00" in scope["path"] or b"%00" in scope["query_string"]):
            errors = _errors(scope, self.routes)
            if errors:
                await validation_problem(errors, scope["path"])(scope, receive, send)
                return
        await self.app(scope, receive, send)


def _path_params(path: str, routes: Sequence[BaseRoute]) -> dict[str, Any]:
    for route in routes:
        regex = getattr(route, "path_regex", None)
        found = regex.match(path) if regex is not None else None
        if found:
            return found.groupdict()
    return {}


def _errors(scope: Scope, routes: Sequence[BaseRoute]) -> list[dict[str, Any]]:
    errors: list[dict[str, Any]] = []

    def check(where: str, name: str, value: Any) -> None:
        reason = unstorable(value) if isinstance(value, str) else None
        if reason is not None:
            errors.append({"type": "value_error", "loc": (where, name), "msg": f"must not contain {reason}",
                           "input": None})

    params = _path_params(scope["path"], routes)
    for name, value in params.items():
        check("path", name, value)
    if not params and "\x00" in scope["path"]:  # no route matches: the path as a whole
        errors.append({"type": "value_error", "loc": ("path",), "msg": "the path must not contain a NUL character",
                       "input": None})
    for name, value in parse_qsl(scope["query_string"].decode("latin-1"), keep_blank_values=True):
        check("query", name, value)
    return errors
