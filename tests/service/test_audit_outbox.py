"""The audit outbox on real PostgreSQL: deferred events commit with their transaction (or not at all), are chained
exactly once and in causal order, by concurrent chainers too; the chainer thread wakes on commit; the outbox
refuses UPDATE; verification reports pending events and rows forged beyond the head; the pending probe reads the
primary-key index, not the heap full of chained (deleted) rows; an API process chains only with its own chainer on,
and ``rff-service api``'s parent chains for the server processes it starts."""

from __future__ import annotations

import os
import threading
import time

import pytest
from sqlalchemy import event, func, select, text
from sqlalchemy.exc import DBAPIError

from service.audit_chainer import AuditChainer, chain_all
from service.audit_log import any_pending, append_event, chain_pending, event_hash, pending_count, verify_chain
from service.db import autocommit_connection, get_engine, session_scope
from service.models import AuditEvent, AuditOutbox, Tenant


@pytest.fixture
def tenant_id(pg_settings) -> str:  # type: ignore[no-untyped-def]
    with session_scope(pg_settings) as s:
        tenant = Tenant(name="acme")
        s.add(tenant)
        s.flush()
        return tenant.id


def _defer(settings, tenant_id: str, n: int, tag: str = "r") -> None:  # type: ignore[no-untyped-def]
    with session_scope(settings) as s:
        for i in range(n):
            append_event(s, tenant_id=tenant_id, event_type="test.deferred", actor="key:x", request_id=f"{tag}{i}",
                         payload={"i": i}, trajectory_keys=[f"k{i}", f"k{i}"], defer=True)


def _chain_types(settings) -> list[tuple[str, str | None]]:  # type: ignore[no-untyped-def]
    with session_scope(settings) as s:
        return [tuple(r) for r in s.execute(select(AuditEvent.event_type, AuditEvent.request_id)
                                            .order_by(AuditEvent.seq)).all()]


def _verify(settings):  # type: ignore[no-untyped-def]
    with session_scope(settings) as s:
        return verify_chain(s)


def test_deferred_events_commit_to_the_outbox_with_their_transaction(pg_settings, tenant_id) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(RuntimeError), session_scope(pg_settings) as s:
        append_event(s, tenant_id=tenant_id, event_type="test.deferred", actor="key:x", defer=True)
        raise RuntimeError("the request failed")
    with session_scope(pg_settings) as s:
        assert pending_count(s) == 0  # rolled back: nothing queued
    _defer(pg_settings, tenant_id, 3)
    with session_scope(pg_settings) as s:
        assert pending_count(s) == 3
        assert s.execute(select(func.count()).select_from(AuditEvent)).scalar_one() == 0  # not chained yet
        row = s.execute(select(AuditOutbox).order_by(AuditOutbox.position)).scalars().first()
        assert row.trajectory_keys == ["k0"]  # de-duplicated and sorted when queued


def test_chaining_moves_outbox_rows_into_the_chain_in_order_once(pg_settings, tenant_id) -> None:  # type: ignore[no-untyped-def]
    _defer(pg_settings, tenant_id, 5)
    with session_scope(pg_settings) as s:
        queued = {r.id: r.created_at for r in s.execute(select(AuditOutbox)).scalars()}
        assert chain_pending(s, limit=2) == 2  # a bounded batch
    assert chain_all(pg_settings) == 3
    assert chain_all(pg_settings) == 0  # nothing is chained twice
    assert _chain_types(pg_settings) == [("test.deferred", f"r{i}") for i in range(5)]
    with session_scope(pg_settings) as s:
        events = s.execute(select(AuditEvent).order_by(AuditEvent.seq)).scalars().all()
        assert pending_count(s) == 0
    assert {e.id: e.created_at for e in events} == queued  # the time it was queued, not chained
    result = _verify(pg_settings)
    assert result.ok and result.checked == 5 and result.pending == 0


def test_a_direct_append_chains_what_was_committed_before_it(pg_settings, tenant_id) -> None:  # type: ignore[no-untyped-def]
    _defer(pg_settings, tenant_id, 2)
    with session_scope(pg_settings) as s:
        event = append_event(s, tenant_id=tenant_id, event_type="job.started", actor="worker")
        assert event is not None and event.seq == 3
    assert _chain_types(pg_settings) == [("test.deferred", "r0"), ("test.deferred", "r1"), ("job.started", None)]
    assert _verify(pg_settings).ok


def test_concurrent_writers_and_chainers_chain_every_event_exactly_once(pg_settings, tenant_id) -> None:  # type: ignore[no-untyped-def]
    chainers = [AuditChainer(pg_settings), AuditChainer(pg_settings)]
    for c in chainers:
        c.start()
    try:
        writers = [threading.Thread(target=_defer, args=(pg_settings, tenant_id, 1, f"w{k}-")) for k in range(40)]
        direct = threading.Thread(target=lambda: [_direct(pg_settings, tenant_id) for _ in range(5)])
        for t in [*writers, direct]:
            t.start()
        for t in [*writers, direct]:
            t.join()
    finally:
        for c in chainers:
            c.stop()  # chains what is left
    with session_scope(pg_settings) as s:
        assert pending_count(s) == 0
        ids = s.execute(select(AuditEvent.request_id).where(AuditEvent.event_type == "test.deferred")).scalars().all()
    assert sorted(ids) == sorted(f"w{k}-0" for k in range(40))
    assert sum(c.chained for c in chainers) <= 40
    result = _verify(pg_settings)
    assert result.ok and result.checked == 45


def _direct(settings, tenant_id: str) -> None:  # type: ignore[no-untyped-def]
    with session_scope(settings) as s:
        append_event(s, tenant_id=tenant_id, event_type="test.direct", actor="worker")


def test_the_chainer_wakes_on_commit(pg_settings, tenant_id) -> None:  # type: ignore[no-untyped-def]
    settings = pg_settings.model_copy(update={"audit_chain_poll_s": 60.0})  # only the wake-up can make it run
    chainer = AuditChainer(settings)
    chainer.start()
    try:
        _defer(settings, tenant_id, 2)
        deadline = time.monotonic() + 10
        while chainer.chained < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert chainer.chained == 2
    finally:
        chainer.stop()
    assert _verify(settings).ok


def test_the_outbox_refuses_update(pg_settings, tenant_id) -> None:  # type: ignore[no-untyped-def]
    _defer(pg_settings, tenant_id, 1)
    with pytest.raises(DBAPIError, match="never updated"), session_scope(pg_settings) as s:
        s.execute(text("UPDATE audit_outbox SET actor = 'evil'"))


def test_verification_reports_pending_events_and_rows_forged_beyond_the_head(pg_settings, tenant_id) -> None:  # type: ignore[no-untyped-def]
    _defer(pg_settings, tenant_id, 3)
    chain_all(pg_settings)
    _defer(pg_settings, tenant_id, 2, tag="late")
    result = _verify(pg_settings)
    assert result.ok and result.checked == 3 and result.pending == 2
    with session_scope(pg_settings) as s:  # a self-consistent row 4 appended without moving the head
        last = s.execute(select(AuditEvent).where(AuditEvent.seq == 3)).scalar_one()
        forged = {"seq": 4, "id": "00000000-0000-4000-8000-000000000001", "tenant_id": tenant_id,
                  "created_at": last.created_at, "event_type": "test.forged", "actor": "key:forger",
                  "model_id": None, "model_version_id": None, "request_id": None, "job_id": None,
                  "trajectory_keys": [], "payload": {}, "prev_hash": last.hash}
        s.add(AuditEvent(**forged, hash=event_hash(forged)))
    result = _verify(pg_settings)
    assert not result.ok and result.first_bad_seq == 4 and "beyond the chain head" in result.reason


def test_a_deferred_payload_is_hashed_as_the_database_gives_it_back(pg_settings, tenant_id) -> None:  # type: ignore[no-untyped-def]
    with session_scope(pg_settings) as s:
        append_event(s, tenant_id=tenant_id, event_type="test.deferred", actor="key:x", defer=True,
                     payload={"pair": (1, 2), "nested": {"b": 1.5, "a": None}})
    with pytest.raises(ValueError), session_scope(pg_settings) as s:  # refused when appended, not by the chainer
        append_event(s, tenant_id=tenant_id, event_type="test.deferred", actor="key:x", defer=True,
                     payload={"x": float("nan")})
    assert chain_all(pg_settings) == 1
    with session_scope(pg_settings) as s:
        event = s.execute(select(AuditEvent)).scalars().one()
        assert event.payload == {"pair": [1, 2], "nested": {"a": None, "b": 1.5}}
    assert _verify(pg_settings).ok


def test_the_pending_probe_reads_the_index_not_the_chained_rows_vacuum_has_not_removed(pg_settings, tenant_id) -> None:  # type: ignore[no-untyped-def]
    # Chained rows are deleted; until vacuum runs they stay in the heap, in front of any new row. A probe that
    # scans the heap reads through all of them on every poll.
    _defer(pg_settings, tenant_id, 2000)
    assert chain_all(pg_settings) == 2000
    with autocommit_connection(pg_settings) as conn:
        assert not any_pending(conn)
    _defer(pg_settings, tenant_id, 1, tag="new")
    executed: list[tuple[str, object]] = []

    def capture(_conn, _cursor, statement, parameters, _context, _many) -> None:  # type: ignore[no-untyped-def]
        executed.append((statement, parameters))

    engine = get_engine(pg_settings)
    event.listen(engine, "before_cursor_execute", capture)
    try:
        with autocommit_connection(pg_settings) as conn:
            assert any_pending(conn)
    finally:
        event.remove(engine, "before_cursor_execute", capture)
    (statement, parameters), = executed
    with autocommit_connection(pg_settings) as conn:
        plan = "\n".join(conn.exec_driver_sql("EXPLAIN (ANALYZE, BUFFERS) " + statement, parameters).scalars())
    assert "audit_outbox_pkey" in plan and "Seq Scan" not in plan, plan


def _pending_after(settings, timeout_s: float) -> int:  # type: ignore[no-untyped-def]
    """The events left in the outbox once it is empty or ``timeout_s`` has passed."""
    deadline = time.monotonic() + timeout_s
    while True:
        with session_scope(settings) as s:
            left = pending_count(s)
        if left == 0 or time.monotonic() > deadline:
            return left
        time.sleep(0.05)


@pytest.mark.parametrize("own_chainer", [True, False])
def test_an_api_process_chains_only_with_its_own_chainer_on(pg_settings, tenant_id, own_chainer: bool) -> None:  # type: ignore[no-untyped-def]
    from test_api_support import TestClient

    from service.api.app import create_app

    chain_all(pg_settings)  # start from an empty outbox
    settings = pg_settings.model_copy(update={"api_audit_chainer": own_chainer, "audit_chain_poll_s": 0.05})
    with TestClient(create_app(settings, enqueue=lambda s, j: None)):  # the lifespan runs
        _defer(settings, tenant_id, 1)  # what a request of this process queues (it wakes the chainer)
        # Off, ~20 of its polls pass and none may chain it.
        assert _pending_after(settings, 10 if own_chainer else 1) == (0 if own_chainer else 1)
    chain_all(pg_settings)


def test_chaining_here_chains_for_the_processes_it_starts_and_turns_theirs_off(pg_settings, tenant_id,  # type: ignore[no-untyped-def]
                                                                                monkeypatch) -> None:
    from service.api_server import CHAINER_ENV, chaining_here

    chain_all(pg_settings)
    monkeypatch.setenv("RFF_DATABASE_URL", pg_settings.resolved_database_url)
    monkeypatch.setenv("RFF_AUDIT_CHAIN_POLL_S", "0.05")
    monkeypatch.delenv(CHAINER_ENV, raising=False)
    with chaining_here():
        assert os.environ[CHAINER_ENV] == "false"  # what a spawned server process inherits
        _defer(pg_settings, tenant_id, 2)  # as another process would: no wake-up here, only its polls find them
        assert _pending_after(pg_settings, 10) == 0
        _defer(pg_settings, tenant_id, 1, tag="last")  # queued just before the stop: the last round takes it
    assert CHAINER_ENV not in os.environ
    with session_scope(pg_settings) as s:
        assert pending_count(s) == 0
    assert ("test.deferred", "last0") in _chain_types(pg_settings) and _verify(pg_settings).ok
