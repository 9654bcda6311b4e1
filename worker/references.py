"""The follow-up job that builds an unlearned model version's reference set, after its deletion job committed.

The calibrated membership audit scores a request against a reference set of the base version
(:mod:`service.reference_sets`). A train job builds its version's set; an unlearning job's new version cannot
inherit its parent's, whose reference agents trained on the trajectories just erased (the purge removes that set
with the weights: it is a copy of personal data). Building the new version's set costs as much as training the
references from scratch (minutes), and nothing in it depends on a later request, so it is not done inside the
next request but right after the one that created the version:

* **created with the result** — :func:`create_reference_job` adds a job of kind ``references`` (method
  ``reference-set``; ``base_version_id`` = the new version, ``dataset_version_id`` = its data, ``config`` = the
  reference settings of the deployment) in the unlearning result's own transaction, so a committed version
  always has its follow-up; the runner sends it right after the commit, and the sweeper re-sends it if that
  message is lost (the job row is the state, as for every job). It is an ordinary job in the API
  (``GET /v1/jobs/{id}``, ``?kind=references``) with its phases (``materializing``, ``loading``, ``references``,
  ``writing-results``) and ETA from earlier jobs of its kind (:mod:`worker.eta`). The deletion job's result names
  it (``reference_job_id``).
* **idempotent, crash-safe** — it is claimed like any job (per-model serialisation, lease, attempts, sweeper;
  :mod:`worker.claim`), and the claim and the write both re-check the target (:func:`obsolete_reason`): a version
  that already has its set completes at once without work; a version that is no longer the model's newest, whose
  weights or data were purged, is never given a set (the job ends ``cancelled``, phase ``superseded``). A killed
  attempt leaves no row; the blobs it may have stored are unreferenced and collected by the sweeper.
* **never resurrects a purged set** — the write takes the model row's lock first, as an unlearning result write
  does, so the two serialise: either the set is stored before the purge (which then removes it with the version)
  or the purge ran first and the version has no weights (nothing is stored). An unlearning run that supersedes a
  version whose follow-up has not run yet cancels it in its own transaction (:func:`supersede_reference_jobs`),
  before its purge: a pending job's dataset version counts as still needed, and must not keep erased data.

**A request that arrives before the follow-up finished waits for it** (documented choice): the claim of an
unlearning job whose base version has no set, while that version's follow-up is pending or running, defers the
job (``defer``, the same countdown as for a busy model; the follow-up re-sends the waiting jobs of its model
when it finishes, so they start at once). Waiting costs the request at most what building the set in-request
would (the follow-up has a head start, and it stores the set for every later request, where an in-request build
would be discarded with the version it audits). When there is no follow-up to wait for (membership audit off at
the time, the follow-up failed or was cancelled) the request builds the set in-request, as before.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.audit_log import append_event
from service.lineage import newest_model_version
from service.models import DatasetVersion, Job, JobStatus, Model, ModelVersion, utcnow
from service.reference_sets import put_reference_set
from service.settings import Settings
from service.storage import ArtifactStore
from worker.claim import RunPlan, job_actor, lock_jobs
from worker.lease import LeaseLost
from worker.results import _transaction as result_transaction
from worker.results import normalise
from worker.specs import reference_options, unlearn_options, version_shadow_options

__all__ = [
    "METHOD",
    "REFERENCES",
    "ReferencesWritten",
    "create_reference_job",
    "finish_obsolete",
    "obsolete_reason",
    "supersede_reference_jobs",
    "waiting_for",
    "write_reference_results",
]

log = logging.getLogger(__name__)

REFERENCES = "references"
"""Job kind of the follow-up."""

METHOD = "reference-set"
"""Its ``Job.method`` (ETA samples are per kind and method)."""

_OPEN = (JobStatus.PENDING, JobStatus.RUNNING)


@dataclass(frozen=True)
class ReferencesWritten:
    """What the follow-up's write did — ``stored`` (the set is the version's now), ``succeeded`` (it had one) or
    ``cancelled`` (obsolete) — and the pending unlearning jobs of the model to wake (they may wait for the set)."""

    action: str
    version_id: str
    reason: str
    wake: tuple[str, ...]


def create_reference_job(session: Session, settings: Settings, *, version: ModelVersion,
                         dataset_version: DatasetVersion, created_by: Job, now: datetime) -> Job | None:
    """The follow-up job for ``version`` (in the caller's transaction), or None when the deployment's membership
    audit is off (no request would use the set)."""
    options: dict[str, Any] | None = reference_options(settings)
    if options is None:
        return None
    shadows = version_shadow_options(settings)
    if shadows is not None:  # TrajAuditor's shadows of the version, stored in the same bundle
        options["shadows"] = shadows
    job = Job(tenant_id=version.tenant_id, kind=REFERENCES, model_id=version.model_id, base_version_id=version.id,
              dataset_version_id=dataset_version.id, method=METHOD, config=options, enqueued_at=now, created_at=now)
    session.add(job)
    session.flush()
    append_event(session, tenant_id=job.tenant_id, event_type="job.created", actor=job_actor(created_by.id),
                 model_id=job.model_id, model_version_id=version.id, job_id=job.id,
                 payload={"kind": REFERENCES, "method": METHOD, "dataset_version_id": dataset_version.id,
                          "follow_up_of_job_id": created_by.id, **options})
    return job


def supersede_reference_jobs(session: Session, version_ids: list[str], *, by_job_id: str, now: datetime) -> list[str]:
    """Cancel the open follow-ups of ``version_ids`` (versions an unlearning run in this transaction supersedes):
    their sets would be purged with the versions. Returns their IDs."""
    if not version_ids:
        return []
    jobs = session.execute(select(Job).where(Job.kind == REFERENCES, Job.base_version_id.in_(version_ids),
                                             Job.status.in_(_OPEN)).with_for_update()).scalars().all()
    for job in jobs:
        finish_obsolete(session, job, f"model version {job.base_version_id} was superseded by job {by_job_id}", now)
    return [j.id for j in jobs]


def obsolete_reason(session: Session, version: ModelVersion | None) -> tuple[str, str] | None:
    """Why the follow-up for ``version`` must not build a set — ``("succeeded", why)`` when it has one already,
    ``("cancelled", why)`` when it is superseded or purged — or None when it should."""
    if version is None:
        return "cancelled", "the job names no model version"
    if version.reference_bundle:
        return "succeeded", f"model version {version.id} already has its reference set"
    if not version.bundle or version.purged_at is not None:
        return "cancelled", f"model version {version.id} was purged"
    newest = newest_model_version(session, version.model_id)
    if newest is None or newest.id != version.id:
        return "cancelled", (f"model version {version.id} was superseded by version "
                             f"{getattr(newest, 'version', None)}")
    dv = session.get(DatasetVersion, version.dataset_version_id) if version.dataset_version_id else None
    if dv is None or dv.bundle is None:
        return "cancelled", f"the data of model version {version.id} was purged"
    return None


def finish_obsolete(session: Session, job: Job, reason: str, now: datetime, *,
                    status: str = JobStatus.CANCELLED) -> None:
    """End a follow-up without work: ``succeeded`` (the set exists) or ``cancelled`` (phase ``superseded``)."""
    job.status, job.finished_at, job.eta_s = status, now, None
    job.phase = "completed" if status == JobStatus.SUCCEEDED else "superseded"
    job.progress = 1.0 if status == JobStatus.SUCCEEDED else job.progress
    job.lease_owner, job.lease_expires_at = None, None
    job.result = {**(job.result or {}), "skipped": True, "reason": reason, "phases": []}
    append_event(session, tenant_id=job.tenant_id, event_type=f"job.{status}", actor=job_actor(job.id),
                 model_id=job.model_id, model_version_id=job.base_version_id, job_id=job.id,
                 payload={"kind": REFERENCES, "reason": reason})


def waiting_for(session: Session, settings: Settings, job: Job, base: ModelVersion) -> str | None:
    """The open follow-up an unlearning ``job`` on ``base`` should wait for (see the module docstring), else None."""
    if base.reference_bundle:
        return None
    options = unlearn_options(job.config, settings)
    if not (options.audit and options.audit_overrides.get("membership")) or \
            options.audit_overrides.get("reference_dir"):
        return None
    return session.execute(select(Job.id).where(Job.kind == REFERENCES, Job.base_version_id == base.id,
                                                Job.status.in_(_OPEN)).limit(1)).scalar_one_or_none()


def _waiting_jobs(session: Session, model_id: str) -> tuple[str, ...]:
    return tuple(session.execute(select(Job.id).where(
        Job.model_id == model_id, Job.kind == "unlearn", Job.status == JobStatus.PENDING,
        Job.merged_into_job_id.is_(None)).order_by(Job.created_at, Job.id)).scalars())


def write_reference_results(settings: Settings, store: ArtifactStore, plan: RunPlan, output: Any,
                            phases: list[dict[str, Any]]) -> ReferencesWritten:
    """Store an ``rff_core.jobs.ReferenceJobOutput`` as the version's set, under the model lock, unless the version
    became obsolete while it was built (then nothing is stored and the job ends without it). One transaction; a
    failed write removes the blobs it stored (:func:`worker.results.discard_written`)."""
    done = result_transaction(settings, store, lambda session, written: _write(session, store, plan, output, phases,
                                                                               written))
    log.info("job %s: %s (model version %s)", plan.job_id, done.reason, done.version_id)
    return done


def _write(session: Session, store: ArtifactStore, plan: RunPlan, output: Any, phases: list[dict[str, Any]],
           written: set[str]) -> ReferencesWritten:
    assert plan.base_version is not None
    now = utcnow()
    session.execute(select(Model.id).where(Model.id == plan.model_id).with_for_update())
    jobs = lock_jobs(session, [plan.job_id])
    if not jobs or jobs[0].status != JobStatus.RUNNING or jobs[0].lease_owner != plan.owner:
        raise LeaseLost(f"job {plan.job_id} is no longer leased to {plan.owner}")
    job = jobs[0]
    version = session.execute(select(ModelVersion).where(ModelVersion.id == plan.base_version.id)
                              .execution_options(populate_existing=True)).scalar_one()
    obsolete = obsolete_reason(session, version)
    if obsolete is not None:
        finish_obsolete(session, job, obsolete[1], now, status=obsolete[0])
        return ReferencesWritten(obsolete[0], version.id, obsolete[1], _waiting_jobs(session, plan.model_id))
    version.reference_bundle = put_reference_set(store, output.reference_dir)
    written.update(version.reference_bundle.values())
    summary = {"fingerprint": output.fingerprint, "count": output.count, "steps": output.steps,
               "population_size": output.population_size, "train_seconds": output.train_seconds,
               "score_seconds": output.score_seconds}
    append_event(session, tenant_id=job.tenant_id, event_type="model.reference_set_built", actor=job_actor(job.id),
                 model_id=job.model_id, model_version_id=version.id, job_id=job.id,
                 payload={"dataset_version_id": version.dataset_version_id, **summary})
    job.status, job.phase, job.progress, job.eta_s = JobStatus.SUCCEEDED, "completed", 1.0, 0.0
    job.finished_at, job.lease_expires_at, job.error = now, None, None
    job.output_version_id = version.id
    job.result = normalise({"model_version_id": version.id, "reference_set": summary,
                            "wall_time_s": output.wall_time_s, "phases": phases})
    session.flush()
    return ReferencesWritten("stored", version.id, "reference set stored", _waiting_jobs(session, plan.model_id))
