"""Jobs that need a person: reading their state, and an operator's decision on them.

A job ends ``needs_attention`` (:class:`~service.models.JobStatus`) when a run finished in a state no machine
should resolve; ``Job.attention`` records ``reason``, ``detail``, what was kept, the ``actions`` the decision
endpoint accepts, and, once taken, the ``decision``. The only reason today is ``utility_loss`` (the utility gate,
:mod:`worker.gate`): the run's new model version is registered ``held`` — not live, no alias on it, the base still
serving and its data intact — and every job of the run (merged requests included) waits in ``needs_attention``.

``POST /v1/jobs/{id}/decision`` (operator scope), on any job of the run, decides for the whole run (its jobs
share the one held version):

* ``accept`` (:func:`accept`): the decision is recorded on each job (who — the API key —, when, the gate's
  numbers), an audit event per job, and the run's primary job goes back to ``pending`` (phase ``accepted``) and to
  the queue; the worker makes the held version live exactly as a normal success would (dataset version, aliases,
  purge, certificates that record the acceptance: ``worker.results.write_accepted``). Refused (409) when the run
  could not go live any more: its base is no longer the model's current version, or the dataset's line dropped
  a trajectory the base holds and the run did not forget (the held weights would hold it under a version that
  says otherwise) — retry then.
* ``retry`` (:func:`retry`): the held version is discarded (its blobs recorded in ``blob_deletions`` and removed
  after the commit), each job of the run ends ``retried`` (finished; ``result.retried_as_job_id``), and each
  request gets a new unlearning job with the method and/or ``method_config`` given — they must differ from the
  held run's (the same seed and config would compute the same result). The new jobs start from the model's
  current version, the held version's base; the request stays open until a run passes the gate or is accepted.

While a version is held, the model's other jobs wait (``worker.claim``): nothing starts from the held version,
and nothing from its base either, which would fork the model's line. They are re-tried every
``defer_delay_s`` and run after the decision, from whatever is then the current version.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.audit_log import append_event
from service.lineage import (
    discard_model_version,
    left_line,
    newest_model_version,
    schedule_blob_deletions,
)
from service.models import (
    DatasetVersion,
    Job,
    JobStatus,
    Model,
    ModelVersion,
    VersionStatus,
    new_id,
    utcnow,
)
from service.notify.outbox import request_changed
from service.security import canonical_json

__all__ = ["DecisionRefused", "Retried", "accept", "attention_summary", "decision_group", "retry"]

UTILITY_LOSS = "utility_loss"


class DecisionRefused(Exception):
    """The decision cannot be taken in the job's state (the API answers 409 with ``code``)."""

    def __init__(self, code: str, detail: str, **extra: Any) -> None:
        super().__init__(detail)
        self.code, self.detail, self.extra = code, detail, extra


@dataclass(frozen=True)
class Retried:
    """What a retry wrote: the run's jobs it decided on, the new jobs (to enqueue after the commit) and the key of
    the doomed blobs' records."""

    decided: list[Job]
    jobs: list[Job]
    blob_job_id: str
    doomed: int


def attention_summary(job: Job) -> dict[str, Any] | None:
    """The part of ``Job.attention`` a deletion request shows for each of its jobs."""
    if not job.attention:
        return None
    a = job.attention
    return {"job_id": job.id, "status": job.status, "reason": a.get("reason"), "detail": a.get("detail"),
            "held_version_id": a.get("held_version_id"), "utility_gate": a.get("utility_gate"),
            "actions": a.get("actions") if job.status == JobStatus.NEEDS_ATTENTION else [],
            "decision": a.get("decision"), "accept_failed": a.get("accept_failed"),
            "links": {"job": f"/v1/jobs/{job.id}", "decision": f"/v1/jobs/{job.id}/decision"}}


def decision_group(session: Session, job: Job) -> tuple[list[Job], ModelVersion]:
    """The run's jobs (primary first) and its held version, locked (model row first, then jobs: the worker's
    order). Refuses a job that waits for no decision."""
    if job.status != JobStatus.NEEDS_ATTENTION or not job.attention:
        raise DecisionRefused("job-not-awaiting-decision",
                              f"Job {job.id} is {job.status}; only a job in needs_attention takes a decision.",
                              job_status=job.status)
    session.execute(select(Model.id).where(Model.id == job.model_id).with_for_update())
    ids = [str(i) for i in job.attention.get("group") or [job.id]]
    rows = {j.id: j for j in session.execute(select(Job).where(Job.id.in_(ids)).with_for_update()
                                             .execution_options(populate_existing=True)).scalars()}
    jobs = [rows[i] for i in ids if i in rows and rows[i].status == JobStatus.NEEDS_ATTENTION]
    if job.id not in {j.id for j in jobs}:
        raise DecisionRefused("job-not-awaiting-decision", f"Job {job.id} changed state; read it again.")
    if job.attention.get("reason") != UTILITY_LOSS:
        raise DecisionRefused("decision-not-supported",
                              f"Job {job.id} needs attention for {job.attention.get('reason')!r}; accept and retry "
                              "apply to a utility_loss hold only.")
    held = session.get(ModelVersion, job.attention.get("held_version_id"))
    if held is None or held.status != VersionStatus.HELD:
        raise DecisionRefused("version-not-held", f"Model version {job.attention.get('held_version_id')} is no "
                                                  "longer held.")
    return jobs, held


def _decision(action: str, actor: str, key_id: str, note: str | None, **extra: Any) -> dict[str, Any]:
    return {"action": action, "actor": actor, "key_id": key_id, "at": utcnow().isoformat(), "note": note, **extra}


def _event(session: Session, job: Job, actor: str, held: ModelVersion, decision: dict[str, Any]) -> None:
    append_event(session, tenant_id=job.tenant_id, event_type="job.decision", actor=actor, model_id=job.model_id,
                 model_version_id=held.id, request_id=job.deletion_request_id, job_id=job.id,
                 payload={**decision, "reason": (job.attention or {}).get("reason"),
                          "utility_gate": (job.attention or {}).get("utility_gate")})


def accept(session: Session, job: Job, *, actor: str, key_id: str, note: str | None = None) -> list[Job]:
    """Record an ``accept`` (module docstring); returns the run's jobs, the primary (to enqueue) first."""
    jobs, held = decision_group(session, job)
    base = session.get(ModelVersion, held.parent_version_id) if held.parent_version_id else None
    current = newest_model_version(session, held.model_id)
    if base is None or current is None or current.id != base.id:
        raise DecisionRefused("base-superseded", f"Model version {held.id}'s base is no longer the model's current "
                                                 "version; retry instead.")
    primary = jobs[0]
    dv = session.get(DatasetVersion, primary.dataset_version_id) if primary.dataset_version_id else None
    if dv is None or dv.bundle is None:
        raise DecisionRefused("training-data-purged", "The base's dataset version is gone; retry instead.")
    forget_keys = set(((primary.result or {}).get("held_run") or {}).get("forget_keys") or [])
    moved = [t for t in left_line(session, dv) if t.id_key not in forget_keys]
    if moved:
        raise DecisionRefused("line-moved", f"The dataset's line dropped {len(moved)} trajectories the base holds "
                                            "while the decision was pending (another model's request); the held "
                                            "weights still hold them, so they cannot go live. Retry instead.",
                              trajectory_keys=sorted(t.id_key for t in moved)[:100])
    decision = _decision("accept", actor, key_id, note)
    now = utcnow()
    for j in jobs:
        _event(session, j, actor, held, decision)
        j.attention = {**(j.attention or {}), "decision": decision}
        j.status, j.phase = JobStatus.PENDING, "accepted"
        request_changed(j)
        if j is primary:
            j.enqueued_at = now
    session.flush()
    return jobs


def _retry_config(old: dict[str, Any], method_config: dict[str, Any]) -> dict[str, Any]:
    """The old job's config with the method config replaced (both the plain and the structured form)."""
    if "method_config" in old:
        return {**old, "method_config": method_config}
    return dict(method_config)


def _method_config(job: Job) -> dict[str, Any]:
    config = dict(job.config or {})
    return dict(config.get("method_config", config)) if "method_config" in config else config


def retry(session: Session, job: Job, *, actor: str, key_id: str, method: str | None,
          method_config: dict[str, Any] | None, note: str | None = None) -> Retried:
    """Record a ``retry`` (module docstring): discard the held version, one new job per request of the run."""
    jobs, held = decision_group(session, job)
    primary = jobs[0]
    new_method = method or primary.method
    old_config = _method_config(primary)
    if method_config is not None:
        new_config = dict(method_config)
    else:
        new_config = old_config if new_method == primary.method else {}
    if new_method == primary.method and canonical_json(new_config) == canonical_json(old_config):
        raise DecisionRefused("retry-unchanged", "A retry needs another method or method_config than the held "
                                                 f"run's ({primary.method}, {old_config}): the same would compute the "
                                                 "same result.", status=422)
    now = utcnow()
    doomed = discard_model_version(session, held, actor=actor, job_id=primary.id,
                                   reason="an operator asked for another run")
    schedule_blob_deletions(session, doomed, job_id=primary.id)
    created: list[Job] = []
    for old in jobs:
        new = Job(id=new_id(), tenant_id=old.tenant_id, kind=old.kind, deletion_request_id=old.deletion_request_id,
                  model_id=old.model_id, base_version_id=held.parent_version_id,
                  dataset_version_id=old.dataset_version_id, method=new_method,
                  config=_retry_config(dict(old.config or {}), new_config), created_at=now, enqueued_at=now)
        session.add(new)
        created.append(new)
        decision = _decision("retry", actor, key_id, note, method=new_method, method_config=new_config,
                             retried_as_job_id=new.id, discarded_version_id=held.id)
        _event(session, old, actor, held, decision)
        old.attention = {**(old.attention or {}), "decision": decision}
        old.status, old.phase, old.finished_at = JobStatus.RETRIED, "retried", now
        request_changed(old)  # the outbox sees the request's status over its jobs at commit (the new one included)
        old.result = {**(old.result or {}), "retried_as_job_id": new.id}
    session.flush()
    for new in created:
        append_event(session, tenant_id=new.tenant_id, event_type="job.created", actor=actor,
                     request_id=new.deletion_request_id, job_id=new.id, model_id=new.model_id,
                     model_version_id=new.base_version_id,
                     payload={"kind": new.kind, "method": new.method, "dataset_version_id": new.dataset_version_id,
                              "retry_of_job_id": next(o.id for o, n in zip(jobs, created, strict=True) if n is new)})
    return Retried(decided=jobs, jobs=created, blob_job_id=primary.id, doomed=len(doomed))
