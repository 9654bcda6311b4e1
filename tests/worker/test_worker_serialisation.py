"""Requests for the same model keep its lineage a line: identical ones are merged into one run, different ones run
one after the other (each rebased on the newest version), and a job waits while another holds the model."""

from __future__ import annotations

from datetime import timedelta
from pathlib import Path

from sqlalchemy import select
from worker_harness import (
    IDS,
    TINY_RFF,
    WorkerProcess,
    add_unlearn_job,
    job_row,
    seed,
    wait_finished,
    wait_for,
    worker_settings,
)

from service.audit_log import verify_chain
from service.db import session_scope
from service.models import AuditEvent, Certificate, DatasetVersion, Job, ModelVersion, Trajectory, utcnow
from service.queue import enqueue_job
from service.security import trajectory_key


def test_identical_requests_merge_and_different_ones_serialise(pg_settings, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    settings = worker_settings(pg_settings)
    seeded = seed(settings)
    # API-shaped job configs: the plain method config (the audit and evaluation defaults come from the settings)
    same = dict(TINY_RFF)
    other = {**TINY_RFF, "steps": 3}
    r1, j1 = add_unlearn_job(settings, seeded, ["traj-00"], config=same)
    r2, j2 = add_unlearn_job(settings, seeded, ["traj-01", "traj-02"], config=same)
    r3, j3 = add_unlearn_job(settings, seeded, ["traj-05"], config=other)
    worker = WorkerProcess(settings, tmp_path).start()
    try:
        for job_id in (j1, j2, j3):
            enqueue_job(settings, job_id)
        jobs = {j: wait_finished(settings, j, worker, timeout=120) for j in (j1, j2, j3)}
        wait_for(lambda: len(worker.task_results()) >= 3, timeout=30, what="all three deliveries",
                 on_timeout=worker.log_tail)
    finally:
        worker.stop()
    assert all(j.status == "succeeded" for j in jobs.values()), ([j.error for j in jobs.values()], worker.log_tail())
    # j2 rode on j1's run: same output version, its own certificate; its own message then did nothing
    assert jobs[j2].merged_into_job_id == j1 and jobs[j1].merged_into_job_id is None
    assert jobs[j2].output_version_id == jobs[j1].output_version_id
    assert jobs[j1].result["merged_job_ids"] == [j2] and jobs[j2].result["run_job_id"] == j1
    assert any("'action': 'skip'" in r and j2 in r for r in worker.task_results())
    # j3 (another config) ran after, rebased on the version j1 produced
    assert jobs[j3].merged_into_job_id is None and jobs[j3].base_version_id == jobs[j1].output_version_id

    with session_scope(settings) as s:
        versions = s.execute(select(ModelVersion).where(ModelVersion.model_id == seeded.model_id)
                             .order_by(ModelVersion.version)).scalars().all()
        assert [v.version for v in versions] == [1, 2, 3]
        assert [v.parent_version_id for v in versions] == [None, versions[0].id, versions[1].id]
        assert versions[1].id == jobs[j1].output_version_id and versions[2].id == jobs[j3].output_version_id
        dvs = s.execute(select(DatasetVersion).where(DatasetVersion.dataset_id == seeded.dataset_id)
                        .order_by(DatasetVersion.version)).scalars().all()
        assert [d.parent_version_id for d in dvs] == [None, dvs[0].id, dvs[1].id]
        assert [v.dataset_version_id for v in versions] == [d.id for d in dvs]
        assert [d.num_trajectories for d in dvs] == [len(IDS), len(IDS) - 3, len(IDS) - 4]
        assert [d.bundle is None for d in dvs] == [True, True, False]  # only the newest data remains
        deleted_in = dict(s.execute(select(Trajectory.id_key, Trajectory.deleted_in_version_id)
                                    .where(Trajectory.status == "deleted")).all())
        key = lambda i: trajectory_key(settings.secret_key, seeded.dataset_id, i)  # noqa: E731
        assert deleted_in == {key("traj-00"): dvs[1].id, key("traj-01"): dvs[1].id, key("traj-02"): dvs[1].id,
                              key("traj-05"): dvs[2].id}
        certs = {c.job_id: c for c in s.execute(select(Certificate)).scalars()}
        assert set(certs) == {j1, j2, j3}
        assert certs[j1].body["trajectories"]["keyed_hashes"] == [key("traj-00")]
        assert certs[j2].body["trajectories"]["keyed_hashes"] == sorted([key("traj-01"), key("traj-02")])
        assert certs[j2].deletion_request_id == r2 and certs[j2].body["job"]["run_job_id"] == j1
        assert certs[j1].body["model"]["after"] == certs[j2].body["model"]["after"]
        assert certs[j3].body["model"]["before"]["version_id"] == versions[1].id
        assert certs[j3].deletion_request_id == r3 and certs[j1].deletion_request_id == r1
        assert len({c.audit_seq for c in certs.values()}) == 3  # one anchoring event each
        merged = s.execute(select(AuditEvent).where(AuditEvent.event_type == "job.merged")).scalars().all()
        assert [(e.job_id, e.payload["merged_into_job_id"]) for e in merged] == [(j2, j1)]
        assert verify_chain(s).ok


def test_job_waits_while_another_job_holds_the_model(pg_settings, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    settings = worker_settings(pg_settings)
    seeded = seed(settings)
    # another worker (elsewhere) is running a job on this model under a live lease
    with session_scope(settings) as s:
        holder = Job(tenant_id=seeded.tenant_id, kind="unlearn", model_id=seeded.model_id, method="rff",
                     config={}, status="running", phase="unlearning", attempts=1, lease_owner="elsewhere:1:t",
                     lease_expires_at=utcnow() + timedelta(minutes=5), started_at=utcnow())
        s.add(holder)
        s.flush()
        holder_id = holder.id
    _, job_id = add_unlearn_job(settings, seeded, ["traj-06"])
    worker = WorkerProcess(settings, tmp_path).start()
    try:
        enqueue_job(settings, job_id)
        wait_for(lambda: sum("'action': 'defer'" in r for r in worker.task_results()) >= 2, timeout=60,
                 what="the job to be deferred twice", on_timeout=worker.log_tail)
        waiting = job_row(settings, job_id)
        assert waiting.status == "pending" and waiting.attempts == 0 and waiting.lease_owner is None
        assert waiting.base_version_id is None  # not rebased or leased while it waits
        with session_scope(settings) as s:  # the other job finishes
            other = s.get(Job, holder_id)
            other.status, other.lease_expires_at, other.finished_at = "failed", None, utcnow()
        job = wait_finished(settings, job_id, worker)
    finally:
        worker.stop()
    assert job.status == "succeeded" and job.attempts == 1, (job.error, worker.log_tail())
    assert job.base_version_id == seeded.model_version_id
    assert job_row(settings, holder_id).lease_owner == "elsewhere:1:t"  # never touched
