"""Jobs: status monitor, listing, cancellation, and an operator's decision on a job that needs one.

The job row is the system of record (never Celery's result backend). A pending job can be cancelled: the
change is one conditional ``UPDATE … WHERE status = 'pending'``, so it cannot race a worker that is claiming
the job at the same moment (the worker's claim is conditional the same way; exactly one wins). A job that is
already running or finished answers 409.

``POST /v1/jobs/{id}/decision`` (operator scope) decides on a job in ``needs_attention`` — today a run the utility
gate held (:mod:`service.attention`): ``{"action": "accept"}`` or ``{"action": "retry", "method": ...,
"method_config": {...}}``; 202 with ``Location`` of the job that carries on (the accepted run's primary job, or the
first new job of a retry); 409 when the job waits for no decision or the decision can no longer be applied; 422 on
a body that does not fit the action. Each decision is an audit event (``job.decision``) naming the key.

``GET /v1/jobs/{id}/plots/{name}.png`` answers an unlearning job's evidence plot (``membership``, ``returns``,
``fisher``, ``visitation``: whichever the worker could draw, :mod:`service.evidence`) as ``image/png``, with the same
scope and tenancy as the job itself; ``GET /v1/jobs/{id}`` lists them (``plots``: name → URL). An unknown job,
another tenant's, or a plot the job does not have is a 404 problem.

Kinds: ``train``, ``unlearn`` (a deletion request's job) and ``references`` — the follow-up an unlearning job
enqueues when its result commits, which builds the new model version's membership-audit reference set
(``base_version_id`` is that version; see ``worker.references``). Cancelling a pending ``references`` job (operator
scope) makes the next request on the version build the set itself.
"""

from __future__ import annotations

import logging
from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query, Response
from sqlalchemy import select, update
from sqlalchemy.orm import Session

from service import attention
from service.api.common import POLL_AFTER_S, enqueue_committed, get_owned, job_out, job_ref, problems
from service.api.deps import Operator, PageDep, Reader, RequesterOrOperator, SessionDep, StateDep
from service.api.pagination import paginate
from service.api.schemas import DecisionIn, DecisionOut, JobOut, PageOf
from service.audit_log import append_event
from service.db import session_scope
from service.evidence import PLOT_NAMES, plot_digests, read_plot
from service.lineage import drain_blob_deletions
from service.models import Certificate, Job, JobStatus, utcnow
from service.notify.outbox import requests_changed
from service.problems import ProblemError

__all__ = ["router"]

log = logging.getLogger(__name__)

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])

StatusFilter = Literal["pending", "running", "succeeded", "failed", "cancelled", "needs_attention", "retried"]
KindFilter = Literal["unlearn", "train", "purge", "references"]


def _has_certificate(session: Session, job: Job) -> bool:
    return session.execute(select(Certificate.id).where(Certificate.job_id == job.id)).first() is not None


@router.get("/{job_id}", response_model=JobOut, operation_id="getJob",
            summary="Status, phase, progress, timings and result links of a job", responses=problems(401, 403, 404))
def get_job(job_id: str, principal: Reader, session: SessionDep, response: Response) -> JobOut:
    job = get_owned(session, Job, job_id, principal.tenant_id, "job")
    if job.status not in JobStatus.FINISHED:
        response.headers["Retry-After"] = POLL_AFTER_S  # how soon polling is worth it
    return job_out(job, has_certificate=_has_certificate(session, job))


@router.get("/{job_id}/plots/{name}.png", operation_id="getJobPlot",
            summary="An evidence plot of an unlearning job (PNG)", response_class=Response,
            responses={200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}},
                             "description": "The PNG image (a strong ETag; If-None-Match answers 304)"},
                       **problems(401, 403, 404)})
def get_job_plot(job_id: Annotated[str, Path(max_length=36)],
                 name: Annotated[str, Path(max_length=40, description=f"One of: {', '.join(PLOT_NAMES)}.")],
                 principal: Reader, session: SessionDep, state: StateDep) -> Response:
    job = get_owned(session, Job, job_id, principal.tenant_id, "job")
    data = read_plot(session, principal.tenant_id, job.id, name, store=state.store)
    if data is None:
        available = ", ".join(plot_digests(job.result)) or "none"
        raise ProblemError(404, "not-found", f"Job {job.id} has no evidence plot {name!r} (available: {available}).",
                           resource="plot", id=name)
    return Response(content=data, media_type="image/png")


@router.get("", response_model=PageOf[JobOut], operation_id="listJobs", summary="Jobs, newest first",
            responses=problems(400, 401, 403))
def list_jobs(
    principal: Reader, session: SessionDep, state: StateDep, page: PageDep,
    status: Annotated[StatusFilter | None, Query(description="Only jobs in this status.")] = None,
    kind: Annotated[KindFilter | None, Query(description="Only jobs of this kind.")] = None,
    model_id: Annotated[str | None, Query(max_length=36)] = None,
    deletion_request_id: Annotated[str | None, Query(max_length=36)] = None,
) -> PageOf[JobOut]:
    stmt = select(Job).where(Job.tenant_id == principal.tenant_id)
    if status is not None:
        stmt = stmt.where(Job.status == status)
    if kind is not None:
        stmt = stmt.where(Job.kind == kind)
    if model_id is not None:
        stmt = stmt.where(Job.model_id == model_id)
    if deletion_request_id is not None:
        stmt = stmt.where(Job.deletion_request_id == deletion_request_id)
    result = paginate(session, stmt, columns=[Job.created_at, Job.id],
                      scope=["jobs", principal.tenant_id, status, kind, model_id, deletion_request_id],
                      codec=state.codec, page_size=page.size, page_token=page.token, descending=True)
    return PageOf[JobOut](items=[job_out(j) for j in result.items], next_page_token=result.next_page_token)


@router.delete("/{job_id}", response_model=JobOut, operation_id="cancelJob", summary="Cancel a pending job",
               responses=problems(401, 403, 404, 409))
def cancel_job(job_id: str, principal: RequesterOrOperator, session: SessionDep) -> JobOut:
    job = get_owned(session, Job, job_id, principal.tenant_id, "job")
    if job.kind in ("train", "references") and not principal.has("operator"):
        what = "a training job" if job.kind == "train" else "a reference-set job"
        raise ProblemError(403, "forbidden", f"Cancelling {what} needs the 'operator' scope (or 'admin').",
                           required_scopes=["admin", "operator"])
    now = utcnow()
    # An accepted held run (phase "accepted") is pending only until the worker applies the decision: cancelling it
    # would leave its version held and the model's jobs waiting for a decision already taken.
    changed = session.execute(update(Job).where(Job.id == job.id, Job.tenant_id == principal.tenant_id,
                                                Job.status == JobStatus.PENDING, Job.phase != "accepted")
                              .values(status=JobStatus.CANCELLED, phase="cancelled", finished_at=now)).rowcount
    if changed != 1:
        session.rollback()
        session.refresh(job)
        if job.status == JobStatus.PENDING:
            raise ProblemError(409, "job-not-cancellable", f"Job {job.id} carries an operator's acceptance that the "
                               "worker is applying; it cannot be cancelled.", job_status=job.status)
        raise ProblemError(409, "job-not-cancellable",
                           f"Job {job.id} is {job.status}; only a pending job can be cancelled.", job_status=job.status)
    append_event(session, tenant_id=principal.tenant_id, event_type="job.cancelled", actor=principal.actor,
                 job_id=job.id, request_id=job.deletion_request_id, model_id=job.model_id,
                 payload={"kind": job.kind})
    requests_changed(session, [job.deletion_request_id])  # the request's status callback, in this transaction
    session.commit()
    session.refresh(job)
    return job_out(job)


@router.post("/{job_id}/decision", status_code=202, response_model=DecisionOut, operation_id="decideJob",
             summary="Accept a held run, or retry it with another method or config (operator scope)",
             responses={**problems(400, 401, 403, 404, 409, 422),
                        202: {"headers": {"Location": {"description": "The job that carries on",
                                                       "schema": {"type": "string"}}}}})
def decide_job(job_id: str, body: DecisionIn, principal: Operator, session: SessionDep, state: StateDep,
               response: Response) -> DecisionOut:
    job = get_owned(session, Job, job_id, principal.tenant_id, "job")
    if body.action == "accept" and (body.method is not None or body.method_config is not None):
        raise ProblemError(422, "decision-body-mismatch", "method and method_config apply to a retry only; an "
                           "accept takes the held run as it is.")
    try:
        if body.action == "accept":
            decided = attention.accept(session, job, actor=principal.actor, key_id=principal.key_id, note=body.note)
            new_jobs: list[Job] = []
            blob_job_id = None
        else:
            retried = attention.retry(session, job, actor=principal.actor, key_id=principal.key_id,
                                      method=body.method, method_config=body.method_config, note=body.note)
            decided, new_jobs, blob_job_id = retried.decided, retried.jobs, retried.blob_job_id
    except attention.DecisionRefused as exc:
        session.rollback()
        extra = {"job_status": job.status, **exc.extra}
        status = int(extra.pop("status", 409))
        raise ProblemError(status, exc.code, exc.detail, **extra) from exc
    held_version_id = str((decided[0].attention or {}).get("held_version_id"))
    out = DecisionOut(job_id=job.id, action=body.action, held_version_id=held_version_id,
                      decided_jobs=[job_ref(j) for j in decided], new_jobs=[job_ref(j) for j in new_jobs],
                      links={"job": f"/v1/jobs/{job.id}", "held_version": f"/v1/model-versions/{held_version_id}"})
    carry_on = new_jobs[0] if new_jobs else decided[0]
    session.commit()
    enqueue_committed(state, new_jobs or decided[:1])
    if blob_job_id is not None:  # the discarded version's weights; the sweeper finishes if this fails
        try:
            with session_scope(state.settings) as s:
                drain_blob_deletions(s, state.store, job_id=blob_job_id)
        except Exception:
            log.exception("could not delete the discarded version's blobs; the sweeper will")
    response.headers["Location"] = f"/v1/jobs/{carry_on.id}"
    return out
