"""Problem details (RFC 9457 members ``type``, ``title``, ``detail``) for jobs that fail, stored in ``Job.error``.

The API serves them as they are under ``GET /v1/jobs/{id}``; the types use the API's ``/problems/<slug>`` scheme.
Titles are fixed per type; the detail says precisely what went wrong (rff_core's messages name the bad field or
the unknown IDs), and ``exception`` names the Python class for operators. Server paths in a detail (a missing
artifact's file, a temporary directory) are redacted as in the API's problems (:class:`service.problems.PathRedactor`):
the row is served to the tenant as it is; the worker's log keeps the full traceback.
"""

from __future__ import annotations

import functools
from typing import Any

from celery.exceptions import SoftTimeLimitExceeded

from service.problems import PROBLEM_TYPES, PathRedactor
from service.settings import get_settings
from worker.specs import JobConfigError

__all__ = ["JOB_PROBLEMS", "JOB_PROBLEM_SLUGS", "poison_problem", "problem", "problem_for_exception"]

JOB_PROBLEM_SLUGS = ("invalid-job-config", "job-input-rejected", "job-error", "job-timeout", "job-lease-expired",
                     "model-has-no-version", "training-data-purged", "unknown-job-kind",
                     "model-trained-meanwhile")
JOB_PROBLEMS: dict[str, str] = {slug: PROBLEM_TYPES[slug][0] for slug in JOB_PROBLEM_SLUGS}
"""slug → title of every problem a job can end with (titles and descriptions live in service.problems, which
the API serves at ``/problems/<slug>``)."""


@functools.cache
def _redactor() -> PathRedactor:
    settings = get_settings()
    return PathRedactor.for_service(settings.data_dir, settings.resolved_artifact_root)


def problem(slug: str, detail: str, **extensions: Any) -> dict[str, Any]:
    return {"type": f"/problems/{slug}", "title": JOB_PROBLEMS[slug], "detail": _redactor()(detail), **extensions}


def poison_problem(attempts: int, limit: int, last_owner: str | None) -> dict[str, Any]:
    """A job whose lease expired on its last allowed attempt (its worker died every time)."""
    return problem("job-lease-expired",
                   f"the job's lease expired {attempts} time(s) (limit {limit}): its worker was killed or stopped "
                   "each time, so it is not retried again", attempts=attempts, last_lease_owner=last_owner)


def problem_for_exception(exc: BaseException, *, phase: str | None, time_limit_s: int | None = None) -> dict[str, Any]:
    """The problem for an exception raised while a job ran (``phase``: where it was)."""
    where = {"phase": phase, "exception": type(exc).__name__}
    if isinstance(exc, SoftTimeLimitExceeded):
        return problem("job-timeout", f"the job ran longer than its soft time limit ({time_limit_s} s) and was "
                                      "stopped", **where)
    if isinstance(exc, JobConfigError):
        return problem("invalid-job-config", str(exc), **where)
    if isinstance(exc, ValueError | TypeError | KeyError):
        # rff_core validates configs and IDs up front with ValueError/TypeError messages naming the culprit.
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
        return problem("job-input-rejected", str(message), **where)
    return problem("job-error", f"{type(exc).__name__}: {exc}", **where)
