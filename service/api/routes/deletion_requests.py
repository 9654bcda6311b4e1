"""Deletion ("right to be forgotten") requests: accept, look up, certificate.

``POST /v1/deletion-requests`` always answers ``202 Accepted`` with ``Location: /v1/jobs/{first job}``, or a
problem *before* anything is written:

* 422 ``unknown-trajectories`` when some IDs are in none of the tenant's datasets (another tenant's IDs are
  unknown too), listing them (capped) with their count;
* 409 ``already-deleted`` when some were already erased, naming the requests that erased them;
* 422 ``no-model-holds-trajectories`` when no current model version is trained on data holding them; with
  ``model_id``, 422 unless that model's newest version holds every one of them.

Without ``model_id`` the request fans out to one unlearning job per current model version (each model's newest
version) whose dataset version holds any of them ("forget me everywhere"). Named IDs that no current model
version holds are listed in the answer (``trajectories_not_held``): no job unlearns or purges them.

Everything is written in one transaction — the request, its trajectory rows, the jobs, the audit events (keyed
hashes only; the free-text reason is logged as its SHA-256, since the log is append-only and the reason may
carry personal data) — and the jobs are enqueued by name after the commit.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from typing import Annotated, Any

from fastapi import APIRouter, Header, Request
from sqlalchemy import select
from sqlalchemy.orm import Session

from service import idempotency, lineage
from service.api.common import (
    deletion_provenance,
    enqueue_committed,
    get_owned,
    job_ref,
    problems,
    unknown_reference,
)
from service.api.deps import Auditor, PageDep, Principal, Reader, Requester, SessionDep, StateDep
from service.api.idempotent import idempotent_call
from service.api.pagination import paginate
from service.api.schemas import (
    CertificateOut,
    CertificatesOut,
    DeletionRequestAccepted,
    DeletionRequestCreate,
    DeletionRequestOut,
    PageOf,
)
from service.audit_log import CHAIN, GENESIS, append_event
from service.models import (
    AuditChainHead,
    Certificate,
    Dataset,
    DeletionRequest,
    DeletionRequestTrajectory,
    Job,
    JobStatus,
    Model,
    ModelVersion,
    Trajectory,
    TrajectoryStatus,
    new_id,
    utcnow,
)
from service.problems import ProblemError
from service.security import trajectory_key
from service.settings import Settings

__all__ = ["LIST_CAP", "overall_status", "router"]

router = APIRouter(prefix="/v1/deletion-requests", tags=["deletion requests"])

LIST_CAP = 100
"""At most this many IDs are listed in a problem or an answer; the count is always given in full."""


def _quote_ids(ids: Sequence[str], limit: int = 10) -> str:
    shown = ", ".join(repr(i) for i in ids[:limit])
    return shown + (f" and {len(ids) - limit} more" if len(ids) > limit else "")


def _too_many(count: int, limit: int, what: str) -> ProblemError:
    message = f"at most {limit} trajectories per request; {what} {count}"
    return ProblemError(422, "validation-error", f"1 field is invalid — trajectory_ids: {message}.",
                        max_trajectory_ids=limit, count=count,
                        errors=[{"location": ["body", "trajectory_ids"], "field": "trajectory_ids",
                                 "pointer": "#/trajectory_ids", "message": message, "type": "too_long"}])


def _already_deleted(session: Session, settings: Settings, deleted: Sequence[Trajectory],
                     deleted_ids: Sequence[str], total: int) -> ProblemError:
    datasets = {t.dataset_id for t in deleted}
    key_to_id = {trajectory_key(settings.secret_key, ds, i): i for ds in datasets for i in deleted_ids}
    provenance = deletion_provenance(session, deleted)
    entries = []
    for t in deleted:
        request_id, version = provenance[t.id]
        entries.append({"trajectory_id": key_to_id.get(t.id_key), "dataset_id": t.dataset_id, "id_key": t.id_key,
                        "deleted_by_request_id": request_id, "deleted_in_version": version})
    described = []
    for e in entries[:10]:
        by = f"request {e['deleted_by_request_id']}" if e["deleted_by_request_id"] else "an earlier request"
        where = f" in dataset version {e['deleted_in_version']}" if e["deleted_in_version"] is not None else ""
        described.append(f"{e['trajectory_id']!r} (by {by}{where})")
    more = f" and {len(entries) - 10} more" if len(entries) > 10 else ""
    all_gone = len(deleted_ids) == total
    lead = (f"All {total} named trajectories were already deleted" if all_gone
            else f"{len(deleted_ids)} of {total} named trajectories were already deleted")
    return ProblemError(409, "already-deleted", f"{lead}: {', '.join(described)}{more}. Nothing was submitted"
                        + ("." if all_gone else "; resubmit without them."), all_deleted=all_gone,
                        deleted=entries[:LIST_CAP], deleted_count=len(deleted_ids))


def _resolve(session: Session, settings: Settings, principal: Principal,
             body: DeletionRequestCreate) -> list[Trajectory]:
    """The live trajectory rows the request names (or its selector matches); problems for unknown/deleted."""
    tenant = principal.tenant_id
    if body.trajectory_ids is not None:
        ids = list(dict.fromkeys(body.trajectory_ids))
        res = lineage.resolve_trajectories(session, settings, tenant_id=tenant, ids=ids, dataset_id=body.dataset_id)
        if res.unknown:
            where = "the dataset" if body.dataset_id else "any of the tenant's datasets"
            raise ProblemError(422, "unknown-trajectories",
                               f"{len(res.unknown)} of {len(ids)} trajectory IDs are not in {where}: "
                               f"{_quote_ids(res.unknown)}.", unknown_ids=res.unknown[:LIST_CAP],
                               unknown_count=len(res.unknown))
        if res.deleted_ids:
            raise _already_deleted(session, settings, res.deleted, res.deleted_ids, len(ids))
        return res.found
    assert body.selector is not None  # the schema requires exactly one of the two
    tasks = body.selector.tasks()
    stmt = select(Trajectory).where(Trajectory.tenant_id == tenant, Trajectory.task.in_(tasks))
    if body.dataset_id is not None:
        stmt = stmt.where(Trajectory.dataset_id == body.dataset_id)
    rows = list(session.execute(stmt.order_by(Trajectory.dataset_id, Trajectory.position)).scalars())
    live = [t for t in rows if t.status == TrajectoryStatus.ACTIVE]
    if not live and rows:
        raise ProblemError(409, "already-deleted", f"All {len(rows)} trajectories matching the selector (task "
                           f"{', '.join(map(str, tasks))}) were already deleted. Nothing was submitted.",
                           all_deleted=True, deleted=[], deleted_count=len(rows))
    if not live:
        raise ProblemError(422, "unknown-trajectories", f"The selector (task {', '.join(map(str, tasks))}) matches "
                           "no trajectory in " + ("the dataset." if body.dataset_id else "the tenant's datasets."),
                           unknown_ids=[], unknown_count=0)
    if len(live) > settings.max_trajectory_ids:
        raise _too_many(len(live), settings.max_trajectory_ids, "the selector matches")
    return live


def _versions(session: Session, principal: Principal, body: DeletionRequestCreate, found: Sequence[Trajectory]
              ) -> tuple[list[ModelVersion], list[Trajectory], list[Trajectory]]:
    """The model versions to unlearn, the trajectory rows the request covers, and the rows none of the versions
    holds (copies of a named ID in data no current model version is trained on)."""
    # One query gives the versions and, per version, the rows its dataset version holds.
    rows = lineage.current_versions_holding_rows(session, tenant_id=principal.tenant_id, trajectories=found,
                                                 model_id=body.model_id)
    versions = [v for v, _ in rows]
    held = {t.id for _, ts in rows for t in ts}
    if body.model_id is None:
        if not versions:
            raise ProblemError(422, "no-model-holds-trajectories",
                               f"No current model version is trained on data holding any of the {len(found)} named "
                               "trajectories, so there is nothing to unlearn.")
        return versions, list(found), [t for t in found if t.id not in held]
    model = session.get(Model, body.model_id)
    assert model is not None  # checked by the caller
    newest = lineage.newest_model_version(session, model.id)
    if newest is None:
        raise ProblemError(422, "no-model-holds-trajectories", f"Model {model.name!r} has no version yet, so "
                           "there is nothing to unlearn.", model_id=model.id)
    # Per ID: a named ID the model's data holds is covered even if another dataset has a copy of it too.
    held_ids = {t.external_id for t in found if t.id in held}
    missing = [i for i in dict.fromkeys(t.external_id for t in found) if i not in held_ids and i is not None]
    if missing:
        count = "any" if not held_ids else f"{len(missing)} of {len(held_ids) + len(missing)}"
        raise ProblemError(422, "no-model-holds-trajectories",
                           f"The newest version (v{newest.version}) of model {model.name!r} is not trained on "
                           f"{count} of the named trajectories: {_quote_ids(missing)}. Name only trajectories in "
                           f"its dataset version {newest.dataset_version_id}, or omit model_id to forget them "
                           "wherever they are.", model_id=model.id, model_version_id=newest.id,
                           not_held_ids=missing[:LIST_CAP], not_held_count=len(missing))
    return versions, [t for t in found if t.id in held], []


def _create(session: Session, settings: Settings, principal: Principal,
            body: DeletionRequestCreate) -> tuple[idempotency.StoredResponse, list[Job]]:
    if body.model_id is not None:
        model = session.execute(select(Model).where(Model.id == body.model_id,
                                                    Model.tenant_id == principal.tenant_id)).scalar_one_or_none()
        if model is None:
            raise unknown_reference("model_id", "model", body.model_id)
    if body.dataset_id is not None:
        dataset = session.execute(select(Dataset).where(Dataset.id == body.dataset_id,
                                                        Dataset.tenant_id == principal.tenant_id)
                                  ).scalar_one_or_none()
        if dataset is None:
            raise unknown_reference("dataset_id", "dataset", body.dataset_id)
    resolved = list({t.id: t for t in _resolve(session, settings, principal, body)}.values())
    versions, found, not_held = _versions(session, principal, body, resolved)

    # Stamped in this transaction (saves a second commit per request): if the send after the commit fails, the
    # sweeper re-sends the job once enqueue_grace_s has passed, exactly as for a message lost later.
    now = utcnow()
    # IDs are assigned here, not at flush, so the rows need no flush of their own: the ORM flushes once.
    request = DeletionRequest(id=new_id(), tenant_id=principal.tenant_id, api_key_id=principal.key_id,
                              reason=body.reason,
                              selector=None if body.selector is None else body.selector.model_dump(mode="json"),
                              model_id=body.model_id, method=body.method, method_config=dict(body.method_config or {}),
                              num_trajectories=len(found))
    session.add(request)
    session.add_all([DeletionRequestTrajectory(request_id=request.id, trajectory_id=t.id) for t in found])
    jobs = [Job(id=new_id(), tenant_id=principal.tenant_id, kind="unlearn", deletion_request_id=request.id,
                model_id=v.model_id, base_version_id=v.id, dataset_version_id=v.dataset_version_id, method=body.method,
                config=dict(body.method_config or {}), status=JobStatus.PENDING, phase="queued",
                enqueued_at=now)
            for v in versions]
    session.add_all(jobs)
    append_event(session, tenant_id=principal.tenant_id, event_type="deletion_request.received",
                 actor=principal.actor, request_id=request.id, model_id=body.model_id,
                 trajectory_keys=[t.id_key for t in found], defer=True,
                 payload={"method": body.method, "method_config": request.method_config,
                          "selector": request.selector, "dataset_id": body.dataset_id,
                          "num_trajectories": len(found), "not_held_count": len(not_held),
                          "job_ids": [j.id for j in jobs], "model_version_ids": [v.id for v in versions],
                          "reason_sha256": hashlib.sha256(body.reason.encode()).hexdigest()})
    for job in jobs:
        append_event(session, tenant_id=principal.tenant_id, event_type="job.created", actor=principal.actor,
                     request_id=request.id, job_id=job.id, model_id=job.model_id,
                     model_version_id=job.base_version_id, defer=True,
                     payload={"kind": "unlearn", "method": job.method, "dataset_version_id": job.dataset_version_id})
    not_held_ids = list(dict.fromkeys(t.external_id or t.id_key for t in not_held))
    accepted = DeletionRequestAccepted(
        request_id=request.id, status="accepted", num_trajectories=len(found), jobs=[job_ref(j) for j in jobs],
        trajectories_not_held=not_held_ids[:LIST_CAP], trajectories_not_held_count=len(not_held_ids),
        links={"self": f"/v1/deletion-requests/{request.id}",
               "certificate": f"/v1/deletion-requests/{request.id}/certificate",
               "jobs": f"/v1/jobs?deletion_request_id={request.id}"})
    stored = idempotency.StoredResponse(202, accepted.model_dump(mode="json"), {"Location": f"/v1/jobs/{jobs[0].id}"})
    return stored, jobs


@router.post("", status_code=202, response_model=DeletionRequestAccepted, operation_id="createDeletionRequest",
             summary="Ask for trajectories to be forgotten (202 + Location of the first job)",
             responses={**problems(400, 401, 403, 409, 413, 422),
                        202: {"headers": {"Location": {"description": "The first job of the request",
                                                       "schema": {"type": "string"}},
                                          "Idempotent-Replayed": {"description": "'true' on a replay",
                                                                  "schema": {"type": "string"}}}}})
def create_deletion_request(
    body: DeletionRequestCreate, principal: Requester, state: StateDep, request: Request,
    idempotency_key: Annotated[str | None, Header(alias="Idempotency-Key",
                                                  description="Makes retries safe (≤ 255 characters); the same "
                                                              "key with another body answers 422.")] = None,
) -> Any:
    key = idempotency.parse_key(idempotency_key)
    settings = state.settings
    if body.trajectory_ids is not None and len(body.trajectory_ids) > settings.max_trajectory_ids:
        raise _too_many(len(body.trajectory_ids), settings.max_trajectory_ids, "got")

    accepted: dict[str, int] = {}

    def work(session: Session) -> tuple[idempotency.StoredResponse, list[Job]]:
        stored, jobs = _create(session, settings, principal, body)
        accepted["trajectories"] = int(stored.body["num_trajectories"])
        return stored, jobs

    def after_commit(jobs: Sequence[Job]) -> None:
        state.metrics.deletion_requests.inc()
        state.metrics.deletion_trajectories.inc(accepted["trajectories"])
        enqueue_committed(state, jobs)

    return idempotent_call(state, principal, key, route="POST /v1/deletion-requests",
                           body=body.model_dump(mode="json", exclude_unset=True), instance=request.url.path,
                           work=work, after_commit=after_commit)


def overall_status(statuses: Sequence[str]) -> str:
    """One status for a request from its jobs' statuses."""
    s = set(statuses)
    if JobStatus.RUNNING in s or (JobStatus.PENDING in s and s != {JobStatus.PENDING}):
        return "running"
    if s == {JobStatus.PENDING}:
        return "pending"
    if s == {JobStatus.SUCCEEDED}:
        return "succeeded"
    if s == {JobStatus.CANCELLED}:
        return "cancelled"
    if JobStatus.SUCCEEDED in s:
        return "partially_succeeded"
    return "failed"


def _jobs_of(session: Session, request: DeletionRequest) -> list[Job]:
    return list(session.execute(select(Job).where(Job.deletion_request_id == request.id,
                                                  Job.tenant_id == request.tenant_id)
                                .order_by(Job.created_at, Job.id)).scalars())


def _out(session: Session, request: DeletionRequest) -> DeletionRequestOut:
    jobs = _jobs_of(session, request)
    counts: dict[str, int] = {}
    for j in jobs:
        counts[j.status] = counts.get(j.status, 0) + 1
    return DeletionRequestOut(
        id=request.id, status=overall_status([j.status for j in jobs]),  # type: ignore[arg-type]
        reason=request.reason, selector=request.selector, model_id=request.model_id, method=request.method,
        method_config=request.method_config or {}, num_trajectories=request.num_trajectories,
        created_at=request.created_at, job_counts=counts, jobs=[job_ref(j) for j in jobs],
        links={"self": f"/v1/deletion-requests/{request.id}",
               "certificate": f"/v1/deletion-requests/{request.id}/certificate",
               "audit_events": f"/v1/audit-events?request_id={request.id}"})


@router.get("", response_model=PageOf[DeletionRequestOut], operation_id="listDeletionRequests",
            summary="Deletion requests, newest first", responses=problems(400, 401, 403))
def list_deletion_requests(principal: Reader, session: SessionDep, state: StateDep,
                           page: PageDep) -> PageOf[DeletionRequestOut]:
    result = paginate(session, select(DeletionRequest).where(DeletionRequest.tenant_id == principal.tenant_id),
                      columns=[DeletionRequest.created_at, DeletionRequest.id],
                      scope=["deletion-requests", principal.tenant_id], codec=state.codec, page_size=page.size,
                      page_token=page.token, descending=True)
    return PageOf[DeletionRequestOut](items=[_out(session, r) for r in result.items],
                                      next_page_token=result.next_page_token)


@router.get("/{request_id}", response_model=DeletionRequestOut, operation_id="getDeletionRequest",
            summary="A deletion request and the status of its jobs", responses=problems(401, 403, 404))
def get_deletion_request(request_id: str, principal: Reader, session: SessionDep) -> DeletionRequestOut:
    return _out(session, get_owned(session, DeletionRequest, request_id, principal.tenant_id, "deletion request"))


def _job_state(job: Job) -> str:
    if job.status == JobStatus.RUNNING:
        return f"job {job.id} is running (phase {job.phase!r}, {100 * (job.progress or 0):.0f}%)"
    if job.status == JobStatus.FAILED:
        message = (job.error or {}).get("message") if isinstance(job.error, dict) else None
        return f"job {job.id} failed" + (f": {message}" if message else "")
    return f"job {job.id} is {job.status}"


@router.get("/{request_id}/certificate", response_model=CertificatesOut, operation_id="getDeletionCertificate",
            summary="The deletion certificates of a request (auditor scope)", responses=problems(401, 403, 404))
def get_certificate(request_id: str, principal: Auditor, session: SessionDep) -> CertificatesOut:
    request = get_owned(session, DeletionRequest, request_id, principal.tenant_id, "deletion request")
    jobs = _jobs_of(session, request)
    certificates = list(session.execute(select(Certificate).where(
        Certificate.deletion_request_id == request.id, Certificate.tenant_id == principal.tenant_id)
        .order_by(Certificate.audit_seq)).scalars())
    certified = {c.job_id for c in certificates}
    pending = [j for j in jobs if j.id not in certified]
    if not certificates:
        raise ProblemError(404, "certificate-not-issued",
                           f"No certificate has been issued yet for deletion request {request.id}: "
                           + "; ".join(_job_state(j) for j in jobs) + ".",
                           job_statuses={j.id: j.status for j in jobs})
    head = session.get(AuditChainHead, CHAIN)
    return CertificatesOut(
        request_id=request.id, complete=not pending,
        certificates=[CertificateOut(id=c.id, job_id=c.job_id, body=c.body, body_sha256=c.body_sha256,
                                     audit_seq=c.audit_seq, audit_hash=c.audit_hash, created_at=c.created_at)
                      for c in certificates],
        pending_jobs=[job_ref(j) for j in pending],
        chain_head={"seq": head.last_seq if head else 0, "hash": head.last_hash if head else GENESIS})
