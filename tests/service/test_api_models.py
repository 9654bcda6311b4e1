"""Models: creation, checkpoint upload (zip and tar of what `rff train` writes, validated without torch), versions
and their lineage, aliases with their append-only history."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from test_api_support import (
    ACT_DIM,
    OBS_DIM,
    checkpoint_archive,
    make_client,
    make_dataset,
    make_tenant,
    module_database,
    upload_npz,
    write_checkpoint,
)

from service.db import session_scope
from service.models import ModelVersion


@pytest.fixture(scope="module")
def db(pg_template, tmp_path_factory):  # type: ignore[no-untyped-def]
    with module_database(pg_template, tmp_path_factory.mktemp("models")) as settings:
        yield settings


@pytest.fixture
def env(db, tmp_path):  # type: ignore[no-untyped-def]
    client, _ = make_client(db)
    tenant = make_tenant(db)
    ds = upload_npz(client, tenant, tmp_path, "ds", ["a", "b", "c"])
    r = client.post("/v1/models", headers=tenant.headers("operator"), json={"name": "walker"})
    assert r.status_code == 201, r.text
    return {"client": client, "tenant": tenant, "settings": db, "dv": ds["latest_version"]["id"], "model": r.json(),
            "tmp": tmp_path}


def _upload(env, archive: bytes, dv: str | None = None):  # type: ignore[no-untyped-def]
    return env["client"].post(f"/v1/models/{env['model']['id']}/versions", headers=env["tenant"].headers("operator"),
                              data={"dataset_version_id": dv or env["dv"]}, files={"file": ("ckpt.zip", archive)})


def test_create_model_and_conflicts(env) -> None:  # type: ignore[no-untyped-def]
    model = env["model"]
    assert model["name"] == "walker" and model["latest_version"] is None and model["aliases"] == {}
    client, h = env["client"], env["tenant"].headers("operator")
    r = client.post("/v1/models", headers=h, json={"name": "walker"})
    assert r.status_code == 409 and model["id"] in r.json()["detail"]
    r = client.post("/v1/models", headers=h, json={"name": "bad name/.."})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "name"
    listed = client.get("/v1/models", headers=env["tenant"].headers("requester")).json()["items"]
    assert [m["id"] for m in listed] == [model["id"]]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict[int, Path]:  # type: ignore[no-untyped-def]
    """Checkpoints exactly as `rff train` writes them (two seeds, a few steps) on data shaped like ``env``'s."""
    root = tmp_path_factory.mktemp("rff-train")
    data = make_dataset(["a", "b", "c"]).save(root / "data")
    out = {}
    for seed in (1, 2):
        run = root / f"run-{seed}"
        subprocess.run([sys.executable, "-m", "rff_core.cli", "train", "--data", str(data), "--out", str(run),
                        "--steps", "2", "--seed", str(seed), "--device", "cpu", "--threads", "1", "--no-progress",
                        "--set", "hidden_dim=16", "--set", "batch_size=4"], check=True, capture_output=True,
                       timeout=300)
        out[seed] = run / "checkpoint"
    return out


def test_the_test_checkpoint_names_the_dimensions_as_rff_train_does(trained, tmp_path) -> None:  # type: ignore[no-untyped-def]
    real = json.loads((trained[1] / "state.json").read_text())
    fake = json.loads((write_checkpoint(tmp_path / "fake") / "state.json").read_text())
    assert set(fake["config"]) <= set(real["config"]) and {"state_dim", "action_dim"} <= set(fake["config"])
    assert (real["config"]["state_dim"], real["config"]["action_dim"]) == (OBS_DIM, ACT_DIM)


def test_upload_checkpoints_builds_a_lineage_with_production_alias(env, trained) -> None:  # type: ignore[no-untyped-def]
    r = _upload(env, checkpoint_archive(trained[1], "zip"))
    assert r.status_code == 201, r.text
    v1 = r.json()
    assert r.headers["location"] == f"/v1/model-versions/{v1['id']}"
    assert (v1["version"], v1["method"], v1["parent_version_id"], v1["dataset_version_id"]) == (1, "upload", None,
                                                                                                env["dv"])
    assert len(v1["weights_sha256"]) == 64 and [e["id"] for e in v1["lineage"]] == [v1["id"]]
    r = _upload(env, checkpoint_archive(trained[2], "tar"))
    assert r.status_code == 201, r.text
    v2 = r.json()
    assert v2["version"] == 2 and v2["parent_version_id"] == v1["id"] and v2["weights_sha256"] != v1["weights_sha256"]
    h = env["tenant"].headers("requester")
    got = env["client"].get(f"/v1/model-versions/{v2['id']}", headers=h).json()
    assert [(e["id"], e["version"]) for e in got["lineage"]] == [(v2["id"], 2), (v1["id"], 1)]
    model = env["client"].get(f"/v1/models/{env['model']['id']}", headers=h).json()
    assert model["latest_version"]["id"] == v2["id"]
    # production followed the line: it pointed at v1, so registering v2 (child of v1) moved it
    assert model["aliases"] == {"production": v2["id"]}
    versions = env["client"].get(f"/v1/models/{env['model']['id']}/versions?page_size=1", headers=h).json()
    assert [v["version"] for v in versions["items"]] == [1] and versions["next_page_token"]


def test_aliases_move_and_keep_history(env) -> None:  # type: ignore[no-untyped-def]
    v1 = _upload(env, checkpoint_archive(write_checkpoint(env["tmp"] / "c1", seed=1))).json()
    v2 = _upload(env, checkpoint_archive(write_checkpoint(env["tmp"] / "c2", seed=2))).json()
    base = f"/v1/models/{env['model']['id']}/aliases"
    h = env["tenant"].headers("operator")
    r = env["client"].put(f"{base}/production", headers=h, json={"version_id": v1["id"]})
    assert r.status_code == 200, r.text
    r = env["client"].put(f"{base}/staging", headers=h, json={"version_id": v2["id"]})
    out = r.json()
    assert {a["alias"]: a["version"] for a in out["aliases"]} == {"production": 1, "staging": 2}
    moves = [(m["alias"], m["from_version_id"], m["to_version_id"]) for m in out["history"]]
    assert moves == [("production", None, v1["id"]), ("production", v1["id"], v2["id"]),
                     ("production", v2["id"], v1["id"]), ("staging", None, v2["id"])]
    assert all(m["moved_by"].startswith("key:") for m in out["history"][2:])
    assert env["client"].get(base, headers=env["tenant"].headers("auditor")).json() == out

    r = env["client"].put(f"{base}/Bad Alias", headers=h, json={"version_id": v1["id"]})
    assert r.status_code == 422 and r.json()["errors"][0]["location"] == ["path", "alias"]
    r = env["client"].put(f"{base}/production", headers=h, json={"version_id": "other"})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "version_id"
    with session_scope(env["settings"]) as s:
        s.get(ModelVersion, v2["id"]).bundle = {}  # what purging a superseded version does
    r = env["client"].put(f"{base}/production", headers=h, json={"version_id": v2["id"]})
    assert r.status_code == 409 and "was purged" in r.json()["detail"]


def test_bad_checkpoints_are_precise_422s(env, trained) -> None:  # type: ignore[no-untyped-def]
    ckpt = shutil.copytree(trained[1], env["tmp"] / "bad")
    (ckpt / "training.safetensors").unlink()
    r = _upload(env, checkpoint_archive(ckpt))
    assert r.status_code == 422 and "lacks training.safetensors" in r.json()["detail"]
    ckpt = shutil.copytree(trained[1], env["tmp"] / "dims")  # as if trained on data with 7-dimensional states
    state = json.loads((ckpt / "state.json").read_text())
    state["config"]["state_dim"] = 7
    (ckpt / "state.json").write_text(json.dumps(state))
    r = _upload(env, checkpoint_archive(ckpt))
    assert r.status_code == 422 and "state_dim/action_dim 7/2" in r.json()["detail"]
    del state["config"]["action_dim"]
    (ckpt / "state.json").write_text(json.dumps(state))
    r = _upload(env, checkpoint_archive(ckpt))
    assert r.status_code == 422 and "lacks positive integer state_dim/action_dim" in r.json()["detail"]
    r = _upload(env, b"not an archive")
    assert r.status_code == 422 and r.json()["type"] == "/problems/invalid-upload"
    r = _upload(env, checkpoint_archive(write_checkpoint(env["tmp"] / "ok")), dv="missing")
    assert r.status_code == 422 and r.json()["errors"][0]["location"] == ["body", "dataset_version_id"]
    model = env["client"].get(f"/v1/models/{env['model']['id']}", headers=env["tenant"].headers()).json()
    assert model["latest_version"] is None
