"""The audit log (auditor scope): events in chain order with filters, and verification of the hash chain.

Filtering by ``trajectory_id`` never stores or compares the raw ID: it is turned into its keyed hash under each
of the tenant's datasets, and events whose ``trajectory_keys`` hold any of those hashes match (a JSONB
``?|`` on PostgreSQL, ``json_each`` on SQLite). The chain is one for the whole deployment; verification checks all
of it but reports to a tenant only its share (:func:`service.audit_log.for_tenant`: whether the chain verified,
its own events covered, its newest one as the head), never the global head or other tenants' counts, whatever the
key's scope (``admin`` is a tenant's admin). The global figures are for the deployment's operator:
``rff-service verify-audit``. The events themselves are filtered to the caller's tenant. Both first chain what is
waiting in the outbox (:mod:`service.audit_log`), so every committed event is listed and checked.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query
from sqlalchemy import Text, cast, literal, or_, select
from sqlalchemy.dialects.postgresql import JSONB, array
from sqlalchemy.orm import Session

from service.api.common import problems
from service.api.deps import Auditor, PageDep, SessionDep, StateDep
from service.api.pagination import paginate
from service.api.schemas import AuditEventOut, ChainVerificationOut, PageOf
from service.audit_chainer import chain_all
from service.audit_log import for_tenant, verify_chain
from service.models import AuditEvent, Dataset
from service.security import trajectory_key

__all__ = ["router"]

router = APIRouter(prefix="/v1", tags=["audit"])


def _has_any_key(session: Session, keys: list[str]) -> Any:
    dialect = session.get_bind().dialect.name
    if dialect == "postgresql":
        return cast(AuditEvent.trajectory_keys, JSONB).has_any(array(keys))
    if dialect == "sqlite":
        from sqlalchemy import func

        each = func.json_each(AuditEvent.trajectory_keys).table_valued("value").alias("each_key")
        return select(literal(1)).select_from(each).where(each.c.value.in_(keys)).exists()
    # Other databases: the keys are hex, so a quoted match on the JSON text is exact.
    return or_(*(cast(AuditEvent.trajectory_keys, Text).like(f'%"{k}"%') for k in keys))


@router.get("/audit-events", response_model=PageOf[AuditEventOut], operation_id="listAuditEvents",
            summary="Audit events in chain order (auditor scope)", responses=problems(400, 401, 403))
def list_audit_events(
    principal: Auditor, session: SessionDep, state: StateDep, page: PageDep,
    model_id: Annotated[str | None, Query(max_length=36)] = None,
    request_id: Annotated[str | None, Query(max_length=36, description="A deletion request ID.")] = None,
    job_id: Annotated[str | None, Query(max_length=36)] = None,
    event_type: Annotated[str | None, Query(max_length=60)] = None,
    trajectory_id: Annotated[str | None, Query(min_length=1, max_length=500,
                                               description="Events concerning this trajectory (matched by its "
                                                           "keyed hash in any of the tenant's datasets).")] = None,
) -> PageOf[AuditEventOut]:
    chain_all(state.settings)  # what is committed is listed, even if the chainer has not reached it yet
    stmt = select(AuditEvent).where(AuditEvent.tenant_id == principal.tenant_id)
    for column, value in ((AuditEvent.model_id, model_id), (AuditEvent.request_id, request_id),
                          (AuditEvent.job_id, job_id), (AuditEvent.event_type, event_type)):
        if value is not None:
            stmt = stmt.where(column == value)
    if trajectory_id is not None:
        dataset_ids = session.execute(select(Dataset.id).where(Dataset.tenant_id == principal.tenant_id)).scalars()
        keys = [trajectory_key(state.settings.secret_key, ds, trajectory_id) for ds in dataset_ids]
        if not keys:
            return PageOf[AuditEventOut](items=[], next_page_token="")
        stmt = stmt.where(_has_any_key(session, keys))
    result = paginate(session, stmt, columns=[AuditEvent.seq],
                      scope=["audit-events", principal.tenant_id, model_id, request_id, job_id, event_type,
                             trajectory_id], codec=state.codec, page_size=page.size, page_token=page.token)
    return PageOf[AuditEventOut](items=[AuditEventOut.model_validate(e) for e in result.items],
                                 next_page_token=result.next_page_token)


@router.get("/audit/verify", response_model=ChainVerificationOut, operation_id="verifyAuditChain",
            summary="Recompute the hash chain; report the tenant's share and its first bad row (auditor scope)",
            responses=problems(401, 403))
def verify(principal: Auditor, session: SessionDep, state: StateDep) -> ChainVerificationOut:
    chain_all(state.settings)
    result = for_tenant(session, verify_chain(session), principal.tenant_id)
    return ChainVerificationOut(**result.to_dict())
