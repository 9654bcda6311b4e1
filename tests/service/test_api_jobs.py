"""Jobs: training jobs created by POST /v1/models/{id}/train, the status monitor, listing with filters and
pagination, and cancellation (only while pending; 409 otherwise)."""

from __future__ import annotations

from datetime import timedelta

import pytest
from sqlalchemy import select
from test_api_support import add_model, make_client, make_tenant, mark_deleted, module_database, upload_npz

from service.db import session_scope
from service.models import AuditEvent, DatasetVersion, Job, utcnow


@pytest.fixture(scope="module")
def db(pg_template, tmp_path_factory):  # type: ignore[no-untyped-def]
    with module_database(pg_template, tmp_path_factory.mktemp("jobs")) as settings:
        yield settings


@pytest.fixture
def env(db, tmp_path):  # type: ignore[no-untyped-def]
    client, recorder = make_client(db)
    tenant = make_tenant(db)
    ds = upload_npz(client, tenant, tmp_path, "ds", ["j1", "j2", "j3"])
    model_id, version_id = add_model(db, tenant, "m", ds["latest_version"]["id"], tmp_path)
    return {"client": client, "recorder": recorder, "tenant": tenant, "settings": db, "ds": ds,
            "model_id": model_id, "version_id": version_id}


def _unlearn(env, ids=("j1",)) -> str:  # type: ignore[no-untyped-def]
    r = env["client"].post("/v1/deletion-requests", headers=env["tenant"].headers("requester"),
                           json={"trajectory_ids": list(ids), "reason": "r"})
    assert r.status_code == 202, r.text
    return r.json()["jobs"][0]["id"]


def test_train_job_is_202_with_location_and_the_config(env) -> None:  # type: ignore[no-untyped-def]
    dv = env["ds"]["latest_version"]["id"]
    r = env["client"].post(f"/v1/models/{env['model_id']}/train", headers=env["tenant"].headers("operator"),
                           json={"dataset_version_id": dv, "steps": 200, "seed": 7,
                                 "agent_overrides": {"hidden_dim": 64}})
    assert r.status_code == 202, r.text
    job = r.json()
    assert r.headers["location"] == f"/v1/jobs/{job['id']}" == job["links"]["self"]
    assert (job["kind"], job["status"], job["method"], job["dataset_version_id"]) == ("train", "pending", "train", dv)
    assert job["config"] == {"steps": 200, "seed": 7, "agent_overrides": {"hidden_dim": 64}}
    assert env["recorder"].sent == [job["id"]]
    with session_scope(env["settings"]) as s:
        assert s.get(Job, job["id"]).enqueued_at is not None
        event = s.execute(select(AuditEvent).where(AuditEvent.job_id == job["id"])).scalar_one()
        assert event.event_type == "job.created" and event.model_id == env["model_id"]


def test_train_validation(env) -> None:  # type: ignore[no-untyped-def]
    url, h = f"/v1/models/{env['model_id']}/train", env["tenant"].headers("operator")
    dv = env["ds"]["latest_version"]["id"]
    r = env["client"].post(url, headers=h, json={"dataset_version_id": dv, "steps": 0})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "steps"
    r = env["client"].post(url, headers=h, json={"dataset_version_id": "nope", "steps": 5})
    assert r.status_code == 422 and r.json()["errors"][0]["location"] == ["body", "dataset_version_id"]
    r = env["client"].post(url, headers=h, json={"dataset_version_id": dv, "steps": 5, "lr": 1})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "lr"
    r = env["client"].post("/v1/models/unknown/train", headers=h, json={"dataset_version_id": dv, "steps": 5})
    assert r.status_code == 404
    mark_deleted(env["settings"], env["ds"]["id"], ["j3"], env["tenant"].id)
    with session_scope(env["settings"]) as s:
        s.get(DatasetVersion, dv).bundle = None  # what the purge does to the version that held j3
    r = env["client"].post(url, headers=h, json={"dataset_version_id": dv, "steps": 5})
    assert r.status_code == 409 and "was purged" in r.json()["detail"]
    assert env["recorder"].sent == []


def test_job_status_monitor(env) -> None:  # type: ignore[no-untyped-def]
    job_id = _unlearn(env)
    h = env["tenant"].headers("requester")
    r = env["client"].get(f"/v1/jobs/{job_id}", headers=h)
    assert r.status_code == 200 and r.headers["retry-after"] == "5"
    job = r.json()
    assert (job["status"], job["phase"], job["progress"], job["attempts"]) == ("pending", "queued", 0.0, 0)
    assert job["links"]["base_version"] == f"/v1/model-versions/{env['version_id']}"
    assert job["timings"]["enqueued_at"] is not None and job["timings"]["started_at"] is None
    started = utcnow() - timedelta(seconds=30)
    with session_scope(env["settings"]) as s:
        row = s.get(Job, job_id)
        row.status, row.phase, row.progress, row.eta_s, row.attempts, row.started_at = (
            "running", "unlearning", 0.25, 90.0, 1, started)
    job = env["client"].get(f"/v1/jobs/{job_id}", headers=h).json()
    assert (job["phase"], job["progress_percent"], job["eta_s"], job["attempts"]) == ("unlearning", 25.0, 90.0, 1)
    # Elapsed so far is the clock's, not the representation's (its ETag holds between polls): run_s waits for the end.
    assert job["timings"]["run_s"] is None and job["timings"]["queued_s"] is not None
    assert job["timings"]["started_at"] is not None
    with session_scope(env["settings"]) as s:
        row = s.get(Job, job_id)
        row.status, row.finished_at, row.output_version_id = "succeeded", started + timedelta(seconds=42), \
            env["version_id"]
        row.result = {"gradient_steps": 75}
    r = env["client"].get(f"/v1/jobs/{job_id}", headers=h)
    job = r.json()
    assert "retry-after" not in r.headers and job["timings"]["run_s"] == 42.0
    assert job["links"]["output_version"] == f"/v1/model-versions/{env['version_id']}"
    assert job["result"] == {"gradient_steps": 75}


def test_job_listing_filters_and_pages_newest_first(env) -> None:  # type: ignore[no-untyped-def]
    unlearn = [_unlearn(env, [i]) for i in ("j1", "j2")]
    train = env["client"].post(f"/v1/models/{env['model_id']}/train", headers=env["tenant"].headers("operator"),
                               json={"dataset_version_id": env["ds"]["latest_version"]["id"], "steps": 5}).json()["id"]
    h = env["tenant"].headers("requester")
    page1 = env["client"].get("/v1/jobs?page_size=2", headers=h).json()
    page2 = env["client"].get(f"/v1/jobs?page_size=2&page_token={page1['next_page_token']}", headers=h).json()
    assert [j["id"] for j in page1["items"] + page2["items"]] == [train, *reversed(unlearn)]
    assert page2["next_page_token"] == ""
    assert [j["id"] for j in env["client"].get("/v1/jobs?kind=train", headers=h).json()["items"]] == [train]
    with session_scope(env["settings"]) as s:
        s.get(Job, unlearn[0]).status = "running"
    running = env["client"].get("/v1/jobs?status=running", headers=h).json()["items"]
    assert [j["id"] for j in running] == [unlearn[0]]
    r = env["client"].get("/v1/jobs?status=exploded", headers=h)
    assert r.status_code == 422 and r.json()["errors"][0]["location"] == ["query", "status"]


def test_cancel_pending_then_409(env) -> None:  # type: ignore[no-untyped-def]
    job_id = _unlearn(env)
    h = env["tenant"].headers("requester")
    r = env["client"].delete(f"/v1/jobs/{job_id}", headers=h)
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "cancelled" and r.json()["timings"]["finished_at"] is not None
    with session_scope(env["settings"]) as s:
        event = s.execute(select(AuditEvent).where(AuditEvent.job_id == job_id,
                                                   AuditEvent.event_type == "job.cancelled")).scalar_one()
        assert event.actor.startswith("key:")
    request_id = r.json()["deletion_request_id"]
    r = env["client"].delete(f"/v1/jobs/{job_id}", headers=h)
    assert r.status_code == 409 and r.json()["job_status"] == "cancelled"
    request = env["client"].get(f"/v1/deletion-requests/{request_id}", headers=h).json()
    assert request["status"] == "cancelled" and request["job_counts"] == {"cancelled": 1}


def test_cancel_running_is_409_and_changes_nothing(env) -> None:  # type: ignore[no-untyped-def]
    job_id = _unlearn(env)
    with session_scope(env["settings"]) as s:
        s.get(Job, job_id).status = "running"
    r = env["client"].delete(f"/v1/jobs/{job_id}", headers=env["tenant"].headers("requester"))
    assert r.status_code == 409 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["type"] == "/problems/job-not-cancellable"
    assert r.json()["detail"] == f"Job {job_id} is running; only a pending job can be cancelled."
    with session_scope(env["settings"]) as s:
        assert s.get(Job, job_id).status == "running"


def test_requester_cannot_cancel_training(env) -> None:  # type: ignore[no-untyped-def]
    train = env["client"].post(f"/v1/models/{env['model_id']}/train", headers=env["tenant"].headers("operator"),
                               json={"dataset_version_id": env["ds"]["latest_version"]["id"], "steps": 5}).json()["id"]
    r = env["client"].delete(f"/v1/jobs/{train}", headers=env["tenant"].headers("requester"))
    assert r.status_code == 403 and "operator" in r.json()["detail"]
    assert env["client"].delete(f"/v1/jobs/{train}", headers=env["tenant"].headers("operator")).status_code == 200
