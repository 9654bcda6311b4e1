"""Claiming a job: the one transaction that decides whether this delivery runs it, and takes the lease if so.

In order, under row locks (the model row first, then the job rows: the order every worker transaction uses):

1. a finished job, a job merged into another run, or a job running under a live lease → nothing to do
   (idempotent redelivery); a running job whose lease expired is taken over, unless it has used up
   ``max_attempts`` (then it fails as a poison job);
2. per-model serialisation: while another job of the same model runs under a live lease, this one stays pending
   and is re-enqueued with a countdown, so model lineage stays a line;
3. rebase: an unlearning job starts from the model's newest version *now* (``base_version_id``) and that
   version's dataset version, whatever was current when the request was made; its forget set is the request's
   trajectories that this dataset version holds plus those it holds that have left the dataset's line since
   (forgotten on another model: the catch-up of :mod:`service.lineage`, so the result can sit on the line);
4. merge: the other pending unlearning jobs of the same model with the same method and config join this run
   (``merged_into_job_id``); one computation over the union of their forget IDs serves them all;
5. lease: ``running``, owner, expiry, ``attempts += 1``, ``job.started`` / ``job.merged`` audit events.

While the model has a version ``held`` by the utility gate (:mod:`worker.gate`), every other job of the model
waits (``defer``, as for a busy model): no run may start from the held version (it is not live) nor from its base
(the held version would then be a fork if accepted). A pending job carrying an operator's ``accept`` decision is
answered ``accept``: the runner applies it (:func:`worker.results.write_accepted`), no computation.
A job in ``needs_attention`` is skipped (a person decides, not a redelivery). A ``purge`` job (a deletion
request's copies in data no model is trained on) is handed to :mod:`worker.purge`, which needs no model lock and
no lease.

An unlearning job whose base version's reference set is still being built by its follow-up (a ``references`` job,
:mod:`worker.references`) is deferred like one behind a busy model: it waits for the set instead of building
it again. A ``references`` job whose version already has its set, or no longer needs one (superseded, purged),
ends here without work.

A job whose request names no trajectory the model's data still holds (another job already removed them) is
completed right here without computation; a job that cannot run (no model version, purged training data, bad
config) fails here with a problem. Either way nothing is leased.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.audit_log import append_event
from service.db import session_scope
from service.erasure.purge import PURGE
from service.lineage import (
    forget_ids_for_job,
    held_model_version,
    holdout_ids_for_version,
    is_member,
    left_line,
    newest_model_version,
    version_numbers,
)
from service.models import (
    DatasetVersion,
    DeletionRequestTrajectory,
    Job,
    JobStatus,
    Model,
    ModelVersion,
    Trajectory,
    TrajectoryStatus,
    utcnow,
)
from service.notify.outbox import request_changed
from service.security import canonical_json
from service.settings import Settings
from worker import lease
from worker.problems import poison_problem, problem
from worker.specs import JobConfigError, train_options, unlearn_options

__all__ = ["Claim", "RunPlan", "claim_job", "defer_delay_s", "fail_in_session", "job_actor", "lock_jobs"]

log = logging.getLogger(__name__)

UNLEARN = "unlearn"
TRAIN = "train"
REFERENCES = "references"
"""The follow-up that builds an unlearned version's reference set (:mod:`worker.references`)."""


@dataclass(frozen=True)
class RunPlan:
    """What a claimed run computes. ORM rows are detached snapshots taken at claim time."""

    job_id: str
    tenant_id: str
    kind: str
    method: str
    config: dict[str, Any]
    owner: str
    attempt: int
    group: tuple[str, ...]
    """This job first, then the jobs merged into the run."""
    model_id: str
    dataset_version: DatasetVersion
    base_version: ModelVersion | None = None
    forget_ids: tuple[str, ...] = ()
    holdout_ids: tuple[str, ...] = ()


@dataclass(frozen=True)
class Claim:
    """The decision: ``run`` (with a plan), ``skip`` (nothing to do), ``defer`` (model busy or a version held for
    a decision: retry later), ``failed`` (failed at claim time), ``completed`` (nothing left to compute),
    ``accept`` (apply an operator's acceptance of a held run) or ``purge`` (a purge job:
    :func:`worker.purge.run_purge` decides and does it)."""

    action: str
    job_id: str
    reason: str
    plan: RunPlan | None = None
    retry_in_s: float | None = None
    merged: tuple[str, ...] = field(default_factory=tuple)


def job_actor(job_id: str) -> str:
    return f"job:{job_id}"


def defer_delay_s(settings: Settings) -> float:
    """Countdown of a job waiting for its model: a third of a lease (how fast a dead holder is noticed), capped."""
    return float(min(max(2.0, settings.lease_s / 3), 60.0))


def lock_jobs(session: Session, job_ids: Sequence[str]) -> list[Job]:
    """``SELECT … FOR UPDATE`` the jobs (fresh from the database), in the order given."""
    rows = session.execute(select(Job).where(Job.id.in_(list(job_ids))).with_for_update()
                           .execution_options(populate_existing=True)).scalars().all()
    by_id = {j.id: j for j in rows}
    return [by_id[i] for i in job_ids if i in by_id]


def fail_in_session(session: Session, job: Job, error: dict[str, Any], now: datetime) -> None:
    """Mark ``job`` failed with ``error`` and append ``job.failed`` (the caller holds the lock and commits)."""
    job.status = JobStatus.FAILED
    job.error = error
    job.phase = "failed"
    job.eta_s = None
    job.finished_at = now
    job.lease_expires_at = None
    append_event(session, tenant_id=job.tenant_id, event_type="job.failed", actor=job_actor(job.id),
                 model_id=job.model_id, request_id=job.deletion_request_id, job_id=job.id,
                 payload={"attempts": job.attempts, "error": error, "merged_into_job_id": job.merged_into_job_id})
    request_changed(job)


def claim_job(settings: Settings, job_id: str, owner: str, *, now: datetime | None = None) -> Claim:
    """Decide and, for ``run``, lease the job (and its merge partners) in one transaction."""
    now = now or utcnow()
    with session_scope(settings) as session:
        peek = session.get(Job, job_id)
        if peek is None:
            return Claim("skip", job_id, "no such job")
        if peek.model_id is not None:
            # One claimer per model at a time: the busy check, rebase and merge below must not interleave.
            session.execute(select(Model.id).where(Model.id == peek.model_id).with_for_update())
        job = lock_jobs(session, [job_id])[0]
        if job.status in JobStatus.FINISHED:
            return Claim("skip", job_id, f"job is already {job.status}")
        if job.merged_into_job_id is not None:
            return Claim("skip", job_id, f"job is merged into job {job.merged_into_job_id}")
        if job.status == JobStatus.NEEDS_ATTENTION:
            return Claim("skip", job_id, "job waits for an operator's decision")
        if lease.is_live(job, now):
            return Claim("skip", job_id, f"job is running under a live lease held by {job.lease_owner}")
        if job.status == JobStatus.RUNNING and job.attempts >= settings.max_attempts:
            fail_in_session(session, job, poison_problem(job.attempts, settings.max_attempts, job.lease_owner), now)
            return Claim("failed", job_id, "lease expired after the last allowed attempt")
        if job.status not in (JobStatus.PENDING, JobStatus.RUNNING):
            return Claim("skip", job_id, f"job has unexpected status {job.status!r}")
        if job.kind == PURGE:  # no model, no lease: worker.purge runs it in a transaction of its own
            if job.attempts >= settings.max_attempts:  # every delivery so far died inside the purge
                fail_in_session(session, job, poison_problem(job.attempts, settings.max_attempts, None), now)
                return Claim("failed", job_id, "the purge was tried the allowed number of times")
            job.attempts += 1  # committed before the purge runs, so a delivery that kills its worker counts
            return Claim("purge", job_id, "a purge job")
        if job.model_id is None:
            fail_in_session(session, job, problem("job-input-rejected", "the job names no model"), now)
            return Claim("failed", job_id, "no model")
        busy = _busy_holder(session, job, now)
        if busy is not None:
            job.enqueued_at = now  # the re-enqueue below is this job's message now: the sweeper must not add one
            return Claim("defer", job_id, f"model {job.model_id} is busy with job {busy}",
                         retry_in_s=defer_delay_s(settings))
        if job.status == JobStatus.PENDING and ((job.attention or {}).get("decision") or {}).get("action") == "accept":
            return Claim("accept", job_id, "an operator accepted the run's held version")
        held = held_model_version(session, job.model_id)
        if held is not None:
            # Nothing starts from the held version nor from its base while a person decides (either would fork
            # the model's line): the job waits; the decision re-enqueues the model's waiting jobs at once.
            job.enqueued_at = now
            return Claim("defer", job_id, f"model {job.model_id} has version {held.version} held for an "
                                          "operator's decision (utility gate)", retry_in_s=defer_delay_s(settings))
        if job.kind == UNLEARN:
            return _claim_unlearn(session, settings, job, owner, now)
        if job.kind == TRAIN:
            return _claim_train(session, settings, job, owner, now)
        if job.kind == REFERENCES:
            return _claim_references(session, settings, job, owner, now)
        fail_in_session(session, job, problem("unknown-job-kind", f"job kind {job.kind!r} is not one of: "
                                                                  f"{UNLEARN}, {TRAIN}, {PURGE}, {REFERENCES}"), now)
        return Claim("failed", job_id, "unknown kind")


def _busy_holder(session: Session, job: Job, now: datetime) -> str | None:
    """Another job of the same model running under a live lease (merged jobs ride on their run's lease)."""
    return session.execute(select(Job.id).where(
        Job.model_id == job.model_id, Job.id != job.id, Job.status == JobStatus.RUNNING,
        Job.merged_into_job_id.is_(None), Job.lease_expires_at > now).limit(1)).scalar_one_or_none()


def _mergeable(session: Session, job: Job) -> list[Job]:
    """Pending unlearning jobs of the same model with the same method and config, oldest first. Rows another
    transaction holds are skipped (they are being claimed by their own message)."""
    key = canonical_json(job.config or {})
    rows = session.execute(select(Job).where(
        Job.model_id == job.model_id, Job.kind == UNLEARN, Job.status == JobStatus.PENDING,
        Job.merged_into_job_id.is_(None), Job.id != job.id, Job.method == job.method,
    ).order_by(Job.created_at, Job.id).with_for_update(skip_locked=True)).scalars().all()
    return [j for j in rows if canonical_json(j.config or {}) == key and not j.attention]


def _previous_members(session: Session, job: Job) -> list[Job]:
    """Jobs merged into ``job`` by an earlier attempt whose lease expired with it (still pointing at it)."""
    return list(session.execute(select(Job).where(
        Job.merged_into_job_id == job.id, Job.status == JobStatus.RUNNING).order_by(Job.created_at, Job.id)
        .with_for_update()).scalars().all())


def _erased_members(session: Session, job: Job, dv: DatasetVersion) -> list[str]:
    """Keyed hashes of the job's requested trajectories that ``dv`` holds but whose rows are already purged."""
    if job.deletion_request_id is None:
        return []
    numbers = version_numbers(session, dv.dataset_id)
    rows = session.execute(select(Trajectory).join(
        DeletionRequestTrajectory, DeletionRequestTrajectory.trajectory_id == Trajectory.id).where(
        DeletionRequestTrajectory.request_id == job.deletion_request_id, Trajectory.dataset_id == dv.dataset_id,
        Trajectory.status == TrajectoryStatus.DELETED)).scalars().all()
    return sorted({t.id_key for t in rows if is_member(t, dv, numbers)})


def _claim_unlearn(session: Session, settings: Settings, job: Job, owner: str, now: datetime) -> Claim:
    try:
        unlearn_options(job.config, settings)
    except JobConfigError as exc:
        fail_in_session(session, job, problem("invalid-job-config", str(exc)), now)
        return Claim("failed", job.id, str(exc))
    base = newest_model_version(session, job.model_id)  # type: ignore[arg-type]
    if base is None:
        fail_in_session(session, job, problem("model-has-no-version",
                                              f"model {job.model_id} has no version to unlearn from"), now)
        return Claim("failed", job.id, "no model version")
    dv = session.get(DatasetVersion, base.dataset_version_id) if base.dataset_version_id else None
    if dv is None:
        fail_in_session(session, job, problem("training-data-purged",
                                              f"model version {base.id} records no dataset version, so there is "
                                              "no data to unlearn against"), now)
        return Claim("failed", job.id, "no dataset version")
    if dv.bundle is None:
        # Another job purged the data this model still relies on: unlearning is impossible, and certifying the
        # request as done would be false. Fail loudly; the operator must retrain the model.
        fail_in_session(session, job, problem(
            "training-data-purged",
            f"dataset version {dv.id} (version {dv.version}), which model version {base.id} was trained on, was "
            f"purged at {dv.purged_at.isoformat() if dv.purged_at else 'an unknown time'}; the forget set no "
            "longer exists, so this model cannot be unlearned — retrain it on the current dataset version"), now)
        return Claim("failed", job.id, "training data purged")

    from worker.references import waiting_for  # references imports claim: import here, not at the top

    follow_up = waiting_for(session, settings, job, base)
    if follow_up is not None:
        # the base's reference set is being built right now by its follow-up: wait for it rather than build it
        # again inside this job (worker.references, "A request that arrives before the follow-up finished")
        job.enqueued_at = now
        return Claim("defer", job.id, f"waiting for job {follow_up} to build the reference set of model version "
                                      f"{base.id}", retry_in_s=defer_delay_s(settings))
    erased_but_trained = _erased_members(session, job, dv)
    if erased_but_trained:
        # The model was trained on trajectories whose rows another job already purged (raw IDs gone): this run
        # could neither name them nor certify them as absent. Refuse rather than issue a false certificate.
        fail_in_session(session, job, problem(
            "training-data-purged",
            f"{len(erased_but_trained)} of the named trajectories are in dataset version {dv.id} (version "
            f"{dv.version}), which model version {base.id} was trained on, but were already purged by another "
            "job; this model cannot be unlearned of them — retrain it on the current dataset version",
            trajectory_keys=erased_but_trained), now)
        return Claim("failed", job.id, "named trajectories purged under another model")
    partners = [*_previous_members(session, job), *_mergeable(session, job)]
    group = [job, *(m for m in partners if not _erased_members(session, m, dv))]
    for member in group:
        member.base_version_id, member.dataset_version_id = base.id, dv.id
    session.flush()
    forget: dict[str, None] = {}
    for member in group:
        forget.update(dict.fromkeys(forget_ids_for_job(session, member)))
    if not forget:
        from worker.results import complete_unchanged  # results imports claim: import here, not at the top

        complete_unchanged(session, settings, group, base, dv, now)
        return Claim("completed", job.id, "the model's data holds none of the named trajectories any more",
                     merged=tuple(m.id for m in group[1:]))
    forget.update(dict.fromkeys(t.external_id for t in left_line(session, dv) if t.external_id is not None))
    holdout = tuple(i for i in holdout_ids_for_version(session, base) if i not in forget)
    _lease_group(session, settings, group, owner, now, base_version_id=base.id, dataset_version_id=dv.id)
    plan = RunPlan(job_id=job.id, tenant_id=job.tenant_id, kind=UNLEARN, method=job.method,
                   config=dict(job.config or {}), owner=owner, attempt=job.attempts,
                   group=tuple(m.id for m in group), model_id=job.model_id,  # type: ignore[arg-type]
                   dataset_version=dv, base_version=base, forget_ids=tuple(forget), holdout_ids=holdout)
    return Claim("run", job.id, "claimed", plan=plan, merged=plan.group[1:])


def _claim_train(session: Session, settings: Settings, job: Job, owner: str, now: datetime) -> Claim:
    try:
        train_options(job.config)
    except JobConfigError as exc:
        fail_in_session(session, job, problem("invalid-job-config", str(exc)), now)
        return Claim("failed", job.id, str(exc))
    dv = session.get(DatasetVersion, job.dataset_version_id) if job.dataset_version_id else None
    if dv is None or dv.bundle is None:
        what = "names no dataset version" if dv is None else f"trains on dataset version {dv.id}, which was purged"
        fail_in_session(session, job, problem("job-input-rejected", f"the training job {what}"), now)
        return Claim("failed", job.id, "no training data")
    _lease_group(session, settings, [job], owner, now, base_version_id=None, dataset_version_id=dv.id)
    plan = RunPlan(job_id=job.id, tenant_id=job.tenant_id, kind=TRAIN, method=job.method,
                   config=dict(job.config or {}), owner=owner, attempt=job.attempts, group=(job.id,),
                   model_id=job.model_id, dataset_version=dv)  # type: ignore[arg-type]
    return Claim("run", job.id, "claimed", plan=plan)


def _claim_references(session: Session, settings: Settings, job: Job, owner: str, now: datetime) -> Claim:
    from worker.references import finish_obsolete, obsolete_reason

    version = session.get(ModelVersion, job.base_version_id) if job.base_version_id else None
    obsolete = obsolete_reason(session, version)
    if obsolete is not None:
        finish_obsolete(session, job, obsolete[1], now, status=obsolete[0])
        return Claim("completed", job.id, obsolete[1])
    assert version is not None and version.dataset_version_id is not None
    dv = session.get(DatasetVersion, version.dataset_version_id)
    assert dv is not None
    _lease_group(session, settings, [job], owner, now, base_version_id=version.id, dataset_version_id=dv.id)
    plan = RunPlan(job_id=job.id, tenant_id=job.tenant_id, kind=REFERENCES, method=job.method,
                   config=dict(job.config or {}), owner=owner, attempt=job.attempts, group=(job.id,),
                   model_id=job.model_id, dataset_version=dv, base_version=version,  # type: ignore[arg-type]
                   holdout_ids=tuple(holdout_ids_for_version(session, version)))
    return Claim("run", job.id, "claimed", plan=plan)


def _lease_group(session: Session, settings: Settings, group: list[Job], owner: str, now: datetime, *,
                 base_version_id: str | None, dataset_version_id: str) -> None:
    primary = group[0]
    for member in group:
        is_primary = member is primary
        lease.take(member, owner, settings, now, phase="starting" if is_primary else "merged")
        if not is_primary:
            member.merged_into_job_id = primary.id
    session.flush()
    common = {"lease_owner": owner, "base_version_id": base_version_id, "dataset_version_id": dataset_version_id}
    append_event(session, tenant_id=primary.tenant_id, event_type="job.started", actor=job_actor(primary.id),
                 model_id=primary.model_id, model_version_id=base_version_id,
                 request_id=primary.deletion_request_id, job_id=primary.id,
                 payload={**common, "attempt": primary.attempts, "kind": primary.kind, "method": primary.method,
                          "merged_job_ids": [m.id for m in group[1:]]})
    for member in group[1:]:
        append_event(session, tenant_id=member.tenant_id, event_type="job.merged", actor=job_actor(member.id),
                     model_id=member.model_id, model_version_id=base_version_id,
                     request_id=member.deletion_request_id, job_id=member.id,
                     payload={**common, "attempt": member.attempts, "merged_into_job_id": primary.id})
    log.info("job %s claimed by %s (attempt %d, merged: %s)", primary.id, owner, primary.attempts,
             [m.id for m in group[1:]] or "none")
