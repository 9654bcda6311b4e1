"""The ``purge`` job of a deletion request: one dataset's copies of the request's trajectories that no model is
trained on, purged directly (nothing to unlearn) in ONE transaction, the blobs deleted after it commits.

The intake writes one such job per dataset holding a copy no current model version is trained on
(:mod:`service.api.intake`). A delivery (:func:`run_purge`, reached through :func:`worker.claim.claim_job`) locks
the job row, then the dataset row, and decides from what still needs the data
(:func:`service.erasure.purge.blockers`):

* an unfinished job on the dataset (a training job on the version, an unlearning job of the dataset's models)
  → **defer**: the job stays pending and is re-sent with a countdown, as a job waiting for its busy model is;
* a model version now trained on the copies (trained after the request was accepted) → **fail** with
  ``model-trained-meanwhile``, nothing purged (a new request unlearns them from that model);
* otherwise → **purge** (:func:`service.erasure.purge.purge_rows`: the line's next version without them, older
  versions' bundles emptied, raw IDs nulled), a ``purge.completed`` audit event and the job's certificate
  anchored on it, the job succeeded, the doomed blobs recorded in ``blob_deletions`` — all one transaction.

After the commit the blobs are deleted (:func:`service.lineage.drain_blob_deletions`, by ``worker.runner`` as after an
unlearning run, with the same ``RFF_TEST_PAUSE_AFTER_COMMIT`` hook); a crash before that leaves
the records to the sweeper, a crash before the commit leaves the job pending (the message is redelivered, or the
sweeper re-sends it) and the blobs the rolled-back write stored unreferenced (removed at once on an error, by the
sweeper's collection after a kill). No lease is taken: the transaction's row locks are the job's ownership, so a
second delivery waits and then finds the job finished. Each delivery's claim counts an attempt (committed before
the purge starts; a deferral gives it back), so a purge that kills its worker every time fails as a poison job
after ``max_attempts``, as a leased job does.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.audit_log import append_event
from service.db import session_scope
from service.erasure.purge import PURGE, Purged, blockers, purge_rows
from service.lineage import schedule_blob_deletions
from service.models import (
    Certificate,
    Dataset,
    DatasetVersion,
    DeletionRequest,
    DeletionRequestTrajectory,
    Job,
    JobStatus,
    Trajectory,
    TrajectoryStatus,
    new_id,
    utcnow,
)
from service.notify.outbox import request_changed
from service.settings import Settings
from service.storage import ArtifactStore
from worker.certificate import body_sha256, certificate_head, normalise
from worker.claim import defer_delay_s, fail_in_session, job_actor, lock_jobs
from worker.problems import problem, problem_for_exception
from worker.results import KEY_SCHEME, discard_written

__all__ = ["PURGE", "PurgeOutcome", "run_purge"]

log = logging.getLogger(__name__)

NO_MODEL_VERDICT = {"membership": None,
                    "reason": "no model version was trained on this copy: its raw data was purged, nothing to unlearn"}


@dataclass(frozen=True)
class PurgeOutcome:
    """``skip`` | ``defer`` | ``failed`` | ``succeeded``, why, and the countdown of a deferral."""

    action: str
    reason: str
    retry_in_s: float | None = None
    blobs_scheduled: bool = False
    """The committed purge recorded blobs to delete: the caller deletes them now (``worker.runner``)."""


def _dataset_ref(version: DatasetVersion | None) -> dict[str, Any] | None:
    if version is None:
        return None
    return {"version_id": version.id, "version": version.version, "fingerprint": version.fingerprint,
            "num_trajectories": version.num_trajectories}


def _certify(session: Session, job: Job, dataset: Dataset, rows: list[Trajectory], purged: Purged | None,
             head: DatasetVersion, now: datetime) -> Certificate:
    """The job's certificate body, then its ``purge.completed`` event committing to the body's hash (as
    :func:`worker.results._certify` does for unlearning, so the signed log covers the body)."""
    request = session.get(DeletionRequest, job.deletion_request_id) if job.deletion_request_id else None
    erased = [] if purged is None else purged.erased_keys
    earlier = sorted(t.id_key for t in rows if t.id_key not in set(erased))
    before = head if purged is None else purged.dataset_version_before
    after = head if purged is None else purged.dataset_version_after
    removed = {"purged_dataset_version_ids": [] if purged is None else purged.purged_dataset_version_ids,
               "retained_dataset_version_ids": [] if purged is None else purged.retained_dataset_version_ids,
               "dataset_purged_whole": purged is not None and purged.dataset_version_after is None}
    certificate_id = new_id()
    body = normalise({
        **certificate_head(certificate_id, now, job, request, run_job_id=job.id, merged_into_job_id=None),
        "kind": PURGE,
        "trajectories": {"dataset_id": dataset.id, "key_scheme": KEY_SCHEME,
                         "keyed_hashes": sorted(t.id_key for t in rows), "erased_by_this_job": erased,
                         "erased_earlier": earlier},
        "model": None,
        "dataset": {"id": dataset.id, "name": dataset.name, "before": _dataset_ref(before),
                    "after": _dataset_ref(after), **removed},
        "method": {"name": PURGE, "config": {}},
        "verdict": NO_MODEL_VERDICT,
    })
    digest = body_sha256(body)
    event = append_event(
        session, tenant_id=job.tenant_id, event_type="purge.completed", actor=job_actor(job.id),
        trajectory_keys=erased, request_id=job.deletion_request_id, job_id=job.id,
        payload={"certificate_id": certificate_id, "certificate_sha256": digest, "dataset_id": dataset.id,
                 "dataset_version_before": before.id, "dataset_version_after": None if after is None else after.id,
                 "erased_count": len(erased), "erased_earlier_count": len(earlier), **removed})
    assert event is not None
    certificate = Certificate(id=certificate_id, tenant_id=job.tenant_id, deletion_request_id=job.deletion_request_id,
                              job_id=job.id, body=body, body_sha256=digest, audit_seq=event.seq,
                              audit_hash=event.hash, created_at=now)
    session.add(certificate)
    return certificate


def _request_rows(session: Session, job: Job, dataset_id: str) -> list[Trajectory]:
    return list(session.execute(select(Trajectory).join(
        DeletionRequestTrajectory, DeletionRequestTrajectory.trajectory_id == Trajectory.id).where(
        DeletionRequestTrajectory.request_id == job.deletion_request_id, Trajectory.dataset_id == dataset_id)
        .order_by(Trajectory.position)).scalars())


def _purge_in(session: Session, settings: Settings, store: ArtifactStore, job_id: str, written: set[str],
              now: datetime) -> tuple[PurgeOutcome, bool]:
    """The transaction's work; returns the outcome and whether blobs were scheduled for deletion."""
    jobs = lock_jobs(session, [job_id])
    if not jobs:
        return PurgeOutcome("skip", "no such job"), False
    job = jobs[0]
    if job.status != JobStatus.PENDING:
        return PurgeOutcome("skip", f"job is already {job.status}"), False
    head = session.get(DatasetVersion, job.dataset_version_id) if job.dataset_version_id else None
    dataset = session.get(Dataset, head.dataset_id) if head is not None else None
    if head is None or dataset is None or job.deletion_request_id is None:
        fail_in_session(session, job, problem("job-input-rejected", "the purge job names no dataset version or "
                                                                    "no deletion request"), now)
        return PurgeOutcome("failed", "no dataset version or request"), False
    session.execute(select(Dataset.id).where(Dataset.id == dataset.id).with_for_update())
    rows = _request_rows(session, job, dataset.id)
    live = [t for t in rows if t.status == TrajectoryStatus.ACTIVE]
    blocking = blockers(session, dataset, live, exclude_jobs=[job.id]) if live else None
    if blocking is not None and blocking.models:
        ids = [mv.id for mv in blocking.models]
        fail_in_session(session, job, problem(
            "model-trained-meanwhile",
            f"{len(ids)} model version(s) are now trained on data holding {len(live)} of the request's copies in "
            f"dataset {dataset.id} ({', '.join(ids)}); nothing was purged — a new deletion request unlearns them",
            model_version_ids=ids), now)
        return PurgeOutcome("failed", "a model was trained on the data meanwhile"), False
    if blocking is not None and blocking.jobs:
        job.enqueued_at = now  # the re-send below is this job's message now: the sweeper must not add one
        job.attempts = max(0, job.attempts - 1)  # waiting is not a crash (the claim counted this delivery)
        return PurgeOutcome("defer", f"dataset {dataset.id} is in use by job {blocking.jobs[0].id}",
                            retry_in_s=defer_delay_s(settings)), False
    job.started_at = now
    purged = None
    if live:
        purged = purge_rows(session, store, settings, tenant_id=job.tenant_id, dataset=dataset, rows=live,
                            request_id=job.deletion_request_id, job_id=job.id, actor=job_actor(job.id),
                            written=written)
    certificate = _certify(session, job, dataset, rows, purged, head, now)
    doomed = [] if purged is None else purged.doomed_blobs
    after = head if purged is None else purged.dataset_version_after
    job.status, job.phase, job.progress, job.eta_s = JobStatus.SUCCEEDED, "completed", 1.0, 0.0
    job.finished_at, job.error = now, None
    request_changed(job)  # its request's status callback, written with this transaction (service.notify.outbox)
    job.dataset_version_id = head.id if after is None else after.id
    job.result = normalise({
        "certificate_id": certificate.id, "output_dataset_version_id": None if after is None else after.id,
        "erased_count": 0 if purged is None else len(purged.erased_keys),
        "purged_dataset_version_ids": [] if purged is None else purged.purged_dataset_version_ids,
        "dataset_purged_whole": after is None, "blobs_purged": len(doomed), "verdict": NO_MODEL_VERDICT,
        "phases": []})
    schedule_blob_deletions(session, doomed, job_id=job.id)
    session.flush()
    return PurgeOutcome("succeeded", f"{len(live)} copies purged from dataset {dataset.id}"), bool(doomed)


def run_purge(settings: Settings, job_id: str) -> PurgeOutcome:
    """One delivery of purge job ``job_id`` (see the module docstring), up to its commit: the caller then deletes
    the blobs it recorded (:func:`service.lineage.drain_blob_deletions`)."""
    store = ArtifactStore.from_settings(settings)
    written: set[str] = set()
    now = utcnow()
    try:
        with session_scope(settings) as session:
            outcome, scheduled = _purge_in(session, settings, store, job_id, written, now)
    except Exception as exc:
        log.exception("purge job %s failed", job_id)
        discard_written(settings, store, written)
        with session_scope(settings) as session:
            jobs = lock_jobs(session, [job_id])
            if jobs and jobs[0].status == JobStatus.PENDING:
                fail_in_session(session, jobs[0], problem_for_exception(exc, phase="purging"), utcnow())
        return PurgeOutcome("failed", f"{type(exc).__name__}: {exc}")
    return PurgeOutcome(outcome.action, outcome.reason, outcome.retry_in_s, blobs_scheduled=scheduled)
