"""A deletion request's lifecycle with a deadline, on PostgreSQL and the embedded SQLite: external_id and its
filter, received_at / due_at (one calendar month, GDPR Art. 12(3)), the operator's audited extension (at most two
further months), the overdue filter, days_left and the ``rff_deletion_requests_overdue`` gauge, the OpenDSR
status beside the native one, expected_completion_at from earlier jobs' measured run times, and the per-tenant
regulation window (PATCH /v1/tenant, rff-service tenant): due_at and the extension limit from the tenant's window at
intake, the deployment's setting when the tenant has none, audited changes, bad values refused as problems."""

from __future__ import annotations

import json
from datetime import UTC, datetime, timedelta

import pytest
from prometheus_client.parser import text_string_to_metric_families
from sqlalchemy import select
from test_api_support import add_model, make_client, make_tenant, upload_npz

from service.audit_chainer import chain_all
from service.db import session_scope
from service.erasure.deadlines import add_months, due_at, latest_due_at
from service.erasure.status import OPENDSR_STATUS, REQUEST_STATUSES, opendsr_status, overall_status
from service.models import AuditEvent, DeletionRequest, Job, Tenant, utcnow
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


# ------------------------------------------------------------------------------------ the per-tenant window
def _set_window(env, tenant, value, scope: str = "admin"):  # type: ignore[no-untyped-def]
    return env["client"].patch("/v1/tenant", json={"request_window_days": value}, headers=tenant.headers(scope))


def _tenant_requests(env, tenant, ids: list[str]) -> list[dict]:  # type: ignore[no-untyped-def]
    """Requests of ``tenant`` (its own dataset holding ``ids``) received together, in one intake batch."""
    rids = []
    for traj_id in ids:
        r = env["client"].post("/v1/deletion-requests", json={"trajectory_ids": [traj_id], "reason": "art. 17"},
                               headers=tenant.headers("requester"))
        assert r.status_code == 202, r.text
        rids.append(r.json()["request_id"])
    return [env["client"].get(f"/v1/deletion-requests/{rid}", headers=tenant.headers("auditor")).json()
            for rid in rids]


def test_tenants_with_different_windows_get_different_deadlines(env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    settings = env["settings"]
    other = make_tenant(settings)
    upload_npz(env["client"], other, tmp_path, "ds", IDS)
    got = env["client"].get("/v1/tenant", headers=other.headers("requester"))
    assert got.status_code == 200 and got.json()["request_window_days"] is None
    assert got.json()["effective_request_window"] == "P1M"  # the deployment sets none: one calendar month

    set_to = _set_window(env, other, 15)
    assert set_to.status_code == 200, set_to.text
    assert set_to.json()["request_window_days"] == 15 and set_to.json()["effective_request_window"] == "P15D"
    assert env["client"].get("/v1/tenant", headers=other.headers("auditor")).json()["request_window_days"] == 15
    assert _set_window(env, env["tenant"], 45).status_code == 200

    # Requests received at the same moment (the clock frozen at intake): 45 and 15 days later, and each one's
    # extension limit is its own window + 2 months.
    received = datetime(2027, 1, 31, 12, tzinfo=UTC)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("service.api.intake.utcnow", lambda: received)
        mine, = _tenant_requests(env, env["tenant"], ["a/0"])
        theirs, = _tenant_requests(env, other, ["a/0"])
    assert _parse(mine["received_at"]) == _parse(theirs["received_at"]) == received
    assert _parse(mine["due_at"]) == received + timedelta(days=45) and mine["window"] == "P45D"
    assert _parse(theirs["due_at"]) == received + timedelta(days=15) and theirs["window"] == "P15D"
    assert _parse(mine["latest_due_at"]) == add_months(received + timedelta(days=45), 2)
    assert _parse(theirs["latest_due_at"]) == add_months(received + timedelta(days=15), 2)
    beyond = _extend(env | {"tenant": other}, theirs["id"], _parse(theirs["latest_due_at"]) + timedelta(seconds=1))
    assert beyond.status_code == 422 and beyond.json()["type"] == "/problems/extension-out-of-range"
    assert _parse(beyond.json()["latest_due_at"]) == add_months(received + timedelta(days=15), 2)

    # A later change of the window applies to new requests only: the earlier deadline and extension limit stay.
    assert _set_window(env, other, 30).status_code == 200
    assert _get(env | {"tenant": other}, theirs["id"])["due_at"] == theirs["due_at"]
    ok = _extend(env | {"tenant": other}, theirs["id"], _parse(theirs["latest_due_at"]))
    assert ok.status_code == 200, ok.text
    newer, = _tenant_requests(env, other, ["b/0"])
    assert newer["window"] == "P30D"
    assert _parse(newer["due_at"]) == _parse(newer["received_at"]) + timedelta(days=30)


def test_null_window_falls_back_to_the_deployment_setting(env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    settings = env["settings"].model_copy(update={"request_window_days": 20})
    client, _ = make_client(settings)
    tenant = make_tenant(settings)
    upload_npz(client, tenant, tmp_path, "ds", IDS)
    local = {"client": client, "tenant": tenant, "settings": settings}
    assert client.get("/v1/tenant", headers=tenant.headers("auditor")).json()["effective_request_window"] == "P20D"
    first, = _tenant_requests(local, tenant, ["a/0"])
    assert first["window"] == "P20D"
    assert _parse(first["due_at"]) == _parse(first["received_at"]) + timedelta(days=20)
    assert _set_window(local, tenant, 10).json()["effective_request_window"] == "P10D"
    second, = _tenant_requests(local, tenant, ["b/0"])
    assert _parse(second["due_at"]) == _parse(second["received_at"]) + timedelta(days=10)
    back = _set_window(local, tenant, None)  # null: the deployment's window again
    assert back.status_code == 200 and back.json()["request_window_days"] is None
    assert back.json()["effective_request_window"] == "P20D"
    third, = _tenant_requests(local, tenant, ["c/0"])
    assert third["window"] == "P20D"
    assert _parse(third["due_at"]) == _parse(third["received_at"]) + timedelta(days=20)
    # Leaving the field out changes nothing (and writes no event).
    assert client.patch("/v1/tenant", json={}, headers=tenant.headers("admin")).json()["request_window_days"] is None


def test_window_change_is_audited_and_admin_only(env) -> None:  # type: ignore[no-untyped-def]
    tenant = env["tenant"]
    for scope in ("requester", "operator", "auditor"):
        refused = _set_window(env, tenant, 45, scope=scope)
        assert refused.status_code == 403 and refused.headers["content-type"] == "application/problem+json"
    assert _set_window(env, tenant, 45).status_code == 200
    assert _set_window(env, tenant, 45).status_code == 200  # unchanged: no second event
    assert _set_window(env, tenant, None).status_code == 200
    chain_all(env["settings"])
    with session_scope(env["settings"]) as s:
        events = s.execute(select(AuditEvent).where(AuditEvent.tenant_id == tenant.id,
                                                    AuditEvent.event_type == "tenant.updated")
                           .order_by(AuditEvent.seq)).scalars().all()
        assert [(e.payload["previous_request_window_days"], e.payload["request_window_days"]) for e in events] == [
            (None, 45), (45, None)]
        assert all(e.actor.startswith("key:") for e in events)
    listed = env["client"].get("/v1/audit-events", params={"event_type": "tenant.updated"},
                               headers=tenant.headers("auditor"))
    assert listed.status_code == 200 and len(listed.json()["items"]) == 2


@pytest.mark.parametrize("value", [0, -1, -30, 367, 100_000, 10**12, 1.5, "45", True])
def test_bad_windows_are_problems(env, value) -> None:  # type: ignore[no-untyped-def]
    r = _set_window(env, env["tenant"], value)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"] == "application/problem+json"
    problem = r.json()
    assert problem["status"] == 422 and problem["errors"][0]["field"] == "request_window_days", problem
    assert env["client"].get("/v1/tenant", headers=env["tenant"].headers()).json()["request_window_days"] is None
    unknown = env["client"].patch("/v1/tenant", json={"request_window": 45}, headers=env["tenant"].headers())
    assert unknown.status_code == 422


def test_operator_cli_sets_a_tenant_window(env, capsys) -> None:  # type: ignore[no-untyped-def]
    from service import serve

    settings = env["settings"]
    with session_scope(settings) as s:
        name = s.get(Tenant, env["tenant"].id).name
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(serve, "get_settings", lambda: settings)
        mp.setattr(serve, "unmigrated_reason", lambda _settings: None)
        assert serve.main(["tenant", name, "--request-window-days", "40"]) == 0
        shown = json.loads(capsys.readouterr().out)
        assert shown["request_window_days"] == 40 and shown["effective_request_window"] == "P40D"
        with pytest.raises(SystemExit):
            serve.main(["tenant", name, "--request-window-days", "0"])
        assert "must be from 1 to 366 days" in capsys.readouterr().err
        assert serve.main(["tenant", "no-such-tenant", "--request-window-days", "40"]) == 2
        assert serve.main(["tenant", name, "--default-window"]) == 0
        assert json.loads(capsys.readouterr().out)["request_window_days"] is None
    rid = _create(env, ["a/0"])["request_id"]
    assert _get(env, rid)["window"] == "P1M"
    chain_all(settings)
    with session_scope(settings) as s:
        actors = s.execute(select(AuditEvent.actor, AuditEvent.payload).where(
            AuditEvent.tenant_id == env["tenant"].id, AuditEvent.event_type == "tenant.updated")
            .order_by(AuditEvent.seq)).all()
    assert [(a, p["request_window_days"]) for a, p in actors] == [("cli", 40), ("cli", None)]
