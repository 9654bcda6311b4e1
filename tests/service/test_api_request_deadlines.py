"""A deletion request's lifecycle with a deadline, on PostgreSQL and the embedded SQLite: external_id and its
filter, received_at / due_at (one calendar month, GDPR Art. 12(3)), the operator's audited extension (at most two
further months), the overdue filter, days_left and the ``rff_deletion_requests_overdue`` gauge, the OpenDSR
status beside the native one, and expected_completion_at from earlier jobs' measured run times."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import pytest
from prometheus_client.parser import text_string_to_metric_families
from sqlalchemy import select
from test_api_support import add_model, make_client, make_tenant, upload_npz

from service.audit_chainer import chain_all
from service.db import session_scope
from service.erasure.deadlines import add_months, due_at, latest_due_at
from service.erasure.status import OPENDSR_STATUS, REQUEST_STATUSES, opendsr_status, overall_status
from service.models import AuditEvent, DeletionRequest, Job, utcnow
from service.settings import Settings

IDS = ["a/0", "a/1", "b/0", "c/0"]


@pytest.fixture(params=["pg_settings", "sqlite_settings"])
def env(request: pytest.FixtureRequest, tmp_path):  # type: ignore[no-untyped-def]
    settings: Settings = request.getfixturevalue(request.param)
    client, _ = make_client(settings)
    tenant = make_tenant(settings)
    ds = upload_npz(client, tenant, tmp_path, "ds", IDS)
    add_model(settings, tenant, "m", ds["latest_version"]["id"], tmp_path)
    return {"client": client, "tenant": tenant, "settings": settings}


def _create(env, ids: list[str], **extra) -> dict:  # type: ignore[no-untyped-def]
    r = env["client"].post("/v1/deletion-requests", json={"trajectory_ids": ids, "reason": "art. 17", **extra},
                           headers=env["tenant"].headers("requester"))
    assert r.status_code == 202, r.text
    return r.json()


def _get(env, request_id: str) -> dict:  # type: ignore[no-untyped-def]
    r = env["client"].get(f"/v1/deletion-requests/{request_id}", headers=env["tenant"].headers("auditor"))
    assert r.status_code == 200, r.text
    return r.json()


def _list(env, **params) -> list[str]:  # type: ignore[no-untyped-def]
    r = env["client"].get("/v1/deletion-requests", params=params, headers=env["tenant"].headers("auditor"))
    assert r.status_code == 200, r.text
    return [i["id"] for i in r.json()["items"]]


def _extend(env, request_id: str, extend_to: datetime, scope: str = "operator", reason: str = "complex"):  # type: ignore[no-untyped-def]
    return env["client"].post(f"/v1/deletion-requests/{request_id}/extend",
                              json={"extend_to": extend_to.isoformat(), "reason": reason},
                              headers=env["tenant"].headers(scope))


def _parse(value: str) -> datetime:
    return datetime.fromisoformat(value.replace("Z", "+00:00"))


@pytest.mark.parametrize(("received", "due"), [
    (datetime(2027, 1, 31, 9, 30, tzinfo=UTC), datetime(2027, 2, 28, 9, 30, tzinfo=UTC)),
    (datetime(2028, 1, 31, 9, 30, tzinfo=UTC), datetime(2028, 2, 29, 9, 30, tzinfo=UTC)),  # leap year
    (datetime(2026, 12, 15, 23, 59, tzinfo=UTC), datetime(2027, 1, 15, 23, 59, tzinfo=UTC)),
    (datetime(2026, 12, 31, tzinfo=UTC), datetime(2027, 1, 31, tzinfo=UTC)),
    (datetime(2027, 3, 31, tzinfo=UTC), datetime(2027, 4, 30, tzinfo=UTC)),
    (datetime(2027, 5, 10, tzinfo=UTC), datetime(2027, 6, 10, tzinfo=UTC)),
])
def test_due_at_is_one_calendar_month_clamped_to_month_end(received: datetime, due: datetime) -> None:
    assert due_at(received, None) == due


def test_window_days_and_the_latest_extension() -> None:
    r = datetime(2027, 1, 31, 12, tzinfo=UTC)
    assert due_at(r, 45) == datetime(2027, 3, 17, 12, tzinfo=UTC)
    assert latest_due_at(r, None) == datetime(2027, 4, 30, 12, tzinfo=UTC)  # received + 3 months
    assert latest_due_at(r, 10) == datetime(2027, 4, 10, 12, tzinfo=UTC)  # the window + 2 months
    assert add_months(datetime(2026, 11, 30, tzinfo=UTC), 3) == datetime(2027, 2, 28, tzinfo=UTC)
    assert add_months(datetime(2026, 10, 5, tzinfo=UTC), 14) == datetime(2027, 12, 5, tzinfo=UTC)


@pytest.mark.parametrize(("jobs", "native", "opendsr"), [
    (["pending"], "pending", "pending"),
    (["running", "pending"], "running", "in_progress"),
    (["succeeded", "pending"], "running", "in_progress"),
    (["needs_attention", "succeeded"], "needs_attention", "in_progress"),
    (["failed"], "failed", "in_progress"),
    (["succeeded", "failed"], "partially_succeeded", "in_progress"),
    (["succeeded", "retried"], "succeeded", "completed"),
    (["cancelled"], "cancelled", "cancelled"),
])
def test_opendsr_status_of_each_native_status(jobs: list[str], native: str, opendsr: str) -> None:
    assert overall_status(jobs) == native and opendsr_status(native) == opendsr
    assert set(OPENDSR_STATUS) == set(REQUEST_STATUSES)
    assert set(OPENDSR_STATUS.values()) == {"pending", "in_progress", "completed", "cancelled"}


def test_external_id_received_at_due_at_and_the_filter(env) -> None:  # type: ignore[no-untyped-def]
    before = utcnow()
    tagged = _create(env, ["a/0"], external_id="DSR-2027-0001")
    other = _create(env, ["b/0"])
    got = _get(env, tagged["request_id"])
    received = _parse(got["received_at"])
    assert before <= received <= utcnow()
    assert got["external_id"] == "DSR-2027-0001" and _parse(got["due_at"]) == add_months(received, 1)
    assert got["status"] == "pending" and got["opendsr_status"] == "pending"
    assert got["overdue"] is False and 27 <= got["days_left"] <= 31
    assert got["expected_completion_at"] is None  # no earlier unlearning job to measure
    assert _get(env, other["request_id"])["external_id"] is None
    assert _list(env, external_id="DSR-2027-0001") == [tagged["request_id"]]
    assert _list(env, external_id="DSR-2027-0002") == []
    assert sorted(_list(env)) == sorted([tagged["request_id"], other["request_id"]])
    # Another tenant does not find it.
    stranger = make_tenant(env["settings"])
    r = env["client"].get("/v1/deletion-requests", params={"external_id": "DSR-2027-0001"},
                          headers=stranger.headers("auditor"))
    assert r.status_code == 200 and r.json()["items"] == []
    too_long = env["client"].post("/v1/deletion-requests", headers=env["tenant"].headers("requester"),
                                  json={"trajectory_ids": ["c/0"], "reason": "r", "external_id": "x" * 256})
    assert too_long.status_code == 422 and too_long.json()["errors"][0]["field"] == "external_id"


def test_extension_is_audited_and_bounded(env) -> None:  # type: ignore[no-untyped-def]
    rid = _create(env, ["a/1"])["request_id"]
    got = _get(env, rid)
    received, due = _parse(got["received_at"]), _parse(got["due_at"])
    latest = add_months(received, 3)

    assert _extend(env, rid, due + timedelta(days=20), scope="requester").status_code == 403
    beyond = _extend(env, rid, latest + timedelta(seconds=1))
    assert beyond.status_code == 422 and beyond.headers["content-type"] == "application/problem+json"
    assert beyond.json()["type"] == "/problems/extension-out-of-range"
    assert beyond.json()["errors"][0]["field"] == "extend_to"
    assert _extend(env, rid, due - timedelta(days=1)).status_code == 422  # not later than the current due_at
    blank = _extend(env, rid, due + timedelta(days=1), reason="  ")
    assert blank.status_code == 422
    assert _parse(_get(env, rid)["due_at"]) == due  # every refusal left it alone

    ok = _extend(env, rid, latest, reason="many systems to search")
    assert ok.status_code == 200, ok.text
    assert _parse(ok.json()["due_at"]) == latest and ok.json()["extension_reason"] == "many systems to search"
    assert _parse(_get(env, rid)["due_at"]) == latest
    chain_all(env["settings"])
    with session_scope(env["settings"]) as s:
        event = s.execute(select(AuditEvent).where(AuditEvent.request_id == rid,
                                                   AuditEvent.event_type == "deletion_request.extended")
                          ).scalar_one()
        assert event.payload["reason"] == "many systems to search"
        assert _parse(event.payload["previous_due_at"]) == due and _parse(event.payload["due_at"]) == latest
        assert event.actor.startswith("key:")
    missing = _extend(env, "no-such-request", latest)
    assert missing.status_code == 404
    with session_scope(env["settings"]) as s:  # a completed request has no deadline left to extend
        for job in s.execute(select(Job).where(Job.deletion_request_id == rid)).scalars():
            job.status = "succeeded"
    closed = _extend(env, rid, latest)
    assert closed.status_code == 409 and closed.json()["type"] == "/problems/request-closed"


def _overdue_metric(env) -> float:  # type: ignore[no-untyped-def]
    r = env["client"].get("/metrics")
    assert r.status_code == 200
    return next(s.value for f in text_string_to_metric_families(r.text) for s in f.samples
                if s.name == "rff_deletion_requests_overdue")


def test_overdue_filter_days_left_and_metric(env) -> None:  # type: ignore[no-untyped-def]
    assert _overdue_metric(env) == 0
    late = _create(env, ["a/0"])
    done_late = _create(env, ["b/0"])
    on_time = _create(env, ["c/0"])
    with session_scope(env["settings"]) as s:
        for rid in (late["request_id"], done_late["request_id"]):
            s.get(DeletionRequest, rid).due_at = utcnow() - timedelta(days=2, hours=1)
        for job in s.execute(select(Job).where(Job.deletion_request_id == done_late["request_id"])).scalars():
            job.status = "succeeded"  # finished after its deadline: late, but no longer overdue
    assert _list(env, overdue="true") == [late["request_id"]]
    assert sorted(_list(env, overdue="false")) == sorted([done_late["request_id"], on_time["request_id"]])
    got = _get(env, late["request_id"])
    assert got["overdue"] is True and got["days_left"] == -2 and got["opendsr_status"] == "pending"
    done = _get(env, done_late["request_id"])
    assert done["overdue"] is False and done["days_left"] is None and done["opendsr_status"] == "completed"
    assert _overdue_metric(env) == 1
    with session_scope(env["settings"]) as s:  # a failed job keeps the request open: still overdue
        for job in s.execute(select(Job).where(Job.deletion_request_id == late["request_id"])).scalars():
            job.status = "failed"
    assert _get(env, late["request_id"])["opendsr_status"] == "in_progress"
    assert _list(env, overdue="true") == [late["request_id"]] and _overdue_metric(env) == 1
    with session_scope(env["settings"]) as s:
        for job in s.execute(select(Job).where(Job.deletion_request_id == late["request_id"])).scalars():
            job.status = "cancelled"
    assert _list(env, overdue="true") == [] and _overdue_metric(env) == 0


def test_expected_completion_from_earlier_jobs(env) -> None:  # type: ignore[no-untyped-def]
    first = _create(env, ["a/0"])
    now = utcnow()
    with session_scope(env["settings"]) as s:  # three earlier unlearning runs took 100, 200 and 900 s
        jobs = list(s.execute(select(Job).where(Job.deletion_request_id == first["request_id"])).scalars())
        for seconds in (100, 200, 900):
            s.add(Job(tenant_id=jobs[0].tenant_id, kind=jobs[0].kind, method=jobs[0].method, status="succeeded",
                      started_at=now - timedelta(hours=2), finished_at=now - timedelta(hours=2, seconds=-seconds)))
    before = utcnow().replace(second=0, microsecond=0)  # taken to the minute
    got = _get(env, first["request_id"])
    expected = _parse(got["expected_completion_at"])
    assert before + timedelta(seconds=200) <= expected <= utcnow() + timedelta(seconds=200)  # the median
    assert _get(env, first["request_id"]) == got or utcnow().second < 2  # stable between polls
    with session_scope(env["settings"]) as s:  # running with the worker's ETA: that ETA
        job = s.execute(select(Job).where(Job.deletion_request_id == first["request_id"])).scalar_one()
        job.status, job.eta_s, job.started_at = "running", 30.0, utcnow()
    before = utcnow().replace(second=0, microsecond=0)
    expected = _parse(_get(env, first["request_id"])["expected_completion_at"])
    assert before + timedelta(seconds=30) <= expected <= utcnow() + timedelta(seconds=30)
    finished = utcnow() - timedelta(minutes=5)
    with session_scope(env["settings"]) as s:
        job = s.execute(select(Job).where(Job.deletion_request_id == first["request_id"])).scalar_one()
        job.status, job.finished_at = "succeeded", finished
    assert _parse(_get(env, first["request_id"])["expected_completion_at"]) == finished
