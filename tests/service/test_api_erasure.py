"""Erasure of every copy, through the API on the real PostgreSQL: a request for IDs held only in datasets without a
model is accepted and purged by its purge jobs (run here with :func:`worker.runner.run_job`, which imports torch
only for unlearning and training runs); ``DELETE /v1/datasets/{id}`` and
``DELETE /v1/datasets/{id}/trajectories/{trajectory_id}`` with their 409s, 410s and audit events;
``GET /v1/trajectories/{id}`` before and after, by keyed hash, and across tenants. The request over four datasets
with a trained model, run by a real worker, is in tests/worker/test_worker_erasure.py.
"""

from __future__ import annotations

import uuid

import pytest
from sqlalchemy import func, select
from test_api_support import add_model, make_client, make_tenant, module_database, upload_npz

import worker.runner
from service.audit_chainer import chain_all
from service.audit_log import verify_chain
from service.db import session_scope
from service.lineage import collect_garbage, referenced_blobs
from service.models import (
    AuditEvent,
    BlobDeletion,
    DatasetVersion,
    Job,
    Trajectory,
    TrajectoryStatus,
    utcnow,
)
from service.problems import PROBLEM_JSON
from service.security import trajectory_key
from service.storage import ArtifactStore
from worker.runner import run_job

IDS = ["p1/ep0", "p1/ep1", "p2/ep0", "p3/ep0"]


@pytest.fixture(scope="module")
def db(pg_template, tmp_path_factory):  # type: ignore[no-untyped-def]
    with module_database(pg_template, tmp_path_factory.mktemp("erasure")) as settings:
        yield settings


@pytest.fixture
def env(db, tmp_path):  # type: ignore[no-untyped-def]
    """A fresh tenant with two datasets holding the same IDs and no model."""
    client, recorder = make_client(db)
    tenant = make_tenant(db)
    seed = uuid.uuid4().int % 2**31  # content of its own: no blob is shared with another test's tenant
    a = upload_npz(client, tenant, tmp_path, "a", IDS, seed=seed)
    b = upload_npz(client, tenant, tmp_path, "b", [*IDS[:2], "only-b"], seed=seed + 1)
    return {"client": client, "recorder": recorder, "tenant": tenant, "settings": db, "a": a, "b": b,
            "tmp": tmp_path}


def _problem(r, status: int) -> dict:  # type: ignore[no-untyped-def]
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == PROBLEM_JSON
    return r.json()


def _blobs(settings) -> set[str]:  # type: ignore[no-untyped-def]
    return {p.name for p in (settings.resolved_artifact_root / "sha256").glob("*/*") if p.is_file()}


def _referenced(settings) -> set[str]:  # type: ignore[no-untyped-def]
    with session_scope(settings) as s:
        return referenced_blobs(s)


def _bundles(settings, dataset_id: str) -> list[dict | None]:  # type: ignore[no-untyped-def]
    with session_scope(settings) as s:
        return list(s.execute(select(DatasetVersion.bundle).where(DatasetVersion.dataset_id == dataset_id)
                              .order_by(DatasetVersion.version)).scalars())


def _active(settings, tenant_id: str, external_id: str) -> int:  # type: ignore[no-untyped-def]
    with session_scope(settings) as s:
        datasets = s.execute(select(Trajectory.dataset_id).where(Trajectory.tenant_id == tenant_id)
                             .distinct()).scalars().all()
        keys = [trajectory_key(settings.secret_key, ds, external_id) for ds in datasets]
        return int(s.execute(select(func.count()).select_from(Trajectory).where(
            Trajectory.id_key.in_(keys), Trajectory.status == TrajectoryStatus.ACTIVE)).scalar_one())


def _locate(env, trajectory_id: str, scope: str = "auditor", **params):  # type: ignore[no-untyped-def]
    return env["client"].get(f"/v1/trajectories/{trajectory_id}", params=params,
                             headers=env["tenant"].headers(scope))


def test_an_id_held_only_in_datasets_without_a_model_is_accepted_and_purged(env) -> None:  # type: ignore[no-untyped-def]
    settings, client, tenant = env["settings"], env["client"], env["tenant"]
    v1_blobs = {d for ds in ("a", "b") for b in _bundles(settings, env[ds]["id"]) for d in b.values()}
    before = _locate(env, "p1/ep0").json()
    assert before["raw_data_remains"] is True and before["deletion_requests"] == []
    assert {d["dataset_id"] for d in before["datasets"]} == {env["a"]["id"], env["b"]["id"]}

    r = client.post("/v1/deletion-requests", json={"trajectory_ids": ["p1/ep0", "p2/ep0"], "reason": "Art. 17"},
                    headers=tenant.headers("requester"))
    assert r.status_code == 202, r.text
    body = r.json()
    jobs = body["jobs"]
    assert sorted(j["kind"] for j in jobs) == ["purge", "purge"] and {j["model_id"] for j in jobs} == {None}
    assert body["num_trajectories"] == 3 and body["trajectories_not_held_count"] == 2  # p1/ep0 twice, p2/ep0 once
    assert env["recorder"].sent == [j["id"] for j in jobs]
    for job in jobs:
        assert run_job(settings, job["id"]).action == "succeeded"
        assert run_job(settings, job["id"]).action == "skip"  # a redelivery does nothing

    assert _active(settings, tenant.id, "p1/ep0") == 0 and _active(settings, tenant.id, "p2/ep0") == 0
    for ds in ("a", "b"):
        bundles = _bundles(settings, env[ds]["id"])
        assert len(bundles) == 2 and bundles[0] is None and bundles[1] is not None  # v1 purged, v2 without them
    with session_scope(settings) as s:
        assert s.execute(select(func.count()).select_from(BlobDeletion)).scalar_one() == 0  # drained after commit
        rows = s.execute(select(Trajectory).where(Trajectory.tenant_id == tenant.id,
                                                  Trajectory.status == TrajectoryStatus.DELETED)).scalars().all()
        assert len(rows) == 3 and all(t.external_id is None for t in rows)
        assert s.execute(select(func.count()).select_from(Trajectory).where(
            Trajectory.tenant_id == tenant.id, Trajectory.status == TrajectoryStatus.ACTIVE)).scalar_one() == 4
    assert v1_blobs & _blobs(settings) <= _referenced(settings)  # gone, but for files a live bundle also holds
    assert v1_blobs - _referenced(settings)
    got = client.get(f"/v1/deletion-requests/{body['request_id']}", headers=tenant.headers("requester")).json()
    assert got["status"] == "succeeded"
    certs = client.get(f"/v1/deletion-requests/{body['request_id']}/certificate", headers=tenant.headers("auditor"))
    assert certs.status_code == 200 and certs.json()["complete"] is True
    bodies = [c["body"] for c in certs.json()["certificates"]]
    assert {b["dataset"]["id"] for b in bodies} == {env["a"]["id"], env["b"]["id"]}
    assert all(b["kind"] == "purge" and b["model"] is None and b["verdict"]["membership"] is None for b in bodies)
    assert sum(len(b["trajectories"]["erased_by_this_job"]) for b in bodies) == 3
    assert all(b["dataset"]["purged_dataset_version_ids"] for b in bodies)

    after = _locate(env, "p1/ep0").json()  # the raw ID is gone; the keyed hash still finds every copy
    assert after["raw_data_remains"] is False and after["trained_weights_remain"] is False
    assert [d["status"] for d in after["datasets"]] == ["deleted", "deleted"]
    assert all(d["versions"] == [{"id": d["versions"][0]["id"], "version": 1, "purged": True}]
               and d["deleted_in_version"] == 2 for d in after["datasets"])
    assert [r["id"] for r in after["deletion_requests"]] == [body["request_id"]]
    request = after["deletion_requests"][0]
    assert request["status"] == "succeeded" and all(j["certificate_id"] for j in request["jobs"])
    by_key = _locate(env, after["datasets"][0]["id_key"], by="id_key").json()
    assert by_key["trajectory_id"] is None and [d["dataset_id"] for d in by_key["datasets"]] == [
        after["datasets"][0]["dataset_id"]]
    # a second request for the erased IDs is refused as already deleted, naming what erased them
    again = _problem(client.post("/v1/deletion-requests", json={"trajectory_ids": ["p1/ep0"], "reason": "again"},
                                 headers=tenant.headers("requester")), 409)
    assert again["type"] == "/problems/already-deleted"
    chain_all(settings)
    with session_scope(settings) as s:
        assert verify_chain(s).ok
        events = s.execute(select(AuditEvent.event_type).where(AuditEvent.request_id == body["request_id"])
                           ).scalars().all()
        assert events.count("purge.completed") == 2 and events.count("trajectories.purged") == 2


def test_a_request_over_a_model_and_a_model_less_copy_gets_both_jobs(env) -> None:  # type: ignore[no-untyped-def]
    model_id, _ = add_model(env["settings"], env["tenant"], "m", env["a"]["latest_version"]["id"], env["tmp"])
    r = env["client"].post("/v1/deletion-requests", json={"trajectory_ids": ["p1/ep1"], "reason": "r"},
                           headers=env["tenant"].headers("requester"))
    assert r.status_code == 202, r.text
    kinds = sorted((j["kind"], j["model_id"] or j["dataset_version_id"]) for j in r.json()["jobs"])
    assert kinds == [("purge", env["b"]["latest_version"]["id"]), ("unlearn", model_id)]
    assert r.json()["trajectories_not_held"] == ["p1/ep1"]
    # with model_id the request is about that model only: the other copy is left alone
    r = env["client"].post("/v1/deletion-requests", json={"trajectory_ids": ["p1/ep1"], "reason": "r",
                                                          "model_id": model_id},
                           headers=env["tenant"].headers("requester"))
    assert [j["kind"] for j in r.json()["jobs"]] == ["unlearn"]


def test_a_purge_job_waits_for_a_training_job_and_fails_for_a_model_trained_meanwhile(env) -> None:  # type: ignore[no-untyped-def]
    settings, tenant = env["settings"], env["tenant"]
    r = env["client"].post("/v1/deletion-requests", json={"trajectory_ids": ["only-b"], "reason": "r"},
                           headers=tenant.headers("requester"))
    purge_id = r.json()["jobs"][0]["id"]
    with session_scope(settings) as s:
        train = Job(tenant_id=tenant.id, kind="train", method="train", dataset_version_id=env["b"]["latest_version"]
                    ["id"], config={}, enqueued_at=utcnow())
        s.add(train)
        s.flush()
        train_id = train.id
    outcome = run_job(settings, purge_id)
    assert outcome.action == "defer" and train_id in outcome.reason and outcome.retry_in_s
    assert _active(settings, tenant.id, "only-b") == 1
    with session_scope(settings) as s:
        s.get(Job, train_id).status = "succeeded"
    add_model(settings, tenant, "late", env["b"]["latest_version"]["id"], env["tmp"])  # what the training wrote
    outcome = run_job(settings, purge_id)
    assert outcome.action == "failed"
    with session_scope(settings) as s:
        job = s.get(Job, purge_id)
        assert job.status == "failed" and job.error["type"] == "/problems/model-trained-meanwhile"
    assert _active(settings, tenant.id, "only-b") == 1 and _bundles(settings, env["b"]["id"])[0] is not None


def test_delete_a_trajectory(env) -> None:  # type: ignore[no-untyped-def]
    settings, client, tenant = env["settings"], env["client"], env["tenant"]
    ds = env["a"]["id"]
    url = f"/v1/datasets/{ds}/trajectories/p3/ep0"
    assert _problem(client.delete(url, headers=tenant.headers("requester")), 403)["type"] == "/problems/forbidden"
    assert _problem(client.delete(f"/v1/datasets/{ds}/trajectories/ghost", headers=tenant.headers("operator")),
                    404)["type"] == "/problems/not-found"
    with session_scope(settings) as s:  # a pending job on the dataset still needs the data
        pending = Job(tenant_id=tenant.id, kind="train", method="train", dataset_version_id=env["a"]["latest_version"]
                      ["id"], config={}, enqueued_at=utcnow())
        s.add(pending)
        s.flush()
        pending_id = pending.id
    body = _problem(client.delete(url, headers=tenant.headers("operator")), 409)
    assert body["type"] == "/problems/data-in-use" and [j["id"] for j in body["jobs"]] == [pending_id]
    with session_scope(settings) as s:
        s.get(Job, pending_id).status = "cancelled"

    r = client.delete(url, headers=tenant.headers("operator"))
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["dataset_deleted"] is False and out["erased_count"] == 1 and out["new_dataset_version_id"]
    assert out["purged_dataset_version_ids"] == [env["a"]["latest_version"]["id"]]
    assert _active(settings, tenant.id, "p3/ep0") == 0
    bundles = _bundles(settings, ds)
    assert bundles[0] is None and bundles[1] is not None
    listed = client.get(f"/v1/datasets/{ds}", headers=tenant.headers("operator")).json()
    assert listed["latest_version"]["num_trajectories"] == 3
    assert _problem(client.delete(url, headers=tenant.headers("operator")), 410)["type"] == \
        "/problems/trajectory-deleted"
    chain_all(settings)
    with session_scope(settings) as s:
        event = s.execute(select(AuditEvent).where(AuditEvent.event_type == "trajectory.deleted",
                                                   AuditEvent.tenant_id == tenant.id)).scalar_one()
        assert event.actor.startswith("key:") and event.trajectory_keys == [trajectory_key(
            settings.secret_key, ds, "p3/ep0")]
        assert "p3/ep0" not in str(event.payload)

    # a model trained on the data: 409, the way out is a deletion request (which unlearns)
    add_model(settings, tenant, "m", out["new_dataset_version_id"], env["tmp"])
    body = _problem(client.delete(f"/v1/datasets/{ds}/trajectories/p2/ep0", headers=tenant.headers("operator")),
                    409)
    assert body["type"] == "/problems/data-in-use" and len(body["model_versions"]) == 1
    assert "deletion-requests" in body["detail"]


def test_delete_a_dataset(env) -> None:  # type: ignore[no-untyped-def]
    settings, client, tenant = env["settings"], env["client"], env["tenant"]
    a, b = env["a"]["id"], env["b"]["id"]
    add_model(settings, tenant, "on-b", env["b"]["latest_version"]["id"], env["tmp"])
    body = _problem(client.delete(f"/v1/datasets/{b}", headers=tenant.headers("operator")), 409)
    assert body["type"] == "/problems/data-in-use" and len(body["model_versions"]) == 1
    assert _problem(client.delete(f"/v1/datasets/{a}", headers=tenant.headers("requester")), 403)

    a_blobs = {d for bundle in _bundles(settings, a) for d in bundle.values()}
    r = client.delete(f"/v1/datasets/{a}", headers=tenant.headers("operator"))
    assert r.status_code == 200, r.text
    assert r.json()["dataset_deleted"] is True and r.json()["erased_count"] == 4
    assert _bundles(settings, a) == [None]
    for i in IDS:
        assert _active(settings, tenant.id, i) == (1 if i in IDS[:2] else 0)  # b's copies stay
    assert a_blobs & _blobs(settings) <= _referenced(settings)  # gone, but for files another bundle also holds
    assert a_blobs - _referenced(settings)
    assert _problem(client.delete(f"/v1/datasets/{a}", headers=tenant.headers("operator")), 410)["type"] == \
        "/problems/dataset-deleted"
    located = _locate(env, "p3/ep0").json()
    assert located["raw_data_remains"] is False and located["datasets"][0]["status"] == "deleted"
    chain_all(settings)
    with session_scope(settings) as s:
        types = s.execute(select(AuditEvent.event_type).where(AuditEvent.tenant_id == tenant.id)).scalars().all()
        assert "dataset.deleted" in types and "dataset.purged" in types
        assert verify_chain(s).ok


def test_lookup_with_a_model_and_tenant_isolation(env) -> None:  # type: ignore[no-untyped-def]
    settings, tenant = env["settings"], env["tenant"]
    model_id, version_id = add_model(settings, tenant, "m", env["a"]["latest_version"]["id"], env["tmp"])
    got = _locate(env, "p1/ep0", scope="requester").json()
    models = {m["model_id"]: m for d in got["datasets"] for m in d["models"]}
    assert models[model_id]["currently_trained_on"] is True and models[model_id]["removed_in"] is None
    assert models[model_id]["trained_versions"] == [
        {"id": version_id, "version": 1, "purged": False, "status": "ready"}]
    assert got["trained_weights_remain"] is True and got["raw_data_remains"] is True

    other = make_tenant(settings)
    client, _ = make_client(settings)
    r = client.get("/v1/trajectories/p1/ep0", headers=other.headers("auditor"))
    assert _problem(r, 404)["type"] == "/problems/not-found"
    key = got["datasets"][0]["id_key"]
    assert client.get(f"/v1/trajectories/{key}", params={"by": "id_key"},
                      headers=other.headers("auditor")).status_code == 404
    # another tenant's delete of this tenant's dataset is a 404 too, and changes nothing
    assert _problem(client.delete(f"/v1/datasets/{env['a']['id']}", headers=other.headers("operator")), 404)
    assert _active(settings, tenant.id, "p1/ep0") == 2
    assert _problem(_locate(env, "never-held"), 404)["type"] == "/problems/not-found"
    assert _locate(env, "p1/ep0", scope="requester").status_code == 200


def test_the_sweeper_finishes_a_purge_whose_blob_deletion_failed(env, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    settings, tenant = env["settings"], env["tenant"]
    store = ArtifactStore(settings.resolved_artifact_root)
    r = env["client"].post("/v1/deletion-requests", json={"trajectory_ids": ["only-b"], "reason": "r"},
                           headers=tenant.headers("requester"))
    job_id = r.json()["jobs"][0]["id"]
    v1 = set(_bundles(settings, env["b"]["id"])[0].values())

    def lost(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise ConnectionError("the store went away after the commit")

    monkeypatch.setattr(worker.runner, "drain_blob_deletions", lost)
    assert run_job(settings, job_id).action == "succeeded"  # committed; the deletion is left to the sweeper
    doomed = v1 - _referenced(settings)
    with session_scope(settings) as s:
        recorded = set(s.execute(select(BlobDeletion.digest).where(BlobDeletion.job_id == job_id)).scalars())
    assert doomed and recorded == doomed and doomed <= _blobs(settings)
    with session_scope(settings) as s:
        collect_garbage(s, store, min_age_s=3600)
        assert s.execute(select(func.count()).select_from(BlobDeletion).where(BlobDeletion.job_id == job_id)
                         ).scalar_one() == 0
    assert not doomed & _blobs(settings)


def test_the_embedded_default_sqlite(sqlite_settings, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The same routes and purge job on SQLite: a model-less request purged, a trajectory and a dataset deleted,
    the lookup after."""
    client, _ = make_client(sqlite_settings)
    tenant = make_tenant(sqlite_settings)
    env = {"client": client, "tenant": tenant}
    a = upload_npz(client, tenant, tmp_path, "a", IDS)
    b = upload_npz(client, tenant, tmp_path, "b", IDS[:2], seed=1)
    r = client.post("/v1/deletion-requests", json={"trajectory_ids": ["p1/ep0"], "reason": "r"},
                    headers=tenant.headers("requester"))
    assert r.status_code == 202, r.text
    for job in r.json()["jobs"]:
        assert run_job(sqlite_settings, job["id"]).action == "succeeded"
    assert _active(sqlite_settings, tenant.id, "p1/ep0") == 0
    r = client.delete(f"/v1/datasets/{a['id']}/trajectories/p2/ep0", headers=tenant.headers("operator"))
    assert r.status_code == 200 and r.json()["erased_count"] == 1, r.text
    assert _bundles(sqlite_settings, a["id"])[:-1] == [None, None]
    r = client.delete(f"/v1/datasets/{b['id']}", headers=tenant.headers("operator"))
    assert r.status_code == 200 and r.json()["dataset_deleted"] is True, r.text
    located = _locate(env, "p1/ep0").json()
    assert located["raw_data_remains"] is False and len(located["datasets"]) == 2
    assert located["deletion_requests"][0]["status"] == "succeeded"
    with session_scope(sqlite_settings) as s:
        assert s.execute(select(func.count()).select_from(BlobDeletion)).scalar_one() == 0
