"""Prometheus metrics of the API process.

* ``rff_http_requests_total{method, route, status}`` and ``rff_http_request_duration_seconds{method, route}``:
  labelled by the route *template* (``/v1/jobs/{job_id}``), never the raw path, so IDs cannot explode the
  label set; requests matching no route count under ``<unmatched>``.
* ``rff_deletion_requests_received_total`` / ``rff_deletion_request_trajectories_total``: accepted deletion
  requests (replays of an idempotent request are not counted again) and the trajectories they named.
* ``rff_intake_batch_size``: how many deletion requests each intake batch took (:mod:`service.api.intake`);
  large batches under load are what keeps the per-request cost down.
* ``rff_rate_limited_total{route}``: requests answered 429 because their API key exceeded its rate limit
  (:mod:`service.api.rate_limit`), by route template; ``rff_rate_limiter_errors_total``: times the limiter's
  counters could not be reached (requests then pass unlimited for a few seconds).
* ``rff_jobs_enqueued_total{kind}`` / ``rff_job_enqueue_failures_total{kind}``: messages sent to the broker.
* ``rff_jobs{status, kind}``: jobs by status, computed from the database at scrape time (the database is the
  system of record, so the gauge is right even across API restarts and with several API processes);
  ``rff_database_up`` is 0 when the queries of the scrape failed.
* From the database at scrape time too, with cheap indexed queries: ``rff_job_queue_depth{kind}`` (jobs waiting
  for a worker: pending, the same count as ``rff_jobs{status="pending"}`` under the name dashboards look for),
  ``rff_job_oldest_pending_age_seconds{kind}`` (0 when none waits: the alert that workers are missing or stuck),
  ``rff_audit_outbox_backlog`` and ``rff_audit_outbox_oldest_age_seconds`` (events committed but not yet in the
  hash chain: a growing backlog means no chainer runs).
* ``rff_job_duration_seconds{kind, status}``: a histogram of finished jobs' run time (``started_at`` →
  ``finished_at``, succeeded and failed). The workers have no metrics endpoint (Celery prefork children, on any
  machine), so it is computed from the job rows as well, in one aggregate query: the counts only grow (job rows
  are never deleted), so ``rate()`` and ``histogram_quantile()`` work as on a process's own histogram, and every
  API process reports the same. The query reads every finished job: with 10 000 of them on PostgreSQL it took
  34 ms and the scrape's database part 53 ms (20 scrapes, a 2-core machine at load average 12, so an upper
  bound). Jobs take seconds to hours, so their number grows slowly; if it ever makes scrapes slow, the cure is a
  duration column with an index, not a smaller window (a histogram's counts must never fall).

* ``rff_deletion_requests_overdue``: deletion requests whose ``due_at`` has passed while they are still open
  (OpenDSR pending or in_progress; service.erasure.status), from the database.

* ``rff_webhook_deliveries{status}`` (status callbacks by state: pending, delivered, failed, abandoned),
  ``rff_webhook_attempts_total{outcome}`` (finished attempts: delivered, retry, failed, interrupted; attempt rows
  are never deleted, so the counts only grow) and ``rff_webhook_oldest_due_age_seconds`` (how late the most
  overdue pending delivery is: a growing value means no dispatcher runs), from the database too (service.notify).

* ``rff_job_phase_seconds{kind, phase}``: a histogram of the seconds each phase of a succeeded job took (its
  recorded phase history, ``result["phases"]``: where a deletion job's time goes). Parsing every job's JSON on
  every scrape would grow without bound, so each process keeps the cumulative counts and reads only the jobs
  that finished since its last scrape (by ``(finished_at, id)``); a new process reads the history once.

Each app has its own registry (tests build many apps in one process). With several uvicorn worker processes
each serves its own counters; the jobs gauge is the same from all of them.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector
from sqlalchemy import Float, and_, case, cast, extract, func, or_, select
from sqlalchemy.orm import Session
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.db import get_sessionmaker
from service.erasure.status import open_request
from service.job_phases import phase_durations
from service.models import (
    AuditOutbox,
    DeletionRequest,
    Job,
    JobStatus,
    WebhookAttempt,
    WebhookDelivery,
    utcnow,
)
from service.settings import Settings

__all__ = ["JOB_DURATION_BUCKETS", "PHASE_BUCKETS", "UNMATCHED_ROUTE", "Metrics", "MetricsMiddleware"]

UNMATCHED_ROUTE = "<unmatched>"
_JOB_STATUSES = JobStatus.ALL
_KINDS = ("unlearn", "train", "purge")
_DELIVERY_STATUSES = ("pending", "delivered", "failed", "abandoned")
_ATTEMPT_OUTCOMES = ("delivered", "retry", "failed", "interrupted")
JOB_DURATION_BUCKETS = (1.0, 5.0, 15.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0, 7200.0, 21600.0)
"""Upper bounds (seconds) of ``rff_job_duration_seconds``: a tiny test job to the 6 h default time limit."""
PHASE_BUCKETS = (0.1, 0.5, 1.0, 2.5, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 300.0, 900.0, 3600.0)
"""Upper bounds (seconds) of ``rff_job_phase_seconds``: a phase takes from milliseconds to an hour."""
log = logging.getLogger(__name__)

_FAMILIES = (
    (GaugeMetricFamily, "rff_jobs", "Jobs by status and kind (from the database).", ["status", "kind"]),
    (GaugeMetricFamily, "rff_job_queue_depth", "Jobs waiting for a worker (pending), by kind.", ["kind"]),
    (GaugeMetricFamily, "rff_job_oldest_pending_age_seconds",
     "Age of the oldest pending job, by kind (0 when none waits).", ["kind"]),
    (GaugeMetricFamily, "rff_audit_outbox_backlog", "Audit events committed but not yet chained.", []),
    (GaugeMetricFamily, "rff_audit_outbox_oldest_age_seconds",
     "Age of the oldest audit event waiting to be chained (0 when none waits).", []),
    (GaugeMetricFamily, "rff_deletion_requests_overdue",
     "Deletion requests past their due_at and not completed or cancelled (from the database).", []),
    (GaugeMetricFamily, "rff_webhook_deliveries", "Status callback deliveries by state.", ["status"]),
    (CounterMetricFamily, "rff_webhook_attempts", "Finished status callback attempts by outcome.", ["outcome"]),
    (GaugeMetricFamily, "rff_webhook_oldest_due_age_seconds",
     "How long the most overdue pending status callback has been due (0 when none is).", []),
    (HistogramMetricFamily, "rff_job_duration_seconds",
     "Run time of finished jobs (started to finished), by kind and final status (from the database).",
     ["kind", "status"]),
    (HistogramMetricFamily, "rff_job_phase_seconds",
     "Seconds each phase of succeeded jobs took, by kind and phase (from their recorded phase histories).",
     ["kind", "phase"]),
)


class _PhaseCounts:
    """Cumulative phase-duration histogram counts over succeeded jobs, extended by the jobs finished since."""

    def __init__(self) -> None:
        self.lock = threading.Lock()  # scrapes may run in parallel threads; each job is counted once
        self.after: tuple[datetime, str] | None = None
        self.counts: dict[tuple[str, str], list[float]] = {}  # per bucket (cumulative), then +Inf
        self.sums: dict[tuple[str, str], float] = {}

    def update(self, session: Session, *, page: int = 2000) -> None:
        while True:
            query = (select(Job.id, Job.kind, Job.started_at, Job.finished_at, Job.result)
                     .where(Job.status == JobStatus.SUCCEEDED, Job.started_at.is_not(None),
                            Job.finished_at.is_not(None))
                     .order_by(Job.finished_at, Job.id).limit(page))
            if self.after is not None:
                done_at, job_id = self.after
                query = query.where(or_(Job.finished_at > done_at, and_(Job.finished_at == done_at, Job.id > job_id)))
            rows = session.execute(query).all()
            for job_id, kind, started, finished, result in rows:
                self.after = (finished, job_id)
                phases = (result or {}).get("phases") or []
                if not phases:
                    continue
                for phase, seconds in phase_durations(phases, (finished - started).total_seconds()).items():
                    key = (kind, phase)
                    counts = self.counts.setdefault(key, [0.0] * (len(PHASE_BUCKETS) + 1))
                    for k, bound in enumerate(PHASE_BUCKETS):
                        counts[k] += seconds <= bound
                    counts[-1] += 1
                    self.sums[key] = self.sums.get(key, 0.0) + seconds
            if len(rows) < page:
                return

    def add_to(self, histogram: HistogramMetricFamily) -> None:
        for (kind, phase), counts in sorted(self.counts.items()):
            buckets = [(f"{bound:g}", counts[k]) for k, bound in enumerate(PHASE_BUCKETS)]
            histogram.add_metric([kind, phase], [*buckets, ("+Inf", counts[-1])], sum_value=self.sums[(kind, phase)])


def _duration_s(session: Session) -> Any:
    """SQL for a job's run time in seconds, on PostgreSQL and SQLite."""
    if session.get_bind().dialect.name == "sqlite":
        return (func.julianday(Job.finished_at) - func.julianday(Job.started_at)) * 86400.0
    return cast(extract("epoch", Job.finished_at - Job.started_at), Float)


def _age_s(now: datetime, then: datetime | str | None) -> float:
    if then is None:
        return 0.0
    if isinstance(then, str):  # the outbox keeps its queue time as ISO text
        then = datetime.fromisoformat(then)
    if then.tzinfo is None:
        then = then.replace(tzinfo=UTC)
    return max(0.0, (now - then).total_seconds())


class _JobsCollector(Collector):
    """The database's figures (see the module docstring), a few indexed queries and one aggregate per scrape."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.phases = _PhaseCounts()

    def describe(self) -> Iterator[Metric]:
        # Names only: without this, registering would run collect() and query the database at app creation.
        for family, name, doc, labels in _FAMILIES:
            yield family(name, doc, labels=labels)
        yield GaugeMetricFamily("rff_database_up", "1 if the database queries of this scrape succeeded.")

    def collect(self) -> Iterator[Metric]:
        up = GaugeMetricFamily("rff_database_up", "1 if the database queries of this scrape succeeded.")
        try:
            session = get_sessionmaker(self.settings)()
            try:
                families = self._families(session)
            finally:
                session.close()
        except Exception as exc:  # a scrape must not fail because the database is down; report it instead
            log.warning("metrics: database queries failed: %s", exc)
            up.add_metric([], 0.0)
            yield up
            return
        yield from families
        up.add_metric([], 1.0)
        yield up

    def _families(self, session: Session) -> list[Metric]:
        made = {name: family(name, doc, labels=labels) for family, name, doc, labels in _FAMILIES}
        now = utcnow()
        rows = session.execute(select(Job.status, Job.kind, func.count()).group_by(Job.status, Job.kind)).all()
        counts: dict[tuple[str, str], int] = {(status, kind): n for status, kind, n in rows}
        kinds = sorted({kind for _, kind in counts} | set(_KINDS))
        for kind in kinds:
            for status in _JOB_STATUSES:
                made["rff_jobs"].add_metric([status, kind], float(counts.get((status, kind), 0)))
            made["rff_job_queue_depth"].add_metric([kind], float(counts.get((JobStatus.PENDING, kind), 0)))
        # ix_jobs_status_model: only the pending jobs are read.
        oldest = dict(session.execute(select(Job.kind, func.min(Job.created_at))
                                      .where(Job.status == JobStatus.PENDING).group_by(Job.kind)).all())
        for kind in kinds:
            made["rff_job_oldest_pending_age_seconds"].add_metric([kind], _age_s(now, oldest.get(kind)))
        # The outbox's primary key is its queue order: the oldest row is the first of the index.
        backlog = int(session.execute(select(func.count()).select_from(AuditOutbox)).scalar_one())
        first = session.execute(select(AuditOutbox.created_at).order_by(AuditOutbox.position).limit(1)).scalar()
        made["rff_audit_outbox_backlog"].add_metric([], float(backlog))
        made["rff_audit_outbox_oldest_age_seconds"].add_metric([], _age_s(now, first))
        overdue = session.execute(select(func.count()).select_from(DeletionRequest).where(
            DeletionRequest.due_at.is_not(None), DeletionRequest.due_at < now, open_request())).scalar_one()
        made["rff_deletion_requests_overdue"].add_metric([], float(overdue))
        self._webhooks(session, now, made)
        self._durations(session, made["rff_job_duration_seconds"])
        with self.phases.lock:
            self.phases.update(session)
            self.phases.add_to(made["rff_job_phase_seconds"])
        return list(made.values())

    @staticmethod
    def _webhooks(session: Session, now: datetime, made: dict[str, Any]) -> None:
        deliveries = dict(session.execute(select(WebhookDelivery.status, func.count())
                                          .group_by(WebhookDelivery.status)).all())
        for status in _DELIVERY_STATUSES:
            made["rff_webhook_deliveries"].add_metric([status], float(deliveries.get(status, 0)))
        attempts = dict(session.execute(select(WebhookAttempt.outcome, func.count())
                                        .group_by(WebhookAttempt.outcome)).all())
        for outcome in _ATTEMPT_OUTCOMES:
            made["rff_webhook_attempts"].add_metric([outcome], float(attempts.get(outcome, 0)))
        due = session.execute(select(func.min(WebhookDelivery.next_attempt_at)).where(
            WebhookDelivery.status == "pending", WebhookDelivery.next_attempt_at <= now)).scalar()
        made["rff_webhook_oldest_due_age_seconds"].add_metric([], _age_s(now, due))

    @staticmethod
    def _durations(session: Session, histogram: HistogramMetricFamily) -> None:
        # Each run time computed once per row (the subquery's OFFSET 0 keeps PostgreSQL from inlining it into
        # every bucket's CASE: 3× faster), then one pass counts the buckets.
        runs = (select(Job.kind, Job.status, _duration_s(session).label("s"))
                .where(Job.status.in_((JobStatus.SUCCEEDED, JobStatus.FAILED)), Job.started_at.is_not(None),
                       Job.finished_at.is_not(None)).offset(0).subquery())
        columns = [func.count(), func.coalesce(func.sum(runs.c.s), 0.0),
                   *(func.sum(case((runs.c.s <= bound, 1), else_=0)) for bound in JOB_DURATION_BUCKETS)]
        for kind, status, total, seconds, *under in session.execute(
                select(runs.c.kind, runs.c.status, *columns).group_by(runs.c.kind, runs.c.status)).all():
            buckets = [(f"{bound:g}", float(n or 0)) for bound, n in zip(JOB_DURATION_BUCKETS, under, strict=True)]
            histogram.add_metric([kind, status], [*buckets, ("+Inf", float(total))], sum_value=float(seconds))


class Metrics:
    """The metric objects of one app, on their own registry."""

    def __init__(self, settings: Settings) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter("rff_http_requests_total", "HTTP requests by method, route template and status.",
                                ["method", "route", "status"], registry=self.registry)
        self.latency = Histogram("rff_http_request_duration_seconds", "HTTP request latency by route template.",
                                 ["method", "route"], registry=self.registry,
                                 buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0))
        self.deletion_requests = Counter("rff_deletion_requests_received_total",
                                         "Deletion requests accepted (replays excluded).", registry=self.registry)
        self.deletion_trajectories = Counter("rff_deletion_request_trajectories_total",
                                             "Trajectories named by accepted deletion requests.",
                                             registry=self.registry)
        self.intake_batch_size = Histogram("rff_intake_batch_size", "Deletion requests per intake batch.",
                                           registry=self.registry, buckets=(1, 2, 4, 8, 16, 32, 64, 128, 256))
        self.enqueued = Counter("rff_jobs_enqueued_total", "Job messages sent to the broker.", ["kind"],
                                registry=self.registry)
        self.enqueue_failures = Counter("rff_job_enqueue_failures_total",
                                        "Job messages that could not be sent (the sweeper re-sends them).", ["kind"],
                                        registry=self.registry)
        self.rate_limited = Counter("rff_rate_limited_total",
                                    "Requests answered 429: their API key exceeded its rate limit.", ["route"],
                                    registry=self.registry)
        self.rate_limiter_errors = Counter("rff_rate_limiter_errors_total",
                                           "Times the rate limiter's counters could not be reached (requests then "
                                           "pass unlimited for a few seconds).", registry=self.registry)
        self.registry.register(_JobsCollector(settings))

    def render(self) -> bytes:
        return generate_latest(self.registry)


class MetricsMiddleware:
    """Pure ASGI middleware: times every HTTP request and labels it by the matched route's template."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics
        # The labelled children, looked up once per label set (``labels()`` validates and locks on every call).
        # Bounded: route templates × methods × statuses.
        self._counts: dict[tuple[str, str, str], Any] = {}
        self._latencies: dict[tuple[str, str], Any] = {}

    def _record(self, method: str, template: str, status: int, seconds: float) -> None:
        key = (method, template, str(status))
        count = self._counts.get(key)
        if count is None:
            count = self._counts[key] = self.metrics.requests.labels(*key)
        latency = self._latencies.get(key[:2])
        if latency is None:
            latency = self._latencies[key[:2]] = self.metrics.latency.labels(method, template)
        count.inc()
        latency.observe(seconds)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500
        sent = False

        async def send_wrapper(message: Message) -> None:
            nonlocal status, sent
            if message["type"] == "http.response.start":
                status, sent = int(message["status"]), True
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        except BaseException:
            if not sent:
                status = 500
            raise
        finally:
            route: Any = scope.get("route")
            template = getattr(route, "path", None) or UNMATCHED_ROUTE
            self._record(scope.get("method", ""), template, status, time.perf_counter() - start)
