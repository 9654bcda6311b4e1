"""Every copy, with a real worker on the real PostgreSQL and Redis: one ID in four datasets of a tenant, one of them
with a trained model (and one with an older version already). The request, accepted by the API's intake, fans out
to the model's unlearning job and one purge job per model-less dataset; when all have run, no row of the ID is
active, every older version's bundle is emptied, the blobs are gone after the sweep, the certificates list all four
datasets and the model, and "where is this ID?" says nothing remains."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import func, select
from worker_harness import (
    WorkerProcess,
    count,
    seed,
    store_blobs,
    tiny_dataset,
    unlearn_config,
    wait_finished,
    wait_for,
    worker_settings,
)

from service.api.intake import Intake, accept_batch
from service.api.routes.deletion_requests import overall_status
from service.api.schemas import DeletionRequestCreate
from service.audit_log import verify_chain
from service.auth import Principal
from service.db import session_scope
from service.erasure.purge import purge_rows
from service.erasure.whereabouts import find_rows, whereabouts
from service.lineage import referenced_blobs, register_dataset_version, schedule_blob_deletions
from service.models import BlobDeletion, Certificate, Dataset, DatasetVersion, Job, Trajectory, TrajectoryStatus
from service.queue import enqueue_job
from service.storage import ArtifactStore
from worker.runner import run_job
from worker.sweeper import sweep


def test_a_request_purges_every_copy_of_an_id_in_four_datasets(pg_settings, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    settings = worker_settings(pg_settings)
    seeded = seed(settings)
    store = ArtifactStore(settings.resolved_artifact_root)
    target = "traj-01"
    dataset_ids = [seeded.dataset_id]
    with session_scope(settings) as s:
        for k in (1, 2, 3):
            ds = Dataset(tenant_id=seeded.tenant_id, name=f"copy-{k}")
            s.add(ds)
            s.flush()
            register_dataset_version(s, store, settings, tenant_id=seeded.tenant_id, dataset=ds,
                                     data=tiny_dataset(seed=10 + k), source_format="native", parent=None,
                                     job_id=None, actor="test")
            dataset_ids.append(ds.id)
        # copy-1 already has an older version: another trajectory was deleted from it before
        ds = s.get(Dataset, dataset_ids[1])
        other = s.execute(select(Trajectory).where(Trajectory.dataset_id == ds.id,
                                                   Trajectory.external_id == "traj-05")).scalar_one()
        schedule_blob_deletions(s, purge_rows(s, store, settings, tenant_id=seeded.tenant_id, dataset=ds,
                                              rows=[other], request_id=None, job_id=None,
                                              actor="test").doomed_blobs, job_id=None)
        old_blobs = {d for (bundle,) in s.execute(select(DatasetVersion.bundle).where(
            DatasetVersion.dataset_id.in_(dataset_ids))) for d in (bundle or {}).values()}
    with session_scope(settings) as s:
        before = whereabouts(s, find_rows(s, settings, tenant_id=seeded.tenant_id, trajectory_id=target),
                             trajectory_id=target, status_of=overall_status)
    assert len(before["datasets"]) == 4 and before["raw_data_remains"] and before["trained_weights_remain"]

    principal = Principal(key_id=seeded.api_key_id, tenant_id=seeded.tenant_id, scopes=frozenset({"requester"}))
    body = DeletionRequestCreate(trajectory_ids=[target], reason="GDPR Art. 17, every copy",
                                 method_config=unlearn_config()["method_config"])
    [outcome] = accept_batch(settings, [Intake(principal=principal, body=body, key=None, instance="/t")])
    assert not isinstance(outcome, BaseException), outcome
    jobs = outcome.jobs
    assert sorted(j.kind for j in jobs) == ["purge", "purge", "purge", "unlearn"]
    assert {j.model_id for j in jobs if j.kind == "unlearn"} == {seeded.model_id}
    request_id = jobs[0].deletion_request_id
    with session_scope(settings) as s:  # the worker's audit settings, as a request's method_config would give
        for job in s.execute(select(Job).where(Job.deletion_request_id == request_id)).scalars():
            if job.kind == "unlearn":
                job.config = unlearn_config()

    worker = WorkerProcess(settings, tmp_path).start()
    try:
        for job in jobs:
            enqueue_job(settings, job.id)
        finished = [wait_finished(settings, job.id, worker) for job in jobs]
    finally:
        worker.stop()
    assert [j.status for j in finished] == ["succeeded"] * 4, [j.error for j in finished]
    assert overall_status([j.status for j in finished]) == "succeeded"

    report = sweep(settings)
    with session_scope(settings) as s:
        rows = list(s.execute(select(Trajectory).where(Trajectory.tenant_id == seeded.tenant_id,
                                                       Trajectory.dataset_id.in_(dataset_ids))).scalars())
        mine = [t for t in rows if t.id_key in {d["id_key"] for d in before["datasets"]}]
        assert len(mine) == 4 and all(t.status == TrajectoryStatus.DELETED and t.external_id is None for t in mine)
        assert sum(t.status == TrajectoryStatus.ACTIVE for t in rows) == 4 * 12 - 4 - 1  # traj-05 of copy-1 too
        for ds in dataset_ids:
            versions = list(s.execute(select(DatasetVersion).where(DatasetVersion.dataset_id == ds)
                                      .order_by(DatasetVersion.version)).scalars())
            assert all(v.bundle is None for v in versions[:-1]) and versions[-1].bundle is not None
            assert len(versions) == (3 if ds == dataset_ids[1] else 2)
        certificates = list(s.execute(select(Certificate).where(Certificate.deletion_request_id == request_id))
                            .scalars())
        assert sorted(c.body["dataset"]["id"] for c in certificates) == sorted(dataset_ids)
        assert [c.body["model"]["id"] for c in certificates if c.body.get("model")] == [seeded.model_id]
        gone = old_blobs - referenced_blobs(s)
        after = whereabouts(s, find_rows(s, settings, tenant_id=seeded.tenant_id, trajectory_id=target),
                            trajectory_id=target, status_of=overall_status)
        assert verify_chain(s).ok
        assert s.execute(select(func.count()).select_from(Job).where(Job.deletion_request_id == request_id,
                                                                      Job.status != "succeeded")).scalar_one() == 0
    assert gone and not gone & store_blobs(settings), report
    assert after["raw_data_remains"] is False and after["trained_weights_remain"] is False
    [model] = [m for d in after["datasets"] for m in d["models"]]
    assert model["currently_trained_on"] is False and model["removed_in"]["deletion_request_id"] == request_id
    assert model["removed_in"]["certificate_id"] and model["removed_in"]["verdict"] is not None
    assert [r["status"] for r in after["deletion_requests"]] == ["succeeded"]


def _model_less(settings, seeded, name: str):  # type: ignore[no-untyped-def]
    """A dataset without a model (the tiny data under another seed) and a request's purge job for ``traj-02``."""
    store = ArtifactStore(settings.resolved_artifact_root)
    with session_scope(settings) as s:
        ds = Dataset(tenant_id=seeded.tenant_id, name=name)
        s.add(ds)
        s.flush()
        dv = register_dataset_version(s, store, settings, tenant_id=seeded.tenant_id, dataset=ds,
                                      data=tiny_dataset(seed=99), source_format="native", parent=None, job_id=None,
                                      actor="test")
        dataset_id, v1 = ds.id, set(dv.bundle.values())
    principal = Principal(key_id=seeded.api_key_id, tenant_id=seeded.tenant_id, scopes=frozenset({"requester"}))
    body = DeletionRequestCreate(trajectory_ids=["traj-02"], reason="r", dataset_id=dataset_id)
    [outcome] = accept_batch(settings, [Intake(principal=principal, body=body, key=None, instance="/t")])
    assert not isinstance(outcome, BaseException), outcome
    [job] = outcome.jobs
    assert job.kind == "purge"
    return dataset_id, v1, job.id


def test_a_worker_killed_after_a_purge_commits_leaves_the_blobs_to_the_sweeper(pg_settings, tmp_path: Path  # type: ignore[no-untyped-def]
                                                                               ) -> None:
    settings = worker_settings(pg_settings)
    seeded = seed(settings, with_model_version=False)
    _, v1, job_id = _model_less(settings, seeded, "orphan")
    marker = tmp_path / "committed"
    worker = WorkerProcess(settings, tmp_path, env={"RFF_TEST_PAUSE_AFTER_COMMIT": str(marker)}).start()
    try:
        enqueue_job(settings, job_id)
        wait_for(marker.exists, what="the purge commit", on_timeout=worker.log_tail)
        worker.kill()  # SIGKILL after the commit, before any blob is deleted
    finally:
        worker.stop()
    with session_scope(settings) as s:
        job = s.get(Job, job_id)
        assert job.status == "succeeded" and job.attempts == 1
        recorded = set(s.execute(select(BlobDeletion.digest).where(BlobDeletion.job_id == job_id)).scalars())
        doomed = v1 - referenced_blobs(s)
    assert doomed and recorded == doomed and doomed <= store_blobs(settings)
    report = sweep(settings)
    assert doomed <= set(report.blobs_collected) and not doomed & store_blobs(settings)
    assert count(settings, BlobDeletion) == 0


@pytest.mark.parametrize("backend", ["pg_settings", "sqlite_settings"])
def test_a_failed_purge_write_fails_the_job_and_removes_its_new_blobs(backend: str, request: pytest.FixtureRequest,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    settings = worker_settings(request.getfixturevalue(backend))
    seeded = seed(settings, with_model_version=False)
    dataset_id, v1, job_id = _model_less(settings, seeded, "orphan")
    before = store_blobs(settings)

    import worker.purge

    def disk_full(*_: object, **__: object) -> None:  # the last write of the transaction, after the new bundle
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(worker.purge, "schedule_blob_deletions", disk_full)
    outcome = run_job(settings, job_id)
    assert outcome.action == "failed", outcome
    with session_scope(settings) as s:
        job = s.get(Job, job_id)
        assert job.status == "failed" and "No space left on device" in job.error["detail"]
        versions = s.execute(select(DatasetVersion).where(DatasetVersion.dataset_id == dataset_id)).scalars().all()
        assert [v.version for v in versions] == [1] and versions[0].bundle is not None  # nothing purged
        assert s.execute(select(func.count()).select_from(Trajectory).where(
            Trajectory.dataset_id == dataset_id, Trajectory.status == TrajectoryStatus.ACTIVE)).scalar_one() == 12
    assert store_blobs(settings) == before and v1 <= before  # the new version's blobs are gone again
