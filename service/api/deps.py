"""FastAPI dependencies: the app's settings, a database session per request, the artifact store, the
authenticated principal and scope checks, and pagination parameters.

Authentication reads ``Authorization: Bearer <key>`` or ``X-API-Key: <key>``; both are declared as security
schemes so the OpenAPI document shows them. Scope checks answer 403 naming the scopes needed; a missing or bad
key answers 401 with ``WWW-Authenticate``.
"""

from __future__ import annotations

import asyncio
import weakref
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field
from typing import Annotated, Any, TypeVar

from fastapi import Depends, Query, Request
from fastapi.concurrency import run_in_threadpool
from sqlalchemy.orm import Session

from service.api.auth_cache import AuthCache
from service.api.pagination import PageTokenCodec, effective_page_size
from service.api.rate_limit import KeyRateLimiter
from service.auth import Principal, authenticate
from service.batching import BatchRunner
from service.db import POOL_SIZE, autocommit_connection, get_sessionmaker
from service.metrics import UNMATCHED_ROUTE, Metrics
from service.problems import ProblemError
from service.queue import EnqueueMany
from service.settings import Settings
from service.storage import ArtifactStore

__all__ = [
    "READ_SCOPES",
    "SECURITY_SCHEMES",
    "Admin",
    "AppState",
    "Auditor",
    "Operator",
    "PageDep",
    "PageParams",
    "Principal",
    "Reader",
    "Requester",
    "RequesterOrOperator",
    "SessionDep",
    "SettingsDep",
    "StateDep",
    "authenticate_key",
    "authenticates",
    "get_principal",
    "require",
    "unlimited_principal",
]

READ_SCOPES = ("requester", "operator", "auditor")


@dataclass
class AppState:
    """What every request of one app shares."""

    settings: Settings
    enqueue: EnqueueMany
    """Sends committed jobs to the broker (:func:`service.queue.enqueue_jobs`)."""
    metrics: Metrics
    codec: PageTokenCodec
    intake: BatchRunner[Any, Any]
    """Where deletion requests go (:mod:`service.api.intake`); started on first use."""
    auth_cache: AuthCache
    rate_limiter: KeyRateLimiter
    """Each key's request rate (:mod:`service.api.rate_limit`), checked once its key authenticated."""
    _store: ArtifactStore | None = None
    _slots: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, asyncio.Semaphore] = field(
        default_factory=weakref.WeakKeyDictionary)

    def session_slots(self) -> asyncio.Semaphore:
        """The running event loop's bound on requests holding a database session (see :func:`get_session`); one
        per loop, as an asyncio semaphore belongs to one (a test client may run each request in a loop of its own)."""
        loop = asyncio.get_running_loop()
        slots = self._slots.get(loop)
        if slots is None:
            slots = self._slots[loop] = asyncio.Semaphore(POOL_SIZE)
        return slots

    @property
    def store(self) -> ArtifactStore:
        # Built on first use so an app whose artifact root is not writable still answers /healthz.
        if self._store is None:
            self._store = ArtifactStore.from_settings(self.settings)
        return self._store


# Dependencies that do no I/O are ``async def``: FastAPI runs a plain ``def`` dependency in the thread pool, and
# each such hop (hand-off, GIL switch, wake-up) cost a request about a millisecond — several per request.
async def get_state(request: Request) -> AppState:
    return request.app.state.rff  # type: ignore[no-any-return]


StateDep = Annotated[AppState, Depends(get_state)]


async def get_settings(state: StateDep) -> Settings:
    return state.settings


SettingsDep = Annotated[Settings, Depends(get_settings)]


async def get_session(state: StateDep) -> AsyncIterator[Session]:
    """One session per request; routes commit explicitly, anything uncommitted is rolled back on close.

    Creating a session does no I/O (it connects on first use), so only closing one that holds a connection
    (a rollback and a pool check-in) goes to the thread pool.

    At most :data:`service.db.POOL_SIZE` requests of an event loop hold a session at once; the others wait here,
    holding neither a thread nor a connection. Without the bound, more requests in flight than threads deadlocked:
    a sync route's session keeps its connection until the response is sent, and FastAPI validates the route's
    answer in the thread pool first, so finished requests held every pooled connection while waiting for a thread,
    and every thread was a route waiting for a connection, until the pool's 30 s timeout (200 dashboards polling
    one API process on a loaded machine). With the bound the sessions need at most the pool; the overflow is left
    to the key lookups, which hold a thread while they wait for a connection.
    """
    async with state.session_slots():
        session = get_sessionmaker(state.settings)()
        try:
            yield session
        finally:
            if session.in_transaction():
                await run_in_threadpool(session.close)
            else:
                session.close()


SessionDep = Annotated[Session, Depends(get_session)]

SECURITY_SCHEMES: dict[str, dict[str, Any]] = {
    "BearerKey": {"type": "http", "scheme": "bearer",
                  "description": "An API key rff_<prefix>_<secret> as a bearer token."},
    "ApiKeyHeader": {"type": "apiKey", "in": "header", "name": "X-API-Key",
                     "description": "The same API key in the X-API-Key header."},
}
"""The OpenAPI security schemes of every route that authenticates (:func:`service.api.app.create_app` declares them;
they are not FastAPI security dependencies: see :func:`require`)."""
_CHALLENGE = {"WWW-Authenticate": 'Bearer realm="rff"'}


def _presented_key(request: Request) -> str | None:
    """The key of ``Authorization: Bearer <key>`` (scheme case-insensitive), else of ``X-API-Key``."""
    authorization = request.headers.get("authorization")
    if authorization:
        scheme, _, credentials = authorization.partition(" ")
        if scheme.lower() == "bearer" and credentials.strip():
            return credentials
    return request.headers.get("x-api-key")


async def get_principal(request: Request) -> Principal:
    """The caller, from its key (cached for ``auth_cache_s``); 401 with a challenge when the key is missing or bad,
    429 when the key is past its rate limit (:mod:`service.api.rate_limit`)."""
    principal = await unlimited_principal(request)
    state: AppState = request.app.state.rff
    route = request.scope.get("route")
    state.rate_limiter.check(principal, getattr(route, "path", UNMATCHED_ROUTE))
    return principal


async def unlimited_principal(request: Request) -> Principal:
    """:func:`get_principal` without the rate limit: for ``/readyz``, which a key may call but never spends it on."""
    state: AppState = request.app.state.rff
    raw = _presented_key(request)
    if not raw or not raw.strip():
        authorization = request.headers.get("authorization")
        detail = ("The Authorization header must use the Bearer scheme ('Authorization: Bearer <key>')."
                  if authorization else "No API key: send 'Authorization: Bearer <key>' or 'X-API-Key: <key>'.")
        raise ProblemError(401, "unauthenticated", detail, headers=_CHALLENGE)
    raw = raw.strip()
    principal = await state.auth_cache.get_or_load(raw, lambda: run_in_threadpool(authenticate_key, state.settings,
                                                                                  raw))
    if principal is None:
        raise ProblemError(401, "unauthenticated", "The API key is malformed, unknown or revoked.",
                           headers={"WWW-Authenticate": 'Bearer realm="rff", error="invalid_token"'})
    request.state.principal = principal
    return principal


def authenticate_key(settings: Settings, raw: str) -> Principal | None:
    """The principal of a presented key (None: malformed, unknown or revoked), read on a short connection."""
    # Its own short connection, released before the route runs; a lone SELECT needs no transaction (and on SQLite
    # must not take the write lock a transaction takes there).
    with autocommit_connection(settings) as conn:
        return authenticate(conn, settings, raw)


def require(*scopes: str) -> Callable[[Request], Awaitable[Principal]]:
    """A dependency passing principals holding any of ``scopes`` (``admin`` holds all).

    One flat dependency taking the request (marked ``authenticates`` for the OpenAPI document), not a tree of
    FastAPI security dependencies: FastAPI solves each node of a route's dependency tree on every request, and the
    tree of the scope check, the principal, the app state and the two security schemes was most of what FastAPI
    spent on the busiest route."""

    async def check(request: Request) -> Principal:
        principal = await get_principal(request)
        if not principal.has_any(scopes):
            needed = " or ".join(repr(s) for s in scopes)
            held = ", ".join(sorted(principal.scopes)) or "none"
            raise ProblemError(403, "forbidden", f"This operation needs the {needed} scope (or 'admin'); the API "
                               f"key has: {held}.", required_scopes=sorted({*scopes, "admin"}))
        return principal

    return authenticates(check)


E = TypeVar("E", bound=Callable[..., Any])


def authenticates(call: E) -> E:
    """Mark ``call`` as authenticating, for the OpenAPI document's security requirements: a :func:`require` check,
    or an endpoint that awaits one itself instead of declaring it."""
    call.authenticates = True  # type: ignore[attr-defined]
    return call


Reader = Annotated[Principal, Depends(require(*READ_SCOPES))]
Requester = Annotated[Principal, Depends(require("requester"))]
Operator = Annotated[Principal, Depends(require("operator"))]
Auditor = Annotated[Principal, Depends(require("auditor"))]
Admin = Annotated[Principal, Depends(require("admin"))]
RequesterOrOperator = Annotated[Principal, Depends(require("requester", "operator"))]


@dataclass(frozen=True)
class PageParams:
    size: int
    token: str | None


async def page_params(
    settings: SettingsDep,
    page_size: Annotated[int | None, Query(ge=1, description="Items per page (default and maximum: see settings; "
                                                             "larger values are coerced to the maximum).")] = None,
    page_token: Annotated[str | None, Query(max_length=2048, description="next_page_token of the previous page.")]
    = None,
) -> PageParams:
    return PageParams(effective_page_size(settings, page_size), page_token or None)


PageDep = Annotated[PageParams, Depends(page_params)]
