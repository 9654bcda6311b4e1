"""The append-only, hash-chained audit log.

Each event row holds the previous row's hash and its own::

    hash_n = SHA-256( canonical_json(row_n without "hash") ‖ prev_hash_n ),   prev_hash_n = hash_{n-1},
    prev_hash_1 = GENESIS (64 zeros),   seq_n = n

so editing any field of a row, deleting a row, inserting one or swapping two breaks the chain at the first
affected row, which :func:`verify_chain` reports. The same events are the leaves of an RFC 9162 Merkle tree,
extended in the transaction that chains them (:mod:`service.ledger.tree`): its signed checkpoints let someone
outside the database check an event's inclusion and that the log only grew. The chain head (newest seq and
hash) lives in ``audit_chain_head``; appenders lock it (``SELECT … FOR UPDATE`` on PostgreSQL; SQLite has one
writer), which both serialises appends across processes and lets verification notice a truncated tail. What a
hash chain cannot show on its own is a wholesale rewrite by someone who holds the database: the signed
checkpoints of the tree (:mod:`service.ledger`), which verifiers keep and compare by consistency proofs, anchor
it externally.

Trajectory IDs appear only as keyed hashes (:func:`service.security.trajectory_key`).

The head lock serialises every appender until its transaction commits. A hot path must not take it: with
``append_event(..., defer=True)`` the event is written to ``audit_outbox`` in the caller's transaction (one
INSERT just before the commit, no lock), so it is durable exactly when the caller's other rows are.
:func:`chain_pending` then moves outbox rows into the chain in batches, under one head lock per batch::

    outbox rows r_1 … r_k (position order)  →  events seq_{n+1} … seq_{n+k}, chained as above; rows deleted

in one transaction, so an event is chained exactly once. Who chains: every API process runs a chainer thread
(:mod:`service.audit_chainer`), woken after each commit that queued events; every direct (non-deferred) append
chains the pending outbox first, so the chain keeps causal order (a worker's ``job.started`` never precedes
the ``deletion_request.received`` committed before it); readers of the log (events, verification,
certificates) chain what is pending before they read; the sweeper does too. An event's ``created_at`` is when
it was queued, not when it was chained. The gap this leaves: until it is chained (about
``audit_chain_min_interval_s`` under load; if its API process dies first, until another process's chainer polls
or the sweeper runs) an outbox row is protected by the database's permissions and the no-UPDATE trigger only,
not by the hash chain.
"""

from __future__ import annotations

import functools
import hashlib
import json
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from sqlalchemy import Connection, Delete, delete, event, func, select
from sqlalchemy.orm import Session

from service.bulk import insert_rows
from service.ledger.tree import append_entries, audit_entry, entry_leaf
from service.models import AuditChainHead, AuditEvent, AuditOutbox, new_id, utcnow
from service.security import canonical_json

__all__ = ["CHAIN", "CHAIN_BATCH", "GENESIS", "TENANT_BREAK_REASON", "ChainVerification", "any_pending", "append_event",
           "chain_pending", "event_hash", "for_tenant", "lock_head", "on_queued", "pending_count", "take_deferred",
           "verify_chain"]

CHAIN = "main"
GENESIS = "0" * 64
CHAIN_BATCH = 1000
"""Outbox rows chained per transaction by :func:`chain_pending`."""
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

    With ``defer`` the event goes to the outbox at commit and is chained later (see the module docstring);
    None is returned.
    """
    encoded = canonical_json(payload or {})  # refuses what JSON cannot hold (NaN, non-string keys) here, not later
    entry_leaf({"payload": json.loads(encoded)})  # and what the tree's leaf (JCS) cannot: integers beyond 2^53
    fields = {"id": new_id(), "tenant_id": tenant_id, "created_at": utcnow().isoformat(timespec="microseconds"),
              "event_type": event_type, "actor": actor,
              # A deferred event is hashed from the outbox row the database gives back; one chained now is
              # normalised through JSON so the hashed value is exactly what the database will give back.
              "payload": (payload or {}) if defer else json.loads(encoded),
              "trajectory_keys": sorted(set(trajectory_keys)), "model_id": model_id,
              "model_version_id": model_version_id, "request_id": request_id, "job_id": job_id}
    if defer:
        session.info.setdefault(_DEFERRED, []).append(fields)
        return None
    head = lock_head(session)
    _chain_outbox(session, head)  # causal order: what was committed before this event precedes it
    values = _chained_row(head, fields)
    append_entries(session, head.last_seq - 1, [audit_entry(values)])
    row = AuditEvent(**values)
    session.add(row)
    session.flush()
    return row


_DEFERRED = "rff_audit_deferred"
_QUEUED = "rff_audit_queued"
_listeners: list[Callable[[], None]] = []


def on_queued(listener: Callable[[], None]) -> Callable[[], None]:
    """Call ``listener()`` after every commit that queued outbox events in this process (the chainer's wake-up);
    returns a function that removes it."""
    _listeners.append(listener)
    return lambda: _listeners.remove(listener) if listener in _listeners else None


def take_deferred(session: Session) -> list[dict[str, Any]]:
    """The outbox rows of the events deferred on ``session`` so far, for a caller that writes them itself, in a
    statement of its own transaction (the intake inserts them with its batch's rows,
    :func:`service.bulk.insert_tables`); the chainer is still woken after the commit. What is deferred later is
    written at commit as usual."""
    pending = session.info.pop(_DEFERRED, None) or []
    if pending:
        session.info[_QUEUED] = True
    return pending


@event.listens_for(Session, "before_commit")
def _write_deferred(session: Session) -> None:
    pending = take_deferred(session)
    if pending:
        insert_rows(session, AuditOutbox.__table__, pending)  # one statement for the transaction's events


@event.listens_for(Session, "after_commit")
def _notify_queued(session: Session) -> None:
    if session.info.pop(_QUEUED, False):
        for listener in list(_listeners):
            listener()


@event.listens_for(Session, "after_rollback")
def _drop_deferred(session: Session) -> None:
    session.info.pop(_DEFERRED, None)
    session.info.pop(_QUEUED, None)


# Built once and reused: the chainer runs them several times a second, and building a statement (and its cache
# key) cost SQLAlchemy more than running it.
# populate_existing: a head loaded by an earlier transaction of this session must not be trusted.
_HEAD_FOR_UPDATE = (select(AuditChainHead).where(AuditChainHead.chain == CHAIN).with_for_update()
                    .execution_options(populate_existing=True))
# In position order on purpose: the first row of the primary-key index. A bare LIMIT 1 lets PostgreSQL scan the
# heap from its start, through every deleted (chained) row that vacuum has not yet removed: with autovacuum
# lagging under load (or off), that probe cost 2–4 ms per poll and grew with every request.
_ANY_PENDING = select(AuditOutbox.position).order_by(AuditOutbox.position).limit(1)


@functools.cache
def _take_oldest(batch: int) -> Delete:
    """Delete the ``batch`` oldest outbox rows, returning them (in no particular order)."""
    oldest = select(AuditOutbox.position).order_by(AuditOutbox.position).limit(batch)
    return (delete(AuditOutbox.__table__).where(AuditOutbox.position.in_(oldest))
            .returning(AuditOutbox.position, *_OUTBOX_FIELDS))


def lock_head(session: Session) -> AuditChainHead:
    """The chain head, locked for the rest of this transaction."""
    head = session.execute(_HEAD_FOR_UPDATE).scalar_one_or_none()
    if head is None:  # a database created without the migration's seed row (tests on create_all)
        head = AuditChainHead(chain=CHAIN, last_seq=0, last_hash=GENESIS)
        session.add(head)
        session.flush()
    return head


def _chained_row(head: AuditChainHead, fields: dict[str, Any]) -> dict[str, Any]:
    """The next event's column values after ``head`` (hash included); advances ``head`` in memory."""
    row = {name: fields[name] for name in _HASHED_FIELDS if name not in ("seq", "prev_hash")}
    row.update(seq=head.last_seq + 1, prev_hash=head.last_hash)
    row["hash"] = event_hash(row)
    head.last_seq, head.last_hash = row["seq"], row["hash"]
    return row


_OUTBOX_FIELDS = [c for c in AuditOutbox.__table__.columns if c.name != "position"]


def _chain_outbox(session: Session, head: AuditChainHead, limit: int | None = None) -> int:
    """Chain outbox rows (oldest first) after ``head``, which the caller holds locked; returns how many.
    Without ``limit``, every row visible now."""
    chained = 0
    while limit is None or chained < limit:
        batch = CHAIN_BATCH if limit is None else min(CHAIN_BATCH, limit - chained)
        # Taken and deleted in one statement (the head lock keeps other chainers out until we commit); RETURNING
        # gives no order, so the rows are put back in position order here.
        taken = session.execute(_take_oldest(batch)).mappings().all()
        if not taken:
            break
        rows = sorted(taken, key=lambda r: r["position"])
        size_before = head.last_seq
        chained_rows = [_chained_row(head, dict(r)) for r in rows]
        insert_rows(session, AuditEvent.__table__, chained_rows)
        append_entries(session, size_before, chained_rows)
        chained += len(rows)
        if len(rows) < batch:
            break
    if chained:
        session.flush()  # the head's new seq and hash
    return chained


def any_pending(db: Session | Connection) -> bool:
    """Whether the outbox holds an event not yet chained."""
    return db.execute(_ANY_PENDING).first() is not None


def chain_pending(session: Session, *, limit: int | None = CHAIN_BATCH) -> int:
    """Move up to ``limit`` outbox rows (None: all visible now) into the chain in the caller's transaction;
    returns how many. Takes the head lock (until the caller commits) only when something is pending."""
    if not any_pending(session):
        return 0
    return _chain_outbox(session, lock_head(session), limit)


def pending_count(session: Session) -> int:
    """Events committed to the outbox and not yet chained."""
    return int(session.execute(select(func.count()).select_from(AuditOutbox)).scalar_one())


@dataclass(frozen=True)
class ChainVerification:
    """Result of recomputing the chain. ``first_bad_seq`` is the first row whose check failed (None if ok)."""

    ok: bool
    checked: int
    head_seq: int
    head_hash: str
    first_bad_seq: int | None = None
    reason: str | None = None
    pending: int = 0
    """Events committed to the outbox but not yet chained when the check ran (not covered by it)."""
    scope: str = "global"
    """``global``: the whole chain's figures; ``tenant``: one tenant's share of them (:func:`for_tenant`)."""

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
    """Recompute every hash in seq order and check the links and the head; stops at the first bad row.

    The rows checked are those up to the head as read first: events chained while the check runs are not
    covered, and are not mistaken for rows inserted behind the head's back.
    """
    head_seq, head_hash = _head_now(session)
    pending = pending_count(session)
    expected_seq, expected_prev, checked = 1, GENESIS, 0
    while True:
        rows = session.execute(
            select(AuditEvent).where(AuditEvent.seq >= expected_seq, AuditEvent.seq <= head_seq)
            .order_by(AuditEvent.seq).limit(batch)
        ).scalars().all()
        if not rows:
            break
        before = expected_seq
        expected_seq, expected_prev, reason, bad = _verify_rows(rows, expected_seq, expected_prev)
        checked += expected_seq - before
        if reason is not None:
            return ChainVerification(False, checked, head_seq, head_hash, bad, reason, pending)
        session.expunge_all()
    last_seq = expected_seq - 1
    if last_seq != head_seq or expected_prev != head_hash:
        return ChainVerification(False, checked, head_seq, head_hash, last_seq + 1,
                                 f"the chain ends at row {last_seq} but the head records row {head_seq}: rows were "
                                 "removed from the end or the head was altered", pending)
    beyond = session.execute(select(func.max(AuditEvent.seq))).scalar_one()
    if beyond is not None and beyond > head_seq and beyond > _head_now(session)[0]:
        return ChainVerification(False, checked, head_seq, head_hash, head_seq + 1,
                                 f"rows {head_seq + 1}…{beyond} lie beyond the chain head: they were inserted "
                                 "without the head being moved", pending)
    return ChainVerification(True, checked, head_seq, head_hash, pending=pending)


TENANT_BREAK_REASON = ("the chain is broken outside this tenant's events; the deployment's operator can locate the "
                       "break ('rff-service verify-audit')")


def for_tenant(session: Session, result: ChainVerification, tenant_id: str) -> ChainVerification:
    """What one tenant may see of a verification of the (deployment-wide) chain: whether it verified, how many of
    *its* events the check covered, its newest covered event as the head, its own pending events, and the bad row
    only when that row is its own event. Other tenants' activity (the global head, event counts, where their rows
    broke) stays hidden; the chain's integrity, one bit, is everyone's business."""
    covered = result.head_seq if result.ok else (result.first_bad_seq or 1) - 1
    count, newest = session.execute(select(func.count(), func.max(AuditEvent.seq))
                                    .where(AuditEvent.tenant_id == tenant_id, AuditEvent.seq <= covered)).one()
    head_hash = GENESIS if newest is None else session.execute(
        select(AuditEvent.hash).where(AuditEvent.seq == newest)).scalar_one()
    first_bad, reason = None, None
    if not result.ok:
        owner = session.execute(select(AuditEvent.tenant_id).where(AuditEvent.seq == result.first_bad_seq)).scalar()
        if owner == tenant_id:
            first_bad, reason = result.first_bad_seq, result.reason
        else:
            reason = TENANT_BREAK_REASON
    pending = int(session.execute(select(func.count()).select_from(AuditOutbox)
                                  .where(AuditOutbox.tenant_id == tenant_id)).scalar_one())
    return ChainVerification(result.ok, int(count), newest or 0, head_hash, first_bad, reason, pending, "tenant")


def _head_now(session: Session) -> tuple[int, str]:
    row = session.execute(select(AuditChainHead.last_seq, AuditChainHead.last_hash)
                          .where(AuditChainHead.chain == CHAIN)).first()
    return (row[0], row[1]) if row else (0, GENESIS)
