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
