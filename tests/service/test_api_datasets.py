"""Dataset upload (NPZ through rff_core.data), the upload cap, format errors, the environment (from the file or the
env_id form field, validated at upload), listing with signed page tokens, and trajectory listing/lookup — including
a deleted trajectory's 410 naming the request that erased it. Decompression bombs: test_upload_bombs.py."""

from __future__ import annotations

import base64
import json

import pytest
from sqlalchemy import select
from test_api_support import make_client, make_tenant, mark_deleted, npz_bytes, upload_npz

from service.db import session_scope
from service.models import AuditEvent, DatasetVersion, Trajectory
from service.problems import PROBLEM_JSON
from service.security import trajectory_key
from service.storage import ArtifactStore

IDS = ["alice/ep-1", "alice/ep-2", "bob/ep-1", "carol/ep-1", "dave/ep-1"]


@pytest.fixture
def env(pg_settings):  # type: ignore[no-untyped-def]
    client, _ = make_client(pg_settings)
    return client, make_tenant(pg_settings), pg_settings


def test_upload_npz_registers_version_1_with_one_row_per_trajectory(env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    client, tenant, settings = env
    r = client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": "npz", "name": "cheetah"},
                    files={"file": ("../../etc/passwd", npz_bytes(tmp_path, IDS, tasks=[0, 1, 1, 2, 0]))})
    assert r.status_code == 201, r.text
    ds = r.json()
    assert r.headers["location"] == f"/v1/datasets/{ds['id']}"
    assert ds["name"] == "cheetah" and [v["version"] for v in ds["versions"]] == [1]
    v1 = ds["latest_version"]
    assert v1["num_trajectories"] == 5 and v1["source_format"] == "npz" and v1["env_id"] == "HalfCheetah-v5"
    assert v1["num_transitions"] == 2 + 3 + 4 + 5 + 2 and not v1["purged"]
    with session_scope(settings) as s:
        rows = s.execute(select(Trajectory).where(Trajectory.dataset_id == ds["id"]).order_by(
            Trajectory.position)).scalars().all()
        assert [t.external_id for t in rows] == IDS
        assert [t.task for t in rows] == [0, 1, 1, 2, 0]
        assert rows[0].id_key == trajectory_key(settings.secret_key, ds["id"], IDS[0])
        bundle = s.get(DatasetVersion, v1["id"]).bundle
        events = s.execute(select(AuditEvent.event_type).where(AuditEvent.tenant_id == tenant.id)).scalars().all()
    assert "dataset.created" in events and "dataset.version_created" in events
    # Stored under content digests only; the client's file name went nowhere and the staging file is gone.
    store = ArtifactStore(settings.resolved_artifact_root)
    assert all(store.exists(d) for d in bundle.values())
    assert not any("passwd" in p.name for p in settings.resolved_artifact_root.rglob("*"))
    assert list((settings.resolved_artifact_root / "tmp").iterdir()) == []


def test_get_dataset_and_list_with_page_tokens(env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    client, tenant, _ = env
    created = [upload_npz(client, tenant, tmp_path, f"ds{i}", [f"d{i}-a", f"d{i}-b"])["id"] for i in range(3)]
    one = client.get(f"/v1/datasets/{created[1]}", headers=tenant.headers("requester")).json()
    assert one["id"] == created[1] and one["versions"][0]["num_trajectories"] == 2

    page1 = client.get("/v1/datasets?page_size=2", headers=tenant.headers("requester")).json()
    assert [d["id"] for d in page1["items"]] == created[:2] and page1["next_page_token"]
    page2 = client.get(f"/v1/datasets?page_size=2&page_token={page1['next_page_token']}",
                       headers=tenant.headers("requester")).json()
    assert [d["id"] for d in page2["items"]] == created[2:] and page2["next_page_token"] == ""


def test_page_size_is_coerced_to_the_maximum_and_validated(pg_settings, tmp_path) -> None:  # type: ignore[no-untyped-def]
    settings = pg_settings.model_copy(update={"page_size_default": 1, "page_size_max": 2})
    client, _ = make_client(settings)
    tenant = make_tenant(settings)
    for i in range(3):
        upload_npz(client, tenant, tmp_path, f"p{i}", [f"p{i}"])
    assert len(client.get("/v1/datasets", headers=tenant.headers()).json()["items"]) == 1  # the default
    assert len(client.get("/v1/datasets?page_size=1000", headers=tenant.headers()).json()["items"]) == 2
    r = client.get("/v1/datasets?page_size=0", headers=tenant.headers())
    assert r.status_code == 422 and r.json()["errors"][0]["location"] == ["query", "page_size"]


def test_forged_or_foreign_page_tokens_are_400(env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    client, tenant, _ = env
    for i in range(2):
        upload_npz(client, tenant, tmp_path, f"t{i}", [f"t{i}"])
    token = client.get("/v1/datasets?page_size=1", headers=tenant.headers()).json()["next_page_token"]
    body, sig = token.split(".")
    payload = json.loads(base64.urlsafe_b64decode(body + "=" * (-len(body) % 4)))
    payload["k"] = ["1970-01-01T00:00:00+00:00", ""]  # try to jump elsewhere in the listing
    forged = base64.urlsafe_b64encode(json.dumps(payload).encode()).rstrip(b"=").decode() + "." + sig
    for bad, reason in ((forged, "signature"), ("garbage", "not a token"), (token + "x", "signature")):
        r = client.get(f"/v1/datasets?page_token={bad}", headers=tenant.headers())
        assert r.status_code == 400 and r.headers["content-type"] == PROBLEM_JSON
        assert r.json()["type"] == "/problems/invalid-page-token" and reason in r.json()["detail"]
    # a genuine token of another listing (the jobs list) is refused too
    r = client.get(f"/v1/jobs?page_token={token}", headers=tenant.headers())
    assert r.status_code == 400 and "another listing" in r.json()["detail"]


def test_upload_over_the_cap_is_413(pg_settings, tmp_path) -> None:  # type: ignore[no-untyped-def]
    settings = pg_settings.model_copy(update={"max_upload_bytes": 4096})
    client, _ = make_client(settings)
    tenant = make_tenant(settings)
    # The file alone is over the cap but the body is within cap + multipart overhead: caught while copying.
    r = client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": "npz", "name": "big"},
                    files={"file": ("x.npz", b"\0" * 5000)})
    assert r.status_code == 413 and r.headers["content-type"] == PROBLEM_JSON
    assert r.json()["limit_bytes"] == 4096 and "4096 bytes" in r.json()["detail"]
    # A body far over the limit is refused from its Content-Length, before it is read.
    r = client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": "npz", "name": "huge"},
                    files={"file": ("x.npz", b"\0" * 200_000)})
    assert r.status_code == 413 and r.json()["type"] == "/problems/content-too-large"
    assert list((settings.resolved_artifact_root / "tmp").iterdir()) == []
    assert client.get("/v1/datasets", headers=tenant.headers()).json()["items"] == []


def test_bad_format_and_unreadable_files_are_precise_422s(env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    client, tenant, _ = env
    good = npz_bytes(tmp_path, ["x"])
    r = client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": "parquet", "name": "a"},
                    files={"file": ("x", good)})
    assert r.status_code == 422
    err = r.json()["errors"][0]
    assert err["location"] == ["body", "format"] and "'npz'" in err["message"]
    r = client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": "hdf5", "name": "a"},
                    files={"file": ("x", b"this is not hdf5 at all")})
    assert r.status_code == 422 and r.json()["type"] == "/problems/invalid-upload"
    assert r.json()["detail"].startswith("The file cannot be read as hdf5:")
    r = client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": "native", "name": "a"},
                    files={"file": ("x", b"neither zip nor tar")})
    assert r.status_code == 422 and "neither a zip nor a tar" in r.json()["detail"]
    r = client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": "npz"},
                    files={"file": ("x", good)})
    assert r.status_code == 422 and r.json()["errors"][0]["location"] == ["body", "name"]
    r = client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": "npz", "name": "../x"},
                    files={"file": ("x", good)})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "name"
    upload_npz(client, tenant, tmp_path, "dup", ["x"])
    r = client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": "npz", "name": "dup"},
                    files={"file": ("x", good)})
    assert r.status_code == 409 and "'dup' already exists" in r.json()["detail"]


def test_trajectory_listing_and_lookup(env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    client, tenant, settings = env
    ds = upload_npz(client, tenant, tmp_path, "traj", IDS, tasks=[0, 1, 1, 2, 0])
    request_id, version = mark_deleted(settings, ds["id"], ["bob/ep-1"], tenant.id)
    h = tenant.headers("requester")

    r = client.get(f"/v1/datasets/{ds['id']}/trajectories/alice/ep-2", headers=h)  # slashes in the ID
    assert r.status_code == 200
    t = r.json()
    assert t["trajectory_id"] == "alice/ep-2" and t["status"] == "active" and t["task"] == 1 and t["length"] == 3
    assert len(t["content_sha256"]) == 64 and t["added_in_version"] == 1

    r = client.get(f"/v1/datasets/{ds['id']}/trajectories/bob/ep-1", headers=h)
    assert r.status_code == 410 and r.headers["content-type"] == PROBLEM_JSON
    gone = r.json()
    assert gone["detail"] == f"Trajectory 'bob/ep-1' was deleted by request {request_id} in dataset version 2."
    assert gone["deleted_by_request_id"] == request_id and gone["deleted_in_version"] == version
    assert gone["id_key"] == trajectory_key(settings.secret_key, ds["id"], "bob/ep-1")

    r = client.get(f"/v1/datasets/{ds['id']}/trajectories/nobody", headers=h)
    assert r.status_code == 404 and "holds no trajectory 'nobody'" in r.json()["detail"]

    page1 = client.get(f"/v1/datasets/{ds['id']}/trajectories?page_size=3", headers=h).json()
    page2 = client.get(f"/v1/datasets/{ds['id']}/trajectories?page_size=3&page_token={page1['next_page_token']}",
                       headers=h).json()
    items = page1["items"] + page2["items"]
    assert page2["next_page_token"] == "" and len(items) == 5
    deleted = items[2]
    assert deleted == {"trajectory_id": None, "id_key": gone["id_key"], "status": "deleted", "content_sha256": None,
                       "task": None, "length": None, "added_in_version": 1, "deleted_in_version": 2,
                       "deleted_at": deleted["deleted_at"], "links": {"dataset": f"/v1/datasets/{ds['id']}"}}
    assert [i["trajectory_id"] for i in items if i["status"] == "active"] == [i for i in IDS if i != "bob/ep-1"]
    only_deleted = client.get(f"/v1/datasets/{ds['id']}/trajectories?status=deleted", headers=h).json()["items"]
    assert [i["id_key"] for i in only_deleted] == [gone["id_key"]]
    # the filter is part of the token's scope: a token of the unfiltered listing is refused for the filtered one
    r = client.get(f"/v1/datasets/{ds['id']}/trajectories?status=active&page_token={page1['next_page_token']}",
                   headers=h)
    assert r.status_code == 400


def _d4rl_hdf5(tmp_path, name: str = "d4rl.hdf5") -> bytes:  # type: ignore[no-untyped-def]
    """A D4RL-style file as D4RL ships them: flat arrays, no manifest, no environment."""
    import h5py
    import numpy as np

    rng = np.random.default_rng(1)
    n = 12
    terminals = np.zeros(n, bool)
    terminals[[3, 7]] = True
    timeouts = np.zeros(n, bool)
    timeouts[-1] = True
    with h5py.File(tmp_path / name, "w") as f:
        f["observations"] = rng.standard_normal((n, 3)).astype(np.float32)
        f["actions"] = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
        f["rewards"] = rng.standard_normal(n).astype(np.float32)
        f["terminals"], f["timeouts"] = terminals, timeouts
    return (tmp_path / name).read_bytes()


def _post(client, tenant, fmt: str, name: str, content: bytes, **fields: str):  # type: ignore[no-untyped-def]
    return client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": fmt, "name": name, **fields},
                       files={"file": ("f", content)})


def test_a_file_naming_no_environment_needs_env_id_and_gets_it(env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    client, tenant, settings = env
    d4rl = _d4rl_hdf5(tmp_path)
    r = _post(client, tenant, "hdf5", "walker", d4rl)
    assert r.status_code == 422 and r.headers["content-type"] == PROBLEM_JSON
    body = r.json()
    assert body["type"] == "/problems/environment-required"
    assert "names no environment" in body["detail"] and "form field env_id" in body["detail"]
    assert body["errors"][0]["location"] == ["body", "env_id"]
    assert {"halfcheetah", "HalfCheetah-v5", "walker2d", "ant-dir", "rff/AntDir-v0"} <= set(body["valid_values"])
    assert client.get("/v1/datasets", headers=tenant.headers()).json()["items"] == []

    r = _post(client, tenant, "hdf5", "walker", d4rl, env_id="walker2d")  # a short name: stored as the gym id
    assert r.status_code == 201, r.text
    assert r.json()["latest_version"]["env_id"] == "Walker2d-v5" and r.json()["latest_version"]["num_trajectories"] == 3

    import numpy as np

    plain = tmp_path / "plain.npz"
    np.savez(plain, observations=np.zeros((4, 3), np.float32), actions=np.zeros((4, 2), np.float32),
             rewards=np.zeros(4, np.float32), terminals=np.array([0, 1, 0, 1], bool))
    r = _post(client, tenant, "npz", "hop", plain.read_bytes(), env_id="Hopper-v5")
    assert r.status_code == 201 and r.json()["latest_version"]["env_id"] == "Hopper-v5", r.text
    assert list((settings.resolved_artifact_root / "tmp").iterdir()) == []


def test_env_id_must_be_known_and_agree_with_the_file(env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    client, tenant, _ = env
    named = npz_bytes(tmp_path, ["x", "y"])  # written by rff_core: names HalfCheetah-v5
    r = _post(client, tenant, "npz", "a", named, env_id="cheetah")
    assert r.status_code == 422 and r.json()["type"] == "/problems/unknown-environment"
    assert "env_id 'cheetah' is not a known environment; valid values: hopper, halfcheetah" in r.json()["detail"]
    assert r.json()["errors"][0]["field"] == "env_id" and "HalfCheetah-v5" in r.json()["valid_values"]

    r = _post(client, tenant, "npz", "a", named, env_id="hopper")
    assert r.status_code == 422 and r.json()["type"] == "/problems/environment-mismatch"
    assert r.json()["file_env_id"] == "HalfCheetah-v5"
    assert r.json()["detail"] == ("The file names environment 'HalfCheetah-v5' but the form field env_id says "
                                  "'hopper'; they must agree (leave env_id out to use the file's).")
    assert client.get("/v1/datasets", headers=tenant.headers()).json()["items"] == []

    r = _post(client, tenant, "npz", "a", named, env_id="halfcheetah")  # the same suite: the file's spelling stays
    assert r.status_code == 201 and r.json()["latest_version"]["env_id"] == "HalfCheetah-v5", r.text

    foreign = npz_bytes(tmp_path, ["z"], env_id="Hopper-v2")  # an environment no suite has
    r = _post(client, tenant, "npz", "b", foreign)
    assert r.status_code == 422 and r.json()["type"] == "/problems/unknown-environment"
    assert r.json()["file_env_id"] == "Hopper-v2"
    assert "'Hopper-v2', which is not a known environment" in r.json()["detail"]
    r = _post(client, tenant, "npz", "b", foreign, env_id="hopper")
    assert r.status_code == 422 and r.json()["type"] == "/problems/environment-mismatch"


def test_openapi_documents_env_id_and_the_decoded_limit(env) -> None:  # type: ignore[no-untyped-def]
    client, _, _ = env
    doc = client.get("/openapi.json").json()
    op = doc["paths"]["/v1/datasets"]["post"]
    ref = op["requestBody"]["content"]["multipart/form-data"]["schema"]["$ref"].rsplit("/", 1)[1]
    fields = doc["components"]["schemas"][ref]["properties"]
    assert "env_id" in fields and "halfcheetah" in fields["env_id"]["description"]
    assert "env_id" not in doc["components"]["schemas"][ref].get("required", [])
    assert "RFF_MAX_DECODED_BYTES" in op["description"] and "env_id" in op["description"]
    assert {"413", "422"} <= set(op["responses"])
