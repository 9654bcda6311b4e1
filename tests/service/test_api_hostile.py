"""What a hostile client sends, answered as problems naming the field, never a 500: a NUL byte or an unpaired
surrogate in an ID, a task index past the database's integer, JSON nested 100 000 deep, a body that is not UTF-8,
a corrupt NPZ, and an artifact store that refuses writes (503, and nothing half-written). Also the OpenAPI document
declaring every status the routes answer, and a 405 naming every method of its path."""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import func, select
from test_api_support import (
    add_model,
    checkpoint_archive,
    make_client,
    make_tenant,
    npz_bytes,
    upload_npz,
    write_checkpoint,
)

from service.db import session_scope
from service.models import AuditEvent, AuditOutbox, Dataset, ModelVersion
from service.problems import PROBLEM_JSON


@pytest.fixture
def env(pg_settings):  # type: ignore[no-untyped-def]
    client, recorder = make_client(pg_settings)
    return client, make_tenant(pg_settings), pg_settings, recorder


def _problem(r: Any, status: int) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == PROBLEM_JSON
    body = r.json()
    assert body["status"] == status and body["type"].startswith("/problems/")
    return body


def _fields(body: dict[str, Any]) -> list[str]:
    return [e["field"] for e in body.get("errors", [])]


def _post_raw(client: Any, path: str, raw: bytes, headers: dict[str, str]) -> Any:
    return client.post(path, content=raw, headers={**headers, "Content-Type": "application/json"})


# ------------------------------------------------------------------------------------------------ NUL bytes
def test_nul_in_a_body_trajectory_id_is_422_naming_it(env) -> None:  # type: ignore[no-untyped-def]
    client, tenant, _, recorder = env
    r = client.post("/v1/deletion-requests", headers=tenant.headers("requester"),
                    json={"trajectory_ids": ["ok", "bad\x00id"], "reason": "gdpr"})
    body = _problem(r, 422)
    assert _fields(body) == ["trajectory_ids.1"] and "NUL" in body["detail"]
    assert recorder.sent == []


def test_nul_in_path_and_query_parameters_is_422_naming_them(env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    client, tenant, _, _ = env
    ds = upload_npz(client, tenant, tmp_path, "nul", ["a", "b"])
    h = tenant.headers("admin")
    body = _problem(client.get(f"/v1/datasets/{ds['id']}/trajectories/a%00b", headers=h), 422)
    assert _fields(body) == ["trajectory_id"] and body["errors"][0]["location"] == ["path", "trajectory_id"]
    body = _problem(client.get("/v1/models/m%00x", headers=h), 422)
    assert _fields(body) == ["model_id"]
    body = _problem(client.get("/v1/audit-events?job_id=j%00", headers=h), 422)
    assert _fields(body) == ["job_id"] and body["errors"][0]["location"] == ["query", "job_id"]
    body = _problem(client.get("/v1/jobs?model_id=%00", headers=h), 422)
    assert _fields(body) == ["model_id"]


def test_nul_in_an_alias_version_id_is_422(env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    client, tenant, settings, _ = env
    ds = upload_npz(client, tenant, tmp_path, "alias", ["a", "b"])
    model_id, _ = add_model(settings, tenant, "m", ds["latest_version"]["id"], tmp_path)
    r = client.put(f"/v1/models/{model_id}/aliases/staging", headers=tenant.headers("operator"),
                   json={"version_id": "v\x00"})
    assert _fields(_problem(r, 422)) == ["version_id"]
    r = client.post(f"/v1/models/{model_id}/versions", headers=tenant.headers("operator"),
                    data={"dataset_version_id": "dv\x00"},
                    files={"file": ("c.zip", checkpoint_archive(write_checkpoint(tmp_path / "ck")))})
    assert _fields(_problem(r, 422)) == ["dataset_version_id"]


# ------------------------------------------------------------------------------------------------ surrogates
def test_unpaired_surrogates_are_422_naming_the_field(env) -> None:  # type: ignore[no-untyped-def]
    client, tenant, _, recorder = env
    h = tenant.headers("requester")
    cases = {
        rb'{"trajectory_ids": ["a\ud800"], "reason": "gdpr"}': "trajectory_ids.0",
        rb'{"trajectory_ids": ["a"], "reason": "\udfff"}': "reason",
        rb'{"trajectory_ids": ["a"], "reason": "r", "method_config": {"\ud800": 1}}': "method_config",
        rb'{"trajectory_ids": ["a"], "reason": "r", "model_id": "\udc00"}': "model_id",
    }
    for raw, field in cases.items():
        body = _problem(_post_raw(client, "/v1/deletion-requests", raw, h), 422)
        assert _fields(body) == [field], (raw, body)
    body = _problem(_post_raw(client, "/v1/api-keys", rb'{"name": "\ud83d", "scopes": ["auditor"]}',
                              tenant.headers("admin")), 422)
    assert _fields(body) == ["name"]
    assert recorder.sent == []


# ------------------------------------------------------------------------------------------------ numbers, nesting
def test_a_task_index_past_the_integer_column_is_422(env) -> None:  # type: ignore[no-untyped-def]
    client, tenant, _, _ = env
    for task in (10**30, [1, 2**31], -1):
        r = client.post("/v1/deletion-requests", headers=tenant.headers("requester"),
                        json={"selector": {"task": task}, "reason": "gdpr"})
        body = _problem(r, 422)
        assert _fields(body) == ["selector.task"] and "2147483647" in body["detail"]


@pytest.mark.parametrize("path", ["/v1/deletion-requests", "/v1/models", "/v1/api-keys"])
def test_json_nested_100000_deep_is_400(env, path: str) -> None:  # type: ignore[no-untyped-def]
    client, tenant, _, _ = env
    deep = b"[" * 100_000 + b"]" * 100_000
    for raw in (deep, b'{"reason": "r", "trajectory_ids": ["a"], "method_config": {"x": ' + deep + b"}}"):
        body = _problem(_post_raw(client, path, raw, tenant.headers("admin")), 400)
        assert body["type"] == "/problems/malformed-json" and "deeply" in body["detail"]


@pytest.mark.parametrize("path", ["/v1/deletion-requests", "/v1/models"])
def test_a_body_that_is_not_utf8_is_400(env, path: str) -> None:  # type: ignore[no-untyped-def]
    client, tenant, _, _ = env
    body = _problem(_post_raw(client, path, b'{"name": "\xff\xfe\xfa"}', tenant.headers("admin")), 400)
    assert body["type"] == "/problems/malformed-json" and "UTF-8" in body["detail"]


# ------------------------------------------------------------------------------------------------ corrupt uploads
def _corrupt_npzs(tmp_path: Path) -> dict[str, bytes]:
    good = npz_bytes(tmp_path, ["a", "b", "c"])
    buf = io.BytesIO()
    np.savez_compressed(buf, observations=np.arange(4000.0).reshape(1000, 4), actions=np.zeros((1000, 2)),
                        rewards=np.zeros(1000), terminals=np.zeros(1000), timeouts=np.zeros(1000))
    deflated = bytearray(buf.getvalue())
    deflated[200:260] = bytes(60)  # inside the first member's deflate stream
    truncated_member = io.BytesIO()
    with zipfile.ZipFile(truncated_member, "w") as zf:
        zf.writestr("observations.npy", good[:40])
    return {"zip magic then garbage": b"PK\x03\x04" + os.urandom(200), "truncated": good[: len(good) // 2],
            "corrupt deflate stream": bytes(deflated), "bad local header": good[:30] + bytes(40) + good[70:],
            "truncated member": truncated_member.getvalue()}


def test_a_corrupt_npz_is_422_invalid_upload(env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    client, tenant, settings, _ = env
    for i, (what, data) in enumerate(_corrupt_npzs(tmp_path).items()):
        r = client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": "npz", "name": f"g{i}"},
                        files={"file": ("g.npz", data)})
        body = _problem(r, 422)
        assert body["type"] == "/problems/invalid-upload", (what, body)
    with session_scope(settings) as s:
        assert s.execute(select(func.count()).select_from(Dataset)).scalar_one() == 0


# ------------------------------------------------------------------------------------------------ read-only store
@contextlib.contextmanager
def _read_only(directory: Path) -> Iterator[None]:
    """``directory`` refuses writes for real: a read-only bind mount as root (permissions do not bind root),
    else no write permission."""
    if os.geteuid() == 0:
        subprocess.run(["mount", "--bind", str(directory), str(directory)], check=True)
        try:
            subprocess.run(["mount", "-o", "remount,bind,ro", str(directory)], check=True)
            yield
        finally:
            subprocess.run(["umount", str(directory)], check=True)
    else:
        modes = {p: p.stat().st_mode for p in [directory, *directory.rglob("*")] if p.is_dir()}
        for p in modes:
            p.chmod(0o555)
        try:
            yield
        finally:
            for p, mode in modes.items():
                p.chmod(mode)


def test_an_unwritable_artifact_store_is_503_and_loses_nothing(env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    client, tenant, settings, _ = env
    ds = upload_npz(client, tenant, tmp_path, "before", ["a", "b"])
    model_id, _ = add_model(settings, tenant, "m", ds["latest_version"]["id"], tmp_path)
    data = npz_bytes(tmp_path, ["x", "y"])
    archive = checkpoint_archive(write_checkpoint(tmp_path / "ck", seed=1))
    root = settings.resolved_artifact_root
    with session_scope(settings) as s:
        events = s.execute(select(func.count()).select_from(AuditEvent)).scalar_one()
        outbox = s.execute(select(func.count()).select_from(AuditOutbox)).scalar_one()
    blobs = sorted(p.name for p in (root / "sha256").rglob("*") if p.is_file())
    with _read_only(root):
        r = client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": "npz", "name": "during"},
                        files={"file": ("d.npz", data)})
        body = _problem(r, 503)
        assert body["type"] == "/problems/storage-unavailable" and r.headers["retry-after"]
        assert str(root) not in r.text
        r = client.post(f"/v1/models/{model_id}/versions", headers=tenant.headers("operator"),
                        data={"dataset_version_id": ds["latest_version"]["id"]}, files={"file": ("c.zip", archive)})
        assert _problem(r, 503)["type"] == "/problems/storage-unavailable"
        # What was stored before stays readable.
        assert client.get(f"/v1/datasets/{ds['id']}", headers=tenant.headers("requester")).status_code == 200
    # Nothing was recorded: no dataset, no version, no audit event, no blob.
    with session_scope(settings) as s:
        assert s.execute(select(Dataset.name)).scalars().all() == ["before"]
        assert s.execute(select(func.count()).select_from(ModelVersion)).scalar_one() == 1
        assert s.execute(select(func.count()).select_from(AuditEvent)).scalar_one() == events
        assert s.execute(select(func.count()).select_from(AuditOutbox)).scalar_one() == outbox
    assert sorted(p.name for p in (root / "sha256").rglob("*") if p.is_file()) == blobs
    # Writable again, the same requests succeed.
    r = client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": "npz", "name": "during"},
                    files={"file": ("d.npz", data)})
    assert r.status_code == 201, r.text
    r = client.post(f"/v1/models/{model_id}/versions", headers=tenant.headers("operator"),
                    data={"dataset_version_id": ds["latest_version"]["id"]}, files={"file": ("c.zip", archive)})
    assert r.status_code == 201, r.text


# ------------------------------------------------------------------------------------------------ the document
def test_every_error_status_is_documented_and_405_names_every_method(env) -> None:  # type: ignore[no-untyped-def]
    client, _, _, _ = env
    doc = client.get("/openapi.json").json()
    for path, operations in doc["paths"].items():
        for method, op in operations.items():
            codes = set(op["responses"])
            if "security" in op:
                assert {"401", "403", "503"} <= codes, (method, path)
            if "requestBody" in op:
                assert {"400", "413", "422"} <= codes, (method, path)
            if any(p["in"] in ("path", "query") for p in op.get("parameters", [])):
                assert "422" in codes, (method, path)
            for code, response in op["responses"].items():
                if int(code) >= 400:
                    assert set(response["content"]) == {PROBLEM_JSON}, (method, path, code)
    create = doc["paths"]["/v1/deletion-requests"]["post"]
    assert create["parameters"][0]["schema"]["minLength"] == 1
    r = client.request("OPTIONS", "/v1/models")
    assert r.status_code == 405 and r.headers["allow"] == "GET, POST" and "GET, POST" in r.json()["detail"]
