"""The API process's audit chainer: a thread that moves outbox events into the hash chain in batches.

Deletion requests commit their audit events to ``audit_outbox`` (see :mod:`service.audit_log`) so that no
request waits for the chain head's lock. This thread is woken after every commit of this process that queued
events, and polls every ``audit_chain_poll_s`` for rows another process left behind (a crash between commit and
chaining); each round chains everything pending, ``audit_chain_batch`` rows per transaction. Under load the
rows of many requests go into one transaction, so the head lock is taken once per batch, not once per request;
after a round that chained something it waits ``audit_chain_min_interval_s`` before the next, so that under load
the events of that interval go together (an idle process's first event is chained at once).
Chainers of several API processes queue for the head like any appender; each chains what is visible when it gets
it, so none chains a row twice.
"""

from __future__ import annotations

import logging
import threading

from service.audit_log import any_pending, chain_pending, on_queued
from service.db import autocommit_connection, session_scope
from service.settings import Settings

__all__ = ["AuditChainer", "chain_all"]

log = logging.getLogger(__name__)


def chain_all(settings: Settings) -> int:
    """Chain every event pending now, one transaction per ``audit_chain_batch`` rows; returns how many.

    Whether anything is pending is read first without a transaction: an idle poll then costs one SELECT, and on
    SQLite it takes no write lock.
    """
    with autocommit_connection(settings) as conn:
        if not any_pending(conn):
            return 0
    total = 0
    while True:
        with session_scope(settings) as session:
            n = chain_pending(session, limit=settings.audit_chain_batch)
        total += n
        if n < settings.audit_chain_batch:
            return total


class AuditChainer:
    """Start with :meth:`start`, stop with :meth:`stop` (chains what is left before it returns)."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._unsubscribe = lambda: None
        self.chained = 0

    def start(self) -> None:
        if self._thread is not None:
            return
        self._unsubscribe = on_queued(self._wake.set)
        self._thread = threading.Thread(target=self._run, name="rff-audit-chainer", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        if self._thread is None:
            return
        self._unsubscribe()
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout)
        self._thread = None

    def _round(self) -> None:
        try:
            self.chained += chain_all(self.settings)
        except Exception:  # the database is away: the events stay in the outbox; the next round retries
            log.exception("audit chainer: chaining failed; retrying at the next round")

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self.settings.audit_chain_poll_s)
            self._wake.clear()
            if self._stop.is_set():
                break
            before = self.chained
            self._round()
            if self.chained > before:
                # Under load, let events gather for a moment: fewer, larger rounds (each costs ~7 statements).
                self._stop.wait(self.settings.audit_chain_min_interval_s)
        self._round()  # what this process queued last
