"""Request-body size limits, enforced while the body streams in (never after buffering it).

JSON endpoints accept at most ``settings.max_request_bytes``; the two upload endpoints (a dataset, a model
checkpoint) accept ``settings.max_upload_bytes`` plus :data:`MULTIPART_OVERHEAD` for the multipart framing and
the small form fields. The file part itself is capped at exactly ``max_upload_bytes`` when it is copied into
the store (see :mod:`service.api.uploads`).

A ``Content-Length`` above the limit is answered 413 before any byte is read; one within it is passed through
uncounted (the server frames the body by it). A body without one (chunked) is
counted as it arrives; the first chunk past the limit raises :class:`ContentTooLarge`, a Starlette
``HTTPException`` that FastAPI's body reader re-raises as is, so the problem handlers answer it. Either way the
answer is an RFC 9457 problem naming the limit.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.problems import PROBLEM_TYPES, ContentTooLarge, problem_response, problem_type_uri

__all__ = ["MULTIPART_OVERHEAD", "BodyLimitMiddleware", "ContentTooLarge"]

MULTIPART_OVERHEAD = 64 * 1024


def _content_length(scope: Scope) -> str | None:
    for name, value in scope["headers"]:  # a scan of the raw list; Headers() would build a copy first
        if name == b"content-length":
            return value.decode("latin-1")
    return None


class BodyLimitMiddleware:
    """Caps request bodies: ``upload_limit`` on (method, path-pattern) pairs in ``upload_routes``, else
    ``default_limit``."""

    def __init__(self, app: ASGIApp, *, default_limit: int, upload_limit: int,
                 upload_routes: Sequence[tuple[str, str]]) -> None:
        self.app = app
        self.default_limit = default_limit
        self.upload_limit = upload_limit
        self.upload_routes = [(method, re.compile(pattern + "$")) for method, pattern in upload_routes]

    def limit_for(self, method: str, path: str) -> int:
        for m, pattern in self.upload_routes:
            # Matched at the end of the path: behind a proxy the path may start with the app's root_path.
            if m == method and pattern.search(path):
                return self.upload_limit
        return self.default_limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.limit_for(scope["method"], scope["path"])
        declared = _content_length(scope)
        if declared is not None and declared.isdigit() and int(declared) <= limit:
            # The server delivers exactly Content-Length bytes (anything after is the next request), so a body
            # declared within the limit stays within it: no need to count it (the hot path).
            await self.app(scope, receive, send)
            return
        if declared is not None and declared.isdigit():
            response = problem_response(413, type_=problem_type_uri("content-too-large"),
                                        title=PROBLEM_TYPES["content-too-large"][0],
                                        detail=f"The request body of {int(declared)} bytes exceeds the limit of "
                                               f"{limit} bytes for this endpoint.",
                                        instance=scope["path"], limit_bytes=limit,
                                        headers={"Connection": "close"})
            await response(scope, receive, send)
            return
        received = 0

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise ContentTooLarge(limit)
            return message

        started = False

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except ContentTooLarge as exc:
            # Raised outside a route's body reader (which the problem handlers cover): answer here if we can.
            if started:
                raise
            response = problem_response(413, type_=problem_type_uri("content-too-large"),
                                        title=PROBLEM_TYPES["content-too-large"][0], detail=str(exc.detail),
                                        instance=scope["path"], limit_bytes=exc.limit)
            await response(scope, receive, send)
