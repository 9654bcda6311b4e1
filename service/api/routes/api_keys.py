"""API keys of the caller's tenant (admin scope): create (the key is shown once), list, revoke."""

from __future__ import annotations

from fastapi import APIRouter, Response
from sqlalchemy import select

from service.api.common import get_owned, problems
from service.api.deps import Admin, PageDep, SessionDep, StateDep
from service.api.pagination import paginate
from service.api.schemas import ApiKeyCreate, ApiKeyCreated, ApiKeyOut, PageOf
from service.audit_log import append_event
from service.auth import create_api_key
from service.models import ApiKey, utcnow
from service.problems import ProblemError

__all__ = ["router"]

router = APIRouter(prefix="/v1/api-keys", tags=["api keys"])


def _out(row: ApiKey) -> ApiKeyOut:
    return ApiKeyOut.model_validate(row)


@router.post("", status_code=201, response_model=ApiKeyCreated, operation_id="createApiKey",
             summary="Create an API key for this tenant", responses=problems(401, 403, 413, 422))
def create_key(body: ApiKeyCreate, principal: Admin, session: SessionDep, state: StateDep,
               response: Response) -> ApiKeyCreated:
    row, key = create_api_key(session, state.settings, tenant_id=principal.tenant_id, name=body.name,
                              scopes=body.scopes, actor=principal.actor)
    session.commit()
    response.headers["Location"] = f"/v1/api-keys/{row.id}"
    return ApiKeyCreated(**_out(row).model_dump(), key=key)


@router.get("", response_model=PageOf[ApiKeyOut], operation_id="listApiKeys", summary="List this tenant's API keys",
            responses=problems(400, 401, 403))
def list_keys(principal: Admin, session: SessionDep, state: StateDep, page: PageDep) -> PageOf[ApiKeyOut]:
    result = paginate(session, select(ApiKey).where(ApiKey.tenant_id == principal.tenant_id),
                      columns=[ApiKey.created_at, ApiKey.id], scope=["api-keys", principal.tenant_id],
                      codec=state.codec, page_size=page.size, page_token=page.token)
    return PageOf[ApiKeyOut](items=[_out(r) for r in result.items], next_page_token=result.next_page_token)


@router.delete("/{key_id}", response_model=ApiKeyOut, operation_id="revokeApiKey", summary="Revoke an API key",
               responses=problems(401, 403, 404, 409))
def revoke_key(key_id: str, principal: Admin, session: SessionDep, state: StateDep) -> ApiKeyOut:
    row = get_owned(session, ApiKey, key_id, principal.tenant_id, "API key")
    if row.id == principal.key_id:
        raise ProblemError(409, "conflict", "An API key cannot revoke itself; revoke it with another admin key.")
    if row.revoked_at is None:  # revoking twice is a no-op that answers the same
        row.revoked_at = utcnow()
        append_event(session, tenant_id=principal.tenant_id, event_type="api_key.revoked", actor=principal.actor,
                     payload={"api_key_id": row.id, "prefix": row.prefix})
        session.commit()
    state.auth_cache.forget_key(row.id)
    return _out(row)
