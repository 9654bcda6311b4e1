"""``GET /v1/datasets/{id}/export`` on PostgreSQL and the embedded SQLite: the dataset's current content as one NPZ
that rff_core's loader reads back trajectory for trajectory and that ``POST /v1/datasets`` takes back; purged
trajectories absent; a dataset purged entirely is 410; another tenant's dataset 404; operator scope; an audit
event per export (none for a 304); a weak ETag of the version's content, answered 304 before any work."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import select
from test_api_support import make_client, make_dataset, make_tenant, npz_bytes, upload_npz

from rff_core.data.formats import from_npz
from service.audit_chainer import chain_all
from service.db import session_scope
from service.models import AuditEvent
from service.problems import PROBLEM_JSON
from service.security import trajectory_key
from service.settings import Settings

SMALL = ["alice/ep-1", "alice/ep-2", "bob/ep-1", "carol/ep-1"]
LARGE = [f"fleet/run-{i:03d}" for i in range(300)]  # well over one 64 KiB chunk: the answer is streamed


@pytest.fixture(params=["pg_settings", "sqlite_settings"])
def env(request: pytest.FixtureRequest):  # type: ignore[no-untyped-def]
    settings: Settings = request.getfixturevalue(request.param)
    client, _ = make_client(settings)
    return client, make_tenant(settings), settings


def _export(client, tenant, dataset_id: str, tmp_path: Path, scope: str = "operator", **headers):  # type: ignore[no-untyped-def]
    r = client.get(f"/v1/datasets/{dataset_id}/export", headers={**tenant.headers(scope), **headers})
    path = tmp_path / f"export-{dataset_id}.npz"
    if r.status_code == 200:
        path.write_bytes(r.content)
    return r, path


def _exports(settings: Settings, tenant_id: str) -> list[AuditEvent]:
    chain_all(settings)
    with session_scope(settings) as s:
        rows = s.execute(select(AuditEvent).where(AuditEvent.tenant_id == tenant_id,
                                                  AuditEvent.event_type == "dataset.exported")
                         .order_by(AuditEvent.seq)).scalars().all()
        s.expunge_all()
        return list(rows)


@pytest.mark.parametrize("ids", [SMALL, LARGE], ids=["small", "streamed"])
def test_export_round_trips_through_the_loader_and_the_upload(env, tmp_path, ids) -> None:  # type: ignore[no-untyped-def]
    client, tenant, settings = env
    ds = upload_npz(client, tenant, tmp_path, "teleop", ids, tasks=[i % 3 for i in range(len(ids))])
    r, path = _export(client, tenant, ds["id"], tmp_path)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/octet-stream"
    assert 'filename="teleop-v1.npz"' in r.headers["content-disposition"]
    assert r.headers["etag"].startswith('W/"') and r.headers["cache-control"] == "private, no-cache"
    assert r.headers["x-rff-dataset-version-id"] == ds["latest_version"]["id"]
    assert r.headers["x-rff-dataset-version"] == "1" and r.headers["x-rff-trajectories"] == str(len(ids))

    exported = from_npz(path)  # verified against its manifest's content hashes
    original = make_dataset(ids, name="teleop", tasks=[i % 3 for i in range(len(ids))])
    assert exported.ids == original.ids and exported.env_id == "HalfCheetah-v5"
    assert exported.content_hashes() == original.content_hashes()
    assert exported.fingerprint() == original.fingerprint()
    assert [i.task for i in exported.infos] == [i.task for i in original.infos]

    again = client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": "npz", "name": "copy"},
                        files={"file": ("teleop-v1.npz", path.read_bytes())})
    assert again.status_code == 201, again.text
    assert again.json()["latest_version"]["fingerprint"] == ds["latest_version"]["fingerprint"]
    listed = client.get(f"/v1/datasets/{again.json()['id']}/trajectories", params={"page_size": 500},
                        headers=tenant.headers("auditor")).json()["items"]
    assert [t["trajectory_id"] for t in listed] == ids

    event, = _exports(settings, tenant.id)
    assert event.actor.startswith("key:") and event.payload["dataset_id"] == ds["id"]
    assert event.payload["dataset_version_id"] == ds["latest_version"]["id"] and event.payload["format"] == "npz"
    assert event.payload["num_trajectories"] == len(ids) and event.payload["bytes"] == len(path.read_bytes())
    assert sorted(event.trajectory_keys) == sorted(trajectory_key(settings.secret_key, ds["id"], i) for i in ids)
    assert list((settings.resolved_artifact_root / "tmp").iterdir()) == []  # the archive went with the answer


def test_purged_trajectories_are_absent_and_a_deleted_dataset_is_gone(env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    client, tenant, settings = env
    ds = upload_npz(client, tenant, tmp_path, "teleop", SMALL)
    first, _ = _export(client, tenant, ds["id"], tmp_path)
    assert first.status_code == 200
    deleted = client.delete(f"/v1/datasets/{ds['id']}/trajectories/bob/ep-1", headers=tenant.headers("operator"))
    assert deleted.status_code == 200, deleted.text

    r, path = _export(client, tenant, ds["id"], tmp_path)
    assert r.status_code == 200 and r.headers["x-rff-dataset-version"] == "2"
    assert r.headers["etag"] != first.headers["etag"]  # new content, new ETag
    exported = from_npz(path)
    assert list(exported.ids) == ["alice/ep-1", "alice/ep-2", "carol/ep-1"]
    assert b"bob/ep-1" not in path.read_bytes()
    assert exported.content_hashes() == {k: v for k, v in make_dataset(SMALL).content_hashes().items()
                                         if k != "bob/ep-1"}
    events = _exports(settings, tenant.id)
    assert len(events) == 2 and events[1].payload["version"] == 2
    assert trajectory_key(settings.secret_key, ds["id"], "bob/ep-1") not in events[1].trajectory_keys
    assert len(events[1].trajectory_keys) == 3

    assert client.delete(f"/v1/datasets/{ds['id']}", headers=tenant.headers("operator")).status_code == 200
    gone, _ = _export(client, tenant, ds["id"], tmp_path)
    assert gone.status_code == 410 and gone.headers["content-type"] == PROBLEM_JSON
    assert gone.json()["type"] == "/problems/dataset-deleted" and gone.json()["dataset_id"] == ds["id"]
    assert len(_exports(settings, tenant.id)) == 2  # nothing left, nothing audited


def test_conditional_export_answers_304_without_an_event(env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    client, tenant, settings = env
    ds = upload_npz(client, tenant, tmp_path, "teleop", SMALL)
    r, _ = _export(client, tenant, ds["id"], tmp_path)
    etag = r.headers["etag"]
    again, _ = _export(client, tenant, ds["id"], tmp_path, **{"If-None-Match": etag})
    assert again.status_code == 304 and again.content == b"" and again.headers["etag"] == etag
    strong_form, _ = _export(client, tenant, ds["id"], tmp_path, **{"If-None-Match": etag.removeprefix("W/")})
    assert strong_form.status_code == 304  # If-None-Match compares weakly
    other, _ = _export(client, tenant, ds["id"], tmp_path, **{"If-None-Match": '"something-else"'})
    assert other.status_code == 200
    assert len(_exports(settings, tenant.id)) == 2  # the two 200s; the 304s sent nothing


def test_scope_and_tenancy(env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    client, tenant, settings = env
    ds = upload_npz(client, tenant, tmp_path, "teleop", SMALL)
    for scope in ("requester", "auditor"):
        refused, _ = _export(client, tenant, ds["id"], tmp_path, scope=scope)
        assert refused.status_code == 403 and refused.json()["type"] == "/problems/forbidden"
    assert client.get(f"/v1/datasets/{ds['id']}/export").status_code == 401
    stranger = make_tenant(settings)
    foreign, _ = _export(client, stranger, ds["id"], tmp_path)
    assert foreign.status_code == 404 and foreign.json()["type"] == "/problems/not-found"
    missing, _ = _export(client, tenant, "no-such-dataset", tmp_path)
    assert missing.status_code == 404
    assert _exports(settings, tenant.id) == [] and _exports(settings, stranger.id) == []
    admin, _ = _export(client, tenant, ds["id"], tmp_path, scope="admin")
    assert admin.status_code == 200


def test_openapi_documents_the_export(env) -> None:  # type: ignore[no-untyped-def]
    client, _, _ = env
    op = client.get("/openapi.json").json()["paths"]["/v1/datasets/{dataset_id}/export"]["get"]
    assert op["operationId"] == "exportDataset"
    ok = op["responses"]["200"]
    assert ok["content"]["application/octet-stream"]["schema"] == {"type": "string", "format": "binary"}
    assert {"ETag", "X-RFF-Dataset-Version", "X-RFF-Trajectories"} <= set(ok["headers"])
    assert {"304", "401", "403", "404", "410"} <= set(op["responses"])


def test_npz_bytes_helper_matches_make_dataset(tmp_path) -> None:
    # The round trips above compare the export with make_dataset: the upload helper must write exactly that.
    path = tmp_path / "u.npz"
    path.write_bytes(npz_bytes(tmp_path, SMALL, name="teleop"))
    assert from_npz(path).fingerprint() == make_dataset(SMALL, name="teleop").fingerprint()


def test_an_export_whose_blobs_vanish_retries_then_gives_up(env, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """A purge that commits while the archive is written takes the version's blobs: the route writes the line's head
    again (here: the same version, its blobs back), and after three such losses answers 409 with nothing audited."""
    from service.api.routes import datasets as routes

    client, tenant, settings = env
    ds = upload_npz(client, tenant, tmp_path, "teleop", SMALL)
    real = routes._write_export
    calls: list[int] = []

    def flaky(store, version, path):  # type: ignore[no-untyped-def]
        calls.append(1)
        return None if len(calls) == 1 else real(store, version, path)

    monkeypatch.setattr(routes, "_write_export", flaky)
    r, path = _export(client, tenant, ds["id"], tmp_path)
    assert r.status_code == 200 and len(calls) == 2 and list(from_npz(path).ids) == SMALL
    assert len(_exports(settings, tenant.id)) == 1

    monkeypatch.setattr(routes, "_write_export", lambda store, version, path: None)
    given_up, _ = _export(client, tenant, ds["id"], tmp_path)
    assert given_up.status_code == 409 and given_up.json()["type"] == "/problems/conflict"
    assert len(_exports(settings, tenant.id)) == 1
    assert list((settings.resolved_artifact_root / "tmp").iterdir()) == []
