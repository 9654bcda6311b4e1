"""No orphaned personal data: a worker SIGKILLed between its result commit and the blob deletion leaves the
purged blobs (the forgotten trajectory's arrays, the old weights) recorded in ``blob_deletions``, and one sweep
removes them; a result write that fails after storing its blobs removes them before letting go of its locks. In
both cases the store ends with exactly the blobs some row references, all intact."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from worker_harness import (
    WorkerProcess,
    add_unlearn_job,
    job_row,
    seed,
    store_blobs,
    unlearn_config,
    wait_for,
    worker_settings,
)

from service.db import session_scope
from service.lineage import referenced_blobs
from service.models import BlobDeletion, DatasetVersion, ModelVersion
from service.queue import enqueue_job
from service.settings import Settings
from service.storage import ArtifactStore
from worker.runner import run_job
from worker.sweeper import sweep

FAST = unlearn_config({"steps": 1}, audit=False)


def _referenced(settings: Settings) -> set[str]:
    with session_scope(settings) as s:
        return referenced_blobs(s)


def _assert_clean(settings: Settings) -> None:
    store = ArtifactStore(settings.resolved_artifact_root)
    used = _referenced(settings)
    assert store_blobs(settings) == used, f"unreferenced blobs left: {sorted(store_blobs(settings) - used)}"
    for digest in used:
        store.verify(digest)


def test_kill_between_commit_and_blob_deletion_then_one_sweep_leaves_no_orphan(pg_settings: Settings,
                                                                               tmp_path: Path) -> None:
    settings = worker_settings(pg_settings)  # gc_min_age_s stays at its default (an hour): the blobs are young
    seeded = seed(settings)
    with session_scope(settings) as s:
        v1_blobs = set(s.get(DatasetVersion, seeded.dataset_version_id).bundle.values())
        m1_blobs = set(s.get(ModelVersion, seeded.model_version_id).bundle.values())
    _, job_id = add_unlearn_job(settings, seeded, ["traj-01"], config=FAST, method="finetune")
    marker = tmp_path / "committed"
    worker = WorkerProcess(settings, tmp_path, env={"RFF_TEST_PAUSE_AFTER_COMMIT": str(marker)}).start()
    try:
        enqueue_job(settings, job_id)
        wait_for(marker.exists, what="the result commit", on_timeout=worker.log_tail)
        worker.kill()  # SIGKILL: parent and child, after the commit, before any blob is deleted
    finally:
        worker.stop()
    assert job_row(settings, job_id).status == "succeeded"
    used = _referenced(settings)
    orphans = store_blobs(settings) - used
    # the purged version 1 (it holds traj-01's arrays) and the old weights are on disk, referenced by nothing
    assert orphans and orphans <= (v1_blobs | m1_blobs)
    assert v1_blobs - used <= orphans
    with session_scope(settings) as s:
        recorded = {r.digest for r in s.query(BlobDeletion)}
    assert recorded == orphans

    report = sweep(settings)
    assert sorted(report.blobs_collected) == sorted(orphans)
    _assert_clean(settings)
    with session_scope(settings) as s:
        assert s.query(BlobDeletion).count() == 0
    assert sweep(settings).blobs_collected == []  # nothing left for the next one


@pytest.mark.parametrize("backend", ["pg_settings", "sqlite_settings"])
def test_failed_result_write_removes_its_own_new_blobs(backend: str, request: pytest.FixtureRequest,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    settings = worker_settings(request.getfixturevalue(backend))
    seeded = seed(settings)
    before = store_blobs(settings)
    _, job_id = add_unlearn_job(settings, seeded, ["traj-02"], config=FAST, method="finetune")

    import worker.results

    def disk_full(*_: object, **__: object) -> None:  # the last write of the transaction, after both bundles
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(worker.results, "schedule_blob_deletions", disk_full)
    outcome = run_job(settings, job_id)
    assert outcome.action == "failed", outcome
    assert "No space left on device" in job_row(settings, job_id).error["detail"]
    assert store_blobs(settings) == before  # the new version's data and weights are gone again
    _assert_clean(settings)


def test_sweep_collects_old_orphans_and_spares_young_ones(sqlite_settings: Settings) -> None:
    settings = worker_settings(sqlite_settings, gc_min_age_s=600)
    seed(settings)
    store = ArtifactStore(settings.resolved_artifact_root)
    old = store.put_bytes(b"arrays of a write killed before its commit")
    young = store.put_bytes(b"a blob of an upload still in flight")
    past = os.path.getmtime(store.path_of(old)) - 3600
    os.utime(store.path_of(old), (past, past))
    report = sweep(settings)
    assert report.blobs_collected == [old]
    assert not store.exists(old) and store.exists(young)
    assert store_blobs(settings) - _referenced(settings) == {young}
