"""Run a job-creating POST under an optional ``Idempotency-Key`` (the rules are in :mod:`service.idempotency`).

The work runs in one transaction that also stores the answer; jobs are enqueued only after that commit. A
replay answers the stored status, body and headers plus ``Idempotent-Replayed: true`` and enqueues nothing.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from fastapi.responses import JSONResponse
from sqlalchemy.orm import Session

from service import idempotency
from service.api.deps import AppState
from service.auth import Principal
from service.db import session_scope
from service.models import Job
from service.problems import ProblemError

__all__ = ["REPLAY_HEADER", "idempotent_call", "respond"]

REPLAY_HEADER = "Idempotent-Replayed"

Work = Callable[[Session], tuple[idempotency.StoredResponse, Sequence[Job]]]


def respond(stored: idempotency.StoredResponse, *, replayed: bool) -> JSONResponse:
    """The HTTP answer of a stored response (``Idempotent-Replayed: true`` on a replay)."""
    headers = {k: v for k, v in stored.headers.items() if k.lower() != "content-type"}
    media_type = stored.headers.get("Content-Type", "application/json")
    if replayed:
        headers[REPLAY_HEADER] = "true"
    return JSONResponse(stored.body, status_code=stored.status, headers=headers, media_type=media_type)


def idempotent_call(state: AppState, principal: Principal, key: str | None, *, route: str, body: Any,
                    instance: str, work: Work, after_commit: Callable[[Sequence[Job]], Any]) -> JSONResponse:
    """Claim ``key`` (if any), run ``work`` in a transaction, store its answer with it, commit, then
    ``after_commit(jobs)``. Domain problems raised by ``work`` are stored and replayed like answers."""
    settings = state.settings
    if key is not None:
        stored = idempotency.claim(settings, tenant_id=principal.tenant_id, key=key, route=route,
                                   fp=idempotency.fingerprint(route, body))
        if stored is not None:
            return respond(stored, replayed=True)
    try:
        with session_scope(settings) as session:
            response, jobs = work(session)
            if key is not None:
                idempotency.record(session, tenant_id=principal.tenant_id, key=key, response=response)
    except ProblemError as exc:
        if key is not None:
            problem = idempotency.StoredResponse.of_problem(exc, instance)
            with session_scope(settings) as session:
                idempotency.record(session, tenant_id=principal.tenant_id, key=key, response=problem)
        raise
    except BaseException:
        if key is not None:
            idempotency.release(settings, tenant_id=principal.tenant_id, key=key)
        raise
    after_commit(jobs)
    return respond(response, replayed=False)
