"""Alembic migrations upgrade and downgrade cleanly on PostgreSQL and SQLite, and the migrated schema is exactly
the SQLAlchemy models (no drift: what `alembic check` verifies)."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from service_support import _admin_execute, _pg_url, migrate
from sqlalchemy import create_engine, inspect, text

from service.models import Base


@pytest.fixture
def empty_pg(pg_template: str) -> Iterator[str]:  # pg_template: fail early if PostgreSQL is missing
    name = f"rff_mig_{uuid.uuid4().hex[:10]}"
    _admin_execute(f'CREATE DATABASE "{name}"')
    try:
        yield _pg_url(name)
    finally:
        _admin_execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def _head() -> str:
    from alembic.config import Config
    from alembic.script import ScriptDirectory
    from service_support import ROOT

    return str(ScriptDirectory.from_config(Config(str(ROOT / "alembic.ini"))).get_current_head())


def _tables(url: str) -> set[str]:
    engine = create_engine(url)
    try:
        return set(inspect(engine).get_table_names())
    finally:
        engine.dispose()


def _drift(url: str) -> list:
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            return compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}), Base.metadata)
    finally:
        engine.dispose()


def _round_trip(url: str) -> None:
    migrate(url)
    assert _tables(url) >= set(Base.metadata.tables) | {"alembic_version"}
    assert _drift(url) == []
    migrate(url, "base", downgrade=True)
    assert _tables(url) == {"alembic_version"}
    migrate(url)  # and up again, from the downgraded state
    assert _tables(url) >= set(Base.metadata.tables)


def test_postgresql_upgrade_downgrade_upgrade(empty_pg: str) -> None:
    _round_trip(empty_pg)
    engine = create_engine(empty_pg)
    with engine.connect() as conn:
        head = conn.execute(text("SELECT chain, last_seq, last_hash FROM audit_chain_head")).all()
        triggers = conn.execute(text("SELECT tgname FROM pg_trigger WHERE tgrelid = 'audit_events'::regclass "
                                     "AND NOT tgisinternal")).scalars().all()
        outbox_triggers = conn.execute(text("SELECT tgname FROM pg_trigger WHERE tgrelid = "
                                            "'audit_outbox'::regclass AND NOT tgisinternal")).scalars().all()
        tree_triggers = conn.execute(text("SELECT tgname FROM pg_trigger WHERE tgrelid = "
                                          "'audit_tree_nodes'::regclass AND NOT tgisinternal")).scalars().all()
    engine.dispose()
    assert head == [("main", 0, "0" * 64)]  # the seeded genesis head
    assert sorted(triggers) == ["audit_events_append_only", "audit_events_no_truncate"]
    assert sorted(outbox_triggers) == ["audit_outbox_no_truncate", "audit_outbox_no_update"]
    assert sorted(tree_triggers) == ["audit_tree_nodes_append_only", "audit_tree_nodes_no_truncate"]


def test_sqlite_upgrade_downgrade_upgrade(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'm.sqlite3'}"
    _round_trip(url)
    engine = create_engine(url)
    with engine.connect() as conn:
        triggers = conn.execute(text("SELECT name FROM sqlite_master WHERE type = 'trigger'")).scalars().all()
    engine.dispose()
    assert sorted(triggers) == ["audit_events_no_delete", "audit_events_no_update", "audit_outbox_no_update",
                                "audit_tree_nodes_no_delete", "audit_tree_nodes_no_update"]


def test_downgrade_refuses_to_drop_unchained_outbox_events(empty_pg: str) -> None:
    migrate(empty_pg)
    engine = create_engine(empty_pg)
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO audit_outbox (id, tenant_id, created_at, event_type, actor, trajectory_keys, "
                          "payload) VALUES ('e1', 't1', '2026-12-16T00:00:00+00:00', 'test.event', 'key:x', '[]', "
                          "'{}')"))
        head = conn.execute(text("SELECT version_num FROM alembic_version")).scalar_one()
    assert head == _head()
    with pytest.raises(RuntimeError, match="1 audit events are waiting in audit_outbox"):
        migrate(empty_pg, "0001", downgrade=True)
    with engine.connect() as conn:  # nothing was dropped: the outbox and its row are still there
        assert conn.execute(text("SELECT id FROM audit_outbox")).scalars().all() == ["e1"]
        assert conn.execute(text("SELECT version_num FROM alembic_version")).scalar_one() == head
    engine.dispose()


def _window_backfill(url: str) -> None:
    """0010 on a database at 0009 holding requests: each gets the window its due_at shows (null: one calendar
    month, or extended so that it cannot tell), tenants get no window of their own; and back down to 0009."""
    migrate(url, "0009")
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO tenants (id, name, created_at) VALUES ('t1', 'acme', "
                          "'2027-01-01T00:00:00+00:00')"))
        conn.execute(text("INSERT INTO api_keys (id, tenant_id, name, prefix, key_hash, scopes, created_at) VALUES "
                          "('k1', 't1', 'k', 'p1', 'h', '[]', '2027-01-01T00:00:00+00:00')"))
        for rid, due, extended in (("month", "2027-02-28T09:30:00+00:00", None),
                                   ("days45", "2027-03-17T09:30:00+00:00", None),
                                   ("extended", "2027-04-30T09:30:00+00:00", "complex")):
            conn.execute(text(
                "INSERT INTO deletion_requests (id, tenant_id, api_key_id, reason, method, method_config, "
                "num_trajectories, created_at, status_callback_urls, received_at, due_at, extension_reason) VALUES "
                "(:id, 't1', 'k1', 'r', 'rff', '{}', 1, '2027-01-31T09:30:00+00:00', '[]', "
                "'2027-01-31T09:30:00+00:00', :due, :ext)"), {"id": rid, "due": due, "ext": extended})
    migrate(url)
    with engine.connect() as conn:
        windows = dict(conn.execute(text("SELECT id, window_days FROM deletion_requests")).tuples().all())
        tenant_window = conn.execute(text("SELECT request_window_days FROM tenants")).scalar_one()
    assert windows == {"month": None, "days45": 45, "extended": None} and tenant_window is None
    migrate(url, "0009", downgrade=True)
    columns = {c["name"] for c in inspect(engine).get_columns("tenants")}
    request_columns = {c["name"] for c in inspect(engine).get_columns("deletion_requests")}
    engine.dispose()
    assert "request_window_days" not in columns and "window_days" not in request_columns
    assert "due_at" in request_columns  # 0009's columns stay


def test_tenant_window_migration_postgresql(empty_pg: str) -> None:
    _window_backfill(empty_pg)


def test_tenant_window_migration_sqlite(tmp_path: Path) -> None:
    _window_backfill(f"sqlite:///{tmp_path / 'w.sqlite3'}")
