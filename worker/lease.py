"""Job leases in the database: which worker process runs a job, and until when it is presumed alive.

A job is *leased* while ``status = running`` and ``lease_expires_at`` is in the future; the lease names its owner
(``hostname:pid:task id``). The claim takes the lease in the same transaction that locks the job row; the
:class:`Heartbeat` thread renews it every ``lease_s / 3`` (a single long gradient step may outlast any progress
throttle) and the progress writer renews it too. Every renewal is a conditional ``UPDATE … WHERE lease_owner =
me AND status = running``: zero rows means the lease was taken away (the sweeper requeued the job, or another
worker took it over after it expired), and the holder must stop without writing results.

A lease that expired is not proof that its holder is dead — only that it stopped renewing. Result writing
therefore re-checks ownership under a row lock (:mod:`worker.results`).
"""

from __future__ import annotations

import logging
import os
import socket
import threading
from collections.abc import Sequence
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import update

from service.db import session_scope
from service.models import Job, JobStatus, utcnow
from service.notify.outbox import request_changed
from service.settings import Settings

__all__ = ["Heartbeat", "LeaseLost", "is_live", "lease_deadline", "make_owner", "renew", "take"]

log = logging.getLogger(__name__)

_OWNER_MAX = 200  # Job.lease_owner column width


class LeaseLost(RuntimeError):
    """This process no longer holds the job's lease: stop, and write nothing."""


def make_owner(task_id: str | None) -> str:
    """``hostname:pid:task id`` — unique per delivery, so a redelivered message never mistakes itself for the
    original holder."""
    return f"{socket.gethostname()}:{os.getpid()}:{task_id or 'direct'}"[:_OWNER_MAX]


def lease_deadline(settings: Settings, now: datetime) -> datetime:
    return now + timedelta(seconds=settings.lease_s)


def is_live(job: Job, now: datetime) -> bool:
    """Is ``job`` running under a lease that has not expired?"""
    return job.status == JobStatus.RUNNING and job.lease_expires_at is not None and job.lease_expires_at > now


def take(job: Job, owner: str, settings: Settings, now: datetime, *, phase: str) -> None:
    """Lease ``job`` to ``owner`` (caller holds the row lock and commits): one more attempt starts now."""
    job.status = JobStatus.RUNNING
    job.lease_owner = owner
    job.lease_expires_at = lease_deadline(settings, now)
    job.attempts += 1
    job.phase = phase
    job.progress = 0.0
    job.eta_s = None
    job.error = None
    job.started_at = now
    request_changed(job)


def renew(settings: Settings, job_ids: Sequence[str], owner: str, **fields: Any) -> bool:
    """Extend the lease of ``job_ids`` held by ``owner`` (and set ``fields``, e.g. phase/progress/eta_s, in the
    same statement). False if any of them is no longer ours."""
    now = utcnow()
    with session_scope(settings) as session:
        result = session.execute(
            update(Job)
            .where(Job.id.in_(list(job_ids)), Job.lease_owner == owner, Job.status == JobStatus.RUNNING)
            .values(lease_expires_at=lease_deadline(settings, now), **fields)
            .execution_options(synchronize_session=False)
        )
        return result.rowcount == len(job_ids)  # type: ignore[attr-defined]


class Heartbeat:
    """A daemon thread renewing a lease every ``lease_s / 3`` until :meth:`stop`; sets :attr:`lost` if a renewal
    finds the lease gone. Database errors are logged and retried at the next beat (the lease has two more)."""

    def __init__(self, settings: Settings, job_ids: Sequence[str], owner: str) -> None:
        self.settings = settings
        self.job_ids = tuple(job_ids)
        self.owner = owner
        self.interval_s = settings.lease_s / 3
        self.lost = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"lease-heartbeat-{self.job_ids[0]}", daemon=True)

    def start(self) -> Heartbeat:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=self.interval_s + 5)

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                if not renew(self.settings, self.job_ids, self.owner):
                    if not self._stop.is_set():
                        log.warning("lease of job %s lost by %s", self.job_ids[0], self.owner)
                        self.lost.set()
                    return
            except Exception:
                log.exception("lease renewal of job %s failed; retrying at the next beat", self.job_ids[0])
