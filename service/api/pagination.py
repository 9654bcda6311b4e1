"""Keyset pagination with opaque, signed page tokens (AIP-158).

A listing is ordered by a tuple of columns ending in a unique one (``(created_at, id)``, ``position``, ``seq``).
The token carries the last row's sort key and the listing's *scope* (route, tenant and filters), serialised as
JSON, base64url-encoded and HMAC-signed with a key derived from the deployment secret: a client cannot forge a
position, and a token from one listing (or another tenant, or other filters) is refused with 400 instead of
silently paging something else. ``next_page_token`` is the empty string on the last page.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import json
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Generic, TypeVar

from sqlalchemy import Select, and_, or_
from sqlalchemy.orm import InstrumentedAttribute, Session

from service.problems import ProblemError
from service.security import canonical_json
from service.settings import Settings

__all__ = ["MAX_PAGE_TOKEN_CHARS", "PAGE_TOKEN_PATTERN", "Page", "PageTokenCodec", "effective_page_size", "paginate"]

T = TypeVar("T")
_SIG_BYTES = 16


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


def _unb64(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


MAX_PAGE_TOKEN_CHARS = 2048
PAGE_TOKEN_PATTERN = r"^([A-Za-z0-9_-]+\.[A-Za-z0-9_-]+)?$"
"""The shape of a page token (payload and signature, base64url, joined by a dot; empty: the first page). A token
of this shape is still refused (400) unless this service signed it for this listing."""


def _encode_value(value: Any) -> Any:
    if isinstance(value, datetime):
        return {"dt": value.isoformat()}
    return value


def _decode_value(value: Any) -> Any:
    if isinstance(value, dict) and set(value) == {"dt"}:
        return datetime.fromisoformat(value["dt"])
    return value


def _invalid(reason: str) -> ProblemError:
    return ProblemError(400, "invalid-page-token", f"The page_token is invalid: {reason}. Restart the listing "
                        "without page_token.", errors=[{"location": ["query", "page_token"], "field": "page_token",
                                                        "message": reason, "type": "invalid_page_token"}])


class PageTokenCodec:
    """Signs and checks page tokens under a key derived from the settings' secret key."""

    def __init__(self, secret_key: str) -> None:
        self._key = hashlib.sha256(b"rff-page-token\x00" + secret_key.encode()).digest()

    def _sign(self, payload: bytes) -> bytes:
        return hmac.new(self._key, payload, hashlib.sha256).digest()[:_SIG_BYTES]

    @staticmethod
    def _scope_digest(scope: Sequence[Any]) -> str:
        return hashlib.sha256(canonical_json(list(scope))).hexdigest()[:16]

    def encode(self, scope: Sequence[Any], key: Sequence[Any]) -> str:
        payload = canonical_json({"s": self._scope_digest(scope), "k": [_encode_value(v) for v in key]})
        return _b64(payload) + "." + _b64(self._sign(payload))

    def decode(self, scope: Sequence[Any], token: str, arity: int) -> list[Any]:
        """The sort key in ``token``; raises a 400 problem when it is malformed, forged or from another listing."""
        if len(token) > MAX_PAGE_TOKEN_CHARS or token.count(".") != 1:
            raise _invalid("not a token issued by this service")
        body, sig = token.split(".")
        try:
            payload, signature = _unb64(body), _unb64(sig)
        except (binascii.Error, ValueError) as exc:
            raise _invalid("not a token issued by this service") from exc
        if not hmac.compare_digest(signature, self._sign(payload)):
            raise _invalid("its signature does not match (it was altered or forged)")
        doc = json.loads(payload)
        if doc.get("s") != self._scope_digest(scope):
            raise _invalid("it belongs to another listing (a different route or filters)")
        key = doc.get("k")
        if not isinstance(key, list) or len(key) != arity:
            raise _invalid("its sort key has the wrong shape")
        try:
            return [_decode_value(v) for v in key]
        except (TypeError, ValueError) as exc:
            raise _invalid("its sort key cannot be read") from exc


def effective_page_size(settings: Settings, requested: int | None) -> int:
    """The default when absent, coerced down to the maximum when above it (AIP-158)."""
    if requested is None:
        return settings.page_size_default
    return min(requested, settings.page_size_max)


@dataclass(frozen=True)
class Page(Generic[T]):
    items: list[T]
    next_page_token: str


def _after(columns: Sequence[InstrumentedAttribute[Any]], values: Sequence[Any], descending: bool) -> Any:
    """Rows strictly after ``values`` in the (lexicographic) order of ``columns``."""
    clauses = []
    for i, col in enumerate(columns):
        equal = [columns[j] == values[j] for j in range(i)]
        beyond = col < values[i] if descending else col > values[i]
        clauses.append(and_(*equal, beyond))
    return or_(*clauses)


def paginate(session: Session, stmt: Select[Any], *, columns: Sequence[InstrumentedAttribute[Any]],
             scope: Sequence[Any], codec: PageTokenCodec, page_size: int, page_token: str | None,
             descending: bool = False) -> Page[Any]:
    """One page of ``stmt`` (a select of one ORM entity) in the order of ``columns``."""
    if page_token:
        stmt = stmt.where(_after(columns, codec.decode(scope, page_token, len(columns)), descending))
    order = [c.desc() if descending else c.asc() for c in columns]
    rows = list(session.execute(stmt.order_by(*order).limit(page_size + 1)).scalars())
    more = len(rows) > page_size
    rows = rows[:page_size]
    token = codec.encode(scope, [getattr(rows[-1], c.key) for c in columns]) if more and rows else ""
    return Page(rows, token)
