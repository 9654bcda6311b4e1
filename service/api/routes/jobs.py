"""Jobs: status monitor, listing, cancellation.

The job row is the system of record (never Celery's result backend). A pending job can be cancelled: the
change is one conditional ``UPDATE … WHERE status = 'pending'``, so it cannot race a worker that is claiming
the job at the same moment (the worker's claim is conditional the same way; exactly one wins). A job that is
already running or finished answers 409.

Kinds: ``train``, ``unlearn`` (a deletion request's job) and ``references`` — the follow-up an unlearning job
enqueues when its result commits, which builds the new model version's membership-audit reference set
(``base_version_id`` is that version; see ``worker.references``). Cancelling a pending ``references`` job (operator
scope) makes the next request on the version build the set itself.
"""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query, Response
from sqlalchemy import select, update
from sqlalchemy.orm import Session

from service.api.common import get_owned, job_out, problems
from service.api.deps import PageDep, Reader, RequesterOrOperator, SessionDep, StateDep
from service.api.pagination import paginate
from service.api.schemas import JobOut, PageOf
from service.audit_log import append_event
from service.models import Certificate, Job, JobStatus, utcnow
from service.problems import ProblemError

__all__ = ["router"]

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])

StatusFilter = Literal["pending", "running", "succeeded", "failed", "cancelled"]
KindFilter = Literal["unlearn", "train", "references"]
_POLL_AFTER_S = "5"


def _has_certificate(session: Session, job: Job) -> bool:
    return session.execute(select(Certificate.id).where(Certificate.job_id == job.id)).first() is not None


@router.get("/{job_id}", response_model=JobOut, operation_id="getJob",
            summary="Status, phase, progress, timings and result links of a job", responses=problems(401, 403, 404))
def get_job(job_id: str, principal: Reader, session: SessionDep, response: Response) -> JobOut:
    job = get_owned(session, Job, job_id, principal.tenant_id, "job")
    if job.status not in JobStatus.FINISHED:
        response.headers["Retry-After"] = _POLL_AFTER_S  # how soon polling is worth it
    return job_out(job, has_certificate=_has_certificate(session, job))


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
    changed = session.execute(update(Job).where(Job.id == job.id, Job.tenant_id == principal.tenant_id,
                                                Job.status == JobStatus.PENDING)
                              .values(status=JobStatus.CANCELLED, phase="cancelled", finished_at=now)).rowcount
    if changed != 1:
        session.rollback()
        session.refresh(job)
        raise ProblemError(409, "job-not-cancellable",
                           f"Job {job.id} is {job.status}; only a pending job can be cancelled.", job_status=job.status)
    append_event(session, tenant_id=principal.tenant_id, event_type="job.cancelled", actor=principal.actor,
                 job_id=job.id, request_id=job.deletion_request_id, model_id=job.model_id,
                 payload={"kind": job.kind})
    session.commit()
    session.refresh(job)
    return job_out(job)
