"""Deletion ("right to be forgotten") requests: accept, look up, certificate.

``POST /v1/deletion-requests`` always answers ``202 Accepted`` with ``Location: /v1/jobs/{first job}``, or a
problem *before* anything is written; what it checks and writes, and how requests are taken in batches, is in
:mod:`service.api.intake`. The audit events go to the outbox and are chained by the process's chainer
(:mod:`service.audit_chainer`), so no request waits for the chain head's lock.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import anyio
from fastapi import APIRouter, Request, Response
from sqlalchemy import select
from sqlalchemy.orm import Session

from service import idempotency
from service.api.common import (
    POLL_AFTER_S,
    get_owned,
    job_ref,
    problems,
)
from service.api.deps import AppState, Auditor, PageDep, Reader, SessionDep, StateDep, authenticates, require
from service.api.idempotent import respond
from service.api.intake import LIST_CAP, ROUTE, Intake, too_many
from service.api.json_body import declares_json_body, json_body
from service.api.pagination import paginate
from service.api.routes.webhooks import check_destinations
from service.api.schemas import (
    CertificateOut,
    CertificatesOut,
    DeletionRequestAccepted,
    DeletionRequestCreate,
    DeletionRequestOut,
    PageOf,
)
from service.attention import attention_summary
from service.audit_chainer import chain_all
from service.audit_log import CHAIN, GENESIS
from service.erasure.status import overall_status
from service.models import (
    AuditChainHead,
    Certificate,
    DeletionRequest,
    Job,
    JobStatus,
)
from service.notify.signing import request_secret
from service.problems import ProblemError

__all__ = ["LIST_CAP", "overall_status", "router"]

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
        attention=[a for a in (attention_summary(j) for j in jobs) if a is not None],
        links={"self": f"/v1/deletion-requests/{request.id}",
               "certificate": f"/v1/deletion-requests/{request.id}/certificate",
               "audit_events": f"/v1/audit-events?request_id={request.id}",
               "deliveries": f"/v1/deletion-requests/{request.id}/deliveries"},
        status_callback_urls=list(request.status_callback_urls or []))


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
def get_deletion_request(request_id: str, principal: Reader, session: SessionDep,
                         response: Response) -> DeletionRequestOut:
    out = _out(session, get_owned(session, DeletionRequest, request_id, principal.tenant_id, "deletion request"))
    if out.status in ("pending", "running"):
        response.headers["Retry-After"] = POLL_AFTER_S  # how soon polling is worth it
    return out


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
