"""The audit log's Merkle tree in SQL: leaf ``seq − 1`` is event ``seq``; every perfect subtree's hash is stored.

Each audit event is one leaf, its *entry*: every column the chain hash covers, and that hash::

    entry_n  = { seq, id, tenant_id, created_at, event_type, actor, model_id, model_version_id, request_id, job_id,
                 trajectory_keys, payload, prev_hash, hash }  of event seq n
    leaf_n-1 = JCS(entry_n)   (RFC 8785: any language recomputes it from the entry's JSON)
    tree of size N = MTH(leaf_0 … leaf_N-1)   (:mod:`service.ledger.merkle`)

``audit_tree_nodes`` holds node (ℓ, i) for every perfect subtree completed so far. The writers of the chain
(:mod:`service.audit_log`) call :func:`append_entries` under the chain head's lock, in the transaction that
inserts the events, so the tree always has exactly the chain's size once committed. Appending k events reads the
right edge (≤ log₂ N rows, one statement) and writes about 2k nodes (one statement); a proof reads its
≤ 2⌈log₂ N⌉ nodes in one statement (:class:`SqlNodes`); storage is 2N − popcount(N) rows.

A database upgraded from a release without the table holds events and no nodes: the first append (or
:func:`sync_tree`, which readers run through :func:`service.audit_chainer.chain_all`) computes the missing leaves
from ``audit_events`` under the head lock, 1000 rows at a time.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from typing import Any

import rfc8785
from sqlalchemy import Connection, func, select, tuple_
from sqlalchemy.orm import Session

from service.bulk import insert_rows
from service.ledger.merkle import Frontier, Node, leaf_hash
from service.models import AuditChainHead, AuditEvent, AuditTreeNode

__all__ = ["ENTRY_FIELDS", "SqlNodes", "TreeError", "append_entries", "audit_entry", "entry_leaf", "sync_tree",
           "tree_size"]

ENTRY_FIELDS = ("seq", "id", "tenant_id", "created_at", "event_type", "actor", "model_id", "model_version_id",
                "request_id", "job_id", "trajectory_keys", "payload", "prev_hash", "hash")
_CATCH_UP_BATCH = 1000
_IN_CHUNK = 500


class TreeError(RuntimeError):
    """The stored tree lacks nodes it must have (the table was tampered with)."""


def audit_entry(event: AuditEvent | Mapping[str, Any]) -> dict[str, Any]:
    """The entry of one event (a row or its column values)."""
    if isinstance(event, Mapping):
        return {name: event[name] for name in ENTRY_FIELDS}
    return {name: getattr(event, name) for name in ENTRY_FIELDS}


def entry_leaf(entry: Mapping[str, Any]) -> bytes:
    """The leaf bytes of an entry: its RFC 8785 canonical JSON."""
    return rfc8785.dumps(dict(entry))


class SqlNodes:
    """The stored nodes as a :class:`~service.ledger.merkle.NodeSource`."""

    def __init__(self, db: Session | Connection) -> None:
        self.db = db

    def nodes(self, wanted: Collection[Node]) -> Mapping[Node, bytes]:
        keys = sorted(wanted)
        out: dict[Node, bytes] = {}
        for start in range(0, len(keys), _IN_CHUNK):
            chunk = keys[start:start + _IN_CHUNK]
            rows = self.db.execute(select(AuditTreeNode.level, AuditTreeNode.idx, AuditTreeNode.hash)
                                   .where(tuple_(AuditTreeNode.level, AuditTreeNode.idx).in_(chunk)))
            out.update({(level, idx): bytes.fromhex(digest) for level, idx, digest in rows})
        missing = [n for n in keys if n not in out]
        if missing:
            raise TreeError(f"the audit tree lacks node(s) {missing[:5]}: audit_tree_nodes was altered")
        return out


def tree_size(db: Session | Connection) -> int:
    """How many leaves the stored tree has (its newest leaf's index + 1)."""
    newest = db.execute(select(func.max(AuditTreeNode.idx)).where(AuditTreeNode.level == 0)).scalar_one()
    return 0 if newest is None else int(newest) + 1


def _frontier(db: Session | Connection, size: int) -> Frontier | None:
    """The right edge of the stored tree of ``size`` leaves, or None when the table lacks it."""
    wanted = Frontier.nodes_of(size)
    if not wanted:
        return Frontier(0, {})
    rows = db.execute(select(AuditTreeNode.level, AuditTreeNode.hash)
                      .where(tuple_(AuditTreeNode.level, AuditTreeNode.idx).in_(wanted))).all()
    if len(rows) != len(wanted):
        return None
    return Frontier(size, {level: bytes.fromhex(digest) for level, digest in rows})


def _insert(session: Session, frontier: Frontier, entries: Sequence[Mapping[str, Any]]) -> None:
    rows = [{"level": level, "idx": idx, "hash": digest.hex()}
            for entry in entries for level, idx, digest in frontier.append(leaf_hash(entry_leaf(entry)))]
    insert_rows(session, AuditTreeNode.__table__, rows)


def _catch_up(session: Session, target: int) -> Frontier:
    """Compute the leaves the table lacks up to ``target`` (events already chained); the caller holds the head
    lock. Returns the right edge of the tree of ``target`` leaves."""
    size = tree_size(session)
    frontier = _frontier(session, size)
    if frontier is None or size > target:
        raise TreeError(f"the audit tree's right edge at size {size} is incomplete or beyond the chain's "
                        f"{target} events: audit_tree_nodes was altered")
    while frontier.size < target:
        rows = session.execute(select(AuditEvent).where(AuditEvent.seq > frontier.size, AuditEvent.seq <= target)
                               .order_by(AuditEvent.seq).limit(_CATCH_UP_BATCH)).scalars().all()
        if not rows or rows[0].seq != frontier.size + 1:
            raise TreeError(f"event {frontier.size + 1} is missing from audit_events")
        _insert(session, frontier, [audit_entry(r) for r in rows])
    session.flush()
    return frontier


def append_entries(session: Session, size_before: int, entries: Sequence[Mapping[str, Any]]) -> None:
    """Add the leaves of ``entries`` (events seq size_before + 1 … in order) to the tree, in the caller's
    transaction; the caller holds the chain head's lock and ``size_before`` is the chain's size before them."""
    if not entries:
        return
    frontier = _frontier(session, size_before)
    if frontier is None:
        frontier = _catch_up(session, size_before)
    _insert(session, frontier, entries)


def sync_tree(session: Session) -> int:
    """Bring the tree up to the chain (only ever behind after an upgrade); returns the leaves added."""
    head_seq = session.execute(select(AuditChainHead.last_seq)).scalar()
    size = tree_size(session)
    if head_seq is None or size >= head_seq:
        return 0
    from service.audit_log import lock_head  # the head module appends through this one

    head = lock_head(session)
    return _catch_up(session, head.last_seq).size - size
