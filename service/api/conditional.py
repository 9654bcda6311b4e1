"""Conditional GET (RFC 9110 §8.8.3, §13.1.2, §15.4.5): a strong ``ETag`` on every ``/v1`` read (and on the JSON
the dashboard's request page polls, ``/dashboard/api/``), and ``304 Not Modified`` when the caller's
``If-None-Match`` names it.

The ETag is a digest of the exact bytes of the 200 answer (BLAKE2b, 128 bits), computed after the route built
them: two answers share an ETag only when they are byte for byte the same representation, so a 304 is never
stale. Any change the representation shows — a job's status, phase, progress or ETA, a deletion request's job
counts, a list's new first item or next page token — is a new ETag. What a 304 saves is the body on the wire and
the client's parsing of it; the server still authenticates, reads the rows and renders them (there is no version
column that would let it skip the read, and the representation is the only thing whose change is certain).

A 304 carries the headers the 200 would have (``ETag``, ``Cache-Control``, ``Retry-After``) and no body or
``Content-Length``/``Content-Type`` (§15.4.5). ``If-None-Match`` is compared weakly (§13.1.2: ``W/"x"`` matches
``"x"``), ``*`` matches any current representation, and a list of tags matches if any does. The check runs only
after the route answered 200, so a caller that may not read the resource gets its 401/403/404, never a 304.
Answers are marked ``Cache-Control: private, no-cache``: a browser may keep one but must revalidate it each time,
and no shared cache stores them (they depend on the API key, which ``X-API-Key`` carries outside
``Authorization``).

Streamed answers (several body messages) pass through untouched, and so does a 200 whose route set its own
``ETag``: a download whose bytes are not reproducible (``GET /v1/datasets/{id}/export`` writes a fresh archive
each time) carries a weak ETag of its content and answers ``If-None-Match`` itself, before doing the work.
"""

from __future__ import annotations

import hashlib

from starlette.types import ASGIApp, Message, Receive, Scope, Send

__all__ = ["CACHE_CONTROL", "ConditionalGetMiddleware", "etag_of", "matches"]

CACHE_CONTROL = b"private, no-cache"
_DROPPED_ON_304 = frozenset({b"content-length", b"content-type"})


def etag_of(body: bytes) -> bytes:
    """The strong entity tag (quoted) of a representation's bytes."""
    return b'"' + hashlib.blake2b(body, digest_size=16).hexdigest().encode() + b'"'


def matches(if_none_match: list[bytes], etag: bytes) -> bool:
    """Whether any ``If-None-Match`` field value names ``etag`` (weak comparison) or is ``*``."""
    for value in if_none_match:
        for part in value.split(b","):
            tag = part.strip()
            if tag == b"*" or tag.removeprefix(b"W/") == etag:
                return True
    return False


class ConditionalGetMiddleware:
    """Pure ASGI middleware: ETags on the 200 answers of GET requests under ``prefixes`` (the API, and the JSON
    the dashboard's request page polls), 304 on a match."""

    def __init__(self, app: ASGIApp, prefixes: tuple[str, ...] = ("/v1/",)) -> None:
        self.app = app
        self.prefixes = prefixes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "GET" or not scope["path"].startswith(self.prefixes):
            await self.app(scope, receive, send)
            return
        conditions = [value for name, value in scope["headers"] if name == b"if-none-match"]
        held: Message | None = None

        async def conditional_send(message: Message) -> None:
            nonlocal held
            if message["type"] == "http.response.start":
                if message["status"] == 200 and not any(k == b"etag" for k, _ in message.get("headers", [])):
                    held = message  # sent with the body, once its ETag is known
                    return
                await send(message)
                return
            if held is None or message["type"] != "http.response.body":
                await send(message)
                return
            start, held = held, None
            body = message.get("body", b"")
            if message.get("more_body", False):  # streamed: no ETag of a body not yet seen
                await send(start)
                await send(message)
                return
            etag = etag_of(body)
            headers = [(k, v) for k, v in start.get("headers", []) if k not in (b"etag", b"cache-control")]
            headers += [(b"etag", etag), (b"cache-control", CACHE_CONTROL)]
            if conditions and matches(conditions, etag):
                await send({"type": "http.response.start", "status": 304,
                            "headers": [(k, v) for k, v in headers if k not in _DROPPED_ON_304]})
                await send({"type": "http.response.body", "body": b""})
                return
            await send({**start, "headers": headers})
            await send(message)

        await self.app(scope, receive, conditional_send)
