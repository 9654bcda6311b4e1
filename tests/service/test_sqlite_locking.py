"""The embedded default's SQLite locking: transactions take the write lock up front (BEGIN IMMEDIATE), reads made
through autocommit_connection take none, and using one leaves the pooled connection's transaction handling intact."""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Callable
from typing import Any

from sqlalchemy import select, text
from test_api_support import make_tenant

from service.api.deps import authenticate_key
from service.audit_chainer import chain_all
from service.db import autocommit_connection, session_scope
from service.models import Tenant


def _sqlite_path(settings) -> str:  # type: ignore[no-untyped-def]
    return settings.resolved_database_url.split("///", 1)[1]


def _lock_held_elsewhere(settings) -> sqlite3.Connection:  # type: ignore[no-untyped-def]
    other = sqlite3.connect(_sqlite_path(settings), timeout=0, isolation_level=None)
    other.execute("BEGIN IMMEDIATE")  # another process's write transaction, left open
    return other


def _finishes(fn: Callable[[], Any], within_s: float = 10.0) -> Any:
    # The busy timeout is 30 s: a call that needed the write lock would still be waiting when the join gives up.
    out: dict[str, Any] = {}
    thread = threading.Thread(target=lambda: out.setdefault("value", fn()), daemon=True)
    thread.start()
    thread.join(within_s)
    assert not thread.is_alive(), "blocked on the write lock another connection holds"
    return out["value"]


def test_reads_through_autocommit_connection_take_no_write_lock(sqlite_settings) -> None:  # type: ignore[no-untyped-def]
    tenant = make_tenant(sqlite_settings)
    other = _lock_held_elsewhere(sqlite_settings)
    try:
        def read() -> list[str]:
            with autocommit_connection(sqlite_settings) as conn:
                return list(conn.execute(select(Tenant.id)).scalars())

        assert tenant.id in _finishes(read)
        assert _finishes(lambda: chain_all(sqlite_settings)) == 0  # the chainer's idle poll
        principal = _finishes(lambda: authenticate_key(sqlite_settings, tenant.keys["requester"]))
        assert principal is not None and principal.tenant_id == tenant.id
    finally:
        other.rollback()
        other.close()


def test_a_transaction_still_takes_the_write_lock_up_front_after_a_autocommit_connection(sqlite_settings) -> None:  # type: ignore[no-untyped-def]
    for _ in range(3):  # the pool hands the same connection back
        with autocommit_connection(sqlite_settings) as conn:
            conn.execute(text("SELECT 1"))
    with session_scope(sqlite_settings) as session:
        session.execute(select(Tenant.id)).all()  # a read only: the lock was taken at BEGIN
        probe = sqlite3.connect(_sqlite_path(sqlite_settings), timeout=0, isolation_level=None)
        try:
            try:
                probe.execute("BEGIN IMMEDIATE")
                locked = False
                probe.rollback()
            except sqlite3.OperationalError as exc:
                locked = "locked" in str(exc)
        finally:
            probe.close()
    assert locked
