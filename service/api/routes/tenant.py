"""The caller's tenant: its settings (any scope reads them; admin scope changes them, audited).

Today the one setting is the regulation window of deletion requests (:mod:`service.erasure.deadlines`): each
tenant is a data controller under its own regulation, so ``PATCH /v1/tenant`` with ``{"request_window_days": 45}``
gives its requests a deadline 45 days after receipt, and ``null`` returns it to the deployment's window
(``RFF_REQUEST_WINDOW_DAYS``, else one calendar month). A change applies to requests received after it; each one is
the audit event ``tenant.updated`` with the previous and the new value. The deployment's operator sets the same
with ``rff-service tenant NAME --request-window-days W``.
"""

from __future__ import annotations

from fastapi import APIRouter
from sqlalchemy import select

from service.api.common import problems
from service.api.deps import Admin, Reader, SessionDep, StateDep
from service.api.schemas import TenantOut, TenantUpdate
from service.erasure.deadlines import set_request_window, window_duration
from service.models import Tenant
from service.problems import ProblemError
from service.settings import Settings

__all__ = ["router", "tenant_out"]

router = APIRouter(prefix="/v1/tenant", tags=["tenant"])


def tenant_out(tenant: Tenant, settings: Settings) -> TenantOut:
    effective = tenant.request_window_days if tenant.request_window_days is not None else settings.request_window_days
    return TenantOut(id=tenant.id, name=tenant.name, created_at=tenant.created_at,
                     request_window_days=tenant.request_window_days,
                     effective_request_window=window_duration(effective),
                     links={"self": "/v1/tenant", "audit_events": "/v1/audit-events?event_type=tenant.updated"})


def _tenant(session: SessionDep, tenant_id: str, *, lock: bool = False) -> Tenant:
    stmt = select(Tenant).where(Tenant.id == tenant_id)
    row = session.execute(stmt.with_for_update() if lock else stmt).scalar_one_or_none()
    if row is None:  # a key outlived its tenant: nothing the caller can fix
        raise ProblemError(404, "not-found", "The API key's tenant no longer exists.", resource="tenant",
                           id=tenant_id)
    return row


@router.get("", response_model=TenantOut, operation_id="getTenant",
            summary="The caller's tenant and its settings (the regulation window)", responses=problems(401, 403, 404))
def get_tenant(principal: Reader, session: SessionDep, state: StateDep) -> TenantOut:
    return tenant_out(_tenant(session, principal.tenant_id), state.settings)


@router.patch("", response_model=TenantOut, operation_id="updateTenant",
              summary="Change the tenant's settings: the regulation window of deletion requests (admin scope; "
                      "audited)", responses=problems(400, 401, 403, 404, 413, 422))
def update_tenant(body: TenantUpdate, principal: Admin, session: SessionDep, state: StateDep) -> TenantOut:
    tenant = _tenant(session, principal.tenant_id, lock=True)
    if "request_window_days" in body.model_fields_set:
        set_request_window(session, tenant, body.request_window_days, actor=principal.actor)
    session.commit()
    return tenant_out(tenant, state.settings)
