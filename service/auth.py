"""API-key authentication, scopes, key management and the idempotent bootstrap of a tenant's first admin key.

A key ``rff_<prefix>_<secret>`` is found by its prefix and checked in constant time against the stored HMAC
(:mod:`service.security`); revoked keys fail like unknown ones. Scopes: ``requester``, ``operator``,
``auditor``, ``admin``; ``admin`` implies every other scope. A :class:`Principal` carries the tenant every query
of the request is filtered on.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from sqlalchemy import Connection, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.audit_log import append_event
from service.db import session_scope
from service.models import ApiKey, Tenant
from service.security import SCOPES, generate_api_key, hash_api_key, split_api_key, verify_api_key
from service.settings import Settings

__all__ = ["ADMIN", "Principal", "authenticate", "bootstrap", "create_api_key", "normalize_scopes"]

ADMIN = "admin"


@dataclass(frozen=True)
class Principal:
    """The authenticated caller: which key, which tenant, which scopes."""

    key_id: str
    tenant_id: str
    scopes: frozenset[str]

    @property
    def actor(self) -> str:
        """How the audit log and alias history name this caller."""
        return f"key:{self.key_id}"

    def has(self, scope: str) -> bool:
        return ADMIN in self.scopes or scope in self.scopes

    def has_any(self, scopes: Iterable[str]) -> bool:
        return any(self.has(s) for s in scopes)


def normalize_scopes(scopes: Iterable[str]) -> list[str]:
    """Sorted, de-duplicated scopes; raises ``ValueError`` naming any unknown one."""
    wanted = set(scopes)
    unknown = sorted(wanted - set(SCOPES))
    if unknown:
        raise ValueError(f"unknown scope(s) {', '.join(map(repr, unknown))}; valid: {', '.join(SCOPES)}")
    if not wanted:
        raise ValueError("at least one scope is required")
    return sorted(wanted)


def authenticate(db: Session | Connection, settings: Settings, raw_key: str) -> Principal | None:
    """The principal of a presented key, or None when it is malformed, unknown, wrong or revoked."""
    prefix = split_api_key(raw_key)
    if prefix is None:
        return None
    row = db.execute(select(ApiKey.id, ApiKey.tenant_id, ApiKey.key_hash, ApiKey.scopes, ApiKey.revoked_at)
                     .where(ApiKey.prefix == prefix)).one_or_none()
    if row is None or row.revoked_at is not None:
        return None
    if not verify_api_key(settings.secret_key, raw_key, row.key_hash):
        return None
    return Principal(key_id=row.id, tenant_id=row.tenant_id, scopes=frozenset(row.scopes))


def create_api_key(session: Session, settings: Settings, *, tenant_id: str, name: str, scopes: Sequence[str],
                   actor: str, key: str | None = None) -> tuple[ApiKey, str]:
    """Add a key (generated unless ``key`` is given) in the caller's transaction; returns (row, full key).

    The full key is returned only here; the database keeps its prefix and HMAC.
    """
    clean_scopes = normalize_scopes(scopes)
    if key is None:
        key, prefix = generate_api_key()
    else:
        found = split_api_key(key)
        if found is None:
            raise ValueError("an API key must look like rff_<12 hex characters>_<secret of at least 16 characters>")
        prefix = found
    row = ApiKey(tenant_id=tenant_id, name=name, prefix=prefix, key_hash=hash_api_key(settings.secret_key, key),
                 scopes=clean_scopes)
    session.add(row)
    session.flush()
    append_event(session, tenant_id=tenant_id, event_type="api_key.created", actor=actor,
                 payload={"api_key_id": row.id, "name": name, "prefix": prefix, "scopes": clean_scopes})
    return row, key


def _bootstrap_once(settings: Settings, tenant_name: str, key: str | None, scopes: Sequence[str]) -> str:
    with session_scope(settings) as session:
        tenant = session.execute(select(Tenant).where(Tenant.name == tenant_name)).scalar_one_or_none()
        if tenant is None:
            tenant = Tenant(name=tenant_name)
            session.add(tenant)
            session.flush()
            append_event(session, tenant_id=tenant.id, event_type="tenant.created", actor="bootstrap",
                         payload={"name": tenant_name})
        if key is not None:
            prefix = split_api_key(key)
            if prefix is None:
                raise ValueError("the bootstrap key must look like rff_<12 hex characters>_<secret of at least 16 "
                                 "characters>")
            existing = session.execute(select(ApiKey).where(ApiKey.prefix == prefix)).scalar_one_or_none()
            if existing is not None:
                if existing.tenant_id != tenant.id or not verify_api_key(settings.secret_key, key, existing.key_hash):
                    raise ValueError(f"an API key with prefix {prefix} already exists and is not this tenant's "
                                     "bootstrap key")
                if existing.revoked_at is not None:
                    raise ValueError(f"the bootstrap key with prefix {prefix} was revoked; choose another key")
                return key
        _, full = create_api_key(session, settings, tenant_id=tenant.id, name="bootstrap", scopes=scopes,
                                 actor="bootstrap", key=key)
        return full


def bootstrap(settings: Settings, tenant_name: str, key: str | None = None,
              scopes: Sequence[str] = (ADMIN,)) -> str:
    """Create the tenant (if missing) and an API key for it; returns the key.

    Idempotent: with ``key`` given, a second call (or a concurrent one in another process) finds the key and
    returns it; without ``key`` each call creates a fresh key (a secret cannot be shown twice).
    """
    try:
        return _bootstrap_once(settings, tenant_name, key, scopes)
    except IntegrityError:
        # Another process created the tenant or the key between our read and our insert: the second pass sees it.
        return _bootstrap_once(settings, tenant_name, key, scopes)
