""""Forget me everywhere": one request, two models trained on the same dataset version, one job each. The first
job takes the trajectories out of the dataset's line but must not purge the data the second model still needs;
the second job unlearns its model, lands on the same derived dataset version, and only then is the raw data
purged."""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import select
from worker_harness import (
    WorkerProcess,
    job_row,
    seed,
    store_blobs,
    trained_checkpoint,
    unlearn_config,
    wait_finished,
    worker_settings,
)

from service.audit_log import verify_chain
from service.db import session_scope
from service.lineage import register_model_version
from service.models import (
    Certificate,
    DatasetVersion,
    DeletionRequest,
    DeletionRequestTrajectory,
    Job,
    Model,
    ModelVersion,
    Trajectory,
    TrajectoryStatus,
    utcnow,
)
from service.queue import enqueue_job
from service.storage import ArtifactStore


def test_one_request_over_two_models_unlearns_both_then_purges(pg_settings, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    settings = worker_settings(pg_settings)
    seeded = seed(settings)
    store = ArtifactStore(settings.resolved_artifact_root)
    trained = trained_checkpoint()
    forget = ["traj-01", "traj-03"]
    with session_scope(settings) as s:
        dv1 = s.get(DatasetVersion, seeded.dataset_version_id)
        second = Model(tenant_id=seeded.tenant_id, name="second-policy")
        s.add(second)
        s.flush()
        register_model_version(s, store, settings, tenant_id=seeded.tenant_id, model=second,
                               checkpoint_dir=trained.path, parent=None, dataset_version=dv1, method="train",
                               config={"agent": trained.config}, holdout_ids=trained.holdout_ids, job_id=None,
                               actor="test")
        v1_blobs = set(dv1.bundle.values())
        rows = s.execute(select(Trajectory).where(Trajectory.dataset_id == seeded.dataset_id,
                                                  Trajectory.external_id.in_(forget))).scalars().all()
        request = DeletionRequest(tenant_id=seeded.tenant_id, api_key_id=seeded.api_key_id, reason="everywhere",
                                  model_id=None, method="rff", method_config={}, num_trajectories=2)
        s.add(request)
        s.flush()
        s.add_all([DeletionRequestTrajectory(request_id=request.id, trajectory_id=r.id) for r in rows])
        jobs = [Job(tenant_id=seeded.tenant_id, kind="unlearn", deletion_request_id=request.id, model_id=m,
                    dataset_version_id=dv1.id, method="rff", config=unlearn_config(), enqueued_at=utcnow())
                for m in (seeded.model_id, second.id)]
        s.add_all(jobs)
        s.flush()
        job_ids, request_id, second_id = [j.id for j in jobs], request.id, second.id

    worker = WorkerProcess(settings, tmp_path).start()
    try:
        enqueue_job(settings, job_ids[0])
        first = wait_finished(settings, job_ids[0], worker)
        assert first.status == "succeeded", first.error
        with session_scope(settings) as s:
            # the second model still trains on version 1: its data and the raw IDs must survive
            assert s.get(DatasetVersion, seeded.dataset_version_id).bundle is not None
            rows = s.execute(select(Trajectory).where(Trajectory.dataset_id == seeded.dataset_id,
                                                      Trajectory.external_id.in_(forget))).scalars().all()
            assert len(rows) == 2 and all(r.status == TrajectoryStatus.ACTIVE and r.deleted_in_version_id for r in rows)
        assert v1_blobs <= store_blobs(settings)

        enqueue_job(settings, job_ids[1])
        done = wait_finished(settings, job_ids[1], worker)
        assert done.status == "succeeded", done.error
    finally:
        worker.stop()

    with session_scope(settings) as s:
        a = s.get(ModelVersion, job_row(settings, job_ids[0]).output_version_id)
        b = s.get(ModelVersion, done.output_version_id)
        assert a.model_id == seeded.model_id and b.model_id == second_id and b.version == 2
        # both land on the same derived dataset version (the line stays linear)
        assert a.dataset_version_id == b.dataset_version_id
        versions = s.execute(select(DatasetVersion).where(DatasetVersion.dataset_id == seeded.dataset_id)
                             .order_by(DatasetVersion.version)).scalars().all()
        assert [v.version for v in versions] == [1, 2] and versions[0].bundle is None
        rows = s.execute(select(Trajectory).where(Trajectory.id.in_(
            select(DeletionRequestTrajectory.trajectory_id).where(
                DeletionRequestTrajectory.request_id == request_id)))).scalars().all()
        assert all(r.status == TrajectoryStatus.DELETED and r.external_id is None for r in rows)
        bodies = [c.body for c in s.query(Certificate).filter_by(deletion_request_id=request_id)]
        assert len(bodies) == 2
        assert verify_chain(s).ok
    assert not v1_blobs & store_blobs(settings)
