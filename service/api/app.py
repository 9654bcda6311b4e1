"""The FastAPI application factory of the RFF unlearning service.

``create_app(settings, enqueue=...)`` builds one app: the ``/v1`` routers, the unversioned operational
endpoints (``/healthz``, ``/readyz``, ``/metrics``, ``/problems/{slug}``), the compliance dashboard
(``/dashboard``, :mod:`service.dashboard`: HTML pages, which answer errors as pages), problem+json handlers for
every other error, request-size limits and metrics middleware. ``enqueue`` (default: the Celery producer,
:func:`service.queue.enqueue_jobs`, sending a commit's jobs as one batch, once their requests are answered) is
what is called with each committed job ID; tests pass a recorder.

Serve with ``rff-service api`` (:mod:`service.api_server`: several processes, each on its own ``SO_REUSEPORT``
listener), or with ``uvicorn --factory service.api.app:create_app`` or ``uvicorn service.api.app:app`` (the module
attribute ``app`` is built from the environment's settings on first access, not at import).

The API process never imports torch (resident memory stays small): it parses datasets with ``rff_core.data``
and checks checkpoints from their headers, and enqueues work by task name.

Once started, the app tunes the process's garbage collector (:mod:`service.api.gc_tuning`). While the app runs
(its lifespan), an :class:`service.audit_chainer.AuditChainer` thread moves the audit events
its requests committed to the outbox into the hash chain (unless ``api_audit_chainer`` is off: ``rff-service api``
chains in its parent process when it runs several), and the deletion-request intake's batch threads
(:mod:`service.api.intake`) take the requests.
"""

from __future__ import annotations

import threading
from collections.abc import AsyncIterator, Iterator, Sequence
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.dependencies.models import Dependant
from fastapi.openapi.utils import get_openapi
from fastapi.routing import APIRoute

from service import idempotency
from service.api.auth_cache import AuthCache
from service.api.common import ERROR_DESCRIPTIONS, enqueue_committed
from service.api.conditional import ConditionalGetMiddleware
from service.api.deps import SECURITY_SCHEMES, AppState
from service.api.gc_tuning import tune_gc
from service.api.intake import Accepted, Intake, accept_batch, newly_accepted
from service.api.json_body import openapi_request_body
from service.api.limits import MULTIPART_OVERHEAD, BodyLimitMiddleware
from service.api.pagination import MAX_PAGE_TOKEN_CHARS, PAGE_TOKEN_PATTERN, PageTokenCodec
from service.api.rate_limit import KeyRateLimiter
from service.api.routes import (
    api_keys,
    audit,
    datasets,
    deletion_requests,
    health,
    jobs,
    ledger,
    models,
    tenant,
    trajectories,
    webhooks,
)
from service.api.schemas import STORABLE_PATTERN
from service.api.url_text import UrlTextMiddleware
from service.audit_chainer import AuditChainer
from service.batching import BatchRunner
from service.dashboard import install as install_dashboard
from service.db import dispose_engines
from service.ledger.keys import log_signer
from service.metrics import Metrics, MetricsMiddleware
from service.problems import PROBLEM_JSON, install_problem_handlers
from service.queue import Enqueue, enqueue_jobs, one_by_one, warm_up
from service.settings import Settings, get_settings

__all__ = ["UPLOAD_ROUTES", "create_app"]

UPLOAD_ROUTES = (("POST", r"/v1/datasets"), ("POST", r"/v1/models/[^/]+/versions"))
"""The multipart endpoints that take ``max_upload_bytes``; every other body is capped at ``max_request_bytes``."""

_DESCRIPTION = """\
Machine unlearning for diffusion-policy offline RL: ask for trajectories to be forgotten, follow the jobs that
make every model trained on them forget, and audit the result.

* Authenticate with `Authorization: Bearer <key>` (or `X-API-Key`). Scopes: requester, operator, auditor,
  admin (all).
* Every error is RFC 9457 `application/problem+json`; `GET /problems/{slug}` explains each problem type.
* Lists are paginated: `page_size` (coerced to the maximum) and the opaque `page_token` from
  `next_page_token` (empty on the last page).
* `POST` endpoints that create jobs take an `Idempotency-Key` (≤ 255 characters); keys are kept indefinitely.
* The audit log is an RFC 9162 Merkle tree with signed C2SP checkpoints; `GET /.well-known/rff-log-key` is the
  signing key, and `GET /v1/certificates/{id}` a certificate that `rff verify-certificate` checks offline.
"""


# The routers carry the full /v1/... prefix themselves (not a nested /v1 router), so each route's own path is its
# full template: what the metrics label requests by. The busiest route's router first: a request is matched against
# the routes in order.
_ROUTERS = (deletion_requests.router, jobs.router, api_keys.router, tenant.router, datasets.router, audit.router,
            ledger.router, ledger.well_known_router, models.router, models.versions_router, trajectories.router,
            webhooks.router, health.router)


def _openapi(app: FastAPI) -> dict[str, Any]:
    """The generated document, with error responses declared as ``application/problem+json`` and FastAPI's
    default validation-error schema replaced by the problem schema."""
    if app.openapi_schema:
        return app.openapi_schema
    doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    _declare_security(doc)
    _declare_json_bodies(doc)
    _declare_error_responses(doc)
    _declare_conditional_get(doc)
    problem_ref = {"$ref": "#/components/schemas/ProblemDetails"}
    for operations in doc.get("paths", {}).values():
        for operation in operations.values():
            for code, response in operation.get("responses", {}).items():
                if not code.isdigit() or int(code) < 400:
                    continue
                content = response.setdefault("content", {})
                content.pop("application/json", None)
                content[PROBLEM_JSON] = {"schema": problem_ref}
                if code == "422":
                    response["description"] = "Validation failed (the problem lists each field)"
    schemas = doc.get("components", {}).get("schemas", {})
    for unused in ("HTTPValidationError", "ValidationError"):
        schemas.pop(unused, None)
    app.openapi_schema = doc
    return doc


def _authenticates(dependant: Dependant) -> bool:
    # A dependency made by service.api.deps.require, or an endpoint calling one itself (marked the same way).
    return getattr(dependant.call, "authenticates", False) or any(_authenticates(d) for d in dependant.dependencies)


def _api_routes() -> list[APIRoute]:
    return [r for router in _ROUTERS for r in router.routes if isinstance(r, APIRoute)]


def _operations(doc: dict[str, Any], route: APIRoute) -> Iterator[dict[str, Any]]:
    """The document's operations of ``route`` (none for a route left out of the schema)."""
    for method in route.methods:
        operation = doc["paths"].get(route.path_format, {}).get(method.lower())
        if operation is not None:
            yield operation


def _declare_security(doc: dict[str, Any]) -> None:
    """The security schemes, and on each operation whose route authenticates (:func:`service.api.deps.require`)
    the requirement of either of them."""
    doc.setdefault("components", {})["securitySchemes"] = SECURITY_SCHEMES
    either = [{name: []} for name in SECURITY_SCHEMES]
    for route in _api_routes():
        if _authenticates(route.dependant):
            for operation in _operations(doc, route):
                operation["security"] = either


def _declare_json_bodies(doc: dict[str, Any]) -> None:
    """The request body of each endpoint that validates its own (:mod:`service.api.json_body`), as FastAPI
    declares a body parameter's."""
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    for route in _api_routes():
        body = openapi_request_body(route.endpoint, schemas)
        if body is not None:
            for operation in _operations(doc, route):
                operation["requestBody"] = body


def _error_codes(operation: dict[str, Any]) -> set[int]:
    """The error statuses any operation of this shape can answer, whatever its route declares."""
    parameters = operation.get("parameters", [])
    codes: set[int] = set()
    if parameters or "requestBody" in operation:
        codes.add(422)  # a field or parameter out of its schema (a NUL in a path or query parameter too)
    if "requestBody" in operation:
        codes |= {400, 413}  # a body that is not JSON (or not multipart); a body past the limit
    if any(p.get("in") == "header" or p.get("name") == "page_token" for p in parameters):
        codes.add(400)  # a malformed Idempotency-Key; a page token not issued by the service
    if "security" in operation:
        codes |= {401, 403, 429, 503}  # the key is checked against the database and its rate limit
    return codes


_RETRY_AFTER = {"Retry-After": {"description": "Seconds to wait before retrying", "required": True,
                                "schema": {"type": "integer", "minimum": 1}}}
_ETAG = {"ETag": {"description": "Entity tag of the representation (strong; weak on a dataset export, whose bytes "
                                 "differ between exports): send it back in If-None-Match",
                  "schema": {"type": "string"}}}
_IF_NONE_MATCH = {"name": "If-None-Match", "in": "header", "required": False, "schema": {"type": "string"},
                  "description": "The ETag of the representation the client holds (or several, or `*`): 304 with no "
                                 "body while it is still current (service.api.conditional)."}


def _declare_conditional_get(doc: dict[str, Any]) -> None:
    """On every ``/v1`` read (:class:`service.api.conditional.ConditionalGetMiddleware`): the ``If-None-Match``
    parameter, the ``ETag`` of the 200 answer, and the 304."""
    for path, operations in doc.get("paths", {}).items():
        operation = operations.get("get")
        if operation is None or not path.startswith("/v1/"):
            continue
        operation.setdefault("parameters", []).append(dict(_IF_NONE_MATCH))
        responses = operation.setdefault("responses", {})
        if "200" in responses:
            responses["200"].setdefault("headers", {}).update(_ETAG)
        responses["304"] = {"description": "Not Modified: the representation still has the ETag named in "
                                           "If-None-Match (no body)", "headers": dict(_ETAG)}
        operation["responses"] = dict(sorted(responses.items()))


def _declare_error_responses(doc: dict[str, Any]) -> None:
    """Every error status an operation can answer in its ``responses`` (beside what its route declares), and the
    shapes the routes check by hand: the ``Idempotency-Key`` header's (:func:`service.idempotency.parse_key`) and a
    page token's (:class:`service.api.pagination.PageTokenCodec`; 400 when it is not one, so not FastAPI's 422)."""
    for operations in doc.get("paths", {}).values():
        for operation in operations.values():
            responses = operation.setdefault("responses", {})
            for code in _error_codes(operation):
                responses.setdefault(str(code), {"description": ERROR_DESCRIPTIONS[code]})
            for code in ("429", "503"):
                if code in responses:
                    responses[code].setdefault("headers", {}).update(_RETRY_AFTER)
            operation["responses"] = dict(sorted(responses.items()))
            for parameter in operation.get("parameters", []):
                if parameter.get("in") == "header" and parameter.get("name") == idempotency.HEADER:
                    parameter["schema"] = dict(idempotency.KEY_SCHEMA)
                elif parameter.get("in") == "query" and parameter.get("name") == "page_token":
                    parameter["schema"] = {"type": "string", "maxLength": MAX_PAGE_TOKEN_CHARS,
                                           "pattern": PAGE_TOKEN_PATTERN}
                elif parameter.get("in") in ("path", "query"):
                    _forbid_nul(parameter.get("schema", {}))


def _forbid_nul(schema: dict[str, Any]) -> None:
    """A path or query string parameter's schema says what :mod:`service.api.url_text` refuses: a NUL."""
    if schema.get("type") == "string" and "pattern" not in schema and "enum" not in schema:
        schema["pattern"] = STORABLE_PATTERN
    for branch in schema.get("anyOf", []):
        _forbid_nul(branch)


def create_app(settings: Settings | None = None, *, enqueue: Enqueue | None = None) -> FastAPI:
    """A new app for ``settings`` (default: the environment's), sending jobs with ``enqueue``."""
    settings = settings or get_settings()
    log_signer(settings)  # no signing key in production (or a bad one): refuse to start, before anything runs
    metrics = Metrics(settings)

    chainer = AuditChainer(settings)
    state: AppState

    def take(items: Sequence[Intake]) -> list[Accepted | BaseException]:
        metrics.intake_batch_size.observe(len(items))
        outcomes = accept_batch(settings, items)
        accepted = newly_accepted(outcomes)
        metrics.deletion_requests.inc(len(accepted))
        metrics.deletion_trajectories.inc(sum(a.trajectories for a in accepted))
        return outcomes

    def enqueue_accepted(_items: Sequence[Intake], outcomes: Sequence[Accepted | BaseException]) -> None:
        # After the answers are out: a job's row is committed, so a send that fails or never happens (a crash
        # here) is the sweeper's, as for a message lost later; the clients need not wait for the broker.
        jobs = [job for a in newly_accepted(outcomes) for job in a.jobs]
        if jobs:
            enqueue_committed(state, jobs)

    intake: BatchRunner[Intake, Accepted] = BatchRunner(take, max_batch=settings.intake_max_batch,
                                                        threads=settings.intake_threads,
                                                        linger_s=settings.intake_linger_ms / 1000, name="rff-intake",
                                                        after_batch=enqueue_accepted)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        if settings.api_audit_chainer:
            chainer.start()
        intake.start()
        if enqueue is None:
            warm_up(settings)
        restore_gc = tune_gc(settings.api_gc_gen0_threshold)  # last: what startup built is frozen
        try:
            yield
        finally:
            restore_gc()
            intake.stop()
            chainer.stop()
            dispose_engines()

    app = FastAPI(title="RFF unlearning service", version="1.0.0", description=_DESCRIPTION, lifespan=lifespan)
    send = enqueue_jobs if enqueue is None else one_by_one(enqueue)
    state = app.state.rff = AppState(settings=settings, enqueue=send, metrics=metrics,
                                     codec=PageTokenCodec(settings.secret_key), intake=intake,
                                     auth_cache=AuthCache(settings.auth_cache_s),
                                     rate_limiter=KeyRateLimiter(settings, metrics))
    install_problem_handlers(app, (settings.data_dir, settings.resolved_artifact_root), routes=_api_routes())

    for router in _ROUTERS:
        app.include_router(router)
    install_dashboard(app, settings)

    # Added inner to outer: metrics sees every answer, the 413s of the body limit and the 304s included.
    app.add_middleware(ConditionalGetMiddleware, prefixes=("/v1/", "/dashboard/api/"))
    app.add_middleware(UrlTextMiddleware, routes=_api_routes())
    app.add_middleware(BodyLimitMiddleware, default_limit=settings.max_request_bytes,
                       upload_limit=settings.max_upload_bytes + MULTIPART_OVERHEAD, upload_routes=UPLOAD_ROUTES)
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app


_app: FastAPI | None = None
_app_lock = threading.Lock()


def __getattr__(name: str) -> Any:
    # ``service.api.app:app`` for uvicorn: built on first access, so importing this module has no side effects.
    global _app
    if name == "app":
        with _app_lock:
            if _app is None:
                _app = create_app()
        return _app
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
