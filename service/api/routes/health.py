"""Unversioned operational endpoints: liveness, readiness, Prometheus metrics, and the problem-type catalogue.

``/healthz`` only says the process answers. ``/readyz`` checks what a request needs: the database
(``SELECT 1``) and the broker (Redis ``PING``; for the serverless ``sqla+sqlite`` broker, opening its SQLite
file; for any other kombu transport, a connection). It answers 503 (problem+json, with per-check results)
when either fails, so a load balancer stops sending traffic. Anonymous callers (load balancers, probes) see only
``ok`` / ``down`` per dependency; a caller presenting an operator or admin key also sees why a check failed (the
driver's message, with URL credentials and server paths removed). A missing or bad key is not an error here: it
gets the anonymous answer.
"""

from __future__ import annotations

import re
import sqlite3
from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import text

from service.api.common import problems
from service.api.deps import StateDep, unlimited_principal
from service.api.schemas import Health, ProblemTypeOut
from service.db import get_engine
from service.problems import PROBLEM_TYPES, PathRedactor, ProblemError, problem_response, problem_type_uri
from service.settings import Settings

__all__ = ["router"]

router = APIRouter(tags=["operations"])
_TIMEOUT_S = 2.0
_DETAIL_SCOPES = ("operator",)
"""Who sees why a readiness check failed (``admin`` holds every scope)."""
_URL_CREDENTIALS = re.compile(r"(\b[A-Za-z][\w+.-]*://)[^@/\s]*@")


def _check_database(settings: Settings) -> str:
    with get_engine(settings).connect() as conn:
        conn.execute(text("SELECT 1")).scalar_one()
    return "ok"


def _check_broker(settings: Settings) -> str:
    url = settings.resolved_broker_url
    if url.startswith(("redis://", "rediss://")):
        import redis

        client = redis.Redis.from_url(url, socket_connect_timeout=_TIMEOUT_S, socket_timeout=_TIMEOUT_S)
        try:
            if not client.ping():
                raise ConnectionError("Redis did not answer PING")
        finally:
            client.close()
        return "ok"
    if url.startswith("sqla+sqlite:///"):
        path = url[len("sqla+sqlite:///"):]
        # rwc: kombu creates the file on first use, so a fresh deployment may not have it yet; a missing or
        # unwritable directory still fails.
        conn = sqlite3.connect(f"file:{path}?mode=rwc", uri=True, timeout=_TIMEOUT_S)
        try:
            conn.execute("SELECT 1").fetchone()
        finally:
            conn.close()
        return "ok"
    from kombu import Connection

    with Connection(url, connect_timeout=_TIMEOUT_S) as conn:
        conn.ensure_connection(max_retries=1, timeout=_TIMEOUT_S)
    return "ok"


@router.get("/healthz", response_model=Health, operation_id="healthz", summary="Liveness: the process answers")
def healthz() -> Health:
    return Health(status="ok")


async def _sees_detail(request: Request) -> bool:
    """Whether the caller presented a valid key with an operator (or admin) scope; anything else is anonymous,
    also a key that cannot be checked now (the database is down)."""
    if not request.headers.get("authorization") and not request.headers.get("x-api-key"):
        return False
    try:
        principal = await unlimited_principal(request)  # readiness probes are never rate limited
    except Exception:  # a bad key (401) or an unreachable database: the anonymous answer, never an error
        return False
    return principal.has_any(_DETAIL_SCOPES)


def _failure(exc: Exception, redact: PathRedactor) -> str:
    first = str(exc).splitlines()[0] if str(exc) else ""
    return redact(_URL_CREDENTIALS.sub(r"\1***@", f"error: {type(exc).__name__}: {first}"))[:300]


@router.get("/readyz", response_model=Health, operation_id="readyz",
            summary="Readiness: the database and the broker are reachable",
            description="Anonymous callers see `ok` or `down` per dependency; an operator or admin key also shows "
                        "why a check failed.", responses=problems(503))
async def readyz(request: Request, state: StateDep) -> Any:
    detailed = await _sees_detail(request)
    checks = await run_in_threadpool(_run_checks, state.settings, request.app.state.problem_redactor, detailed)
    failed = [name for name, result in checks.items() if result != "ok"]
    if failed:
        return problem_response(503, type_=problem_type_uri("service-unavailable"),
                                title=PROBLEM_TYPES["service-unavailable"][0],
                                detail=f"Not ready: {' and '.join(failed)} unreachable.", instance="/readyz",
                                checks=checks, headers={"Retry-After": "5"})
    return Health(status="ready", checks=checks)


def _run_checks(settings: Settings, redact: PathRedactor, detailed: bool) -> dict[str, str]:
    checks: dict[str, str] = {}
    for name, check in (("database", _check_database), ("broker", _check_broker)):
        try:
            checks[name] = check(settings)
        except Exception as exc:  # any failure makes the instance not ready; report the reason per check
            checks[name] = _failure(exc, redact) if detailed else "down"
    return checks


@router.get("/metrics", operation_id="metrics", summary="Prometheus metrics",
            response_class=Response, responses={200: {"content": {"text/plain": {}}}})
def metrics(state: StateDep) -> Response:
    from prometheus_client import CONTENT_TYPE_LATEST

    return Response(state.metrics.render(), media_type=CONTENT_TYPE_LATEST)


@router.get("/problems/{slug}", response_model=ProblemTypeOut, operation_id="getProblemType",
            summary="What a problem type means", responses=problems(404))
def problem_type(slug: str) -> ProblemTypeOut:
    if slug not in PROBLEM_TYPES:
        raise ProblemError(404, "not-found", f"No problem type {slug!r}; known: {', '.join(sorted(PROBLEM_TYPES))}.")
    title, description = PROBLEM_TYPES[slug]
    return ProblemTypeOut(type=problem_type_uri(slug), title=title, description=description)
