"""The callbacks' transactional outbox: an event is written in the transaction that changes a request's status.

Code that changes a job's status calls :func:`request_changed` (``job`` attached to its session) or
:func:`requests_changed` (a Core ``UPDATE``); that only notes the request on the session. The callers: the
worker's lease (``worker.lease.take``: running), its results (``worker.results._succeed``) and failures
(``worker.claim.fail_in_session``, the sweeper's poison jobs included), and the API's cancellation
(``DELETE /v1/jobs/{id}``). A requeue (back to pending) calls nothing. Just before the
session commits (a ``before_commit`` listener), for each noted request, in ID order:

1. the request row is locked (``SELECT … FOR UPDATE``): two transactions finishing jobs of one request take turns,
   so the second sees the first's job statuses and the last change is never missed; every transaction locks its
   requests in the same order, so two of them cannot deadlock on it;
2. its status is computed from its jobs (:func:`service.erasure.status.overall_status`, what the API shows) and
   compared with the newest event's (``pending`` before the first); unchanged, or back to ``pending`` (a job
   requeued), writes nothing;
3. otherwise one ``webhook_events`` row (``id`` = the ``webhook-id``, ``body`` = the exact JSON to send) and one
   ``webhook_deliveries`` row per destination — the request's ``status_callback_urls`` and the tenant's webhook
   endpoints — due now. A request with no destination gets no event.

The rows commit or roll back with the status change itself: a crash before the commit leaves neither, one after
it leaves deliveries the dispatcher (:mod:`service.notify.dispatch`) sends whenever a worker runs next. The event
body carries no trajectory IDs, only the request's ID, status and job counts, and links.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from datetime import datetime
from typing import Any

from sqlalchemy import event, select
from sqlalchemy.orm import Session, object_session

from service.erasure.status import overall_status
from service.models import (
    DeletionRequest,
    Job,
    WebhookDelivery,
    WebhookEndpoint,
    WebhookEvent,
    new_id,
    utcnow,
)

__all__ = ["EVENT_TYPE", "event_body", "request_changed", "requests_changed", "write_status_events"]

EVENT_TYPE = "deletion_request.status_changed"
_CHANGED = "rff_notify_changed"


def request_changed(job: Job) -> None:
    """Note that ``job`` (attached to a session) changed status: its request's event is decided at commit."""
    if job.deletion_request_id is None:
        return
    session = object_session(job)
    if session is None:
        raise RuntimeError(f"job {job.id} is not attached to a session: its status change cannot be announced")
    requests_changed(session, [job.deletion_request_id])


def requests_changed(session: Session, request_ids: Iterable[str | None]) -> None:
    """Note requests whose jobs ``session`` changed (for writes that bypass the ORM objects)."""
    noted = session.info.setdefault(_CHANGED, set())
    noted.update(r for r in request_ids if r is not None)


@event.listens_for(Session, "before_commit")
def _write_noted(session: Session) -> None:
    noted = session.info.pop(_CHANGED, None)
    if noted:
        write_status_events(session, sorted(noted))


@event.listens_for(Session, "after_rollback")
def _drop_noted(session: Session) -> None:
    session.info.pop(_CHANGED, None)


def event_body(event_id: str, request: DeletionRequest, status: str, previous: str, job_counts: dict[str, int],
               at: datetime) -> str:
    """The JSON of one event, as sent and signed (Standard Webhooks' ``type`` / ``timestamp`` / ``data``)."""
    base = f"/v1/deletion-requests/{request.id}"
    body: dict[str, Any] = {
        "type": EVENT_TYPE, "timestamp": at.isoformat().replace("+00:00", "Z"),
        "data": {"event_id": event_id, "request_id": request.id, "status": status, "previous_status": previous,
                 "job_counts": dict(sorted(job_counts.items())),
                 "links": {"self": base, "certificate": f"{base}/certificate", "deliveries": f"{base}/deliveries"}}}
    return json.dumps(body, separators=(",", ":"), ensure_ascii=False)


def _previous_status(session: Session, request_id: str) -> str:
    newest = session.execute(select(WebhookEvent.status).where(WebhookEvent.request_id == request_id)
                             .order_by(WebhookEvent.created_at.desc(), WebhookEvent.id.desc()).limit(1)).scalar()
    return newest or "pending"


def write_status_events(session: Session, request_ids: Sequence[str], *,
                        now: datetime | None = None) -> list[WebhookEvent]:
    """Steps 1–3 of the module docstring for ``request_ids`` in the caller's transaction; the events written."""
    now = now or utcnow()
    session.flush()
    requests = session.execute(select(DeletionRequest).where(DeletionRequest.id.in_(list(request_ids)))
                               .order_by(DeletionRequest.id).with_for_update()).scalars().all()
    endpoints: dict[str, list[WebhookEndpoint]] = {}
    written = []
    for request in requests:
        statuses = list(session.execute(select(Job.status).where(Job.deletion_request_id == request.id)).scalars())
        status = overall_status(statuses)
        previous = _previous_status(session, request.id)
        if status == previous or status == "pending":
            continue
        if request.tenant_id not in endpoints:
            endpoints[request.tenant_id] = list(session.execute(select(WebhookEndpoint).where(
                WebhookEndpoint.tenant_id == request.tenant_id, WebhookEndpoint.deleted_at.is_(None))
                .order_by(WebhookEndpoint.created_at, WebhookEndpoint.id)).scalars())
        targets: list[tuple[str | None, str]] = [(None, url) for url in request.status_callback_urls or []]
        targets += [(e.id, e.url) for e in endpoints[request.tenant_id]]
        if not targets:
            continue
        counts: dict[str, int] = {}
        for s in statuses:
            counts[s] = counts.get(s, 0) + 1
        event_id = "msg_" + new_id().replace("-", "")
        row = WebhookEvent(id=event_id, tenant_id=request.tenant_id, request_id=request.id, event_type=EVENT_TYPE,
                           status=status, body=event_body(event_id, request, status, previous, counts, now),
                           created_at=now)
        session.add(row)
        session.flush()  # the deliveries reference it
        session.add_all([WebhookDelivery(tenant_id=request.tenant_id, event_id=event_id, request_id=request.id,
                                         endpoint_id=endpoint_id, url=url, next_attempt_at=now, created_at=now)
                         for endpoint_id, url in targets])
        written.append(row)
    session.flush()
    return written
