"""service.lineage on real PostgreSQL: dataset versions and membership, trajectory resolution, model lineage and
aliases, and a purge that removes the raw data of every superseded version."""

from __future__ import annotations

import io
import tarfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
from test_api_support import write_checkpoint

from rff_core.data import Episode, TrajectoryDataset
from rff_core.data.formats import to_npz
from service import lineage
from service.audit_log import verify_chain
from service.db import session_scope
from service.models import AliasMove, AuditEvent, Dataset, Model, ModelAlias, Tenant, TrajectoryStatus
from service.storage import ArtifactStore


def _dataset(n: int = 6) -> TrajectoryDataset:
    rng = np.random.default_rng(0)
    eps = []
    for k in range(n):
        length = 5 + k
        obs = rng.normal(size=(length + 1, 3)).astype(np.float32)
        timeouts = np.zeros(length, dtype=bool)
        timeouts[-1] = True
        eps.append(Episode(observations=obs[:-1], actions=rng.uniform(-1, 1, (length, 2)).astype(np.float32),
                           rewards=np.ones(length, np.float32), next_observations=obs[1:],
                           terminals=np.zeros(length, dtype=bool), timeouts=timeouts, id=f"user-{k}", task=k % 2))
    return TrajectoryDataset.from_episodes("lineage", "HalfCheetah-v5", eps)


def _checkpoint(root: Path, seed: int) -> Path:
    """A structurally valid checkpoint for this test's 3/2-dimensional data (built without torch)."""
    return write_checkpoint(root, seed=seed, obs_dim=3, act_dim=2)


@pytest.fixture
def world(pg_settings, tmp_path: Path):  # type: ignore[no-untyped-def]
    store = ArtifactStore(pg_settings.resolved_artifact_root)
    path = to_npz(_dataset(), tmp_path / "upload.npz")
    data = lineage.import_dataset_file(path, "npz", "drives")
    with session_scope(pg_settings) as s:
        tenant = Tenant(name="acme")
        s.add(tenant)
        s.flush()
        ds = Dataset(tenant_id=tenant.id, name="drives")
        s.add(ds)
        s.flush()
        v1 = lineage.register_dataset_version(s, store, pg_settings, tenant_id=tenant.id, dataset=ds, data=data,
                                              source_format="npz", parent=None, job_id=None, actor="key:t")
        ids = (tenant.id, ds.id, v1.id)
    return store, ids


def test_register_resolve_and_membership(pg_settings, world) -> None:  # type: ignore[no-untyped-def]
    store, (tenant_id, _, v1_id) = world
    with session_scope(pg_settings) as s:
        v1 = s.get(lineage.DatasetVersion, v1_id)
        members = lineage.dataset_version_members(s, v1)
        assert [t.external_id for t in members] == [f"user-{k}" for k in range(6)]
        assert all(t.id_key != t.external_id and len(t.id_key) == 64 for t in members)
        res = lineage.resolve_trajectories(s, pg_settings, tenant_id=tenant_id, ids=["user-1", "ghost", "user-1"])
        assert [t.external_id for t in res.found] == ["user-1"] and res.unknown == ["ghost"]
        other = lineage.resolve_trajectories(s, pg_settings, tenant_id="another-tenant", ids=["user-1"])
        assert other.unknown == ["user-1"] and not other.found
        with lineage.materialize_dataset_version(store, v1) as d:
            assert TrajectoryDataset.load(d).equals(_dataset().with_name("drives"))


def test_model_lineage_aliases_and_purge(pg_settings, world, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    store, (tenant_id, ds_id, v1_id) = world
    with session_scope(pg_settings) as s:
        model = Model(tenant_id=tenant_id, name="policy")
        s.add(model)
        s.flush()
        v1 = s.get(lineage.DatasetVersion, v1_id)
        m1 = lineage.register_model_version(s, store, pg_settings, tenant_id=tenant_id, model=model,
                                            checkpoint_dir=_checkpoint(tmp_path / "c1", 1), parent=None,
                                            dataset_version=v1, method="train", config={}, holdout_ids=["user-5"],
                                            job_id=None, actor="key:t")
        assert s.get(ModelAlias, (model.id, "production")).model_version_id == m1.id
        assert lineage.holdout_ids_for_version(s, m1) == ("user-5",)
        found = lineage.resolve_trajectories(s, pg_settings, tenant_id=tenant_id, ids=["user-2"]).found
        assert [mv.id for mv in lineage.current_versions_holding(s, tenant_id=tenant_id, trajectories=found)] == [
            m1.id]
        old_blobs = set(v1.bundle.values()) | set(m1.bundle.values())
        # the unlearning job's writes: retained data as version 2, new model version, purge
        retained = _dataset().with_name("drives").without(["user-2"])
        v2 = lineage.register_dataset_version(s, store, pg_settings, tenant_id=tenant_id, dataset=s.get(Dataset, ds_id),
                                              data=retained, source_format="derived", parent=v1, job_id=None,
                                              actor="job:x")
        m2 = lineage.register_model_version(s, store, pg_settings, tenant_id=tenant_id, model=model,
                                            checkpoint_dir=_checkpoint(tmp_path / "c2", 2), parent=m1,
                                            dataset_version=v2, method="rff", config={}, holdout_ids=["user-5"],
                                            job_id="job-x", actor="job:x")
        doomed = lineage.purge_trajectories(s, store, pg_settings, tenant_id=tenant_id, dataset=s.get(Dataset, ds_id),
                                            trajectories=found, new_version=v2, request_id=None, job_id=None,
                                            actor="job:x", superseded_models=[m1])
        assert set(doomed) == old_blobs - set(v2.bundle.values()) - set(m2.bundle.values())
        assert m2.version == 2 and m2.parent_version_id == m1.id
        assert s.get(ModelAlias, (model.id, "production")).model_version_id == m2.id
        assert [(a.from_version_id, a.to_version_id) for a in s.query(AliasMove).order_by(AliasMove.moved_at)] == [
            (None, m1.id), (m1.id, m2.id)]
        moved = s.query(AuditEvent).filter_by(event_type="model.alias_moved").order_by(AuditEvent.seq).all()
        assert [(e.job_id, e.actor) for e in moved] == [(None, "key:t"), ("job-x", "job:job-x")]
        t = found[0]
        assert t.status == TrajectoryStatus.DELETED and t.external_id is None and t.deleted_in_version_id == v2.id
        assert v1.bundle is None and v1.purged_at is not None and m1.bundle == {}
        # user-2 is a member of v1 (history) but not of v2
        assert "user-2" not in [x.external_id for x in lineage.dataset_version_members(s, v2)]
        res = lineage.resolve_trajectories(s, pg_settings, tenant_id=tenant_id, ids=["user-2"])
        assert res.deleted_ids == ["user-2"] and not res.found
        assert lineage.current_versions_holding(s, tenant_id=tenant_id, trajectories=found) == []
    store.delete(doomed)
    assert not any(store.exists(d) for d in doomed)
    with session_scope(pg_settings) as s:
        with pytest.raises(lineage.LineageError, match="purged"), lineage.materialize_dataset_version(
                store, s.get(lineage.DatasetVersion, v1_id)):
            pass
        assert verify_chain(s).ok


def test_bad_uploads_are_refused_with_the_reason(tmp_path: Path) -> None:
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(lineage.DatasetImportError, match="cannot read the upload as npz"):
        lineage.import_dataset_file(bad, "npz", "x")
    with pytest.raises(lineage.DatasetImportError, match="unknown dataset format"):
        lineage.import_dataset_file(bad, "csv", "x")
    evil = tmp_path / "evil.tar"
    with tarfile.open(evil, "w") as tf:
        info = tarfile.TarInfo("../escape.txt")
        info.size = 2
        tf.addfile(info, io.BytesIO(b"hi"))
    with pytest.raises(lineage.DatasetImportError, match="unsafe path"):
        lineage.import_dataset_file(evil, "native", "x")
    assert not (tmp_path.parent / "escape.txt").exists()
    native = tmp_path / "native.zip"
    saved = _dataset().save(tmp_path / "ds")
    with zipfile.ZipFile(native, "w") as zf:
        for f in saved.iterdir():
            zf.write(f, f"ds/{f.name}")
    assert lineage.import_dataset_file(native, "native", "renamed").name == "renamed"
    ckpt = _checkpoint(tmp_path / "ck", 3)
    (ckpt / "weights.safetensors").write_bytes(b"\x00" * 16)
    with pytest.raises(lineage.LineageError, match=r"invalid safetensors header|does not match"):
        lineage.validate_checkpoint_dir(ckpt)


def test_garbage_collection_removes_only_old_unreferenced_blobs(pg_settings, world) -> None:  # type: ignore[no-untyped-def]
    import os
    import time

    store, (_, _, v1_id) = world
    orphan_old = store.put_bytes(b"raw trajectory bytes of a rolled-back upload")
    orphan_new = store.put_bytes(b"blob of a registration still in flight")
    old = time.time() - 7200
    os.utime(store.path_of(orphan_old), (old, old))
    with session_scope(pg_settings) as s:
        used = set(s.get(lineage.DatasetVersion, v1_id).bundle.values())
        for digest in used:
            os.utime(store.path_of(digest), (old, old))
        assert lineage.collect_garbage(s, store, min_age_s=3600) == [orphan_old]
    assert not store.exists(orphan_old) and store.exists(orphan_new)
    assert all(store.exists(d) for d in used)


def test_registering_trajectories_refreshes_the_planners_statistics(pg_settings, world) -> None:  # type: ignore[no-untyped-def]
    from sqlalchemy import text

    with session_scope(pg_settings) as s:  # a fresh database: only an explicit ANALYZE sets last_analyze
        analyzed, rows = s.execute(text(
            "SELECT s.last_analyze, c.reltuples FROM pg_stat_user_tables s JOIN pg_class c ON c.oid = s.relid "
            "WHERE s.relname = 'trajectories'")).one()
    assert analyzed is not None and rows == 6


def test_a_derived_version_extends_the_newest_version_only(pg_settings, world) -> None:  # type: ignore[no-untyped-def]
    """Two derivations from version 1 would fork the line (what per-model derivation did): the second is refused,
    and content equal to the newest version's is the newest version itself."""
    store, (tenant_id, ds_id, v1_id) = world
    full = _dataset().with_name("drives")
    with session_scope(pg_settings) as s:
        ds, v1 = s.get(Dataset, ds_id), s.get(lineage.DatasetVersion, v1_id)
        v2 = lineage.register_dataset_version(s, store, pg_settings, tenant_id=tenant_id, dataset=ds,
                                              data=full.without(["user-1"]), source_format="derived", parent=v1,
                                              job_id=None, actor="job:a")
        with pytest.raises(lineage.LineageError, match=r"extends the line's newest version \(2\), not version 1"):
            lineage.register_dataset_version(s, store, pg_settings, tenant_id=tenant_id, dataset=ds,
                                             data=full.without(["user-2"]), source_format="derived", parent=v1,
                                             job_id=None, actor="job:b")
        same = lineage.register_dataset_version(s, store, pg_settings, tenant_id=tenant_id, dataset=ds,
                                                data=full.without(["user-1"]), source_format="derived", parent=v2,
                                                job_id=None, actor="job:b")
        assert same.id == v2.id
        assert lineage.newest_dataset_version(s, ds_id).id == v2.id
        # the row of user-1 left the line at version 2: a model still on version 1 would have to catch up on it
        row = next(t for t in lineage.dataset_version_members(s, v1) if t.external_id == "user-1")
        row.deleted_in_version_id = v2.id
        s.flush()
        assert [t.external_id for t in lineage.left_line(s, v1)] == ["user-1"]
        assert lineage.left_line(s, v2) == []
