"""A deletion request's deadline (``due_at``), its audited extension, and when it is expected to complete.

GDPR Art. 12(3): the controller answers "within one month of receipt", extendable "by two further months where
necessary". Other regulations count days (the CCPA 45, Brazil's LGPD 15), so the window is per tenant — each tenant
is a controller under its own jurisdiction — with the deployment's setting as the fallback:

    W(tenant)        = tenants.request_window_days           when set (days, 1 ≤ W ≤ 366; PATCH /v1/tenant)
                     = RFF_REQUEST_WINDOW_DAYS               otherwise, when set (the deployment's window)
                     = one calendar month                    otherwise (GDPR Art. 12(3))

W is resolved once, at intake, and kept on the request (``deletion_requests.window_days``; null: one calendar
month), so a tenant's later change moves neither the deadline nor the extension limit of requests already
received. Months are calendar months, as the courts read them (same day of the next month; when that month is
shorter, its last day):

    add_months(t, n) = t with month + n (year carried), day = min(t.day, days in that month), time kept
    due_at(r)        = add_months(received_at, 1)             (W = one calendar month)
                     = received_at + W days                   (W in days)
    latest(r)        = add_months(received_at, 1 + 2)         (the furthest an extension may move due_at)
                     = add_months(received_at + W days, 2)    (W in days)

so Jan 31 → Feb 28 (Feb 29 in a leap year), Dec 15 → Jan 15 of the next year. A tenant's admin sets its window
with ``PATCH /v1/tenant``, the deployment's operator with ``rff-service tenant NAME --request-window-days W``;
both are audited (``tenant.updated``, the previous and the new value).

Expected completion (``expected_completion_at``) is from measured durations, never from fixed guesses:

    expected_completion_at = now + max_j remaining_j     over the request's unfinished jobs j
    remaining_j = eta_s(j)                                a running job: the worker's ETA (worker.eta, from the
                                                          phase durations of earlier jobs like it)
                = median wall time of the last 50 succeeded jobs of j's kind and method      (a pending job)

The jobs of one request run side by side on the workers, so the request ends with its slowest job (``max``). It
is null when any unfinished job has nothing to go on (no ETA yet, no earlier job of its kind) or waits for a
person (``needs_attention``); for a finished request it is when its last job finished. ``now`` is taken to the
whole minute and the answer to the whole second, so an unchanged request keeps its representation (and its ETag,
:mod:`service.api.conditional`) for up to a minute instead of changing on every poll.
"""

from __future__ import annotations

import calendar
import statistics
from collections.abc import Iterable, Sequence
from datetime import datetime, timedelta

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.audit_log import append_event
from service.models import Job, JobStatus, Tenant

__all__ = ["EXTENSION_MONTHS", "add_months", "due_at", "expected_completion_at", "latest_due_at",
           "request_windows", "set_request_window", "window_duration"]

EXTENSION_MONTHS = 2
"""GDPR Art. 12(3): two further months at most."""


_RECENT = 50


def add_months(t: datetime, months: int) -> datetime:
    """``t`` moved ``months`` calendar months on; the day clamped to the target month's last day."""
    index = t.month - 1 + months
    year, month = t.year + index // 12, index % 12 + 1
    return t.replace(year=year, month=month, day=min(t.day, calendar.monthrange(year, month)[1]))


def due_at(received_at: datetime, window_days: int | None) -> datetime:
    """The deadline of a request received at ``received_at``: one calendar month, or ``window_days`` days."""
    return add_months(received_at, 1) if window_days is None else received_at + timedelta(days=window_days)


def latest_due_at(received_at: datetime, window_days: int | None) -> datetime:
    """The furthest an extension may set ``due_at``: the window plus two further months."""
    if window_days is None:
        return add_months(received_at, 1 + EXTENSION_MONTHS)
    return add_months(due_at(received_at, window_days), EXTENSION_MONTHS)


def window_duration(window_days: int | None) -> str:
    """The window as an ISO 8601 duration: ``P1M`` (one calendar month) or ``P<W>D``."""
    return "P1M" if window_days is None else f"P{window_days}D"


def request_windows(session: Session, tenant_ids: Iterable[str], default_days: int | None) -> dict[str, int | None]:
    """``{tenant ID: W}`` (module docstring) for new requests of these tenants, in one query; ``default_days`` is
    the deployment's setting (``request_window_days``)."""
    ids = sorted(set(tenant_ids))
    found = dict(session.execute(select(Tenant.id, Tenant.request_window_days).where(Tenant.id.in_(ids)))
                 .tuples().all()) if ids else {}
    return {t: default_days if found.get(t) is None else found[t] for t in ids}


def set_request_window(session: Session, tenant: Tenant, window_days: int | None, *, actor: str) -> bool:
    """Set ``tenant``'s window (None: the deployment's) in the caller's transaction, audited as ``tenant.updated``
    with the previous and the new value; False (and no event) when it already is that. The caller checked the
    bounds (1 ≤ W ≤ MAX_REQUEST_WINDOW_DAYS) and commits."""
    previous = tenant.request_window_days
    if previous == window_days:
        return False
    tenant.request_window_days = window_days
    append_event(session, tenant_id=tenant.id, event_type="tenant.updated", actor=actor,
                 payload={"tenant_id": tenant.id, "request_window_days": window_days,
                          "previous_request_window_days": previous})
    return True


def _median_run_s(session: Session, kind: str, method: str) -> float | None:
    rows = session.execute(select(Job.started_at, Job.finished_at).where(
        Job.kind == kind, Job.method == method, Job.status == JobStatus.SUCCEEDED, Job.started_at.is_not(None),
        Job.finished_at.is_not(None), Job.merged_into_job_id.is_(None))
        .order_by(Job.finished_at.desc()).limit(_RECENT)).all()
    runs = [(f - s).total_seconds() for s, f in rows]
    return statistics.median(runs) if runs else None


def expected_completion_at(session: Session, jobs: Sequence[Job], now: datetime, *,
                           medians: dict[tuple[str, str], float | None] | None = None) -> datetime | None:
    """When the request with these jobs is expected to be done (module docstring); None with nothing to go on.
    ``medians`` caches the measured run time per (kind, method) across calls (a page of requests)."""
    counted = [j for j in jobs if j.status != JobStatus.RETRIED]
    if not counted:
        return None
    unfinished = [j for j in counted if j.status in (JobStatus.PENDING, JobStatus.RUNNING)]
    if not unfinished:
        if any(j.status == JobStatus.NEEDS_ATTENTION for j in counted):
            return None  # waits for a person: no duration to measure
        ends = [j.finished_at for j in counted if j.finished_at is not None]
        return max(ends) if ends else None
    medians = {} if medians is None else medians
    remaining: list[float] = []
    for job in unfinished:
        if job.status == JobStatus.RUNNING and job.eta_s is not None:
            remaining.append(max(0.0, float(job.eta_s)))
            continue
        key = (job.kind, job.method)
        if key not in medians:
            medians[key] = _median_run_s(session, *key)
        if medians[key] is None:
            return None
        remaining.append(float(medians[key]))  # type: ignore[arg-type]
    return now.replace(second=0, microsecond=0) + timedelta(seconds=round(max(remaining)))
