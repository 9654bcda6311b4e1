"""service.bulk on real PostgreSQL and on SQLite: lists bound as one parameter, many rows inserted by one
statement whose text does not depend on their number, values bound as their columns bind them, several tables'
rows (parents and their children) inserted by one statement, with an update after them in the same statement,
which alone makes the write atomic in a session without a transaction."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta, timezone

import pytest
from sqlalchemy import bindparam, event, select, update
from sqlalchemy.exc import IntegrityError

from service.bulk import in_list, insert_rows, insert_tables
from service.db import autocommit_connection, get_engine, on_postgresql, session_scope, single_write_session
from service.models import AuditOutbox, Dataset, Tenant


@pytest.mark.parametrize("backend", ["postgresql", "sqlite"])
def test_in_list_matches_lists_of_any_length(backend: str, pg_settings, sqlite_settings) -> None:  # type: ignore[no-untyped-def]
    settings = pg_settings if backend == "postgresql" else sqlite_settings
    names = [f"in-list-{k}" for k in range(5)]
    with session_scope(settings) as s:
        s.add_all([Tenant(name=n) for n in names])
        s.flush()
        postgresql = on_postgresql(s)
        assert postgresql == (backend == "postgresql")
        stmt = select(Tenant.name).where(in_list(Tenant.name, "names", postgresql=postgresql)).order_by(Tenant.name)
        for wanted in ([], names[:1], names[1:4], [*names, "absent"]):
            got = list(s.execute(stmt, {"names": wanted}).scalars())
            assert got == sorted(set(wanted) & set(names))
        compiled = str(stmt.compile(dialect=s.get_bind().dialect))
        assert ("ANY" in compiled) == postgresql  # one array parameter on PostgreSQL, whatever the list's length



def _statements(settings, table: str):  # type: ignore[no-untyped-def]
    """A recorder of the statements sent that insert into ``table`` and a function that stops recording."""
    sent: list[str] = []

    def record(_conn, _cursor, statement, *_args) -> None:  # type: ignore[no-untyped-def]
        if f"INSERT INTO {table} " in statement:
            sent.append(statement)

    engine = get_engine(settings)
    event.listen(engine, "before_cursor_execute", record)
    return sent, lambda: event.remove(engine, "before_cursor_execute", record)


def test_insert_rows_is_one_statement_of_one_text_for_any_number_of_rows(pg_settings) -> None:  # type: ignore[no-untyped-def]
    sent, stop = _statements(pg_settings, "tenants")
    try:
        for n in (3, 5):
            with session_scope(pg_settings) as s:
                insert_rows(s, Tenant.__table__, [{"name": f"bulk-{n}-{k}"} for k in range(n)])
    finally:
        stop()
    assert len(sent) == 2 and sent[0] == sent[1]  # one statement per call, not per row; no text per row count
    with session_scope(pg_settings) as s:
        rows = s.execute(select(Tenant).where(Tenant.name.like("bulk-%"))).scalars().all()
    assert sorted(t.name for t in rows) == sorted([f"bulk-3-{k}" for k in range(3)] + [f"bulk-5-{k}" for k in range(5)])
    assert len({t.id for t in rows}) == 8  # the callable default (new_id) ran once per row
    assert all(t.created_at.tzinfo is not None for t in rows)


@pytest.mark.parametrize("backend", ["postgresql", "sqlite"])
def test_insert_rows_round_trips_every_kind_of_value_in_order(backend: str, pg_settings, sqlite_settings) -> None:  # type: ignore[no-untyped-def]
    settings = pg_settings if backend == "postgresql" else sqlite_settings
    when = datetime(2026, 1, 2, 3, 4, 5, 678901, tzinfo=timezone(timedelta(hours=2)))
    rows = [{"id": f"evt-{k}", "tenant_id": "t", "created_at": f"2026-01-0{k + 1}T00:00:00+00:00",
             "event_type": "e", "actor": "a\"quoted\" \\ ünïcode", "model_id": None, "model_version_id": None,
             "request_id": "r", "job_id": None, "trajectory_keys": keys, "payload": payload}
            for k, (keys, payload) in enumerate([(["x", "y"], {"nested": {"list": [1, 2.5, None, True]}, "s": "é"}),
                                                 ([], {}), (["z"], {"when": "literal", "n": -3})])]
    with session_scope(settings) as s:
        insert_rows(s, AuditOutbox.__table__, rows)
        insert_rows(s, Tenant.__table__, [{"id": "bulk-tz", "name": "bulk-tz", "created_at": when}])
    with session_scope(settings) as s:
        got = s.execute(select(AuditOutbox.__table__).order_by(AuditOutbox.position)).mappings().all()
        tenant = s.get(Tenant, "bulk-tz")
    assert [{k: v for k, v in g.items() if k != "position"} for g in got] == rows  # in the order given
    assert tenant is not None and tenant.created_at == when and tenant.created_at.utcoffset() == timedelta(0)


def test_insert_rows_binds_values_through_the_columns_types(pg_settings) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="naive datetime"), session_scope(pg_settings) as s:
        insert_rows(s, Tenant.__table__, [{"name": "bulk-naive", "created_at": datetime(2026, 1, 1)}])


def test_a_timestamp_inside_a_json_value_is_refused_as_the_json_column_refuses_it(pg_settings) -> None:  # type: ignore[no-untyped-def]
    row = {"id": "evt-dt", "tenant_id": "t", "created_at": "2026-01-01T00:00:00+00:00", "event_type": "e",
           "actor": "a", "model_id": None, "model_version_id": None, "request_id": None, "job_id": None,
           "trajectory_keys": [], "payload": {"when": datetime(2026, 1, 1, tzinfo=UTC)}}
    with pytest.raises(TypeError, match="datetime"), session_scope(pg_settings) as s:
        insert_rows(s, AuditOutbox.__table__, [row])


def test_insert_rows_refuses_rows_naming_different_or_unknown_columns(pg_settings) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="different columns"), session_scope(pg_settings) as s:
        insert_rows(s, Tenant.__table__, [{"name": "bulk-a"}, {"name": "bulk-b", "id": "bulk-b"}])
    with pytest.raises(ValueError, match=r"no columns \['colour'\]"), session_scope(pg_settings) as s:
        insert_rows(s, Tenant.__table__, [{"name": "bulk-c", "colour": "red"}])
    with session_scope(pg_settings) as s:
        assert not s.execute(select(Tenant).where(Tenant.name.like("bulk-%"))).first()  # nothing half written


@pytest.mark.parametrize("backend", ["postgresql", "sqlite"])
def test_insert_tables_writes_parents_and_children_in_one_statement(backend: str, pg_settings, sqlite_settings) -> None:  # type: ignore[no-untyped-def]
    settings = pg_settings if backend == "postgresql" else sqlite_settings
    tenants = [{"id": f"bulk-t{k}", "name": f"bulk-t{k}"} for k in range(2)]
    datasets = [{"tenant_id": f"bulk-t{k % 2}", "name": f"bulk-d{k}"} for k in range(3)]
    sent, stop = _statements(settings, "datasets")
    try:
        with session_scope(settings) as s:
            insert_tables(s, [(Tenant.__table__, tenants), (AuditOutbox.__table__, []), (Dataset.__table__, datasets)])
    finally:
        stop()
    if backend == "postgresql":  # the tenants' insert rides in the datasets' statement, as a CTE
        assert len(sent) == 1 and "INSERT INTO tenants " in sent[0]
    with session_scope(settings) as s:
        got = s.execute(select(Dataset.name, Dataset.tenant_id).where(Dataset.name.like("bulk-%"))
                        .order_by(Dataset.name)).all()
        assert [tuple(r) for r in got] == [(d["name"], d["tenant_id"]) for d in datasets]
        assert len({d.id for d in s.execute(select(Dataset).where(Dataset.name.like("bulk-%"))).scalars()}) == 3


def test_insert_tables_checks_foreign_keys_and_writes_nothing_when_one_fails(pg_settings) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(IntegrityError, match="datasets_tenant_id_fkey"), session_scope(pg_settings) as s:
        insert_tables(s, [(Tenant.__table__, [{"id": "bulk-ok", "name": "bulk-ok"}]),
                          (Dataset.__table__, [{"tenant_id": "bulk-missing", "name": "bulk-orphan"}])])
    with session_scope(pg_settings) as s:
        assert s.get(Tenant, "bulk-ok") is None


@pytest.mark.parametrize("backend", ["postgresql", "sqlite"])
def test_insert_tables_then_runs_an_update_in_the_same_statement(backend: str, pg_settings, sqlite_settings) -> None:  # type: ignore[no-untyped-def]
    settings = pg_settings if backend == "postgresql" else sqlite_settings
    with session_scope(settings) as s:
        insert_rows(s, Tenant.__table__, [{"id": "bulk-u1", "name": "bulk-u1-old"}])
    rename = update(Tenant.__table__).where(Tenant.__table__.c.id == bindparam("tid")).values(name=bindparam("new"))
    sent, stop = _statements(settings, "tenants")
    try:
        with single_write_session(settings) as s:
            insert_tables(s, [(Tenant.__table__, [{"id": "bulk-u2", "name": "bulk-u2"}]),
                              (Dataset.__table__, [{"tenant_id": "bulk-u2", "name": "bulk-u2-d"}])],
                          then=(rename, {"tid": "bulk-u1", "new": "bulk-u1-new"}))
    finally:
        stop()
    if backend == "postgresql":  # both inserts are CTEs of the update
        assert len(sent) == 1 and "INSERT INTO datasets " in sent[0] and "UPDATE tenants SET name" in sent[0]
    with session_scope(settings) as s:
        assert s.get(Tenant, "bulk-u1").name == "bulk-u1-new"
        assert s.execute(select(Dataset.tenant_id).where(Dataset.name == "bulk-u2-d")).scalar_one() == "bulk-u2"


@pytest.mark.parametrize("backend", ["postgresql", "sqlite"])
def test_a_failing_update_writes_none_of_the_inserts_without_a_transaction(backend: str, pg_settings,  # type: ignore[no-untyped-def]
                                                                            sqlite_settings) -> None:
    settings = pg_settings if backend == "postgresql" else sqlite_settings
    with session_scope(settings) as s:
        insert_rows(s, Tenant.__table__, [{"id": "bulk-f1", "name": "bulk-f1"}, {"id": "bulk-f2", "name": "bulk-f2"}])
    # The update breaks the names' uniqueness: the statement (on SQLite, the transaction) fails as a whole.
    clash = update(Tenant.__table__).where(Tenant.__table__.c.id == "bulk-f2").values(name="bulk-f1")
    with pytest.raises(IntegrityError), single_write_session(settings) as s:
        insert_tables(s, [(Tenant.__table__, [{"id": "bulk-f3", "name": "bulk-f3"}]),
                          (Dataset.__table__, [{"tenant_id": "bulk-f3", "name": "bulk-f3-d"}])], then=(clash, {}))
    with session_scope(settings) as s:
        assert s.get(Tenant, "bulk-f3") is None and s.get(Tenant, "bulk-f2").name == "bulk-f2"
        assert s.execute(select(Dataset).where(Dataset.name == "bulk-f3-d")).first() is None


def test_single_write_session_commits_each_statement_on_postgresql_and_is_one_transaction_on_sqlite(  # type: ignore[no-untyped-def]
        pg_settings, sqlite_settings) -> None:
    for settings, seen_before_the_end in ((pg_settings, True), (sqlite_settings, False)):
        name = f"bulk-ws-{seen_before_the_end}"
        with single_write_session(settings) as s:
            insert_rows(s, Tenant.__table__, [{"name": name}])
            with autocommit_connection(settings) as other:  # another connection, while the session is open
                seen = other.execute(select(Tenant.name).where(Tenant.name == name)).first() is not None
        assert seen == seen_before_the_end
        with session_scope(settings) as s:
            assert s.execute(select(Tenant.name).where(Tenant.name == name)).scalar_one() == name
