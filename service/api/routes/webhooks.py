"""Status callbacks in the API: the tenant's webhook endpoints (operator scope: create — the signing secret is
shown once —, list, get, delete) and the delivery log of a deletion request (any read scope).

Destinations are checked by :mod:`service.notify.destinations` when registered (here, and for a request's
``status_callback_urls`` in :mod:`service.api.routes.deletion_requests`) and again at every send; a refusal is a
422 ``callback-destination-refused`` problem naming the URL and the rule.
"""

from __future__ import annotations

from collections.abc import Sequence

from fastapi import APIRouter, Response
from sqlalchemy import select, update

from service.api.common import get_owned, problems
from service.api.deps import Operator, PageDep, Reader, SessionDep, StateDep
from service.api.pagination import paginate
from service.api.schemas import (
    PageOf,
    WebhookAttemptOut,
    WebhookDeliveriesOut,
    WebhookDeliveryOut,
    WebhookEndpointCreate,
    WebhookEndpointCreated,
    WebhookEndpointOut,
)
from service.audit_log import append_event
from service.models import DeletionRequest, WebhookAttempt, WebhookDelivery, WebhookEndpoint, WebhookEvent, utcnow
from service.notify.destinations import RefusedDestination, check
from service.notify.signing import endpoint_secret, new_salt
from service.problems import ProblemError
from service.settings import Settings

__all__ = ["check_destinations", "refused_problem", "router"]

router = APIRouter(tags=["webhooks"])


def refused_problem(exc: RefusedDestination, field: str, index: int | None = None) -> ProblemError:
    """The 422 problem of a refused destination, naming the URL, the rule and the field."""
    location: list[str | int] = ["body", field] + ([] if index is None else [index])
    pointer = f"#/{field}" + ("" if index is None else f"/{index}")
    return ProblemError(422, "callback-destination-refused", f"Callback destination {exc.url!r} is refused: "
                        f"{exc.reason}.", url=exc.url, reason=exc.reason,
                        errors=[{"location": location, "field": field, "pointer": pointer, "message": exc.reason,
                                 "type": "destination_refused"}])


def check_destinations(settings: Settings, urls: Sequence[str], field: str) -> None:
    """Check every URL (resolving hosts: call it off the event loop); the first refusal as a problem."""
    for index, url in enumerate(urls):
        try:
            check(url, settings)
        except RefusedDestination as exc:
            raise refused_problem(exc, field, index) from None


@router.post("/v1/webhook-endpoints", status_code=201, response_model=WebhookEndpointCreated,
             operation_id="createWebhookEndpoint", summary="Register a destination for every request's status "
             "changes (the signing secret is shown once)", responses=problems(401, 403, 413, 422))
def create_endpoint(body: WebhookEndpointCreate, principal: Operator, session: SessionDep, state: StateDep,
                    response: Response) -> WebhookEndpointCreated:
    try:
        check(body.url, state.settings)
    except RefusedDestination as exc:
        raise refused_problem(exc, "url") from None
    row = WebhookEndpoint(tenant_id=principal.tenant_id, url=body.url, description=body.description,
                          secret_salt=new_salt(), created_by=principal.actor)
    session.add(row)
    session.flush()
    append_event(session, tenant_id=principal.tenant_id, event_type="webhook_endpoint.created", actor=principal.actor,
                 payload={"webhook_endpoint_id": row.id, "url": row.url})
    session.commit()
    response.headers["Location"] = f"/v1/webhook-endpoints/{row.id}"
    return WebhookEndpointCreated(**WebhookEndpointOut.model_validate(row).model_dump(),
                                  secret=endpoint_secret(state.settings, row.id, row.secret_salt))


@router.get("/v1/webhook-endpoints", response_model=PageOf[WebhookEndpointOut], operation_id="listWebhookEndpoints",
            summary="This tenant's webhook endpoints (deleted ones included, marked)",
            responses=problems(400, 401, 403))
def list_endpoints(principal: Operator, session: SessionDep, state: StateDep,
                   page: PageDep) -> PageOf[WebhookEndpointOut]:
    result = paginate(session, select(WebhookEndpoint).where(WebhookEndpoint.tenant_id == principal.tenant_id),
                      columns=[WebhookEndpoint.created_at, WebhookEndpoint.id],
                      scope=["webhook-endpoints", principal.tenant_id], codec=state.codec, page_size=page.size,
                      page_token=page.token)
    return PageOf[WebhookEndpointOut](items=[WebhookEndpointOut.model_validate(r) for r in result.items],
                                      next_page_token=result.next_page_token)


@router.get("/v1/webhook-endpoints/{endpoint_id}", response_model=WebhookEndpointOut,
            operation_id="getWebhookEndpoint", summary="A webhook endpoint", responses=problems(401, 403, 404))
def get_endpoint(endpoint_id: str, principal: Operator, session: SessionDep) -> WebhookEndpointOut:
    return WebhookEndpointOut.model_validate(
        get_owned(session, WebhookEndpoint, endpoint_id, principal.tenant_id, "webhook endpoint"))


@router.delete("/v1/webhook-endpoints/{endpoint_id}", response_model=WebhookEndpointOut,
               operation_id="deleteWebhookEndpoint",
               summary="Delete a webhook endpoint (its pending deliveries are abandoned)",
               responses=problems(401, 403, 404))
def delete_endpoint(endpoint_id: str, principal: Operator, session: SessionDep) -> WebhookEndpointOut:
    row = get_owned(session, WebhookEndpoint, endpoint_id, principal.tenant_id, "webhook endpoint")
    if row.deleted_at is None:  # deleting twice answers the same
        now = utcnow()
        row.deleted_at = now
        abandoned = session.execute(update(WebhookDelivery).where(
            WebhookDelivery.endpoint_id == row.id, WebhookDelivery.status == "pending")
            .values(status="abandoned", next_attempt_at=None, last_error="the webhook endpoint was deleted")
            .execution_options(synchronize_session=False)).rowcount
        append_event(session, tenant_id=principal.tenant_id, event_type="webhook_endpoint.deleted",
                     actor=principal.actor, payload={"webhook_endpoint_id": row.id, "abandoned_deliveries": abandoned})
        session.commit()
    return WebhookEndpointOut.model_validate(row)


@router.get("/v1/deletion-requests/{request_id}/deliveries", response_model=WebhookDeliveriesOut,
            operation_id="listDeletionRequestDeliveries",
            summary="The status callbacks of a request: every delivery and each of its attempts",
            responses=problems(401, 403, 404))
def list_deliveries(request_id: str, principal: Reader, session: SessionDep) -> WebhookDeliveriesOut:
    request = get_owned(session, DeletionRequest, request_id, principal.tenant_id, "deletion request")
    rows = session.execute(select(WebhookDelivery, WebhookEvent).join(
        WebhookEvent, WebhookEvent.id == WebhookDelivery.event_id).where(
        WebhookDelivery.request_id == request.id, WebhookDelivery.tenant_id == principal.tenant_id)
        .order_by(WebhookEvent.created_at, WebhookEvent.id, WebhookDelivery.created_at, WebhookDelivery.id)).all()
    attempts: dict[str, list[WebhookAttempt]] = {}
    if rows:
        for a in session.execute(select(WebhookAttempt).where(
                WebhookAttempt.delivery_id.in_([d.id for d, _ in rows])).order_by(WebhookAttempt.attempt)).scalars():
            attempts.setdefault(a.delivery_id, []).append(a)
    return WebhookDeliveriesOut(request_id=request.id, deliveries=[
        WebhookDeliveryOut(id=d.id, webhook_id=e.id, event_type=e.event_type, event_status=e.status,
                           endpoint_id=d.endpoint_id, url=d.url, status=d.status,  # type: ignore[arg-type]
                           attempts=d.attempts, next_attempt_at=d.next_attempt_at,
                           last_status_code=d.last_status_code, last_error=d.last_error,
                           delivered_at=d.delivered_at, created_at=d.created_at,
                           attempt_log=[WebhookAttemptOut.model_validate(a) for a in attempts.get(d.id, [])])
        for d, e in rows])
