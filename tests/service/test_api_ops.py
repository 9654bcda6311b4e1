"""Operations and cross-cutting behaviour: health and readiness, Prometheus metrics, problem+json for every error
class (unknown route, wrong method, validation, unhandled 500, database down), the OpenAPI document, the real
Celery producer (messages land in Redis and in the serverless SQLite broker), the embedded default end to end,
and an API process that never imports torch."""

from __future__ import annotations

import base64
import json
import os
import socket
import sqlite3
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import kombu.exceptions
import pytest
import redis
from test_api_support import ROOT, TestClient, add_model, make_client, make_tenant, npz_bytes, upload_npz

import service.queue
from service.api.app import UPLOAD_ROUTES, create_app
from service.api.limits import BodyLimitMiddleware
from service.db import session_scope
from service.models import Job
from service.problems import PROBLEM_JSON, PROBLEM_TYPES
from service.queue import (
    RUN_JOB_TASK,
    VISIBILITY_MARGIN_S,
    BrokerUnavailable,
    celery_config,
    enqueue_job,
    enqueue_jobs,
    producer,
    redis_message,
)

PROBLEM_MEMBERS = {"type", "title", "status", "detail", "instance"}


def _assert_problem(r, status: int) -> dict:  # type: ignore[no-untyped-def]
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == PROBLEM_JSON
    body = r.json()
    assert set(body) >= PROBLEM_MEMBERS and body["status"] == status
    return body


def test_healthz_and_readyz(pg_settings) -> None:  # type: ignore[no-untyped-def]
    client, _ = make_client(pg_settings)
    assert client.get("/healthz").json() == {"status": "ok", "checks": {}}
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json() == {"status": "ready", "checks": {"database": "ok", "broker": "ok"}}


def test_readyz_fails_when_the_database_is_unreachable(pg_settings) -> None:  # type: ignore[no-untyped-def]
    settings = pg_settings.model_copy(update={"database_url": "postgresql+psycopg://postgres@127.0.0.1:1/none"})
    client, _ = make_client(settings)
    assert client.get("/healthz").status_code == 200  # alive, just not ready
    body = _assert_problem(client.get("/readyz"), 503)
    assert body["checks"] == {"broker": "ok", "database": "down"}  # anonymous: up or down, no address
    assert body["detail"] == "Not ready: database unreachable."
    assert "127.0.0.1" not in json.dumps(body)
    # a key cannot be checked while the database is down: the same anonymous answer, not an error
    body = _assert_problem(client.get("/readyz", headers={"X-API-Key": "rff_0123456789ab_" + "x" * 30}), 503)
    assert body["checks"] == {"broker": "ok", "database": "down"}
    # a request needing the database is a 503 problem too, not a 500
    body = _assert_problem(client.get("/v1/jobs", headers={"X-API-Key": "rff_0123456789ab_" + "x" * 30}), 503)
    assert body["type"] == "/problems/service-unavailable"


def test_readyz_fails_when_the_broker_is_unreachable(pg_settings) -> None:  # type: ignore[no-untyped-def]
    client, _ = make_client(pg_settings.model_copy(update={"broker_url": "redis://rff:hunter2@127.0.0.1:1/0"}))
    tenant = make_tenant(pg_settings)
    for headers in ({}, tenant.headers("requester"), tenant.headers("auditor"), {"X-API-Key": "rff_bad"}):
        body = _assert_problem(client.get("/readyz", headers=headers), 503)
        assert body["checks"] == {"database": "ok", "broker": "down"} and "broker" in body["detail"]
        assert "127.0.0.1" not in json.dumps(body) and "hunter2" not in json.dumps(body)  # no address to anyone
    for scope in ("operator", "admin"):  # why it failed, without the URL's credentials
        body = _assert_problem(client.get("/readyz", headers=tenant.headers(scope)), 503)
        assert body["checks"]["database"] == "ok" and body["checks"]["broker"].startswith("error: ")
        assert "hunter2" not in json.dumps(body)


def test_every_error_class_is_problem_json(pg_settings) -> None:  # type: ignore[no-untyped-def]
    client, _ = make_client(pg_settings)
    tenant = make_tenant(pg_settings)
    body = _assert_problem(client.get("/v1/no-such-thing"), 404)
    assert body["detail"] == "No route matches GET /v1/no-such-thing." and body["type"] == "about:blank"
    body = _assert_problem(client.patch("/v1/jobs", headers=tenant.headers()), 405)
    assert "PATCH is not allowed on /v1/jobs" in body["detail"]
    _assert_problem(client.get("/v1/jobs/x"), 401)
    _assert_problem(client.get("/v1/jobs/x", headers=tenant.headers()), 404)
    body = _assert_problem(client.post("/v1/models", headers=tenant.headers(), json={"nam": "x"}), 422)
    assert {e["field"] for e in body["errors"]} == {"name", "nam"}
    assert {e["pointer"] for e in body["errors"]} == {"#/name", "#/nam"}

    app = create_app(pg_settings, enqueue=lambda s, j: None)

    @app.get("/boom")
    def boom() -> None:
        raise RuntimeError("kaboom")

    body = _assert_problem(TestClient(app, raise_server_exceptions=False).get("/boom"), 500)
    assert body["type"] == "/problems/internal-error" and "RuntimeError" in body["detail"]
    assert body["request_id"] in body["detail"] and "kaboom" not in body["detail"]  # no internals leak


def test_problem_types_are_documented(pg_settings) -> None:  # type: ignore[no-untyped-def]
    client, _ = make_client(pg_settings)
    r = client.get("/problems/unknown-trajectories")
    assert r.status_code == 200 and r.json()["title"] == PROBLEM_TYPES["unknown-trajectories"][0]
    assert _assert_problem(client.get("/problems/nope"), 404)["detail"].startswith("No problem type 'nope'")


def test_openapi_declares_problem_json_and_stable_operation_ids(pg_settings) -> None:  # type: ignore[no-untyped-def]
    client, _ = make_client(pg_settings)
    doc = client.get("/openapi.json").json()
    ops = [(path, method, op) for path, methods in doc["paths"].items() for method, op in methods.items()]
    ids = [op["operationId"] for _, _, op in ops]
    assert len(ids) == len(set(ids)) and "createDeletionRequest" in ids and "getJob" in ids
    for path, method, op in ops:
        for code, response in op["responses"].items():
            if int(code) >= 400:
                assert list(response["content"]) == [PROBLEM_JSON], (path, method, code)
                assert response["content"][PROBLEM_JSON]["schema"] == {"$ref": "#/components/schemas/ProblemDetails"}
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    create = doc["paths"]["/v1/deletion-requests"]["post"]
    assert set(create["responses"]) >= {"202", "401", "403", "409", "413", "422"}
    assert "Location" in create["responses"]["202"]["headers"]
    assert {"BearerKey", "ApiKeyHeader"} <= set(doc["components"]["securitySchemes"])
    either = [{"BearerKey": []}, {"ApiKeyHeader": []}]
    for path, method, op in ops:  # every /v1 route authenticates; the operational endpoints do not
        assert (op.get("security") == either) == path.startswith("/v1/"), (path, method)


def test_metrics_count_requests_by_route_template_and_jobs_by_status(pg_settings, tmp_path) -> None:  # type: ignore[no-untyped-def]
    client, recorder = make_client(pg_settings)
    tenant = make_tenant(pg_settings)
    ds = upload_npz(client, tenant, tmp_path, "ds", ["m1", "m2"])
    add_model(pg_settings, tenant, "m", ds["latest_version"]["id"], tmp_path)
    client.post("/v1/deletion-requests", headers=tenant.headers("requester"),
                json={"trajectory_ids": ["m1", "m2"], "reason": "r"})
    assert len(recorder.sent) == 1  # the job is sent after the answer: wait for it
    client.get("/v1/jobs/123", headers=tenant.headers())
    client.get("/v1/jobs/456", headers=tenant.headers())
    client.get("/not/a/route")
    text_ = client.get("/metrics").text
    assert 'rff_http_requests_total{method="GET",route="/v1/jobs/{job_id}",status="404"} 2.0' in text_
    assert 'rff_http_requests_total{method="POST",route="/v1/deletion-requests",status="202"} 1.0' in text_
    assert 'rff_http_requests_total{method="GET",route="<unmatched>",status="404"} 1.0' in text_
    assert "rff_deletion_requests_received_total 1.0" in text_
    assert "rff_deletion_request_trajectories_total 2.0" in text_
    assert 'rff_jobs{kind="unlearn",status="pending"} 1.0' in text_
    assert 'rff_jobs_enqueued_total{kind="unlearn"} 1.0' in text_
    assert 'rff_http_request_duration_seconds_count{method="POST",route="/v1/datasets"} 1.0' in text_
    assert "rff_database_up 1.0" in text_


def test_celery_config_sets_the_visibility_timeout_everywhere(pg_settings, sqlite_settings) -> None:  # type: ignore[no-untyped-def]
    config = celery_config(pg_settings)
    expected = pg_settings.job_time_limit_s + VISIBILITY_MARGIN_S
    assert config["broker_transport_options"] == {"visibility_timeout": expected}
    assert config["result_backend_transport_options"] == {"visibility_timeout": expected}
    assert config["visibility_timeout"] == expected > pg_settings.job_time_limit_s
    assert config["task_acks_late"] is True and config["worker_prefetch_multiplier"] == 1
    assert config["task_routes"][RUN_JOB_TASK] == {"queue": pg_settings.long_queue}
    from kombu.transport.sqlalchemy import Transport

    embedded = celery_config(sqlite_settings.model_copy(update={"broker_poll_interval_s": 0.05}))
    assert embedded["broker_transport_options"] == {}  # the SQLAlchemy transport would pass them to create_engine
    assert Transport.polling_interval == 0.05


def _redis_messages(url: str, queue: str) -> list[dict]:
    client = redis.Redis.from_url(url)
    try:
        return [json.loads(raw) for raw in client.lrange(queue, 0, -1)]
    finally:
        client.close()


def _own_queue(settings):  # type: ignore[no-untyped-def]
    # A queue name of this test's own: other test sessions on this machine share the Redis server (and may run
    # a worker consuming the default queue).
    return settings.model_copy(update={"long_queue": f"rff.long.test-{uuid.uuid4().hex[:8]}"})


def test_enqueue_job_lands_in_the_redis_queue(pg_settings, redis_url) -> None:  # type: ignore[no-untyped-def]
    settings = _own_queue(pg_settings)
    enqueue_job(settings, "job-123")
    messages = _redis_messages(redis_url, settings.long_queue)
    assert len(messages) == 1
    assert messages[0]["headers"]["task"] == RUN_JOB_TASK
    args, kwargs, _ = json.loads(base64.b64decode(messages[0]["body"]))
    assert (args, kwargs) == (["job-123"], {})


def test_enqueue_jobs_sends_a_batch_in_order_each_message_complete(pg_settings, redis_url) -> None:  # type: ignore[no-untyped-def]
    settings = _own_queue(pg_settings)
    ids = [f"job-{i}" for i in range(5)]
    assert enqueue_jobs(settings, ids) == {}
    messages = _redis_messages(redis_url, settings.long_queue)
    # LPUSH, consumed from the right: the first job sent is the last element
    assert [json.loads(base64.b64decode(m["body"]))[0] for m in reversed(messages)] == [[i] for i in ids]
    assert all(m["headers"]["task"] == RUN_JOB_TASK for m in messages)
    assert len({m["headers"]["id"] for m in messages}) == 5  # one task ID per message
    assert len({m["properties"]["delivery_tag"] for m in messages}) == 5


def test_the_redis_message_is_the_one_kombu_stores_for_the_same_publish(pg_settings, redis_url) -> None:  # type: ignore[no-untyped-def]
    settings = _own_queue(pg_settings)
    app = producer(settings)
    queue = app.amqp.queues[settings.long_queue]
    with app.producer_or_acquire() as prod:  # what enqueue_jobs falls back to: kombu's own publish
        service.queue._publish(app, prod, queue, "job-9", declare=True, retry=False)
    (by_kombu,) = _redis_messages(redis_url, settings.long_queue)
    ours = json.loads(redis_message(app, queue.name, "job-9"))

    def generated_ids_named(message: dict) -> dict:  # the task ID and the delivery tag are fresh per message
        text = json.dumps({k: v for k, v in message.items() if k != "body"})
        text = text.replace(message["headers"]["id"], "<task id>")
        return json.loads(text.replace(message["properties"]["delivery_tag"], "<delivery tag>"))

    assert generated_ids_named(ours) == generated_ids_named(by_kombu)
    assert json.loads(base64.b64decode(ours["body"])) == json.loads(base64.b64decode(by_kombu["body"]))
    assert ours["headers"]["id"] != by_kombu["headers"]["id"]


def test_enqueue_jobs_with_the_broker_down_fails_fast_then_retries_after_the_back_off(pg_settings, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    settings = pg_settings.model_copy(update={"broker_url": f"redis://127.0.0.1:{port}/0", "enqueue_backoff_s": 1.0})
    patient = []
    original = service.queue._publish

    def recording(app, prod, queue, job_id, *, declare, retry):  # type: ignore[no-untyped-def]
        if retry:
            patient.append(job_id)
        return original(app, prod, queue, job_id, declare=declare, retry=retry)

    monkeypatch.setattr(service.queue, "_publish", recording)
    failed = enqueue_jobs(settings, ["a", "b", "c"])
    assert sorted(failed) == ["a", "b", "c"]
    assert all(isinstance(e, kombu.exceptions.OperationalError) and f"127.0.0.1:{port}" in str(e)
               for e in failed.values())
    assert patient == ["a"]  # the batch failed, then one patient try, and the rest were not attempted

    # within the back-off: nothing is tried, every job is reported at once
    again = enqueue_jobs(settings, ["d", "e"])
    assert sorted(again) == ["d", "e"] and all(isinstance(e, BrokerUnavailable) for e in again.values())
    with pytest.raises(BrokerUnavailable, match="not tried"):
        enqueue_job(settings, "f")  # the single-job form raises what the batch reports
    assert patient == ["a"]

    time.sleep(1.1)  # after it, the broker is tried again
    with pytest.raises(kombu.exceptions.OperationalError, match="Connection refused"):
        enqueue_job(settings, "g")
    assert patient == ["a", "g"]


def test_default_app_enqueues_committed_jobs_to_redis(pg_settings, redis_url, tmp_path) -> None:  # type: ignore[no-untyped-def]
    pg_settings = _own_queue(pg_settings)
    client = TestClient(create_app(pg_settings), raise_server_exceptions=False)  # the real producer
    tenant = make_tenant(pg_settings)
    ds = upload_npz(client, tenant, tmp_path, "ds", ["r1", "r2"])
    add_model(pg_settings, tenant, "m1", ds["latest_version"]["id"], tmp_path)
    add_model(pg_settings, tenant, "m2", ds["latest_version"]["id"], tmp_path, seed=1)
    r = client.post("/v1/deletion-requests", headers=tenant.headers("requester"),
                    json={"trajectory_ids": ["r1"], "reason": "r"})
    assert r.status_code == 202
    job_ids = [j["id"] for j in r.json()["jobs"]]
    assert client.app.state.rff.intake.wait_idle(30)  # the batch's jobs are sent after its answers
    sent = [json.loads(base64.b64decode(m["body"]))[0] for m in _redis_messages(redis_url, pg_settings.long_queue)]
    assert sorted(sent) == sorted([[j] for j in job_ids])
    with session_scope(pg_settings) as s:
        assert all(s.get(Job, j).enqueued_at is not None for j in job_ids)


def test_embedded_default_end_to_end_on_sqlite(sqlite_settings, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """SQLite + the serverless sqla broker: upload, deletion request, message in the broker file, audit lookup."""
    settings = sqlite_settings
    client = TestClient(create_app(settings), raise_server_exceptions=False)
    tenant = make_tenant(settings)
    assert client.get("/readyz").json()["checks"] == {"database": "ok", "broker": "ok"}
    ds = upload_npz(client, tenant, tmp_path, "ds", ["s1", "s2", "s3"], tasks=[0, 1, 1])
    add_model(settings, tenant, "m", ds["latest_version"]["id"], tmp_path)
    r = client.post("/v1/deletion-requests", headers={**tenant.headers("requester"), "Idempotency-Key": "k1"},
                    json={"selector": {"task": 1}, "reason": "r"})
    assert r.status_code == 202, r.text
    job_id = r.json()["jobs"][0]["id"]
    again = client.post("/v1/deletion-requests", headers={**tenant.headers("requester"), "Idempotency-Key": "k1"},
                        json={"selector": {"task": 1}, "reason": "r"})
    assert again.json() == r.json() and again.headers["idempotent-replayed"] == "true"
    broker = settings.resolved_broker_url.removeprefix("sqla+sqlite:///")
    with sqlite3.connect(broker) as conn:
        payloads = [row[0] for row in conn.execute("SELECT payload FROM kombu_message")]
    bodies = [json.loads(base64.b64decode(json.loads(p)["body"]))[0] for p in payloads]
    assert bodies == [[job_id]]
    events = client.get("/v1/audit-events?trajectory_id=s2", headers=tenant.headers("auditor")).json()["items"]
    assert [e["event_type"] for e in events] == ["deletion_request.received"]
    page = client.get("/v1/jobs?page_size=1", headers=tenant.headers()).json()
    assert [j["id"] for j in page["items"]] == [job_id] and page["next_page_token"] == ""
    assert client.delete(f"/v1/jobs/{job_id}", headers=tenant.headers("requester")).json()["status"] == "cancelled"
    model_id = client.get("/v1/models", headers=tenant.headers()).json()["items"][0]["id"]
    r = client.post(f"/v1/models/{model_id}/train", headers={**tenant.headers("operator"), "Idempotency-Key": "t"},
                    json={"dataset_version_id": ds["latest_version"]["id"], "steps": 5})
    assert r.status_code == 202 and r.headers["location"] == f"/v1/jobs/{r.json()['id']}"
    assert client.get("/v1/audit/verify", headers=tenant.headers("auditor")).json()["ok"] is True


def test_the_api_process_never_imports_torch(sqlite_settings, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A fresh interpreter builds the app, serves an NPZ upload, and has not imported torch."""
    data = tmp_path / "upload.npz"
    data.write_bytes(npz_bytes(tmp_path, ["x1", "x2"]))
    script = textwrap.dedent(f"""
        import sys, warnings
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient
        from service.api.app import create_app
        from service.auth import bootstrap
        from service.settings import Settings
        settings = Settings(env="test", data_dir={str(sqlite_settings.data_dir)!r},
                            secret_key={sqlite_settings.secret_key!r})
        key = bootstrap(settings, "t")
        client = TestClient(create_app(settings, enqueue=lambda s, j: None))
        r = client.post("/v1/datasets", headers={{"Authorization": "Bearer " + key}},
                        data={{"format": "npz", "name": "d"}}, files={{"file": ("f", open({str(data)!r}, "rb"))}})
        assert r.status_code == 201, r.text
        assert client.get("/openapi.json").status_code == 200
        # VmHWM is this process image's peak; ru_maxrss would carry the forking pytest parent's peak over exec
        hwm_kb = int(next(l for l in open("/proc/self/status") if l.startswith("VmHWM")).split()[1])
        print("torch" in sys.modules, hwm_kb // 1024)
    """)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, env=env,
                         cwd=Path(ROOT))
    assert out.returncode == 0, out.stderr
    torch_loaded, rss_mb = out.stdout.split()
    assert torch_loaded == "False"
    assert int(rss_mb) < 200, f"API process peak RSS {rss_mb} MiB"


@pytest.mark.parametrize("scheme", ["redis", "sqla"])
def test_producer_is_cached_per_process(pg_settings, sqlite_settings, scheme) -> None:  # type: ignore[no-untyped-def]
    settings = pg_settings if scheme == "redis" else sqlite_settings
    assert producer(settings) is producer(settings)
    assert producer(settings).conf.broker_url == settings.resolved_broker_url


def test_upload_routes_get_the_upload_limit_and_everything_else_the_json_limit() -> None:
    mw = BodyLimitMiddleware(lambda *a: None, default_limit=10, upload_limit=99, upload_routes=UPLOAD_ROUTES)  # type: ignore[arg-type]
    assert mw.limit_for("POST", "/v1/datasets") == 99
    assert mw.limit_for("POST", "/v1/models/abc/versions") == 99
    assert mw.limit_for("POST", "/prefix/v1/datasets") == 99  # behind a proxy's root_path
    assert mw.limit_for("GET", "/v1/datasets") == 10
    assert mw.limit_for("POST", "/v1/deletion-requests") == 10
    assert mw.limit_for("POST", "/v1/models/abc/versions/x") == 10
