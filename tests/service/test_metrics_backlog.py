"""``/metrics`` reports what an operator alerts on, from the database at scrape time, on PostgreSQL and SQLite:
queue depth and the oldest pending job's age per kind, the audit outbox's backlog and oldest event's age, and a
histogram of finished jobs' run time (the workers have no metrics endpoint)."""

from __future__ import annotations

from datetime import timedelta

import pytest
from prometheus_client.parser import text_string_to_metric_families
from test_api_support import make_client, make_tenant

from service.db import session_scope
from service.metrics import JOB_DURATION_BUCKETS
from service.models import AuditOutbox, Job, new_id, utcnow
from service.settings import Settings


def _scrape(settings: Settings) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    client, _ = make_client(settings)
    r = client.get("/metrics")
    assert r.status_code == 200
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(r.text) for s in family.samples}


@pytest.mark.parametrize("backend", ["pg_settings", "sqlite_settings"])
def test_metrics_report_backlogs_and_job_durations(request: pytest.FixtureRequest, backend: str) -> None:
    settings: Settings = request.getfixturevalue(backend)
    empty = _scrape(settings)
    assert empty[("rff_job_queue_depth", (("kind", "unlearn"),))] == 0
    assert empty[("rff_job_oldest_pending_age_seconds", (("kind", "unlearn"),))] == 0
    assert empty[("rff_audit_outbox_backlog", ())] == 0 and empty[("rff_audit_outbox_oldest_age_seconds", ())] == 0

    tenant = make_tenant(settings)
    now = utcnow()
    ago = lambda s: now - timedelta(seconds=s)  # noqa: E731
    with session_scope(settings) as s:
        for age in (100, 50, 10):
            s.add(Job(tenant_id=tenant.id, kind="unlearn", method="rff", status="pending", created_at=ago(age)))
        s.add(Job(tenant_id=tenant.id, kind="train", method="diffusion_ql", status="pending", created_at=ago(30)))
        s.add(Job(tenant_id=tenant.id, kind="unlearn", method="rff", status="running", created_at=ago(900),
                  started_at=ago(800)))
        for seconds in (2, 40, 4000):
            s.add(Job(tenant_id=tenant.id, kind="unlearn", method="rff", status="succeeded", created_at=ago(9000),
                      started_at=ago(5000), finished_at=ago(5000 - seconds)))
        s.add(Job(tenant_id=tenant.id, kind="train", method="diffusion_ql", status="failed", created_at=ago(60),
                  started_at=ago(20), finished_at=ago(19.5)))
        for age in (300, 5):
            s.add(AuditOutbox(id=new_id(), tenant_id=tenant.id, created_at=ago(age).isoformat(timespec="microseconds"),
                              event_type="test.event", actor="test", trajectory_keys=[], payload={}))
    m = _scrape(settings)
    assert m[("rff_database_up", ())] == 1
    assert m[("rff_job_queue_depth", (("kind", "unlearn"),))] == 3
    assert m[("rff_job_queue_depth", (("kind", "train"),))] == 1
    assert 100 <= m[("rff_job_oldest_pending_age_seconds", (("kind", "unlearn"),))] < 160
    assert 30 <= m[("rff_job_oldest_pending_age_seconds", (("kind", "train"),))] < 90
    assert m[("rff_audit_outbox_backlog", ())] == 2
    assert 300 <= m[("rff_audit_outbox_oldest_age_seconds", ())] < 360

    def bucket(kind: str, status: str, le: str) -> float:
        return m[("rff_job_duration_seconds_bucket", (("kind", kind), ("le", le), ("status", status)))]

    assert [bucket("unlearn", "succeeded", f"{b:g}") for b in JOB_DURATION_BUCKETS] == [
        0, 1, 1, 1, 2, 2, 2, 2, 2, 2, 3, 3]  # 2 s, 40 s and 4000 s against 1, 5, 15, 30, 60, …, 3600, 7200, 21600
    assert bucket("unlearn", "succeeded", "+Inf") == 3
    assert m[("rff_job_duration_seconds_count", (("kind", "unlearn"), ("status", "succeeded")))] == 3
    assert m[("rff_job_duration_seconds_sum", (("kind", "unlearn"), ("status", "succeeded")))] == pytest.approx(
        4042, abs=0.01)
    assert bucket("train", "failed", "1") == 1
    assert m[("rff_job_duration_seconds_sum", (("kind", "train"), ("status", "failed")))] == pytest.approx(
        0.5, abs=0.01)
    assert ("rff_job_duration_seconds_count", (("kind", "unlearn"), ("status", "running"))) not in m


@pytest.mark.parametrize("backend", ["pg_settings", "sqlite_settings"])
def test_phase_histogram_counts_each_succeeded_job_once_across_scrapes(request: pytest.FixtureRequest,
                                                                       backend: str) -> None:
    settings: Settings = request.getfixturevalue(backend)
    client, _ = make_client(settings)  # one app: its collector carries the counts from scrape to scrape
    tenant = make_tenant(settings)
    now = utcnow()

    def add_job(total: float, phases: list[tuple[str, float]]) -> None:
        # the phase history as the worker records it: each phase's start in seconds since the job began
        with session_scope(settings) as s:
            s.add(Job(tenant_id=tenant.id, kind="unlearn", method="rff", status="succeeded",
                      started_at=now - timedelta(seconds=total + 1), finished_at=now - timedelta(seconds=1),
                      result={"phases": [{"phase": p, "at_s": at, "progress": 0.0} for p, at in phases]}))

    def scrape() -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
        r = client.get("/metrics")
        return {(s.name, tuple(sorted(s.labels.items()))): s.value
                for family in text_string_to_metric_families(r.text) for s in family.samples}

    def phase(m: dict, name: str, what: str) -> float:
        return m[(f"rff_job_phase_seconds_{what}", (("kind", "unlearn"), ("phase", name)))]

    add_job(60.0, [("materializing", 0.0), ("unlearning", 1.0), ("auditing", 7.0)])  # 1 s, 6 s, 53 s
    first = scrape()
    assert phase(first, "auditing", "count") == 1 and phase(first, "auditing", "sum") == pytest.approx(53.0)
    assert phase(first, "unlearning", "sum") == pytest.approx(6.0)
    assert first[("rff_job_phase_seconds_bucket", (("kind", "unlearn"), ("le", "5"), ("phase", "unlearning")))] == 0
    assert first[("rff_job_phase_seconds_bucket", (("kind", "unlearn"), ("le", "10"), ("phase", "unlearning")))] == 1
    def phases_only(m: dict) -> dict:
        return {k: v for k, v in m.items() if k[0].startswith("rff_job_phase_seconds")}

    assert phases_only(scrape()) == phases_only(first)  # nothing new: the same counts, nothing counted twice
    add_job(20.0, [("materializing", 0.0), ("auditing", 2.0)])  # 2 s, 18 s
    later = scrape()
    assert phase(later, "auditing", "count") == 2 and phase(later, "auditing", "sum") == pytest.approx(71.0)
    assert phase(later, "materializing", "count") == 2 and phase(later, "unlearning", "count") == 1
