"""``Idempotency-Key`` for POSTs that create jobs (draft-ietf-httpapi-idempotency-key-header, Stripe's rules).

Flow of one keyed request, with the lookup key composite ``(tenant, key)`` so one tenant can never read
another's stored answers:

1. :func:`claim` inserts the row ``completed = false`` in its own transaction, *before* any work. The primary
   key makes a concurrent second claim fail; that request then reads the row and answers

   * 422 when the row's route or body fingerprint differs (the key was reused for another request),
   * the stored status, body and headers when the row is completed (a replay; nothing is redone),
   * 409 while the first request is still in flight.

   A claim left uncompleted for :data:`STALE_CLAIM_S` (its process died between claim and completion) is taken
   over, so a crash cannot lock a key forever.
2. :func:`record` stores the answer in the same transaction as the work, so the effect and the stored answer
   commit together. Domain errors (unknown IDs, …) are stored too, as Stripe does, and replay identically.
3. :func:`release` deletes the claim after an unexpected failure, so the client can retry with the same key.

Requests that fail validation never reach :func:`claim`, so nothing is stored for them. Keys are kept
indefinitely (the table is small: one row per keyed request).
"""

from __future__ import annotations

import functools
import hashlib
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any

from sqlalchemy import Dialect, Executable, Insert, Row, Update, bindparam, delete, insert, select, update
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.bulk import Then, recordset, recordset_json, recordset_rows
from service.db import autocommit_connection, is_sqlite, session_scope
from service.models import IdempotencyKey, utcnow
from service.problems import PROBLEM_JSON, ProblemError
from service.security import canonical_json
from service.settings import Settings

__all__ = ["HEADER", "KEY_SCHEMA", "MAX_KEY_LENGTH", "STALE_CLAIM_S", "StoredResponse", "claim", "claim_many",
           "fingerprint", "parse_key", "record", "record_many_statement", "release"]

HEADER = "Idempotency-Key"
MAX_KEY_LENGTH = 255
STALE_CLAIM_S = 600
"""An uncompleted claim older than this is considered abandoned (no request runs this long)."""


@dataclass(frozen=True)
class StoredResponse:
    status: int
    body: dict[str, Any]
    headers: dict[str, str] = field(default_factory=dict)

    @classmethod
    def of_problem(cls, exc: ProblemError, instance: str) -> StoredResponse:
        """A domain problem as the stored answer of its key (replayed like any answer)."""
        return cls(exc.status, exc.body(instance), {**exc.headers, "Content-Type": PROBLEM_JSON})


_VISIBLE_ASCII = re.compile(r"[\x21-\x7e]+")
KEY_SCHEMA = {"type": "string", "minLength": 1, "maxLength": MAX_KEY_LENGTH, "pattern": r"^[\x21-\x7e]+$"}
"""The header's JSON schema: 1 to 255 visible ASCII characters (what :func:`parse_key` accepts, unquoted)."""


def parse_key(raw: str | None) -> str | None:
    """The key of an ``Idempotency-Key`` header (a bare token or an RFC 8941 sf-string), or None if absent.

    Raises a 400 problem when it is empty, longer than 255 characters or holds non-printable characters.
    """
    if raw is None:
        return None
    value = raw.strip()
    if len(value) >= 2 and value[0] == value[-1] == '"':
        value = value[1:-1]
    problem = None
    if not value:
        problem = "it is empty"
    elif len(value) > MAX_KEY_LENGTH:
        problem = f"it is {len(value)} characters long; the maximum is {MAX_KEY_LENGTH}"
    elif not _VISIBLE_ASCII.fullmatch(value):
        problem = "it may only hold visible ASCII characters (no spaces or control characters)"
    if problem:
        raise ProblemError(400, "invalid-idempotency-key", f"The Idempotency-Key header is invalid: {problem}.",
                           errors=[{"location": ["header", HEADER], "field": HEADER, "message": problem,
                                    "type": "invalid_idempotency_key"}])
    return value


def fingerprint(route: str, body: Any) -> str:
    """SHA-256 of the route and the canonical JSON of the request body."""
    return hashlib.sha256(canonical_json({"route": route, "body": body})).hexdigest()


def _replay_or_refuse(row: IdempotencyKey, route: str, fp: str) -> StoredResponse | None:
    if row.route != route or row.fingerprint != fp:
        raise ProblemError(422, "idempotency-key-reused",
                           f"The Idempotency-Key {row.key!r} was already used with a different request "
                           f"({'another route' if row.route != route else 'another body'}); use a new key for "
                           "a new request.")
    if row.completed:
        assert row.response_status is not None and row.response_body is not None
        return StoredResponse(row.response_status, row.response_body, dict(row.response_headers or {}))
    return None


def _execute_alone(settings: Settings, stmt: Executable, params: list[dict[str, Any]]) -> list[Row[Any]]:
    """Run one statement committed on its own; the rows it returns. On PostgreSQL a single autocommitted statement
    (one round trip instead of BEGIN, statement, COMMIT); SQLite keeps the session's BEGIN IMMEDIATE transaction."""
    if is_sqlite(settings.resolved_database_url):
        with session_scope(settings) as session:
            result = session.connection().execute(stmt, params)
            return list(result) if result.returns_rows else []
    with autocommit_connection(settings) as conn:
        result = conn.execute(stmt, params)
        return list(result) if result.returns_rows else []


def claim(settings: Settings, *, tenant_id: str, key: str, route: str, fp: str) -> StoredResponse | None:
    """Claim ``key`` for this request. Returns the stored response to replay, or None when the caller may run.

    Raises 422 (key reused with another request) or 409 (same request still in flight).
    """
    try:
        _execute_alone(settings, insert(IdempotencyKey.__table__), [{
            "tenant_id": tenant_id, "key": key, "route": route, "fingerprint": fp, "completed": False,
            "created_at": utcnow()}])
        return None
    except IntegrityError:
        pass
    with session_scope(settings) as session:
        row = session.execute(select(IdempotencyKey).where(IdempotencyKey.tenant_id == tenant_id,
                                                           IdempotencyKey.key == key)).scalar_one_or_none()
        if row is None:  # released by its owner between our insert and this read: claim again
            return claim(settings, tenant_id=tenant_id, key=key, route=route, fp=fp)
        stored = _replay_or_refuse(row, route, fp)
        if stored is not None:
            return stored
        cutoff = utcnow() - timedelta(seconds=STALE_CLAIM_S)
        if row.created_at < cutoff:
            # Compare-and-set on created_at: of several requests finding the same stale claim, one wins.
            taken = session.execute(update(IdempotencyKey).where(
                IdempotencyKey.tenant_id == tenant_id, IdempotencyKey.key == key,
                IdempotencyKey.completed.is_(False), IdempotencyKey.created_at == row.created_at,
            ).values(created_at=utcnow())).rowcount
            if taken == 1:
                return None
    raise ProblemError(409, "idempotency-key-in-use",
                       f"A request with Idempotency-Key {key!r} is still being processed; retry after it completes.",
                       headers={"Retry-After": "1"})


_CLAIM_COLUMNS = ("tenant_id", "key", "route", "fingerprint", "completed", "created_at")


@functools.cache
def _claim_statement(postgresql: bool) -> Insert:
    # Built once. On PostgreSQL the claims are bound as one JSON recordset (service.bulk: one statement text for
    # every batch size); on SQLite as an executemany, which SQLAlchemy sends as one multi-row INSERT … RETURNING.
    table = IdempotencyKey.__table__
    if postgresql:
        stmt = pg_insert(table).from_select(list(_CLAIM_COLUMNS), recordset_rows(table, _CLAIM_COLUMNS))
    else:
        stmt = sqlite_insert(table)
    return stmt.on_conflict_do_nothing().returning(table.c.tenant_id, table.c.key)


@functools.cache
def _claim_sql(dialect: Dialect) -> str:
    # SQLAlchemy cannot cache a statement with ON CONFLICT (no cache key): it compiled the claim for every batch
    # (about 1 ms). Its PostgreSQL text does not depend on the batch, so it is compiled once, here.
    return str(_claim_statement(True).compile(dialect=dialect))


@functools.cache
def _record_statement(postgresql: bool) -> Update:
    table = IdempotencyKey.__table__
    if postgresql:  # one UPDATE … FROM the answers' recordset for the batch (service.bulk)
        answers = recordset(table, "answers")
        return (update(table).where(table.c.tenant_id == answers.c.tenant_id, table.c.key == answers.c.key)
                .values(completed=True, response_status=answers.c.response_status,
                        response_body=answers.c.response_body, response_headers=answers.c.response_headers))
    return (update(table).where(table.c.tenant_id == bindparam("t"), table.c.key == bindparam("k"))
            .values(completed=True, response_status=bindparam("response_status"),
                    response_body=bindparam("response_body"), response_headers=bindparam("response_headers")))


def claim_many(settings: Settings, claims: Sequence[tuple[str, str, str, str]]) -> set[tuple[str, str]]:
    """Claim several ``(tenant_id, key, route, fingerprint)`` at once, committed on their own (one
    ``INSERT … ON CONFLICT DO NOTHING``); returns the ``(tenant_id, key)`` pairs claimed. A pair not returned was
    taken already (or twice in ``claims``): :func:`claim` it alone to learn whether to replay, refuse or take over.
    """
    if not claims:
        return set()
    now = utcnow()
    values = [{"tenant_id": t, "key": k, "route": r, "fingerprint": fp, "completed": False, "created_at": now}
              for t, k, r, fp in claims]
    if is_sqlite(settings.resolved_database_url):
        return {(t, k) for t, k in _execute_alone(settings, _claim_statement(False), values)}
    with autocommit_connection(settings) as conn:
        rows = recordset_json(IdempotencyKey.__table__, values, conn.dialect)
        return {(t, k) for t, k in conn.exec_driver_sql(_claim_sql(conn.dialect), {"rows": rows})}


def record_many_statement(dialect: Dialect, records: Sequence[tuple[str, str, StoredResponse]]) -> Then | None:
    """The statement storing the answers of several ``(tenant_id, key, response)``, with its parameters (None for
    none): one ``UPDATE … FROM`` their recordset on PostgreSQL, which :func:`service.bulk.insert_tables` can run
    in the statement of a batch's inserts; an executemany elsewhere. Core: the ORM's bulk UPDATE costs several
    times more per row."""
    if not records:
        return None
    if dialect.name == "postgresql":
        rows = [{"tenant_id": t, "key": k, "response_status": r.status, "response_body": r.body,
                 "response_headers": r.headers} for t, k, r in records]
        return _record_statement(True), {"rows": recordset_json(IdempotencyKey.__table__, rows, dialect)}
    return _record_statement(False), [{"t": t, "k": k, "response_status": r.status, "response_body": r.body,
                                       "response_headers": r.headers} for t, k, r in records]


def record(session: Session, *, tenant_id: str, key: str, response: StoredResponse) -> None:
    """Store the answer of a claimed key in the caller's transaction."""
    session.execute(update(IdempotencyKey).where(IdempotencyKey.tenant_id == tenant_id, IdempotencyKey.key == key)
                    .values(completed=True, response_status=response.status, response_body=response.body,
                            response_headers=response.headers))


def release(settings: Settings, *, tenant_id: str, key: str) -> None:
    """Drop an uncompleted claim (the request failed unexpectedly; a retry may run it)."""
    with session_scope(settings) as session:
        session.execute(delete(IdempotencyKey).where(IdempotencyKey.tenant_id == tenant_id,
                                                     IdempotencyKey.key == key,
                                                     IdempotencyKey.completed.is_(False)))
