"""A deletion request's one status, from its jobs' statuses: what ``GET /v1/deletion-requests/{id}`` shows and
what the status callbacks announce (:mod:`service.notify.outbox`), so the two never disagree."""

from __future__ import annotations

from collections.abc import Sequence

from service.models import JobStatus

__all__ = ["REQUEST_STATUSES", "overall_status"]

REQUEST_STATUSES = (
    "pending", "running", "needs_attention", "succeeded", "failed", "cancelled", "partially_succeeded",
)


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
