"""A deletion request's one status, from its jobs' statuses: what ``GET /v1/deletion-requests/{id}`` shows and
what the status callbacks announce (:mod:`service.notify.outbox`), so the two never disagree.

Each native status also has an OpenDSR view (``opendsr_status``; OpenDSR's request statuses are ``pending``,
``in_progress``, ``completed`` and ``cancelled``). The map, and why:

==========================  =================  ===============================================================
native ``status``           ``opendsr_status`` why
==========================  =================  ===============================================================
``pending``                 ``pending``        no job has started
``running``                 ``in_progress``    a job runs (or some are done and others wait)
``needs_attention``         ``in_progress``    a person must decide (utility gate); the request is not done
``failed``                  ``in_progress``    the data is still held: an operator retries the job, so the
                                               controller must not read "done" (OpenDSR has no failed state)
``partially_succeeded``     ``in_progress``    some copies are still held (a job failed or was cancelled)
``succeeded``               ``completed``      every job of the request succeeded
``cancelled``               ``cancelled``      every job was cancelled
==========================  =================  ===============================================================

The native ``status`` stays beside it, so a controller mapping ``in_progress`` still sees ``failed`` or
``needs_attention``. A request is *open* (it can be overdue) while its OpenDSR status is ``pending`` or
``in_progress``; :func:`open_request` is that test in SQL, for the ``?overdue=true`` filter and the
``rff_deletion_requests_overdue`` gauge.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import and_, exists, not_, or_, select

from service.models import DeletionRequest, Job, JobStatus

__all__ = ["OPENDSR_STATUS", "REQUEST_STATUSES", "open_request", "opendsr_status", "overall_status",
           "with_opendsr_status"]

REQUEST_STATUSES = (
    "pending", "running", "needs_attention", "succeeded", "failed", "cancelled", "partially_succeeded",
)

OPENDSR_STATUS: dict[str, str] = {
    "pending": "pending", "running": "in_progress", "needs_attention": "in_progress", "failed": "in_progress",
    "partially_succeeded": "in_progress", "succeeded": "completed", "cancelled": "cancelled",
}


def overall_status(statuses: Sequence[str]) -> str:
    """One status for a request from its jobs' statuses: a job an operator replaced by a retry (``retried``) does
    not count (its replacement does); any job waiting for a person makes the request ``needs_attention``."""
    s = set(statuses) - {JobStatus.RETRIED}
    if JobStatus.NEEDS_ATTENTION in s:
        return "needs_attention"
    if JobStatus.RUNNING in s or (JobStatus.PENDING in s and s != {JobStatus.PENDING}):
        return "running"
    if s == {JobStatus.PENDING}:
        return "pending"
    if s == {JobStatus.SUCCEEDED}:
        return "succeeded"
    if s == {JobStatus.CANCELLED}:
        return "cancelled"
    if JobStatus.SUCCEEDED in s:
        return "partially_succeeded"
    return "failed"


def opendsr_status(status: str) -> str:
    """The OpenDSR status of a native request status (the table above)."""
    return OPENDSR_STATUS[status]


def _has(*statuses: str, other: bool = False) -> Any:
    """SQL: the request has a counted job in ``statuses`` (``other``: in any status but those)."""
    cond = Job.status.not_in([*statuses, JobStatus.RETRIED]) if other else Job.status.in_(statuses)
    return exists(select(Job.id).where(Job.deletion_request_id == DeletionRequest.id, cond))


def _only(status: str) -> Any:
    return and_(_has(status), not_(_has(status, other=True)))


def open_request() -> Any:
    """SQL: the request's OpenDSR status is ``pending`` or ``in_progress`` — not every counted job succeeded and
    not every counted job was cancelled (``retried`` jobs do not count; a request without counted jobs is
    ``failed``, so open), exactly when :func:`overall_status` maps to an open status."""
    return not_(or_(_only(JobStatus.SUCCEEDED), _only(JobStatus.CANCELLED)))


def with_opendsr_status(status: str) -> Any:
    """SQL: the request's OpenDSR status is ``status`` (what the dashboard's status filter selects): ``pending``
    (every counted job pending), ``in_progress`` (open, not pending), ``completed``, ``cancelled``."""
    if status == "pending":
        return _only(JobStatus.PENDING)
    if status == "in_progress":
        return and_(open_request(), not_(_only(JobStatus.PENDING)))
    if status == "completed":
        return _only(JobStatus.SUCCEEDED)
    if status == "cancelled":
        return _only(JobStatus.CANCELLED)
    raise ValueError(f"unknown OpenDSR status {status!r}")
