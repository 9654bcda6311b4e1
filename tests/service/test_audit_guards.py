"""The audit tables cannot be emptied: UPDATE, DELETE (with or without WHERE) and, on PostgreSQL, TRUNCATE (also
as one of several tables of one TRUNCATE) are refused by the database itself, on the real PostgreSQL and on the
embedded SQLite default."""

from __future__ import annotations

import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.exc import DatabaseError

from service.auth import bootstrap
from service.db import dispose_engines
from service.settings import Settings

_COUNTS = "SELECT (SELECT count(*) FROM audit_events), (SELECT count(*) FROM audit_chain_head)"


def _counts(url: str) -> tuple[int, int]:
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            return tuple(conn.execute(text(_COUNTS)).one())  # type: ignore[return-value]
    finally:
        engine.dispose()


def _refused(url: str, sql: str, match: str) -> None:
    engine = create_engine(url)
    try:
        with pytest.raises(DatabaseError, match=match), engine.begin() as conn:
            conn.execute(text(sql))
    finally:
        engine.dispose()


@pytest.mark.parametrize("sql, match", [
    ("TRUNCATE audit_events", r"audit_events is append-only \(TRUNCATE refused\)"),
    ("TRUNCATE audit_events RESTART IDENTITY", r"audit_events is append-only \(TRUNCATE refused\)"),
    ("TRUNCATE tenants, audit_events CASCADE", r"audit_events is append-only \(TRUNCATE refused\)"),
    ("TRUNCATE audit_outbox", r"audit_outbox is append-only \(TRUNCATE refused\)"),
    ("TRUNCATE audit_chain_head", r"audit_chain_head is append-only \(TRUNCATE refused\)"),
    ("DELETE FROM audit_events", r"audit_events is append-only \(DELETE refused\)"),
    ("UPDATE audit_events SET actor = 'x'", r"audit_events is append-only \(UPDATE refused\)"),
])
def test_postgresql_refuses_emptying_the_audit_log(pg_settings: Settings, sql: str, match: str) -> None:
    bootstrap(pg_settings, "t")  # tenant.created + api_key.created, chained
    dispose_engines()
    before = _counts(pg_settings.resolved_database_url)
    assert before[0] >= 2 and before[1] == 1
    _refused(pg_settings.resolved_database_url, sql, match)
    assert _counts(pg_settings.resolved_database_url) == before


@pytest.mark.parametrize("sql, match", [
    ("DELETE FROM audit_events", r"audit_events is append-only \(DELETE refused\)"),  # SQLite's TRUNCATE
    ("DELETE FROM audit_events WHERE seq > 0", r"audit_events is append-only \(DELETE refused\)"),
    ("UPDATE audit_events SET actor = 'x'", r"audit_events is append-only \(UPDATE refused\)"),
])
def test_sqlite_refuses_emptying_the_audit_log(sqlite_settings: Settings, sql: str, match: str) -> None:
    bootstrap(sqlite_settings, "t")
    dispose_engines()
    url = sqlite_settings.resolved_database_url
    before = _counts(url)
    assert before[0] >= 2
    _refused(url, sql, match)
    assert _counts(url) == before
