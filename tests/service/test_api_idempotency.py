"""Idempotency-Key on job-creating POSTs: a replay returns the stored answer and creates nothing; the same key
with another body is 422; a key still in flight is 409 (and a stale claim is taken over); keys are per tenant."""

from __future__ import annotations

from datetime import timedelta

import pytest
from sqlalchemy import select
from test_api_support import add_model, make_client, make_tenant, module_database, upload_npz

from service.db import session_scope
from service.idempotency import STALE_CLAIM_S, fingerprint
from service.models import DeletionRequest, IdempotencyKey, Job, utcnow

BODY = {"trajectory_ids": ["p1", "p2"], "reason": "erasure"}


@pytest.fixture(scope="module")
def db(pg_template, tmp_path_factory):  # type: ignore[no-untyped-def]
    with module_database(pg_template, tmp_path_factory.mktemp("idem")) as settings:
        yield settings


@pytest.fixture
def env(db, tmp_path):  # type: ignore[no-untyped-def]
    client, recorder = make_client(db)
    tenant = make_tenant(db)
    ds = upload_npz(client, tenant, tmp_path, "ds", ["p1", "p2", "p3"])
    model_id, _ = add_model(db, tenant, "m", ds["latest_version"]["id"], tmp_path)
    return {"client": client, "recorder": recorder, "tenant": tenant, "settings": db, "ds": ds,
            "model_id": model_id}


def _post(env, body, key, tenant=None):  # type: ignore[no-untyped-def]
    tenant = tenant or env["tenant"]
    return env["client"].post("/v1/deletion-requests", json=body,
                              headers={**tenant.headers("requester"), "Idempotency-Key": key})


def _jobs(env) -> int:  # type: ignore[no-untyped-def]
    with session_scope(env["settings"]) as s:
        return len(s.execute(select(Job).where(Job.tenant_id == env["tenant"].id)).scalars().all())


def test_replay_returns_the_stored_answer_and_creates_nothing(env) -> None:  # type: ignore[no-untyped-def]
    first = _post(env, BODY, "key-1")
    assert first.status_code == 202 and "idempotent-replayed" not in first.headers
    again = _post(env, dict(reversed(list(BODY.items()))), "key-1")  # same body, other key order
    assert again.status_code == 202
    assert again.json() == first.json() and again.headers["location"] == first.headers["location"]
    assert again.headers["idempotent-replayed"] == "true"
    assert _jobs(env) == 1 and env["recorder"].sent == [first.json()["jobs"][0]["id"]]  # enqueued once
    with session_scope(env["settings"]) as s:
        assert len(s.execute(select(DeletionRequest).where(
            DeletionRequest.tenant_id == env["tenant"].id)).scalars().all()) == 1
    assert _post(env, BODY, '"key-1"').json() == first.json()  # the RFC 8941 sf-string form is the same key


def test_same_key_with_another_body_is_422(env) -> None:  # type: ignore[no-untyped-def]
    assert _post(env, BODY, "key-2").status_code == 202
    r = _post(env, {**BODY, "reason": "another reason"}, "key-2")
    assert r.status_code == 422 and r.json()["type"] == "/problems/idempotency-key-reused"
    assert "different request (another body)" in r.json()["detail"]
    r = env["client"].post(f"/v1/models/{env['model_id']}/train", headers={
        **env["tenant"].headers("operator"), "Idempotency-Key": "key-2"},
        json={"dataset_version_id": env["ds"]["latest_version"]["id"], "steps": 10})
    assert r.status_code == 422 and "another route" in r.json()["detail"]
    assert _jobs(env) == 1


def test_a_key_in_flight_is_409_and_a_stale_claim_is_taken_over(env) -> None:  # type: ignore[no-untyped-def]
    fp = fingerprint("POST /v1/deletion-requests", BODY)
    with session_scope(env["settings"]) as s:
        s.add(IdempotencyKey(tenant_id=env["tenant"].id, key="busy", route="POST /v1/deletion-requests",
                             fingerprint=fp, completed=False))
        s.add(IdempotencyKey(tenant_id=env["tenant"].id, key="stale", route="POST /v1/deletion-requests",
                             fingerprint=fp, completed=False,
                             created_at=utcnow() - timedelta(seconds=STALE_CLAIM_S + 5)))
    r = _post(env, BODY, "busy")
    assert r.status_code == 409 and r.json()["type"] == "/problems/idempotency-key-in-use"
    assert r.headers["retry-after"] == "1" and _jobs(env) == 0
    r = _post(env, BODY, "stale")  # its owner died: the request runs and completes the key
    assert r.status_code == 202 and _jobs(env) == 1
    assert _post(env, BODY, "stale").headers["idempotent-replayed"] == "true"


def test_domain_errors_are_stored_and_replayed(env) -> None:  # type: ignore[no-untyped-def]
    body = {"trajectory_ids": ["p1", "ghost"], "reason": "r"}
    first = _post(env, body, "key-err")
    assert first.status_code == 422 and first.json()["unknown_ids"] == ["ghost"]
    again = _post(env, body, "key-err")
    assert again.status_code == 422 and again.json() == first.json()
    assert again.headers["content-type"] == "application/problem+json"
    assert again.headers["idempotent-replayed"] == "true"


def test_validation_failures_store_nothing(env) -> None:  # type: ignore[no-untyped-def]
    assert _post(env, {"trajectory_ids": [], "reason": "r"}, "key-v").status_code == 422
    assert _post(env, BODY, "key-v").status_code == 202  # the key was never claimed


def test_keys_are_scoped_per_tenant(env) -> None:  # type: ignore[no-untyped-def]
    other = make_tenant(env["settings"])
    upload_npz(env["client"], other, env["settings"].data_dir, "ds", ["p1", "p2"])
    assert _post(env, BODY, "shared-key").status_code == 202
    r = _post(env, BODY, "shared-key", tenant=other)
    # the other tenant's own first use: no replay of tenant A's answer (their data holds no model: a purge job)
    assert r.status_code == 202 and "idempotent-replayed" not in r.headers
    assert [j["kind"] for j in r.json()["jobs"]] == ["purge"]


@pytest.mark.parametrize(("key", "reason"), [("k" * 256, "256 characters"), ("", "empty"), ("a b", "visible ASCII"),
                                            ("é", "visible ASCII")], ids=["too-long", "empty", "space", "non-ascii"])
def test_malformed_keys_are_400(env, key, reason) -> None:  # type: ignore[no-untyped-def]
    headers = {**env["tenant"].headers("requester"), "Idempotency-Key": key}
    r = env["client"].post("/v1/deletion-requests", json=BODY, headers={k: v.encode() for k, v in headers.items()})
    assert r.status_code == 400 and r.json()["type"] == "/problems/invalid-idempotency-key"
    assert reason in r.json()["detail"] and r.json()["errors"][0]["location"] == ["header", "Idempotency-Key"]
    assert _jobs(env) == 0


def test_training_jobs_take_idempotency_keys_too(env) -> None:  # type: ignore[no-untyped-def]
    url = f"/v1/models/{env['model_id']}/train"
    headers = {**env["tenant"].headers("operator"), "Idempotency-Key": "train-1"}
    body = {"dataset_version_id": env["ds"]["latest_version"]["id"], "steps": 50, "seed": 3}
    first = env["client"].post(url, headers=headers, json=body)
    again = env["client"].post(url, headers=headers, json=body)
    assert first.status_code == again.status_code == 202
    assert first.json()["id"] == again.json()["id"] and again.headers["location"] == first.headers["location"]
    assert _jobs(env) == 1 and env["recorder"].sent == [first.json()["id"]]
