"""The dashboard's pages: server-rendered HTML over the same queries and tenancy as the ``/v1`` API.

Every page reads through the API's own route functions (``list_models``, ``get_job``, ``locate_trajectory``,
``verify``, …) called as plain Python with the signed-in principal, so a page shows exactly what the API would
answer that key, and another tenant's object is the same "not found" (404) — rendered as a page here
(:func:`service.dashboard.install`). Only the request list has a query of its own, because the API's list has no
status, date or trajectory filter; it still renders each row with the API's :func:`request_out`.

The request page's live part is :mod:`service.dashboard.static` ``dashboard.js``: it polls
``/dashboard/api/requests/{id}`` (the API's request and job representations, with ETags: an unchanged answer is a
304 with no body) every ``dashboard_poll_s`` and updates the job rows in place; when the request finishes it
fetches the page once more and swaps in the outcome section (verdict, evidence, certificate), without a reload.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Iterable
from datetime import UTC, date, datetime, time, timedelta
from typing import Annotated, Any
from urllib.parse import urlencode

from fastapi import APIRouter, Depends, Form, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from sqlalchemy import and_, or_, select
from sqlalchemy.orm import Session

from service.api.common import get_owned
from service.api.deps import PageParams, SessionDep, StateDep, authenticate_key
from service.api.pagination import paginate
from service.api.routes import audit as audit_routes
from service.api.routes import deletion_requests as request_routes
from service.api.routes import jobs as job_routes
from service.api.routes import ledger as ledger_routes
from service.api.routes import models as model_routes
from service.api.routes import trajectories as trajectory_routes
from service.api.schemas import AuditEventOut, DeletionRequestOut, JobOut
from service.auth import Principal
from service.dashboard import render
from service.dashboard.render import page
from service.dashboard.session import CSRF_COOKIE, SIGN_IN_SCOPES, SessionCodec
from service.dashboard.signin import SignedIn, current, require_page_scope
from service.dashboard.svg import lineage_svg
from service.erasure.status import open_request, with_opendsr_status
from service.erasure.whereabouts import find_rows
from service.evidence import PLOT_NAMES, read_plot
from service.ledger.certificate import verify_document
from service.ledger.checkpoint import open_checkpoint
from service.ledger.keys import log_signer
from service.models import (
    AuditEvent,
    Certificate,
    DeletionRequest,
    DeletionRequestTrajectory,
    Job,
    JobStatus,
    Model,
    Trajectory,
    utcnow,
)
from service.problems import ProblemError

__all__ = ["router"]

router = APIRouter(prefix="/dashboard", include_in_schema=False)

STATUS_FILTERS = ("pending", "in_progress", "completed", "cancelled")
_PAGE_SIZE = 50
_EVENTS_SHOWN = 200

Page = Annotated[SignedIn, Depends(current)]


# ---------------------------------------------------------------------------------------------- sign-in / out
@router.get("", response_class=HTMLResponse)
def home() -> Response:
    return RedirectResponse("/dashboard/requests", status_code=303)


def _safe_next(value: str | None) -> str:
    """Where to go after signing in: a dashboard path only (no open redirect)."""
    if value and value.startswith("/dashboard/") and not value.startswith("//") and "\\" not in value:
        return value
    return "/dashboard/requests"


def _codec(request: Request) -> SessionCodec:
    return request.app.state.rff_dashboard


@router.get("/sign-in", response_class=HTMLResponse)
def sign_in_form(request: Request, next: Annotated[str | None, Query(max_length=2000)] = None) -> Response:
    return _sign_in_page(request, _safe_next(next), None, 200)


def _sign_in_page(request: Request, next_path: str, error: str | None, status: int) -> Response:
    codec = _codec(request)
    token, cookie = codec.sign_in_csrf(request)
    response = page(request, "sign_in.html", status=status, title="Sign in", csrf_token=token, next=next_path,
                    error=error, signed_in=None)
    if cookie is not None:
        codec.set_sign_in_cookie(response, request, cookie)
    return response


@router.post("/sign-in", response_class=HTMLResponse)
async def sign_in(request: Request, api_key: Annotated[str, Form(max_length=300)] = "",
                  csrf_token: Annotated[str, Form(max_length=200)] = "",
                  next: Annotated[str, Form(max_length=2000)] = "") -> Response:
    codec = _codec(request)
    if not codec.check_sign_in_csrf(request, csrf_token):
        raise ProblemError(403, "forbidden", "The sign-in form's CSRF token is missing or does not match its "
                                             "cookie: reload the sign-in page and try again.")
    state = request.app.state.rff
    principal = await run_in_threadpool(authenticate_key, state.settings, api_key.strip()) if api_key.strip() else None
    target = _safe_next(next)
    if principal is None:
        return _sign_in_page(request, target, "That API key is malformed, unknown or revoked.", 401)
    if not principal.has_any(SIGN_IN_SCOPES):
        held = ", ".join(sorted(principal.scopes)) or "none"
        return _sign_in_page(request, target, f"The dashboard needs a key with the 'auditor' or 'requester' scope "
                                              f"(or 'admin'); this key has: {held}.", 403)
    response = RedirectResponse(target, status_code=303)
    codec.set_cookie(response, request, codec.issue(principal.key_id))
    response.delete_cookie(CSRF_COOKIE, path="/dashboard")
    return response


@router.post("/sign-out")
async def sign_out(request: Request, csrf_token: Annotated[str, Form(max_length=200)] = "") -> Response:
    codec = _codec(request)
    session = codec.read(request)
    if session is not None and not codec.check_session_csrf(session, csrf_token):
        raise ProblemError(403, "forbidden", "The sign-out form's CSRF token is missing or wrong.")
    response = RedirectResponse("/dashboard/sign-in", status_code=303)
    codec.clear_cookie(response)
    return response


# ---------------------------------------------------------------------------------------------- requests
def _day(value: str | None, name: str) -> date | None:
    if not value:
        return None
    try:
        return date.fromisoformat(value)
    except ValueError as exc:
        raise ProblemError(422, "validation-error",
                           f"{name} must be a date such as 2026-12-22; got {value!r}.") from exc


def _request_filter(session: Session, state: Any, tenant_id: str, q: str) -> Any:
    """Requests whose external ID or ID is ``q``, or that name the trajectory ID ``q``."""
    rows = find_rows(session, state.settings, tenant_id=tenant_id, trajectory_id=q)
    naming = select(DeletionRequestTrajectory.request_id).where(
        DeletionRequestTrajectory.trajectory_id.in_([r.id for r in rows]))
    return or_(DeletionRequest.external_id == q, DeletionRequest.id == q, DeletionRequest.id.in_(naming))


def _model_names(session: Session, tenant_id: str, model_ids: Iterable[str | None]) -> dict[str, str]:
    ids = sorted({m for m in model_ids if m})
    if not ids:
        return {}
    return dict(session.execute(select(Model.id, Model.name).where(Model.id.in_(ids), Model.tenant_id == tenant_id))
                .tuples().all())


def verdict_labels(jobs: Iterable[Job]) -> list[str]:
    """The distinct verdict labels of a request's counted jobs' results (membership label, or the reason)."""
    labels: list[str] = []
    for job in jobs:
        if job.status == JobStatus.RETRIED:
            continue
        verdict = (job.result or {}).get("verdict")
        if not isinstance(verdict, dict):
            continue
        membership = verdict.get("membership")
        label = membership.get("verdict") if isinstance(membership, dict) else verdict.get("reason")
        if label and label not in labels:
            labels.append(str(label))
    return labels


@router.get("/requests", response_class=HTMLResponse)
def requests_page(
    request: Request, signed: Page, session: SessionDep, state: StateDep,
    status: Annotated[str | None, Query(max_length=20)] = None,
    received_from: Annotated[str | None, Query(max_length=10)] = None,
    received_to: Annotated[str | None, Query(max_length=10)] = None,
    q: Annotated[str | None, Query(max_length=500)] = None,
    overdue: Annotated[str | None, Query(max_length=5)] = None,
    page_token: Annotated[str | None, Query(max_length=2048)] = None,
) -> Response:
    principal = signed.principal
    status = status or None
    q = (q or "").strip() or None
    if status is not None and status not in STATUS_FILTERS:
        raise ProblemError(422, "validation-error",
                           f"status must be one of {', '.join(STATUS_FILTERS)}; got {status!r}.")
    start, end = _day(received_from, "received_from"), _day(received_to, "received_to")
    late = overdue == "1"
    stmt = select(DeletionRequest).where(DeletionRequest.tenant_id == principal.tenant_id)
    if status is not None:
        stmt = stmt.where(with_opendsr_status(status))
    if start is not None:
        stmt = stmt.where(DeletionRequest.received_at >= datetime.combine(start, time.min, UTC))
    if end is not None:
        stmt = stmt.where(DeletionRequest.received_at < datetime.combine(end + timedelta(days=1), time.min, UTC))
    if q is not None:
        stmt = stmt.where(_request_filter(session, state, principal.tenant_id, q))
    if late:
        stmt = stmt.where(and_(DeletionRequest.due_at.is_not(None), DeletionRequest.due_at < utcnow(),
                               open_request()))
    result = paginate(session, stmt, columns=[DeletionRequest.created_at, DeletionRequest.id],
                      scope=["dashboard-requests", principal.tenant_id, status, received_from, received_to, q, late],
                      codec=state.codec, page_size=_PAGE_SIZE, page_token=page_token or None, descending=True)
    jobs = request_routes.jobs_by_request(session, principal.tenant_id, result.items)
    outs = request_routes.requests_out(session, result.items, principal.tenant_id, jobs=jobs)
    names = _model_names(session, principal.tenant_id,
                         [j.model_id for js in jobs.values() for j in js] + [o.model_id for o in outs])
    rows = []
    for out in outs:
        touched = list(dict.fromkeys(m for m in [*(j.model_id for j in jobs[out.id]), out.model_id] if m))
        rows.append({"out": out, "deadline": render.deadline(out), "models": [names.get(m, m) for m in touched],
                     "verdicts": verdict_labels(jobs[out.id])})
    filters = {"status": status or "", "received_from": received_from or "", "received_to": received_to or "",
               "q": q or "", "overdue": "1" if late else ""}
    next_url = None
    if result.next_page_token:
        next_url = "/dashboard/requests?" + urlencode({**{k: v for k, v in filters.items() if v},
                                                        "page_token": result.next_page_token})
    return page(request, "requests.html", title="Deletion requests", signed_in=signed, rows=rows, filters=filters,
                statuses=STATUS_FILTERS, next_url=next_url, first_url="/dashboard/requests?" + urlencode(
                    {k: v for k, v in filters.items() if v}) if page_token else None)


def _owned_request(session: Session, principal: Principal, request_id: str) -> DeletionRequest:
    return get_owned(session, DeletionRequest, request_id, principal.tenant_id, "deletion request")


def _request_and_jobs(session: Session, principal: Principal, request_id: str) -> tuple[DeletionRequestOut,
                                                                                         list[JobOut]]:
    """The API's representations of a request and of each of its jobs (a 404 problem for another tenant's)."""
    out = request_routes.get_deletion_request(request_id, principal, session, Response())
    return out, [job_routes.get_job(ref.id, principal, session, Response()) for ref in out.jobs]


@router.get("/api/requests/{request_id}")
def request_state(request_id: str, signed: Page, session: SessionDep) -> Response:
    """What ``dashboard.js`` polls: the request and the few fields of each job the page shows (an ETag, and 304 on
    a match, from :class:`service.api.conditional.ConditionalGetMiddleware`)."""
    out, jobs = _request_and_jobs(session, signed.principal, request_id)
    css, text = render.deadline(out)
    return JSONResponse({"request": out.model_dump(mode="json"), "deadline": {"class": css, "text": text},
                         "jobs": [render.job_live(j) for j in jobs]})


@router.get("/requests/{request_id}", response_class=HTMLResponse)
def request_page(request: Request, request_id: str, signed: Page, session: SessionDep, state: StateDep) -> Response:
    principal = signed.principal
    out, jobs = _request_and_jobs(session, principal, request_id)
    names = _model_names(session, principal.tenant_id, [j.model_id for j in jobs] + [out.model_id])
    trajectories = list(session.execute(select(DeletionRequestTrajectory.trajectory_id).where(
        DeletionRequestTrajectory.request_id == out.id).limit(50)).scalars())
    raw_ids = list(session.execute(select(Trajectory.external_id).where(Trajectory.id.in_(trajectories)))
                   .scalars()) if trajectories else []  # None: erased, only its keyed hash is kept
    events = None
    certificates: list[Certificate] = []
    if principal.has("auditor"):
        events = audit_routes.list_audit_events(principal, session, state, PageParams(_EVENTS_SHOWN, None),
                                                request_id=out.id).items
        certificates = list(session.execute(select(Certificate).where(
            Certificate.deletion_request_id == out.id, Certificate.tenant_id == principal.tenant_id)
            .order_by(Certificate.audit_seq)).scalars())
    return page(request, "request.html", title=f"Request {out.external_id or out.id}", signed_in=signed, out=out,
                deadline=render.deadline(out), jobs=[(j, render.job_live(j)) for j in jobs], model_names=names,
                trajectory_ids=raw_ids, events=events,
                outcomes=[render.outcome(j) for j in jobs if j.result],
                certificates=certificates, poll_s=state.settings.dashboard_poll_s, plot_names=PLOT_NAMES)


# ---------------------------------------------------------------------------------------------- certificates
def _verifiable(session: Session, state: Any, principal: Principal, certificate_id: str) -> dict[str, Any]:
    return ledger_routes.verifiable_certificate(certificate_id, principal, session, state)


@router.get("/requests/{request_id}/certificate", response_class=HTMLResponse)
def certificate_page(request: Request, request_id: str, signed: Page, session: SessionDep,
                     state: StateDep) -> Response:
    principal = require_page_scope(signed, "auditor", "see certificates")
    out = request_routes.get_deletion_request(request_id, principal, session, Response())
    answer = request_routes.get_certificate(request_id, principal, session, state)
    verifier = log_signer(state.settings).verifier
    checked = []
    for certificate in answer.certificates:
        doc = _verifiable(session, state, principal, certificate.id)
        report = verify_document(doc, verifier, origin=state.settings.log_origin)
        checked.append({"certificate": certificate, "report": report, "tree_size": doc["tree_size"],
                        "checkpoint": doc["checkpoint"]})
    return page(request, "certificate.html", title=f"Certificate of {out.external_id or out.id}", signed_in=signed,
                out=out, answer=answer, checked=checked, log_key=str(verifier))


@router.get("/certificates/{certificate_id}.json")
def certificate_download(certificate_id: str, signed: Page, session: SessionDep, state: StateDep) -> Response:
    principal = require_page_scope(signed, "auditor", "download certificates")
    doc = _verifiable(session, state, principal, certificate_id)
    return Response(json.dumps(doc, indent=2, sort_keys=True), media_type="application/json", headers={
        "Content-Disposition": f'attachment; filename="certificate-{certificate_id}.json"'})


# ---------------------------------------------------------------------------------------------- evidence
@router.get("/jobs/{job_id}/plots/{name}.png")
def plot(job_id: str, name: str, signed: Page, session: SessionDep) -> Response:
    """An evidence picture of a job, through :func:`service.evidence.read_plot` (404 when the job has none)."""
    principal = signed.principal
    job = get_owned(session, Job, job_id, principal.tenant_id, "job")
    data = read_plot(session, principal.tenant_id, job.id, name) if name in PLOT_NAMES else None
    if data is None:
        raise ProblemError(404, "not-found", f"Job {job.id} has no {name!r} plot.", resource="plot", id=name)
    return Response(data, media_type="image/png", headers={"Cache-Control": "private, max-age=3600"})


# ---------------------------------------------------------------------------------------------- trajectories
@router.get("/trajectories", response_class=HTMLResponse)
def trajectory_page(request: Request, signed: Page, session: SessionDep, state: StateDep,
                    id: Annotated[str | None, Query(max_length=500)] = None) -> Response:
    trajectory_id = (id or "").strip()
    found = None
    if trajectory_id:
        found = trajectory_routes.locate_trajectory(signed.principal, session, state, trajectory_id)
    return page(request, "trajectory.html", title=f"Where is {trajectory_id}?" if trajectory_id else "Where is this "
                "ID?", signed_in=signed, trajectory_id=trajectory_id, found=found)


# ---------------------------------------------------------------------------------------------- models
def _all_pages(fetch: Any) -> list[Any]:
    items: list[Any] = []
    token: str | None = None
    while True:
        result = fetch(PageParams(500, token))
        items += result.items
        token = result.next_page_token or None
        if token is None:
            return items


@router.get("/models", response_class=HTMLResponse)
def models_page(request: Request, signed: Page, session: SessionDep, state: StateDep) -> Response:
    models = _all_pages(lambda p: model_routes.list_models(signed.principal, session, state, p))
    return page(request, "models.html", title="Models", signed_in=signed, models=models)


@router.get("/models/{model_id}", response_class=HTMLResponse)
def model_page(request: Request, model_id: str, signed: Page, session: SessionDep, state: StateDep) -> Response:
    principal = signed.principal
    model = model_routes.get_model(model_id, principal, session)
    versions = _all_pages(lambda p: model_routes.list_versions(model_id, principal, session, state, p))
    aliases = model_routes.list_aliases(model_id, principal, session)
    return page(request, "model.html", title=f"Model {model.name}", signed_in=signed, model=model, versions=versions,
                aliases=aliases, graph=lineage_svg(versions, aliases.aliases))


# ---------------------------------------------------------------------------------------------- audit log
@router.get("/audit", response_class=HTMLResponse)
def audit_page(request: Request, signed: Page, session: SessionDep, state: StateDep) -> Response:
    principal = require_page_scope(signed, "auditor", "see the audit log")
    verification = audit_routes.verify(principal, session, state)
    note = ledger_routes.checkpoint(principal, session, state, None).body.decode()
    verifier = log_signer(state.settings).verifier
    try:
        opened = open_checkpoint(note, verifier, origin=state.settings.log_origin)
        checkpoint = {"ok": True, "size": opened.size, "root": base64.b64encode(opened.root).decode(),
                      "origin": opened.origin, "detail": f"signature verified with {verifier.name}"}
    except Exception as exc:  # a checkpoint that does not verify is what this page exists to show
        checkpoint = {"ok": False, "detail": str(exc)}
    newest = session.execute(select(AuditEvent).where(AuditEvent.tenant_id == principal.tenant_id)
                             .order_by(AuditEvent.seq.desc()).limit(50)).scalars()
    return page(request, "audit.html", title="Audit log", signed_in=signed, verification=verification, note=note,
                checkpoint=checkpoint, log_key=str(verifier),
                events=[AuditEventOut.model_validate(e) for e in newest])
