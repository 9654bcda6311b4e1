"""The service on an S3 artifact store (moto in server mode): an API upload's bundle lands in the bucket and
nothing of it stays on the API machine, and garbage collection lists and deletes through the same store."""

from __future__ import annotations

import time
from pathlib import Path

from test_api_support import make_client, make_tenant, npz_bytes

from service.db import session_scope
from service.lineage import collect_garbage, referenced_blobs
from service.models import DatasetVersion
from service.storage import ArtifactStore

IDS = ["alice/ep-1", "bob/ep-1", "carol/ep-1"]


def test_api_upload_writes_the_bundle_to_the_object_store(s3_settings, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    settings = s3_settings
    client, _ = make_client(settings)
    tenant = make_tenant(settings)
    r = client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": "npz", "name": "cheetah"},
                    files={"file": ("../../etc/passwd", npz_bytes(tmp_path, IDS))})
    assert r.status_code == 201, r.text
    with session_scope(settings) as s:
        bundle = s.get(DatasetVersion, r.json()["latest_version"]["id"]).bundle
    # a second machine with only the settings (its own scratch) reads every blob, verified
    other = ArtifactStore.from_settings(settings.model_copy(update={"scratch_dir": tmp_path / "other-host"}))
    assert other.remote and {d for d, _ in other.blobs()} == set(bundle.values())
    out = other.materialize(bundle, other.scratch / "dataset")
    assert sorted(p.name for p in out.iterdir()) == sorted(bundle)
    # the API machine kept nothing: no local store, an empty scratch
    assert not settings.resolved_artifact_root.exists()
    assert [p for p in settings.resolved_scratch_dir.rglob("*") if p.is_file()] == []


def test_garbage_collection_on_the_object_store(s3_settings, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    settings = s3_settings
    client, _ = make_client(settings)
    tenant = make_tenant(settings)
    r = client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": "npz", "name": "cheetah"},
                    files={"file": ("d.npz", npz_bytes(tmp_path, IDS))})
    assert r.status_code == 201, r.text
    store = ArtifactStore.from_settings(settings)
    orphan = store.put_bytes(b'{"rolled back": "registration"}')
    with session_scope(settings) as s:
        used = referenced_blobs(s)
        assert collect_garbage(s, store, min_age_s=3600) == []  # too young
        time.sleep(1.1)  # S3's LastModified has a resolution of one second
        assert collect_garbage(s, store, min_age_s=0) == [orphan]
    assert {d for d, _ in store.blobs()} == used
