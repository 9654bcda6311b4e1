"""POST /v1/deletion-requests: validation, unknown and already-deleted IDs, fan-out to every current model
version holding the IDs, the one-transaction write (request, trajectory rows, jobs, audit events) and
enqueue-after-commit; GET of the request's status and its certificate."""

from __future__ import annotations

import hashlib

import pytest
from sqlalchemy import select
from test_api_support import (
    Recorder,
    add_model,
    make_client,
    make_tenant,
    mark_deleted,
    module_database,
    upload_npz,
    write_checkpoint,
)

from service import lineage
from service.audit_chainer import chain_all
from service.audit_log import append_event
from service.db import session_scope
from service.models import (
    AuditEvent,
    AuditOutbox,
    Certificate,
    DatasetVersion,
    DeletionRequest,
    DeletionRequestTrajectory,
    Job,
    Model,
    ModelVersion,
    Trajectory,
)
from service.problems import PROBLEM_JSON
from service.storage import ArtifactStore

IDS = ["u1/ep0", "u1/ep1", "u2/ep0", "u3/ep0", "u4/ep0", "u5/ep0"]


@pytest.fixture(scope="module")
def db(pg_template, tmp_path_factory):  # type: ignore[no-untyped-def]
    """One database for the module; every test works in a tenant of its own."""
    with module_database(pg_template, tmp_path_factory.mktemp("deletion")) as settings:
        yield settings


@pytest.fixture
def env(db, tmp_path):  # type: ignore[no-untyped-def]
    """A fresh tenant with one dataset (6 trajectories, tasks 0/1/2) and one model trained on it."""
    client, recorder = make_client(db)
    tenant = make_tenant(db)
    ds = upload_npz(client, tenant, tmp_path, "ds", IDS, tasks=[0, 0, 1, 1, 2, 2])
    model_id, version_id = add_model(db, tenant, "m1", ds["latest_version"]["id"], tmp_path)
    return {"client": client, "recorder": recorder, "tenant": tenant, "settings": db, "ds": ds,
            "model_id": model_id, "version_id": version_id, "tmp": tmp_path}


@pytest.fixture
def bare(db):  # type: ignore[no-untyped-def]
    """A fresh tenant without data: enough for requests refused before any lookup."""
    client, recorder = make_client(db)
    return {"client": client, "recorder": recorder, "tenant": make_tenant(db), "settings": db}


def _post(env, body, headers=None):  # type: ignore[no-untyped-def]
    return env["client"].post("/v1/deletion-requests", json=body,
                              headers={**env["tenant"].headers("requester"), **(headers or {})})


def _problem(r, status: int) -> dict:  # type: ignore[no-untyped-def]
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == PROBLEM_JSON
    return r.json()


def _count(env, model) -> int:  # type: ignore[no-untyped-def]
    with session_scope(env["settings"]) as s:
        return len(s.execute(select(model).where(model.tenant_id == env["tenant"].id)).scalars().all())


def test_accepted_request_writes_everything_and_enqueues_after_commit(env) -> None:  # type: ignore[no-untyped-def]
    settings, recorder = env["settings"], env["recorder"]
    r = _post(env, {"trajectory_ids": ["u1/ep0", "u2/ep0", "u1/ep0"], "reason": "GDPR art. 17, ticket 42"})
    assert r.status_code == 202, r.text
    body = r.json()
    assert len(body["jobs"]) == 1
    job = body["jobs"][0]
    assert r.headers["location"] == f"/v1/jobs/{job['id']}"
    assert body["status"] == "accepted" and body["num_trajectories"] == 2  # duplicates collapse
    assert job["model_id"] == env["model_id"] and job["base_version_id"] == env["version_id"]
    assert job["dataset_version_id"] == env["ds"]["latest_version"]["id"] and job["status"] == "pending"
    assert body["links"]["self"] == f"/v1/deletion-requests/{body['request_id']}"
    assert body["trajectories_not_held"] == [] and body["trajectories_not_held_count"] == 0
    assert recorder.sent == [job["id"]]
    with session_scope(settings) as s:
        request = s.get(DeletionRequest, body["request_id"])
        assert request.reason == "GDPR art. 17, ticket 42" and request.method == "rff"
        named = s.execute(select(Trajectory.external_id).join(
            DeletionRequestTrajectory, DeletionRequestTrajectory.trajectory_id == Trajectory.id).where(
            DeletionRequestTrajectory.request_id == request.id)).scalars().all()
        assert sorted(named) == ["u1/ep0", "u2/ep0"]
        row = s.get(Job, job["id"])
        assert (row.kind, row.method, row.config, row.enqueued_at is not None) == ("unlearn", "rff", {}, True)
        # The request committed its events to the outbox; the chainer (not running here: no lifespan) chains them.
        queued = s.execute(select(AuditOutbox.event_type).where(AuditOutbox.request_id == request.id)
                           .order_by(AuditOutbox.position)).scalars().all()
        assert queued == ["deletion_request.received", "job.created"]
    assert chain_all(settings) >= 2
    with session_scope(settings) as s:
        assert s.execute(select(AuditOutbox).where(AuditOutbox.request_id == request.id)).first() is None
        received = s.execute(select(AuditEvent).where(AuditEvent.event_type == "deletion_request.received",
                                                      AuditEvent.request_id == request.id)).scalar_one()
        keys = s.execute(select(Trajectory.id_key).where(Trajectory.external_id.in_(["u1/ep0", "u2/ep0"]),
                                                         Trajectory.tenant_id == env["tenant"].id)).scalars().all()
        assert received.request_id == request.id and received.trajectory_keys == sorted(keys)
        assert received.payload["job_ids"] == [job["id"]]
        assert received.payload["reason_sha256"] == hashlib.sha256(b"GDPR art. 17, ticket 42").hexdigest()
        text = str(received.payload) + str(received.trajectory_keys)
        assert "u1/ep0" not in text and "ticket 42" not in text  # no raw IDs or free text in the log
        created = s.execute(select(AuditEvent).where(AuditEvent.event_type == "job.created",
                                                     AuditEvent.request_id == request.id)).scalar_one()
        assert (created.job_id, created.model_id, created.model_version_id) == (job["id"], env["model_id"],
                                                                                 env["version_id"])


def test_request_status_and_job_summary(env) -> None:  # type: ignore[no-untyped-def]
    body = _post(env, {"trajectory_ids": ["u3/ep0"], "reason": "r"}).json()
    h = env["tenant"].headers("requester")
    got = env["client"].get(f"/v1/deletion-requests/{body['request_id']}", headers=h).json()
    assert got["status"] == "pending" and got["job_counts"] == {"pending": 1} and got["num_trajectories"] == 1
    with session_scope(env["settings"]) as s:
        s.get(Job, body["jobs"][0]["id"]).status = "running"
    got = env["client"].get(f"/v1/deletion-requests/{body['request_id']}", headers=h).json()
    assert got["status"] == "running" and got["jobs"][0]["status"] == "running"
    listed = env["client"].get("/v1/deletion-requests", headers=h).json()["items"]
    assert [i["id"] for i in listed] == [body["request_id"]]


def test_forget_me_everywhere_fans_out_to_every_model(env) -> None:  # type: ignore[no-untyped-def]
    dv = env["ds"]["latest_version"]["id"]
    m2, v2 = add_model(env["settings"], env["tenant"], "m2", dv, env["tmp"], seed=1)
    other = upload_npz(env["client"], env["tenant"], env["tmp"], "other", ["z1", "z2"])
    add_model(env["settings"], env["tenant"], "m3", other["latest_version"]["id"], env["tmp"], seed=2)
    r = _post(env, {"trajectory_ids": ["u4/ep0"], "reason": "forget me", "method": "finetune",
                    "method_config": {"steps": 10}})
    assert r.status_code == 202, r.text
    jobs = r.json()["jobs"]
    assert sorted((j["model_id"], j["base_version_id"]) for j in jobs) == sorted(
        [(env["model_id"], env["version_id"]), (m2, v2)])  # m3's data does not hold u4/ep0
    assert r.headers["location"] == f"/v1/jobs/{jobs[0]['id']}"
    assert env["recorder"].sent == [j["id"] for j in jobs]
    with session_scope(env["settings"]) as s:
        rows = s.execute(select(Job).where(Job.tenant_id == env["tenant"].id)).scalars().all()
        assert {j.deletion_request_id for j in rows} == {r.json()["request_id"]}
        assert {(j.method, str(j.config)) for j in rows} == {("finetune", "{'steps': 10}")}


def test_only_the_newest_version_of_a_model_is_targeted(env) -> None:  # type: ignore[no-untyped-def]


    settings = env["settings"]
    with session_scope(settings) as s:
        model = s.get(Model, env["model_id"])
        parent = s.get(ModelVersion, env["version_id"])
        newer = lineage.register_model_version(
            s, ArtifactStore(settings.resolved_artifact_root), settings, tenant_id=env["tenant"].id, model=model,
            checkpoint_dir=write_checkpoint(env["tmp"] / "v2", seed=5), parent=parent,
            dataset_version=s.get(DatasetVersion, env["ds"]["latest_version"]["id"]), method="train", config={},
            holdout_ids=(), job_id=None, actor="test").id
    jobs = _post(env, {"trajectory_ids": ["u1/ep1"], "reason": "r"}).json()["jobs"]
    assert [j["base_version_id"] for j in jobs] == [newer]


def test_model_id_targets_one_model_and_must_hold_every_id(env) -> None:  # type: ignore[no-untyped-def]
    m2, v2 = add_model(env["settings"], env["tenant"], "m2", env["ds"]["latest_version"]["id"], env["tmp"], seed=1)
    r = _post(env, {"trajectory_ids": ["u1/ep0"], "reason": "r", "model_id": m2})
    assert r.status_code == 202 and [j["base_version_id"] for j in r.json()["jobs"]] == [v2]

    other = upload_npz(env["client"], env["tenant"], env["tmp"], "other", ["z1", "z2"])
    body = _problem(_post(env, {"trajectory_ids": ["u1/ep1", "z1"], "reason": "r", "model_id": m2}), 422)
    assert body["type"] == "/problems/no-model-holds-trajectories"
    assert body["not_held_ids"] == ["z1"] and body["not_held_count"] == 1 and "'m2'" in body["detail"]
    assert other["id"]  # z1 exists (not unknown): it is just not in m2's data

    body = _problem(_post(env, {"trajectory_ids": ["u1/ep1"], "reason": "r", "model_id": "no-such-model"}), 422)
    assert body["errors"][0]["location"] == ["body", "model_id"] and "no model" in body["errors"][0]["message"]


def test_ids_no_model_holds_get_a_purge_job(env) -> None:  # type: ignore[no-untyped-def]
    orphan = upload_npz(env["client"], env["tenant"], env["tmp"], "orphan", ["o1", "o2"])
    r = _post(env, {"trajectory_ids": ["o1"], "reason": "r"})
    assert r.status_code == 202, r.text
    [job] = r.json()["jobs"]
    assert (job["kind"], job["model_id"], job["dataset_version_id"]) == ("purge", None,
                                                                       orphan["latest_version"]["id"])
    assert r.json()["trajectories_not_held"] == ["o1"] and env["recorder"].sent == [job["id"]]
    with session_scope(env["settings"]) as s:
        created = s.execute(select(AuditOutbox.payload).where(AuditOutbox.job_id == job["id"])).scalar_one()
        assert created == {"kind": "purge", "method": "purge", "dataset_version_id": job["dataset_version_id"]}


def test_ids_no_model_holds_are_reported_in_the_answer(env) -> None:  # type: ignore[no-untyped-def]
    upload_npz(env["client"], env["tenant"], env["tmp"], "orphan", ["o1"])
    r = _post(env, {"trajectory_ids": ["u1/ep0", "o1"], "reason": "r"})
    assert r.status_code == 202
    assert r.json()["trajectories_not_held"] == ["o1"] and r.json()["trajectories_not_held_count"] == 1


def test_unknown_ids_are_named_capped_and_counted(env) -> None:  # type: ignore[no-untyped-def]
    body = _problem(_post(env, {"trajectory_ids": ["u1/ep0", "ghost-1", "ghost-2"], "reason": "r"}), 422)
    assert body["type"] == "/problems/unknown-trajectories"
    assert body["unknown_ids"] == ["ghost-1", "ghost-2"] and body["unknown_count"] == 2
    assert body["detail"] == "2 of 3 trajectory IDs are not in any of the tenant's datasets: 'ghost-1', 'ghost-2'."
    many = [f"g{i}" for i in range(150)]
    body = _problem(_post(env, {"trajectory_ids": many, "reason": "r"}), 422)
    assert body["unknown_count"] == 150 and body["unknown_ids"] == many[:100] and "and 140 more" in body["detail"]
    # restricted to a dataset, IDs of another dataset are unknown there
    other = upload_npz(env["client"], env["tenant"], env["tmp"], "other", ["z1"])
    body = _problem(_post(env, {"trajectory_ids": ["u1/ep0"], "reason": "r", "dataset_id": other["id"]}), 422)
    assert body["unknown_ids"] == ["u1/ep0"] and "not in the dataset" in body["detail"]
    assert _count(env, DeletionRequest) == 0


def test_already_deleted_ids_are_409_naming_the_request(env) -> None:  # type: ignore[no-untyped-def]
    earlier, version = mark_deleted(env["settings"], env["ds"]["id"], ["u2/ep0"], env["tenant"].id)
    body = _problem(_post(env, {"trajectory_ids": ["u1/ep0", "u2/ep0"], "reason": "r"}), 409)
    assert body["type"] == "/problems/already-deleted" and body["all_deleted"] is False
    assert body["deleted_count"] == 1
    entry = body["deleted"][0]
    assert (entry["trajectory_id"], entry["deleted_by_request_id"], entry["deleted_in_version"]) == (
        "u2/ep0", earlier, version)
    assert body["detail"].startswith(f"1 of 2 named trajectories were already deleted: 'u2/ep0' (by request {earlier}"
                                     f" in dataset version {version})")
    body = _problem(_post(env, {"trajectory_ids": ["u2/ep0"], "reason": "r"}), 409)
    assert body["all_deleted"] is True and body["detail"].startswith("All 1 named trajectories were already deleted")
    assert _count(env, DeletionRequest) == 1  # only the one mark_deleted made


def test_selector_names_behaviour_instead_of_ids(env) -> None:  # type: ignore[no-untyped-def]
    r = _post(env, {"selector": {"task": 1}, "reason": "drop task 1"})
    assert r.status_code == 202, r.text
    assert r.json()["num_trajectories"] == 2
    with session_scope(env["settings"]) as s:
        request = s.get(DeletionRequest, r.json()["request_id"])
        assert request.selector == {"task": 1}
        named = s.execute(select(Trajectory.external_id).join(
            DeletionRequestTrajectory, DeletionRequestTrajectory.trajectory_id == Trajectory.id).where(
            DeletionRequestTrajectory.request_id == request.id)).scalars().all()
    assert sorted(named) == ["u2/ep0", "u3/ep0"]
    body = _problem(_post(env, {"selector": {"task": [7, 8]}, "reason": "r"}), 422)
    assert "matches no trajectory" in body["detail"]
    mark_deleted(env["settings"], env["ds"]["id"], ["u4/ep0", "u5/ep0"], env["tenant"].id)
    body = _problem(_post(env, {"selector": {"task": 2}, "reason": "r"}), 409)
    assert body["all_deleted"] is True


@pytest.mark.parametrize(("body", "field", "fragment"), [
    ({"trajectory_ids": [], "reason": "r"}, "trajectory_ids", "at least 1"),
    ({"trajectory_ids": ["a"], "reason": ""}, "reason", "at least 1"),
    ({"trajectory_ids": ["a"], "reason": "   "}, "reason", "blank"),
    ({"trajectory_ids": ["a"], "reason": "r" * 2001}, "reason", "at most 2000"),
    ({"trajectory_ids": ["a"], "reason": "r", "priority": "high"}, "priority", "Extra inputs"),
    ({"trajectory_ids": ["a"], "reason": "r", "method": "magic"}, "method", "'rff'"),
    ({"reason": "r"}, "body", "give exactly one of trajectory_ids and selector"),
    ({"trajectory_ids": ["a"], "selector": {"task": 1}, "reason": "r"}, "body", "exactly one"),
    ({"selector": {"source": "x"}, "reason": "r"}, "selector.source", "Extra inputs"),
    ({"trajectory_ids": ["a", ""], "reason": "r"}, "trajectory_ids.1", "at least 1"),
    ({"trajectory_ids": ["a"], "reason": "r", "method_config": {"x": "y" * 17000}}, "method_config", "bytes"),
    ({"trajectory_ids": ["a"], "reason": "r", "method_config": {"a": {"b": {"c": {"d": {"e": {"f": {}}}}}}}},
     "method_config", "deeper"),
    ({"trajectory_ids": "a", "reason": "r"}, "trajectory_ids", "valid array"),
], ids=["empty-ids", "empty-reason", "blank-reason", "long-reason", "extra-field", "bad-method", "neither",
        "both", "selector-extra", "empty-id", "big-config", "deep-config", "ids-not-a-list"])
def test_validation_errors_name_the_field(bare, body, field, fragment) -> None:  # type: ignore[no-untyped-def]
    env = bare
    problem = _problem(_post(env, body), 422)
    assert problem["type"] == "/problems/validation-error"
    assert any(e["field"] == field and fragment in e["message"] for e in problem["errors"]), problem
    assert problem["detail"].startswith("1 field is invalid") or problem["detail"].startswith("2 fields")
    assert _count(env, DeletionRequest) == 0


def test_too_many_ids_and_too_large_bodies(bare) -> None:  # type: ignore[no-untyped-def]
    env = bare
    settings = env["settings"].model_copy(update={"max_trajectory_ids": 3, "max_request_bytes": 2048})
    client, _ = make_client(settings)
    h = env["tenant"].headers("requester")
    r = client.post("/v1/deletion-requests", headers=h, json={"trajectory_ids": ["a", "b", "c", "d"], "reason": "r"})
    body = _problem(r, 422)
    assert body["max_trajectory_ids"] == 3 and body["count"] == 4
    assert body["errors"][0]["location"] == ["body", "trajectory_ids"]
    big = {"trajectory_ids": ["x" * 400] * 3, "reason": "r" * 1000}
    body = _problem(client.post("/v1/deletion-requests", headers=h, json=big), 413)
    assert body["limit_bytes"] == 2048 and body["type"] == "/problems/content-too-large"

    def chunks():  # type: ignore[no-untyped-def]
        # no Content-Length: the limit is enforced while the body streams in
        yield b'{"trajectory_ids": ["a"], "reason": "'
        for _ in range(10):
            yield b"r" * 500
        yield b'"}'

    r = client.post("/v1/deletion-requests", headers={**h, "Content-Type": "application/json"}, content=chunks())
    assert "content-length" not in {k.lower() for k in r.request.headers}
    body = _problem(r, 413)
    assert "2048 bytes" in body["detail"]
    assert _count(env, DeletionRequest) == 0


def test_malformed_json_is_400(bare) -> None:  # type: ignore[no-untyped-def]
    r = bare["client"].post("/v1/deletion-requests", content=b'{"trajectory_ids": [', headers={
        **bare["tenant"].headers("requester"), "Content-Type": "application/json"})
    body = _problem(r, 400)
    assert body["type"] == "/problems/malformed-json" and "not valid JSON" in body["detail"]


def test_the_caller_is_checked_before_the_body_is_read(bare) -> None:  # type: ignore[no-untyped-def]
    malformed = {"content": b'{"trajectory_ids": [', "headers": {"Content-Type": "application/json"}}
    anonymous = _problem(bare["client"].post("/v1/deletion-requests", **malformed), 401)
    assert anonymous["type"] == "/problems/unauthenticated"
    auditor = {**malformed["headers"], **bare["tenant"].headers("auditor")}
    r = bare["client"].post("/v1/deletion-requests", content=malformed["content"], headers=auditor)
    assert _problem(r, 403)["required_scopes"] == ["admin", "requester"]


def test_enqueue_failure_still_accepts_and_leaves_the_job_for_the_sweeper(db, tmp_path) -> None:  # type: ignore[no-untyped-def]
    client, recorder = make_client(db, Recorder(fail=True))
    tenant = make_tenant(db)
    ds = upload_npz(client, tenant, tmp_path, "ds", ["a", "b"])
    add_model(db, tenant, "m", ds["latest_version"]["id"], tmp_path)
    r = client.post("/v1/deletion-requests", headers=tenant.headers("requester"),
                    json={"trajectory_ids": ["a"], "reason": "r"})
    assert r.status_code == 202
    with session_scope(db) as s:
        job = s.get(Job, r.json()["jobs"][0]["id"])
        # committed and pending, stamped at commit: the sweeper re-sends it once enqueue_grace_s has passed, as
        # for any lost message (tests/worker/test_worker_sweeper.py)
        assert job.status == "pending" and job.enqueued_at is not None and job.started_at is None
    assert recorder.sent == []  # waits for the send, which comes after the answer
    assert 'rff_job_enqueue_failures_total{kind="unlearn"} 1.0' in client.get("/metrics").text


def test_certificate_is_404_until_issued_then_served(env) -> None:  # type: ignore[no-untyped-def]
    body = _post(env, {"trajectory_ids": ["u1/ep0"], "reason": "r"}).json()
    client, tenant = env["client"], env["tenant"]
    url = f"/v1/deletion-requests/{body['request_id']}/certificate"
    assert client.get(url, headers=tenant.headers("requester")).status_code == 403  # auditor scope
    problem = _problem(client.get(url, headers=tenant.headers("auditor")), 404)
    job_id = body["jobs"][0]["id"]
    assert problem["type"] == "/problems/certificate-not-issued"
    assert f"job {job_id} is pending" in problem["detail"] and problem["job_statuses"] == {job_id: "pending"}
    with session_scope(env["settings"]) as s:
        job = s.get(Job, job_id)
        job.status, job.phase, job.progress = "running", "unlearning", 0.4
    assert "is running (phase 'unlearning', 40%)" in client.get(url, headers=tenant.headers("auditor")).json()[
        "detail"]

    with session_scope(env["settings"]) as s:
        s.get(Job, job_id).status = "succeeded"
        event = append_event(s, tenant_id=tenant.id, event_type="certificate.issued", actor=f"job:{job_id}",
                             request_id=body["request_id"], job_id=job_id)
        s.add(Certificate(tenant_id=tenant.id, deletion_request_id=body["request_id"], job_id=job_id,
                          body={"erased": 1}, body_sha256="c" * 64, audit_seq=event.seq, audit_hash=event.hash))
        seq, digest = event.seq, event.hash
    r = client.get(url, headers=tenant.headers("auditor"))
    assert r.status_code == 200, r.text
    cert = r.json()
    assert cert["complete"] is True and cert["pending_jobs"] == []
    assert (cert["certificates"][0]["audit_seq"], cert["certificates"][0]["audit_hash"]) == (seq, digest)
    assert cert["chain_head"] == {"seq": seq, "hash": digest}
    job = client.get(f"/v1/jobs/{job_id}", headers=tenant.headers("requester")).json()
    assert job["links"]["certificate"] == url and "retry-after" not in {k.lower() for k in job}


def test_an_id_in_two_datasets_is_covered_where_the_model_holds_it(env) -> None:  # type: ignore[no-untyped-def]
    upload_npz(env["client"], env["tenant"], env["tmp"], "copy", ["u1/ep0", "c2"])  # no model trained on it
    r = _post(env, {"trajectory_ids": ["u1/ep0"], "reason": "r", "model_id": env["model_id"]})
    assert r.status_code == 202, r.text
    assert r.json()["num_trajectories"] == 1 and r.json()["trajectories_not_held"] == []
    with session_scope(env["settings"]) as s:
        rows = s.execute(select(Trajectory.dataset_id).join(
            DeletionRequestTrajectory, DeletionRequestTrajectory.trajectory_id == Trajectory.id).where(
            DeletionRequestTrajectory.request_id == r.json()["request_id"])).scalars().all()
    assert rows == [env["ds"]["id"]]  # only the model's copy
    r = _post(env, {"trajectory_ids": ["u1/ep0"], "reason": "r"})  # everywhere: both copies, one not held
    assert r.status_code == 202 and r.json()["num_trajectories"] == 2
    assert r.json()["trajectories_not_held"] == ["u1/ep0"] and r.json()["trajectories_not_held_count"] == 1
    assert sorted(j["kind"] for j in r.json()["jobs"]) == ["purge", "unlearn"]  # the copy is purged directly
