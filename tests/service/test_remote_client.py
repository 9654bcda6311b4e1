"""The polling protocol of ``rff remote status --watch`` (service.remote.watch), against a scripted server
(httpx.MockTransport): conditional GETs reuse the cached body on 304, the wait between polls is the server's
Retry-After (the longest of the request's and its jobs'), a 429 is retried after its Retry-After, and the watch
ends at the first final status. tests/e2e/test_remote_cli.py runs the client against the real service."""

from __future__ import annotations

import io
import json
from collections.abc import Iterator

import httpx
import pytest

from service.remote import Remote, RemoteError, watch


def _request(status: str, job_status: str) -> dict:
    return {"id": "r1", "status": status, "job_counts": {job_status: 1},
            "jobs": [{"id": "j1", "kind": "unlearn", "status": job_status}]}


def _job(status: str, progress: float) -> dict:
    return {"id": "j1", "status": status, "phase": "unlearning", "progress": progress, "eta_s": 3.0}


def _scripted(answers: dict[str, Iterator[httpx.Response]], seen: list[httpx.Request]) -> httpx.MockTransport:
    def handle(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return next(answers[request.url.path])
    return httpx.MockTransport(handle)


def _ok(body: dict, etag: str, retry_after: str | None = None) -> httpx.Response:
    headers = {"ETag": etag, **({"Retry-After": retry_after} if retry_after else {})}
    return httpx.Response(200, json=body, headers=headers)


def test_watch_revalidates_waits_retry_after_and_stops_at_a_final_status() -> None:
    seen: list[httpx.Request] = []
    answers = {
        "/v1/deletion-requests/r1": iter([
            _ok(_request("running", "running"), '"a"', "5"),
            httpx.Response(304, headers={"ETag": '"a"', "Retry-After": "5"}),
            httpx.Response(429, headers={"Retry-After": "0"}, json={"title": "Too Many Requests"}),
            _ok(_request("succeeded", "succeeded"), '"b"'),
        ]),
        "/v1/jobs/j1": iter([
            _ok(_job("running", 0.25), '"x"', "7"),
            _ok(_job("running", 0.5), '"y"', "5"),
            _ok(_job("succeeded", 1.0), '"z"'),
        ]),
    }
    sleeps: list[float] = []
    out = io.StringIO()
    with Remote("http://rff.test", "k", transport=_scripted(answers, seen)) as remote:
        final = watch(remote, "r1", interval_s=2.0, out=out, sleep=sleeps.append)
    assert final["status"] == "succeeded"
    assert sleeps == [7.0, 5.0]  # the longest Retry-After of the poll; the 429's wait is inside request()
    request_polls = [r for r in seen if r.url.path == "/v1/deletion-requests/r1"]
    assert [r.headers.get("if-none-match") for r in request_polls] == [None, '"a"', '"a"', '"a"']
    assert [r.headers.get("if-none-match") for r in seen if r.url.path == "/v1/jobs/j1"] == [None, '"x"', '"y"']
    assert all(r.headers["authorization"] == "Bearer k" for r in seen)
    assert remote.not_modified == 1
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("r1 running") and "25.0%" in lines[0] and "phase unlearning, eta 3s" in lines[0]
    assert "50.0%" in lines[1] and "100.0%" in lines[2] and lines[-1].startswith("succeeded after")


def test_a_problem_body_is_title_detail_and_type() -> None:
    problem = {"type": "https://rff.dev/problems/validation-error", "title": "Validation error", "status": 422,
               "detail": "1 field is invalid.",
               "errors": [{"location": ["body", "reason"], "field": "reason", "message": "Field required",
                           "type": "missing"}]}

    def handle(request: httpx.Request) -> httpx.Response:
        return httpx.Response(422, content=json.dumps(problem), headers={"Content-Type": "application/problem+json"})

    with Remote("http://rff.test", None, transport=httpx.MockTransport(handle)) as remote, \
            pytest.raises(RemoteError) as caught:
        remote.post_json("/v1/deletion-requests", {})
    assert caught.value.status == 422 and caught.value.problem == problem
    assert str(caught.value).splitlines() == [
        "Validation error: 1 field is invalid.",
        "  [type https://rff.dev/problems/validation-error, HTTP 422]",
        "  - reason: Field required"]


def test_export_resolves_a_name_streams_to_the_file_and_waits_out_a_429(tmp_path, monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    import argparse

    from service import remote as remote_module

    payload = bytes(range(256)) * 1000  # several chunks
    seen: list[httpx.Request] = []
    answers = {
        "/v1/datasets": iter([_ok({"items": [{"id": "d0", "name": "other"}], "next_page_token": "p2"}, '"l1"'),
                              _ok({"items": [{"id": "d1", "name": "teleop"}], "next_page_token": None}, '"l2"')]),
        "/v1/datasets/d1/export": iter([
            httpx.Response(429, headers={"Retry-After": "0"}, json={"title": "Too Many Requests"}),
            httpx.Response(200, content=payload, headers={"Content-Type": "application/octet-stream",
                                                          "X-RFF-Dataset-Version": "2", "X-RFF-Trajectories": "7",
                                                          "X-RFF-Dataset-Version-Id": "v2"})]),
    }
    slept: list[float] = []
    monkeypatch.setattr(remote_module.time, "sleep", slept.append)
    out = tmp_path / "now.npz"
    args = argparse.Namespace(dataset="teleop", out=str(out), json=False)
    with Remote("http://rff.test", "k", transport=_scripted(answers, seen)) as remote:
        assert remote_module._cmd_datasets_export(remote, args) == 0
    assert out.read_bytes() == payload and slept == [0.0]
    assert [r.url.params.get("page_token") for r in seen if r.url.path == "/v1/datasets"] == [None, "p2"]
    assert capsys.readouterr().out.strip() == (f"dataset d1 version 2 (7 trajectories) exported to {out} "
                                               f"({len(payload)} bytes)")
    assert list(tmp_path.iterdir()) == [out]  # no partial file left beside it


def test_a_refused_export_leaves_no_file(tmp_path) -> None:  # type: ignore[no-untyped-def]
    problem = {"type": "/problems/dataset-deleted", "title": "Dataset deleted", "status": 410,
               "detail": "Dataset 'teleop' was deleted."}

    def handle(request: httpx.Request) -> httpx.Response:
        return httpx.Response(410, content=json.dumps(problem), headers={"Content-Type": "application/problem+json"})

    out = tmp_path / "gone.npz"
    with Remote("http://rff.test", "k", transport=httpx.MockTransport(handle)) as remote, \
            pytest.raises(RemoteError) as caught:
        remote.download("/v1/datasets/d1/export", out)
    assert caught.value.status == 410 and "Dataset deleted: Dataset 'teleop' was deleted." in str(caught.value)
    assert "dataset-deleted, HTTP 410" in str(caught.value)
    assert list(tmp_path.iterdir()) == []
