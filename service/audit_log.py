"""The append-only, hash-chained audit log.

Each event row holds the previous row's hash and its own::

    hash_n = SHA-256( canonical_json(row_n without "hash") ‖ prev_hash_n ),   prev_hash_n = hash_{n-1},
    prev_hash_1 = GENESIS (64 zeros),   seq_n = n

so editing any field of a row, deleting a row, inserting one or swapping two breaks the chain at the first
affected row, which :func:`verify_chain` reports. The chain head (newest seq and hash) lives in
``audit_chain_head``; appenders lock it (``SELECT … FOR UPDATE`` on PostgreSQL; SQLite has one writer), which
both serialises appends across processes and lets verification notice a truncated tail. What a hash chain cannot
show on its own is a wholesale rewrite by someone who holds the database: publish the head hash (it is on every
certificate) to anchor it externally.

Trajectory IDs appear only as keyed hashes (:func:`service.security.trajectory_key`).

The head lock serialises every appender until its transaction commits, so a hot path should hold it as briefly
as possible: ``append_event(..., defer=True)`` queues the event on the session and appends it (with every other
deferred event of the transaction) just before the commit, so the lock covers only those inserts and the commit.
Use it where the caller does not need the event's seq or hash.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from sqlalchemy import event, insert, select
from sqlalchemy.orm import Session

from service.models import AuditChainHead, AuditEvent, new_id, utcnow
from service.security import canonical_json

__all__ = ["CHAIN", "GENESIS", "ChainVerification", "append_event", "event_hash", "verify_chain"]

CHAIN = "main"
GENESIS = "0" * 64
_HASHED_FIELDS = ("seq", "id", "tenant_id", "created_at", "event_type", "actor", "model_id", "model_version_id",
                  "request_id", "job_id", "trajectory_keys", "payload", "prev_hash")


def _row_fields(event: AuditEvent) -> dict[str, Any]:
    return {name: getattr(event, name) for name in _HASHED_FIELDS}


def event_hash(fields: dict[str, Any]) -> str:
    """The hash of one event from its fields (``prev_hash`` included, ``hash`` excluded)."""
    body = {k: fields[k] for k in _HASHED_FIELDS if k != "prev_hash"}
    return hashlib.sha256(canonical_json(body) + fields["prev_hash"].encode()).hexdigest()


def append_event(
    session: Session,
    *,
    tenant_id: str,
    event_type: str,
    actor: str,
    payload: dict[str, Any] | None = None,
    trajectory_keys: Iterable[str] = (),
    model_id: str | None = None,
    model_version_id: str | None = None,
    request_id: str | None = None,
    job_id: str | None = None,
    defer: bool = False,
) -> AuditEvent | None:
    """Append one event in the caller's transaction (it becomes visible, with the new head, at commit).

    With ``defer`` the event is appended just before the commit (see the module docstring) and None is returned.
    """
    fields = {"tenant_id": tenant_id, "event_type": event_type, "actor": actor, "payload": payload,
              "trajectory_keys": tuple(trajectory_keys), "model_id": model_id, "model_version_id": model_version_id,
              "request_id": request_id, "job_id": job_id}
    if defer:
        session.info.setdefault(_DEFERRED, []).append(fields)
        return None
    return _append(session, **fields)


_DEFERRED = "rff_audit_deferred"


@event.listens_for(Session, "before_commit")
def _append_deferred(session: Session) -> None:
    pending = session.info.pop(_DEFERRED, None)
    if pending:
        _append_many(session, pending)


@event.listens_for(Session, "after_rollback")
def _drop_deferred(session: Session) -> None:
    session.info.pop(_DEFERRED, None)


def _lock_head(session: Session) -> AuditChainHead:
    # populate_existing: a head loaded by an earlier transaction of this session must not be trusted.
    head = session.execute(
        select(AuditChainHead).where(AuditChainHead.chain == CHAIN).with_for_update().execution_options(
            populate_existing=True)
    ).scalar_one_or_none()
    if head is None:  # a database created without the migration's seed row (tests on create_all)
        head = AuditChainHead(chain=CHAIN, last_seq=0, last_hash=GENESIS)
        session.add(head)
        session.flush()
    return head


def _chained_row(head: AuditChainHead, fields: dict[str, Any]) -> dict[str, Any]:
    """The next event's column values after ``head`` (hash included); advances ``head`` in memory."""
    row: dict[str, Any] = {
        "seq": head.last_seq + 1,
        "id": new_id(),
        "tenant_id": fields["tenant_id"],
        "created_at": utcnow().isoformat(timespec="microseconds"),
        "event_type": fields["event_type"],
        "actor": fields["actor"],
        "model_id": fields["model_id"],
        "model_version_id": fields["model_version_id"],
        "request_id": fields["request_id"],
        "job_id": fields["job_id"],
        "trajectory_keys": sorted(set(fields["trajectory_keys"])),
        # Normalise through JSON so the hashed value is exactly what the database gives back.
        "payload": json.loads(canonical_json(fields["payload"] or {})),
        "prev_hash": head.last_hash,
    }
    row["hash"] = event_hash(row)
    head.last_seq, head.last_hash = row["seq"], row["hash"]
    return row


def _append_many(session: Session, pending: Sequence[dict[str, Any]]) -> None:
    """Append the deferred events under one head lock: one multi-row INSERT, one UPDATE of the head (at the
    commit's flush), so the lock is held for three round trips whatever the number of events."""
    head = _lock_head(session)
    rows = [_chained_row(head, fields) for fields in pending]
    session.execute(insert(AuditEvent.__table__), rows)  # Core: one INSERT even when columns are None


def _append(session: Session, **fields: Any) -> AuditEvent:
    head = _lock_head(session)
    event = AuditEvent(**_chained_row(head, fields))
    session.add(event)
    session.flush()
    return event


@dataclass(frozen=True)
class ChainVerification:
    """Result of recomputing the chain. ``first_bad_seq`` is the first row whose check failed (None if ok)."""

    ok: bool
    checked: int
    head_seq: int
    head_hash: str
    first_bad_seq: int | None = None
    reason: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _verify_rows(rows: Sequence[AuditEvent], expected_seq: int, expected_prev: str) -> tuple[int, str, str | None,
                                                                                              int | None]:
    for row in rows:
        if row.seq != expected_seq:
            return expected_seq, expected_prev, f"row {expected_seq} is missing (next row has seq {row.seq})", \
                expected_seq
        if row.prev_hash != expected_prev:
            return expected_seq, expected_prev, f"row {row.seq}: prev_hash does not match row {row.seq - 1}'s hash", \
                row.seq
        if event_hash(_row_fields(row)) != row.hash:
            return expected_seq, expected_prev, f"row {row.seq}: contents do not match its hash", row.seq
        expected_seq, expected_prev = row.seq + 1, row.hash
    return expected_seq, expected_prev, None, None


def verify_chain(session: Session, *, batch: int = 1000) -> ChainVerification:
    """Recompute every hash in seq order and check the links and the head; stops at the first bad row."""
    head = session.execute(select(AuditChainHead).where(AuditChainHead.chain == CHAIN)).scalar_one_or_none()
    head_seq, head_hash = (head.last_seq, head.last_hash) if head else (0, GENESIS)
    expected_seq, expected_prev, checked = 1, GENESIS, 0
    while True:
        rows = session.execute(
            select(AuditEvent).where(AuditEvent.seq >= expected_seq).order_by(AuditEvent.seq).limit(batch)
        ).scalars().all()
        if not rows:
            break
        before = expected_seq
        expected_seq, expected_prev, reason, bad = _verify_rows(rows, expected_seq, expected_prev)
        checked += expected_seq - before
        if reason is not None:
            return ChainVerification(False, checked, head_seq, head_hash, bad, reason)
        session.expunge_all()
    last_seq = expected_seq - 1
    if last_seq != head_seq or expected_prev != head_hash:
        return ChainVerification(False, checked, head_seq, head_hash, last_seq + 1,
                                 f"the chain ends at row {last_seq} but the head records row {head_seq}: rows were "
                                 "removed from the end or the head was altered")
    return ChainVerification(True, checked, head_seq, head_hash)
