"""Cheap polling and fair use: ETag / If-None-Match → 304 on jobs, deletion requests and lists, and per-API-key rate
limits answering 429 problems with Retry-After.

On PostgreSQL + Redis (the rate-limit counters in the broker's Redis, shared by two apps) and on the embedded
default (SQLite, counters in process memory). A 304 must never be stale: every test changes what the resource shows
(a job's progress, phase and status; a list's new first item) and expects a 200 with a new ETag.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
from service_support import free_port
from test_api_support import TestClient, add_model, make_client, make_tenant, upload_npz

from service.api.conditional import matches
from service.api.rate_limit import KeyRateLimiter
from service.db import session_scope
from service.models import Job, utcnow
from service.problems import PROBLEM_JSON
from service.settings import Settings


def _world(settings: Settings, tmp_path: Path) -> dict[str, Any]:
    client, _ = make_client(settings)
    tenant = make_tenant(settings)
    ds = upload_npz(client, tenant, tmp_path, "ds", ["a", "b", "c", "d"])
    add_model(settings, tenant, "m", ds["latest_version"]["id"], tmp_path)
    return {"client": client, "tenant": tenant, "settings": settings, "ds": ds}


def _request(world: dict[str, Any], ids: list[str]) -> dict[str, Any]:
    r = world["client"].post("/v1/deletion-requests", headers=world["tenant"].headers("requester"),
                             json={"trajectory_ids": ids, "reason": "polling test"})
    assert r.status_code == 202, r.text
    return r.json()  # type: ignore[no-any-return]


def _get(world: dict[str, Any], path: str, etag: str | None = None, scope: str = "requester") -> Any:
    headers = world["tenant"].headers(scope)
    if etag is not None:
        headers["If-None-Match"] = etag
    return world["client"].get(path, headers=headers)


def _not_modified(r: Any, etag: str) -> None:
    assert r.status_code == 304, r.text
    assert r.content == b"" and r.headers["etag"] == etag
    assert "content-type" not in r.headers and r.headers.get("content-length", "0") == "0"


def _update_job(settings: Settings, job_id: str, **values: Any) -> None:
    with session_scope(settings) as s:
        row = s.get(Job, job_id)
        for name, value in values.items():
            setattr(row, name, value)


@pytest.mark.parametrize("backend", ["pg_settings", "sqlite_settings"])
def test_job_304_until_its_progress_phase_or_status_changes(backend: str, request: pytest.FixtureRequest,
                                                            tmp_path: Path) -> None:
    world = _world(request.getfixturevalue(backend), tmp_path)
    job_id = _request(world, ["a"])["jobs"][0]["id"]
    path = f"/v1/jobs/{job_id}"
    first = _get(world, path)
    assert first.status_code == 200 and first.headers["cache-control"] == "private, no-cache"
    etag = first.headers["etag"]
    assert re.fullmatch(r'"[0-9a-f]{32}"', etag)
    again = _get(world, path, etag)
    _not_modified(again, etag)
    assert again.headers["retry-after"] == "5"  # the 304 carries the 200's headers: still worth polling
    _not_modified(_get(world, path, f'W/{etag}'), etag)  # If-None-Match compares weakly
    _not_modified(_get(world, path, f'"stale", {etag}'), etag)  # any tag of a list
    _not_modified(_get(world, path, "*"), etag)
    assert _get(world, path, '"something-else"').status_code == 200

    seen = {etag}
    for change in ({"status": "running", "phase": "materialising", "progress": 0.02, "started_at": utcnow()},
                   {"progress": 0.25}, {"phase": "unlearning"}, {"eta_s": 40.0},
                   {"status": "succeeded", "progress": 1.0, "finished_at": utcnow()}):
        _update_job(world["settings"], job_id, **change)
        r = _get(world, path, etag)
        assert r.status_code == 200, change  # never a stale 304
        body = r.json()
        assert all(body[k] == v for k, v in change.items() if not k.endswith("_at")), (change, body)
        etag = r.headers["etag"]
        assert etag not in seen, change
        seen.add(etag)
        _not_modified(_get(world, path, etag), etag)  # and stable while nothing changes (run_s is not the clock's)
    assert "retry-after" not in _get(world, path).headers  # finished: nothing more to poll for

    # Another tenant's key holding the ETag learns nothing: its 404, not a 304.
    other = make_tenant(world["settings"])
    r = world["client"].get(path, headers={**other.headers("requester"), "If-None-Match": etag})
    assert r.status_code == 404 and r.headers["content-type"] == PROBLEM_JSON and "etag" not in r.headers


def test_deletion_request_and_lists_304_until_they_change(pg_settings: Settings, tmp_path: Path) -> None:
    world = _world(pg_settings, tmp_path)
    accepted = _request(world, ["a"])
    request_path = f"/v1/deletion-requests/{accepted['request_id']}"
    r = _get(world, request_path)
    assert r.status_code == 200 and r.json()["status"] == "pending" and r.headers["retry-after"] == "5"
    request_etag = r.headers["etag"]
    _not_modified(_get(world, request_path, request_etag), request_etag)

    lists = ["/v1/jobs", "/v1/deletion-requests", "/v1/jobs?status=pending&page_size=1"]
    etags = {}
    for path in lists:
        r = _get(world, path)
        assert r.status_code == 200, r.text
        etags[path] = r.headers["etag"]
        _not_modified(_get(world, path, etags[path]), etags[path])

    # A new element: every list that shows it has a new representation, with the new item first.
    newer = _request(world, ["b"])
    for path in lists:
        r = _get(world, path, etags[path])
        assert r.status_code == 200 and r.headers["etag"] != etags[path], path
        first = r.json()["items"][0]
        assert first["id"] in (newer["request_id"], newer["jobs"][0]["id"]), path
    # The older request's own representation did not change.
    _not_modified(_get(world, request_path, request_etag), request_etag)

    # Its job starts: the request's status is a new representation.
    _update_job(pg_settings, accepted["jobs"][0]["id"], status="running", phase="unlearning", progress=0.5)
    r = _get(world, request_path, request_etag)
    assert r.status_code == 200 and r.json()["status"] == "running" and r.headers["etag"] != request_etag


def test_datasets_list_304_on_the_embedded_default(sqlite_settings: Settings, tmp_path: Path) -> None:
    world = _world(sqlite_settings, tmp_path)
    r = _get(world, "/v1/datasets", scope="operator")
    etag = r.headers["etag"]
    _not_modified(_get(world, "/v1/datasets", etag, scope="operator"), etag)
    upload_npz(world["client"], world["tenant"], tmp_path, "second", ["x", "y"])
    r = _get(world, "/v1/datasets", etag, scope="operator")
    assert r.status_code == 200 and r.headers["etag"] != etag
    assert [d["name"] for d in r.json()["items"]] == ["ds", "second"]  # oldest first


def test_if_none_match_parsing() -> None:
    etag = b'"0123"'
    assert matches([b'"0123"'], etag) and matches([b'W/"0123"'], etag) and matches([b' "x" ,W/"0123" '], etag)
    assert matches([b'"x"', b'"0123"'], etag) and matches([b"*"], etag)
    assert not matches([b'"01234"'], etag) and not matches([b"0123"], etag) and not matches([b""], etag)


def _limited(settings: Settings, limit: str, **extra: Any) -> Settings:
    return settings.model_copy(update={"rate_limit": limit, **extra})


def _assert_rate_limited(r: Any, limit: str) -> dict[str, Any]:
    assert r.status_code == 429, r.text
    assert r.headers["content-type"] == PROBLEM_JSON
    body = r.json()
    retry_after = int(r.headers["retry-after"])
    assert body["type"] == "/problems/rate-limited" and body["status"] == 429 and body["limit"] == limit
    assert body["retry_after_s"] == retry_after and 1 <= retry_after <= 60
    return body  # type: ignore[no-any-return]


def _metric(client: TestClient, name: str) -> float:
    total = 0.0
    for line in client.get("/metrics").text.splitlines():
        if line.startswith(name) and not line.startswith("#"):
            total += float(line.rsplit(" ", 1)[1])
    return total


@pytest.mark.parametrize("backend", ["pg_settings", "sqlite_settings"])
def test_a_burst_past_the_key_limit_is_429_with_retry_after(backend: str, request: pytest.FixtureRequest,
                                                           tmp_path: Path) -> None:
    settings = _limited(request.getfixturevalue(backend), "5/minute")
    client, _ = make_client(settings)
    limiter: KeyRateLimiter = client.app.state.rff.rate_limiter  # type: ignore[attr-defined]
    assert limiter.storage_url == ("memory://" if backend == "sqlite_settings" else settings.broker_url)
    tenant = make_tenant(settings)
    reader = tenant.headers("auditor")
    answers = [client.get("/v1/jobs", headers=reader) for _ in range(7)]
    assert [a.status_code for a in answers] == [200] * 5 + [429] * 2
    body = _assert_rate_limited(answers[-1], "5/minute")
    assert "5/minute" in body["detail"] and body["instance"] == "/v1/jobs"
    # Per key: the same tenant's other key still has its allowance; POSTs are counted too.
    requester = tenant.headers("requester")
    posts = [client.post("/v1/deletion-requests", headers=requester, json={"trajectory_ids": ["none"]})
             for _ in range(6)]
    assert [p.status_code for p in posts] == [422] * 5 + [429]  # past the limit, before the body is looked at
    _assert_rate_limited(posts[-1], "5/minute")
    # Health, readiness (even with the spent key) and metrics are never limited.
    for _ in range(3):
        assert client.get("/healthz").status_code == 200
        assert client.get("/readyz", headers=reader).status_code == 200
        assert client.get("/metrics").status_code == 200
    text = client.get("/metrics").text
    assert 'rff_rate_limited_total{route="/v1/jobs"} 2.0' in text
    assert 'rff_rate_limited_total{route="/v1/deletion-requests"} 1.0' in text
    assert 'rff_http_requests_total{method="GET",route="/v1/jobs",status="429"} 2.0' in text


def test_two_apps_on_one_redis_share_each_keys_counters(pg_settings: Settings) -> None:
    settings = _limited(pg_settings, "6/minute")
    (one, _), (two, _) = make_client(settings), make_client(settings)
    tenant = make_tenant(settings)
    h = tenant.headers("auditor")
    codes = [client.get("/v1/jobs", headers=h).status_code for client in (one, two) * 3]
    assert codes == [200] * 6
    _assert_rate_limited(two.get("/v1/jobs", headers=h), "6/minute")
    _assert_rate_limited(one.get("/v1/jobs", headers=h), "6/minute")
    assert _metric(one, "rff_rate_limited_total") == 1.0 and _metric(two, "rff_rate_limited_total") == 1.0


def test_embedded_counters_are_per_process(sqlite_settings: Settings) -> None:
    # In memory (no Redis in the embedded default): each app, like each API process, counts on its own.
    settings = _limited(sqlite_settings, "2/minute")
    (one, _), (two, _) = make_client(settings), make_client(settings)
    h = make_tenant(settings).headers("auditor")
    assert [one.get("/v1/jobs", headers=h).status_code for _ in range(3)] == [200, 200, 429]
    assert [two.get("/v1/jobs", headers=h).status_code for _ in range(3)] == [200, 200, 429]


def test_several_limits_each_enforced_and_the_moving_window(pg_settings: Settings) -> None:
    settings = _limited(pg_settings, "100/second;3/minute", rate_limit_strategy="moving-window")
    client, _ = make_client(settings)
    h = make_tenant(settings).headers("auditor")
    assert [client.get("/v1/jobs", headers=h).status_code for _ in range(4)] == [200, 200, 200, 429]
    _assert_rate_limited(client.get("/v1/jobs", headers=h), "3/minute")


def test_an_unreachable_limiter_fails_open_and_is_counted(pg_settings: Settings) -> None:
    settings = _limited(pg_settings, "1/minute", rate_limit_storage_url=f"redis://127.0.0.1:{free_port()}/0")
    client, _ = make_client(settings)
    h = make_tenant(settings).headers("auditor")
    assert [client.get("/v1/jobs", headers=h).status_code for _ in range(3)] == [200, 200, 200]
    # One failed try, then the backoff: the other requests did not wait on a dead Redis.
    assert _metric(client, "rff_rate_limiter_errors_total") == 1.0


def test_rate_limits_off_and_bad_settings(sqlite_settings: Settings) -> None:
    client, _ = make_client(_limited(sqlite_settings, "1/minute", rate_limit_enabled=False))
    h = make_tenant(sqlite_settings).headers("auditor")
    assert {client.get("/v1/jobs", headers=h).status_code for _ in range(3)} == {200}
    with pytest.raises(ValueError, match="RFF_RATE_LIMIT"):
        Settings(env="test", rate_limit="fast please")
    assert Settings(env="test", broker_url="redis://r:6379/2").resolved_rate_limit_storage_url == "redis://r:6379/2"
    assert Settings(env="test").resolved_rate_limit_storage_url == "memory://"


def test_the_document_declares_conditional_get_and_429(sqlite_settings: Settings) -> None:
    client, _ = make_client(sqlite_settings)
    doc = client.get("/openapi.json").json()
    for path in ("/v1/jobs/{job_id}", "/v1/jobs", "/v1/deletion-requests/{request_id}", "/v1/deletion-requests"):
        get = doc["paths"][path]["get"]
        assert "If-None-Match" in [p["name"] for p in get["parameters"] if p["in"] == "header"], path
        assert "ETag" in get["responses"]["304"]["headers"] and "ETag" in get["responses"]["200"]["headers"]
        assert get["responses"]["429"]["headers"]["Retry-After"]["required"] is True
    post = doc["paths"]["/v1/deletion-requests"]["post"]
    assert "429" in post["responses"] and "304" not in post["responses"]
    assert "429" not in doc["paths"]["/healthz"]["get"]["responses"]
    assert "304" not in doc["paths"]["/healthz"]["get"]["responses"]


def test_more_concurrent_polls_than_threads_and_pooled_connections(pg_settings: Settings, tmp_path: Path) -> None:
    # 200 dashboards polling at once on one process: more requests in flight than the route thread pool (40) and the
    # database pool (40 + 10). A sync route's session holds its connection until the answer, which FastAPI validates
    # in the thread pool, is sent: unbounded, the finished requests held every connection waiting for a thread while
    # every thread waited for a connection (until the pool's 30 s timeout: 500s). service.api.deps.get_session.
    import asyncio

    import httpx

    world = _world(_limited(pg_settings, "1000/second"), tmp_path)  # one key: above the default 100/second
    job_id = _request(world, ["a"])["jobs"][0]["id"]
    app = world["client"].app
    headers = world["tenant"].headers("requester")

    async def burst() -> list[int]:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as client:
            answers = await asyncio.gather(*(client.get(f"/v1/jobs/{job_id}", headers=headers) for _ in range(200)))
        return [a.status_code for a in answers]

    assert asyncio.run(burst()) == [200] * 200
