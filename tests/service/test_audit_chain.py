"""The hash-chained audit log detects an edited, deleted, inserted or reordered row (on real PostgreSQL), and the
database itself refuses UPDATE and DELETE on audit_events."""

from __future__ import annotations

import itertools

import pytest
from sqlalchemy import text
from sqlalchemy.exc import DBAPIError

from service.audit_log import GENESIS, append_event, event_hash, verify_chain
from service.db import session_scope
from service.models import AuditEvent, Tenant


def _fill(settings, n: int = 5) -> None:  # type: ignore[no-untyped-def]
    with session_scope(settings) as s:
        tenant = Tenant(name="acme")
        s.add(tenant)
        s.flush()
        for i in range(n):
            append_event(s, tenant_id=tenant.id, event_type="test.event", actor="key:x", payload={"i": i, "x": 0.5},
                         trajectory_keys=[f"k{i}"])


def _tamper(settings, sql: str) -> None:  # type: ignore[no-untyped-def]
    # An attacker holding the database owner's rights can switch the append-only trigger off; the chain still tells.
    with session_scope(settings) as s:
        s.execute(text("ALTER TABLE audit_events DISABLE TRIGGER audit_events_append_only"))
        s.execute(text(sql))
        s.execute(text("ALTER TABLE audit_events ENABLE TRIGGER audit_events_append_only"))


def _verify(settings):  # type: ignore[no-untyped-def]
    with session_scope(settings) as s:
        return verify_chain(s)


def test_intact_chain_verifies_and_links(pg_settings) -> None:  # type: ignore[no-untyped-def]
    _fill(pg_settings)
    result = _verify(pg_settings)
    assert result.ok and result.checked == 5 and result.head_seq == 5
    with session_scope(pg_settings) as s:
        rows = s.query(AuditEvent).order_by(AuditEvent.seq).all()
        assert rows[0].prev_hash == GENESIS
        for prev, row in itertools.pairwise(rows):
            assert row.prev_hash == prev.hash
        fields = {k: getattr(rows[2], k) for k in ("seq", "id", "tenant_id", "created_at", "event_type", "actor",
                                                   "model_id", "model_version_id", "request_id", "job_id",
                                                   "trajectory_keys", "payload", "prev_hash")}
        assert event_hash(fields) == rows[2].hash
        assert result.head_hash == rows[-1].hash


def test_database_refuses_update_and_delete(pg_settings) -> None:  # type: ignore[no-untyped-def]
    _fill(pg_settings, 2)
    for sql in ("UPDATE audit_events SET actor = 'evil' WHERE seq = 1", "DELETE FROM audit_events WHERE seq = 2"):
        with pytest.raises(DBAPIError, match="append-only"), session_scope(pg_settings) as s:
            s.execute(text(sql))
    assert _verify(pg_settings).ok


@pytest.mark.parametrize(
    ("sql", "first_bad"),
    [
        ("UPDATE audit_events SET payload = '{\"i\": 2, \"x\": 0.75}' WHERE seq = 3", 3),
        ("UPDATE audit_events SET actor = 'key:someone-else' WHERE seq = 1", 1),
        ("DELETE FROM audit_events WHERE seq = 2", 2),
        # reorder: swap the sequence numbers of rows 2 and 3
        ("UPDATE audit_events SET seq = -1 WHERE seq = 2; UPDATE audit_events SET seq = 2 WHERE seq = 3; "
         "UPDATE audit_events SET seq = 3 WHERE seq = -1", 2),
        # truncate the tail: the head still records row 5
        ("DELETE FROM audit_events WHERE seq = 5", 5),
    ],
    ids=["edit-payload", "edit-actor", "delete-interior", "reorder", "truncate-tail"],
)
def test_tampering_is_detected_at_the_first_bad_row(pg_settings, sql: str, first_bad: int) -> None:  # type: ignore[no-untyped-def]
    _fill(pg_settings)
    _tamper(pg_settings, sql)
    result = _verify(pg_settings)
    assert not result.ok
    assert result.first_bad_seq == first_bad
    assert result.reason


def test_inserted_row_is_detected(pg_settings) -> None:  # type: ignore[no-untyped-def]
    _fill(pg_settings)
    # Forge a row between 2 and 3: shift 3.. up by one and insert a self-consistent row 3 linked to row 2.
    with session_scope(pg_settings) as s:
        s.execute(text("ALTER TABLE audit_events DISABLE TRIGGER audit_events_append_only"))
        s.execute(text("UPDATE audit_events SET seq = seq + 100 WHERE seq >= 3"))
        s.execute(text("UPDATE audit_events SET seq = seq - 99 WHERE seq >= 100"))
        row2 = s.query(AuditEvent).filter_by(seq=2).one()
        forged = AuditEvent(seq=3, id="00000000-0000-4000-8000-000000000000", tenant_id=row2.tenant_id,
                            created_at=row2.created_at, event_type="test.event", actor="key:forger",
                            trajectory_keys=[], payload={"forged": True}, prev_hash=row2.hash)
        forged.hash = event_hash({k: getattr(forged, k) for k in (
            "seq", "id", "tenant_id", "created_at", "event_type", "actor", "model_id", "model_version_id",
            "request_id", "job_id", "trajectory_keys", "payload", "prev_hash")})
        s.add(forged)
        s.flush()
        s.execute(text("ALTER TABLE audit_events ENABLE TRIGGER audit_events_append_only"))
    result = _verify(pg_settings)
    assert not result.ok
    assert result.first_bad_seq == 4  # the original row 3 no longer links to its predecessor
