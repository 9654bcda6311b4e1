"""The sweeper: the database, not the broker, decides which jobs still need a message.

Two kinds of stranded job, found with ``SELECT … FOR UPDATE SKIP LOCKED`` (a row another transaction is claiming
or finishing is left to it) and fixed in one transaction, then re-enqueued after the commit:

* **lost message** — ``pending`` and not (re-)enqueued for ``enqueue_grace_s`` (``enqueued_at`` older, or never
  set and the row older): the broker lost it, or the API's enqueue failed after its commit. The job is sent again.
  A pending job may also simply be waiting behind long jobs in the queue; re-sending it is harmless (the claim
  is idempotent) but wasteful, so each further re-send of the same job waits twice as long (grace · 2ⁿ, n = its
  earlier lost-message recoveries, capped at 2⁶).
* **expired lease** — ``running`` with ``lease_expires_at`` in the past: its worker died (or hung) mid-job. With
  attempts left (``attempts < max_attempts``) it goes back to ``pending`` (lease and merge cleared) and is sent
  again; otherwise it fails as a poison job (``job-lease-expired``), so a job that kills its worker every time
  does not loop forever.

Each sweep first chains the audit events waiting in the outbox (:func:`service.audit_chainer.chain_all`), the
safety net for events an API process committed and could not chain (it died). Every recovery appends a
``job.recovered`` audit event (``reason``: ``message_lost`` | ``lease_expired``), every
poisoned job ``job.failed``. Last, each sweep collects the artifact store's garbage
(:func:`service.lineage.collect_garbage`): the blobs a committed purge recorded whose writer died before deleting
them, and every blob no row references that is older than ``gc_min_age_s`` (left by a killed or failed write; the
age spares writes in flight). :func:`sweep` is a plain function (tests call it directly); ``rff.sweep`` runs it on
worker start and on beat's schedule.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import and_, or_, select

from service.audit_chainer import chain_all
from service.audit_log import append_event
from service.db import session_scope
from service.lineage import collect_garbage
from service.models import AuditEvent, Job, JobStatus, utcnow
from service.queue import enqueue_job
from service.settings import Settings
from service.storage import ArtifactStore
from worker.claim import fail_in_session
from worker.problems import poison_problem

__all__ = ["RECOVERED_EVENT", "SweepReport", "sweep"]

log = logging.getLogger(__name__)

RECOVERED_EVENT = "job.recovered"
ACTOR = "sweeper"
_MAX_BACKOFF_EXP = 6


@dataclass(frozen=True)
class SweepReport:
    """Job IDs per outcome of one sweep."""

    message_lost: list[str] = field(default_factory=list)
    lease_expired: list[str] = field(default_factory=list)
    poisoned: list[str] = field(default_factory=list)
    enqueue_failed: list[str] = field(default_factory=list)
    blobs_collected: list[str] = field(default_factory=list)
    """Digests of the unreferenced blobs this sweep deleted from the artifact store."""

    def as_dict(self) -> dict[str, Any]:
        counts = {k: len(v) for k, v in asdict(self).items()}
        return {**asdict(self), "counts": counts}


def _lost_message_counts(session: Any, job_ids: list[str]) -> Counter[str]:
    if not job_ids:
        return Counter()
    rows = session.execute(select(AuditEvent.job_id, AuditEvent.payload).where(
        AuditEvent.event_type == RECOVERED_EVENT, AuditEvent.job_id.in_(job_ids))).all()
    return Counter(job_id for job_id, payload in rows if (payload or {}).get("reason") == "message_lost")


def sweep(settings: Settings, *, now: datetime | None = None,
          enqueue: Callable[[Settings, str], None] = enqueue_job) -> SweepReport:
    """One sweep (see the module docstring); returns what it did."""
    now = now or utcnow()
    grace = timedelta(seconds=settings.enqueue_grace_s)
    report = SweepReport()
    chained = chain_all(settings)
    if chained:
        log.info("sweep: chained %d audit events left in the outbox", chained)
    with session_scope(settings) as session:
        stale = session.execute(select(Job).where(
            Job.status == JobStatus.PENDING, Job.merged_into_job_id.is_(None),
            or_(Job.enqueued_at < now - grace, and_(Job.enqueued_at.is_(None), Job.created_at < now - grace)),
        ).order_by(Job.created_at).with_for_update(skip_locked=True)).scalars().all()
        earlier = _lost_message_counts(session, [j.id for j in stale])
        for job in stale:
            since = job.enqueued_at or job.created_at
            if now - since < grace * (2 ** min(earlier[job.id], _MAX_BACKOFF_EXP)):
                continue
            append_event(session, tenant_id=job.tenant_id, event_type=RECOVERED_EVENT, actor=ACTOR,
                         model_id=job.model_id, request_id=job.deletion_request_id, job_id=job.id,
                         payload={"reason": "message_lost", "previous_enqueued_at": since.isoformat(),
                                  "resend": earlier[job.id] + 1})
            job.enqueued_at = now
            report.message_lost.append(job.id)

        expired = session.execute(select(Job).where(
            Job.status == JobStatus.RUNNING,
            or_(Job.lease_expires_at < now, Job.lease_expires_at.is_(None)),
        ).order_by(Job.created_at).with_for_update(skip_locked=True)).scalars().all()
        for job in expired:
            if job.attempts >= settings.max_attempts:
                fail_in_session(session, job, poison_problem(job.attempts, settings.max_attempts, job.lease_owner),
                                now)
                report.poisoned.append(job.id)
                continue
            append_event(session, tenant_id=job.tenant_id, event_type=RECOVERED_EVENT, actor=ACTOR,
                         model_id=job.model_id, request_id=job.deletion_request_id, job_id=job.id,
                         payload={"reason": "lease_expired", "attempts": job.attempts,
                                  "previous_lease_owner": job.lease_owner,
                                  "lease_expired_at": None if job.lease_expires_at is None
                                  else job.lease_expires_at.isoformat(),
                                  "merged_into_job_id": job.merged_into_job_id, "phase": job.phase})
            job.status, job.phase, job.eta_s = JobStatus.PENDING, "requeued", None
            job.lease_owner, job.lease_expires_at, job.merged_into_job_id = None, None, None
            job.enqueued_at = now
            report.lease_expired.append(job.id)
    for job_id in (*report.message_lost, *report.lease_expired):
        try:
            enqueue(settings, job_id)
        except Exception:  # enqueued_at is already bumped: the next sweep after the grace period tries again
            log.exception("sweeper could not enqueue job %s", job_id)
            report.enqueue_failed.append(job_id)
    try:
        with session_scope(settings) as session:
            report.blobs_collected.extend(collect_garbage(session, ArtifactStore(settings.resolved_artifact_root),
                                                          min_age_s=settings.gc_min_age_s))
    except Exception:  # the job recovery above is done and committed; the next sweep collects again
        log.exception("sweeper could not collect the artifact store's garbage")
    if report.message_lost or report.lease_expired or report.poisoned or report.blobs_collected:
        log.info("sweep: %s", {k: len(v) for k, v in asdict(report).items()})
    return report
