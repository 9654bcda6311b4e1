"""Deletion ("right to be forgotten") requests: accept, look up, certificate.

``POST /v1/deletion-requests`` always answers ``202 Accepted`` with ``Location: /v1/jobs/{first job}``, or a
problem *before* anything is written; what it checks and writes, and how requests are taken in batches, is in
:mod:`service.api.intake`. The audit events go to the outbox and are chained by the process's chainer
(:mod:`service.audit_chainer`), so no request waits for the chain head's lock.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from datetime import datetime, timedelta
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Query, Request, Response
from sqlalchemy import and_, not_, select
from sqlalchemy.orm import Session

from service import idempotency
from service.api.common import (
    POLL_AFTER_S,
    get_owned,
    job_ref,
    problems,
)
from service.api.deps import (
    AppState,
    Auditor,
    Operator,
    PageDep,
    Reader,
    SessionDep,
    StateDep,
    authenticates,
    require,
)
from service.api.idempotent import respond
from service.api.intake import LIST_CAP, ROUTE, Intake, too_many
from service.api.json_body import declares_json_body, json_body
from service.api.pagination import paginate
from service.api.routes.webhooks import check_destinations
from service.api.schemas import (
    MAX_EXTERNAL_ID_CHARS,
    CertificateOut,
    CertificatesOut,
    DeletionRequestAccepted,
    DeletionRequestCreate,
    DeletionRequestExtend,
    DeletionRequestOut,
    PageOf,
)
from service.attention import attention_summary
from service.audit_chainer import chain_all
from service.audit_log import CHAIN, GENESIS, append_event
from service.erasure.deadlines import expected_completion_at, latest_due_at, window_duration
from service.erasure.status import open_request, opendsr_status, overall_status
from service.models import (
    AuditChainHead,
    Certificate,
    DeletionRequest,
    Job,
    JobStatus,
    utcnow,
)
from service.notify.signing import request_secret
from service.problems import ProblemError

__all__ = ["LIST_CAP", "jobs_by_request", "overall_status", "request_out", "requests_out", "router"]

_DAY = timedelta(days=1)

router = APIRouter(prefix="/v1/deletion-requests", tags=["deletion requests"])

_requester = require("requester")

_IDEMPOTENCY_KEY_PARAMETER = {
    "name": "Idempotency-Key", "in": "header", "required": False,
    "schema": idempotency.KEY_SCHEMA,
    "description": "Makes retries safe (≤ 255 characters); the same key with another body answers 422."}


@router.post("", status_code=202, response_model=DeletionRequestAccepted, operation_id="createDeletionRequest",
             summary="Ask for trajectories to be forgotten (202 + Location of the first job)",
             responses={**problems(400, 401, 403, 409, 413, 422),
                        202: {"headers": {"Location": {"description": "The first job of the request",
                                                       "schema": {"type": "string"}},
                                          "Idempotent-Replayed": {"description": "'true' on a replay",
                                                                  "schema": {"type": "string"}}}}},
             openapi_extra={"parameters": [_IDEMPOTENCY_KEY_PARAMETER]})
@authenticates
@declares_json_body(DeletionRequestCreate)
async def create_deletion_request(request: Request) -> Any:
    # The busiest route takes only the request: the caller, the body and the key are read here, not declared as
    # FastAPI parameters, whose per-request solving was about a quarter of the event loop's work per request
    # (service.api.json_body raises the validation errors FastAPI would). The caller is checked before the body is
    # read, so an unauthenticated caller learns nothing about its body (FastAPI parsed the JSON first: a malformed
    # body answered 400 before the 401). async: nothing here blocks; the work runs in the process's intake batches
    # (service.api.intake).
    state: AppState = request.app.state.rff
    principal = await _requester(request)
    body = await json_body(request, DeletionRequestCreate)
    key = idempotency.parse_key(request.headers.get("idempotency-key"))
    settings = state.settings
    if body.trajectory_ids is not None and len(body.trajectory_ids) > settings.max_trajectory_ids:
        raise too_many(len(body.trajectory_ids), settings.max_trajectory_ids, "got")
    if body.status_callback_urls:  # resolves the hosts: off the event loop
        await anyio.to_thread.run_sync(check_destinations, settings, body.status_callback_urls,
                                       "status_callback_urls")
    fp = "" if key is None else idempotency.fingerprint(ROUTE, body.model_dump(mode="json", exclude_unset=True))
    outcome = await state.intake.run(
        Intake(principal=principal, body=body, key=key, instance=request.scope["path"], fingerprint=fp))
    answer = outcome.response
    if body.status_callback_urls and answer.status == 202:  # derived, never stored with the answer
        answer = replace(answer, body={**answer.body, "status_callback_secret": request_secret(
            settings, answer.body["request_id"])})
    return respond(answer, replayed=outcome.replayed)


def _jobs_of(session: Session, request: DeletionRequest) -> list[Job]:
    return list(session.execute(select(Job).where(Job.deletion_request_id == request.id,
                                                  Job.tenant_id == request.tenant_id)
                                .order_by(Job.created_at, Job.id)).scalars())


def jobs_by_request(session: Session, tenant_id: str, requests: Sequence[DeletionRequest]) -> dict[str, list[Job]]:
    """The jobs of several requests in one query (each request's in :func:`_jobs_of`'s order): for a page of
    requests, instead of a query per request."""
    out: dict[str, list[Job]] = {r.id: [] for r in requests}
    if out:
        for job in session.execute(select(Job).where(Job.deletion_request_id.in_(list(out)),
                                                      Job.tenant_id == tenant_id)
                                   .order_by(Job.created_at, Job.id)).scalars():
            out[job.deletion_request_id or ""].append(job)
    return out


def requests_out(session: Session, requests: Sequence[DeletionRequest], tenant_id: str,
                 now: datetime | None = None, *, jobs: dict[str, list[Job]] | None = None) -> list[DeletionRequestOut]:
    """A page of requests: their jobs read in one query (or given, from :func:`jobs_by_request`), and the measured
    run times that pending jobs' expected completion needs read once per kind and method for the page."""
    now = now or utcnow()
    jobs = jobs_by_request(session, tenant_id, requests) if jobs is None else jobs
    medians: dict[tuple[str, str], float | None] = {}
    return [request_out(session, r, now, jobs=jobs[r.id], medians=medians) for r in requests]


def request_out(session: Session, request: DeletionRequest, now: datetime | None = None, *,
                jobs: Sequence[Job] | None = None,
                medians: dict[tuple[str, str], float | None] | None = None) -> DeletionRequestOut:
    """The API's representation of a request (``jobs``: its jobs, when already read; ``medians``: a cache of
    run times shared by the requests of one page, :func:`service.erasure.deadlines.expected_completion_at`)."""
    now = now or utcnow()
    jobs = _jobs_of(session, request) if jobs is None else list(jobs)
    counts: dict[str, int] = {}
    for j in jobs:
        counts[j.status] = counts.get(j.status, 0) + 1
    status = overall_status([j.status for j in jobs])
    dsr = opendsr_status(status)
    is_open = dsr in ("pending", "in_progress")
    days_left = None if request.due_at is None or not is_open else int((request.due_at - now) / _DAY)
    return DeletionRequestOut(
        id=request.id, status=status, opendsr_status=dsr,  # type: ignore[arg-type]
        reason=request.reason, selector=request.selector, model_id=request.model_id, method=request.method,
        method_config=request.method_config or {}, num_trajectories=request.num_trajectories,
        created_at=request.created_at, job_counts=counts, jobs=[job_ref(j) for j in jobs],
        attention=[a for a in (attention_summary(j) for j in jobs) if a is not None],
        links={"self": f"/v1/deletion-requests/{request.id}",
               "certificate": f"/v1/deletion-requests/{request.id}/certificate",
               "audit_events": f"/v1/audit-events?request_id={request.id}",
               "deliveries": f"/v1/deletion-requests/{request.id}/deliveries",
               "extend": f"/v1/deletion-requests/{request.id}/extend"},
        status_callback_urls=list(request.status_callback_urls or []),
        external_id=request.external_id, received_at=request.received_at, due_at=request.due_at,
        window=window_duration(request.window_days),
        latest_due_at=latest_due_at(request.received_at, request.window_days), days_left=days_left,
        overdue=is_open and request.due_at is not None and request.due_at < now,
        extension_reason=request.extension_reason,
        expected_completion_at=expected_completion_at(session, jobs, now, medians=medians))


@router.get("", response_model=PageOf[DeletionRequestOut], operation_id="listDeletionRequests",
            summary="Deletion requests, newest first", responses=problems(400, 401, 403))
def list_deletion_requests(
    principal: Reader, session: SessionDep, state: StateDep, page: PageDep,
    external_id: Annotated[str | None, Query(max_length=MAX_EXTERNAL_ID_CHARS,
                                             description="Only requests with this external_id.")] = None,
    overdue: Annotated[bool | None, Query(description="true: only open requests past their due_at; false: only "
                                                      "the others.")] = None,
) -> PageOf[DeletionRequestOut]:
    now = utcnow()
    stmt = select(DeletionRequest).where(DeletionRequest.tenant_id == principal.tenant_id)
    if external_id is not None:
        stmt = stmt.where(DeletionRequest.external_id == external_id)
    if overdue is not None:
        late = and_(DeletionRequest.due_at.is_not(None), DeletionRequest.due_at < now, open_request())
        stmt = stmt.where(late if overdue else not_(late))
    # The scope binds a page token to its filters; "overdue" moves with the clock, so a later page may see a
    # request cross its deadline (it is then counted where it now belongs).
    result = paginate(session, stmt,
                      columns=[DeletionRequest.created_at, DeletionRequest.id],
                      scope=["deletion-requests", principal.tenant_id, external_id, overdue], codec=state.codec,
                      page_size=page.size, page_token=page.token, descending=True)
    return PageOf[DeletionRequestOut](items=requests_out(session, result.items, principal.tenant_id, now),
                                      next_page_token=result.next_page_token)


@router.get("/{request_id}", response_model=DeletionRequestOut, operation_id="getDeletionRequest",
            summary="A deletion request and the status of its jobs", responses=problems(401, 403, 404))
def get_deletion_request(request_id: str, principal: Reader, session: SessionDep,
                         response: Response) -> DeletionRequestOut:
    out = request_out(session, get_owned(session, DeletionRequest, request_id, principal.tenant_id, "deletion request"))
    if out.status in ("pending", "running"):
        response.headers["Retry-After"] = POLL_AFTER_S  # how soon polling is worth it
    return out


@router.post("/{request_id}/extend", response_model=DeletionRequestOut, operation_id="extendDeletionRequest",
             summary="Extend a request's deadline, with a reason (operator scope; audited)",
             responses=problems(400, 401, 403, 404, 409, 422))
def extend_deletion_request(request_id: str, body: DeletionRequestExtend, principal: Operator,
                            session: SessionDep) -> DeletionRequestOut:
    """GDPR Art. 12(3) lets the controller extend the month by two further months: ``extend_to`` must be later
    than the current ``due_at`` and no later than :func:`service.erasure.deadlines.latest_due_at`."""
    request = session.execute(select(DeletionRequest).where(
        DeletionRequest.id == request_id, DeletionRequest.tenant_id == principal.tenant_id)
        .with_for_update()).scalar_one_or_none()
    if request is None:
        raise ProblemError(404, "not-found", f"No deletion request with ID {request_id!r} exists.",
                           resource="deletion request", id=request_id)
    status = overall_status([j.status for j in _jobs_of(session, request)])
    if opendsr_status(status) not in ("pending", "in_progress"):
        raise ProblemError(409, "request-closed", f"Deletion request {request.id} is {status}: a closed request "
                           "has no deadline to extend.", request_status=status)
    latest = latest_due_at(request.received_at, request.window_days)
    previous = request.due_at
    if body.extend_to > latest:
        raise _bad_extension(f"extend_to may be at most {latest.isoformat()} (two further months after the "
                             f"window, GDPR Art. 12(3)); got {body.extend_to.isoformat()}", latest=latest)
    if previous is not None and body.extend_to <= previous:
        raise _bad_extension(f"extend_to must be later than the current due_at {previous.isoformat()}; got "
                             f"{body.extend_to.isoformat()}", latest=latest)
    request.due_at = body.extend_to
    request.extension_reason = body.reason
    append_event(session, tenant_id=principal.tenant_id, event_type="deletion_request.extended",
                 actor=principal.actor, request_id=request.id,
                 payload={"previous_due_at": None if previous is None else previous.isoformat(),
                          "due_at": body.extend_to.isoformat(), "reason": body.reason})
    session.commit()
    return request_out(session, request)


def _bad_extension(message: str, *, latest: datetime) -> ProblemError:
    # Its own type, not validation-error: whether extend_to fits depends on the request's received_at and due_at.
    return ProblemError(422, "extension-out-of-range", f"1 field is invalid — extend_to: {message}.",
                        latest_due_at=latest.isoformat(),
                        errors=[{"location": ["body", "extend_to"], "field": "extend_to", "pointer": "#/extend_to",
                                 "message": message, "type": "extension_out_of_range"}])


def _job_state(job: Job) -> str:
    if job.status == JobStatus.RUNNING:
        return f"job {job.id} is running (phase {job.phase!r}, {100 * (job.progress or 0):.0f}%)"
    if job.status == JobStatus.FAILED:
        message = (job.error or {}).get("message") if isinstance(job.error, dict) else None
        return f"job {job.id} failed" + (f": {message}" if message else "")
    if job.status == JobStatus.NEEDS_ATTENTION:
        return f"job {job.id} needs an operator's decision ({(job.attention or {}).get('reason')})"
    return f"job {job.id} is {job.status}"


@router.get("/{request_id}/certificate", response_model=CertificatesOut, operation_id="getDeletionCertificate",
            summary="The deletion certificates of a request (auditor scope)", responses=problems(401, 403, 404))
def get_certificate(request_id: str, principal: Auditor, session: SessionDep, state: StateDep) -> CertificatesOut:
    chain_all(state.settings)  # the chain head shown covers every committed event
    request = get_owned(session, DeletionRequest, request_id, principal.tenant_id, "deletion request")
    jobs = _jobs_of(session, request)
    certificates = list(session.execute(select(Certificate).where(
        Certificate.deletion_request_id == request.id, Certificate.tenant_id == principal.tenant_id)
        .order_by(Certificate.audit_seq)).scalars())
    certified = {c.job_id for c in certificates}
    pending = [j for j in jobs if j.id not in certified and j.status != JobStatus.RETRIED]  # replaced by a retry
    if not certificates:
        raise ProblemError(404, "certificate-not-issued",
                           f"No certificate has been issued yet for deletion request {request.id}: "
                           + "; ".join(_job_state(j) for j in jobs) + ".",
                           job_statuses={j.id: j.status for j in jobs})
    head = session.get(AuditChainHead, CHAIN)
    return CertificatesOut(
        request_id=request.id, complete=not pending,
        certificates=[CertificateOut(id=c.id, job_id=c.job_id, body=c.body, body_sha256=c.body_sha256,
                                     audit_seq=c.audit_seq, audit_hash=c.audit_hash, created_at=c.created_at,
                                     verifiable=f"/v1/certificates/{c.id}")
                      for c in certificates],
        pending_jobs=[job_ref(j) for j in pending],
        chain_head={"seq": head.last_seq if head else 0, "hash": head.last_hash if head else GENESIS})
