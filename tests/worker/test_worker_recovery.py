"""Crash recovery with real workers: a worker SIGKILLed mid-job (whole process group) and a broker message that
never arrived are both recovered by the sweeper, and the job completes exactly once."""

from __future__ import annotations

from datetime import timedelta
from pathlib import Path

from sqlalchemy import select
from worker_harness import (
    TINY_RFF,
    WorkerProcess,
    add_unlearn_job,
    count,
    job_row,
    seed,
    unlearn_config,
    wait_finished,
    wait_for,
    worker_settings,
)

from service.audit_log import verify_chain
from service.db import session_scope
from service.models import AuditEvent, Certificate, DatasetVersion, Job, ModelVersion, Trajectory, utcnow
from service.queue import enqueue_job


def _events(settings, job_id: str) -> list[AuditEvent]:  # type: ignore[no-untyped-def]
    with session_scope(settings) as s:
        return list(s.execute(select(AuditEvent).where(AuditEvent.job_id == job_id)
                              .order_by(AuditEvent.seq)).scalars())


def test_killed_worker_job_is_recovered_and_completes_exactly_once(pg_settings, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    settings = worker_settings(pg_settings, lease_s=6, sweep_interval_s=1)
    seeded = seed(settings)
    # enough steps that the run is still computing when the worker is killed
    _, job_id = add_unlearn_job(settings, seeded, ["traj-03", "traj-05"],
                                config=unlearn_config({**TINY_RFF, "steps": 150}, audit=False))
    first = WorkerProcess(settings, tmp_path, name="first").start()
    try:
        enqueue_job(settings, job_id)
        running = wait_for(lambda: (j := job_row(settings, job_id)).phase == "unlearning" and j.progress > 0.1 and j,
                           interval=0.05, what="the job to be mid-computation", on_timeout=first.log_tail)
        first.kill()
    finally:
        first.stop()
    assert running.status == "running" and running.attempts == 1
    killed_owner = running.lease_owner
    after_kill = job_row(settings, job_id)
    assert after_kill.status == "running" and after_kill.lease_owner == killed_owner  # nothing cleaned up: a crash
    assert count(settings, ModelVersion) == 1 and count(settings, Certificate) == 0

    # a new worker with beat: its sweeps see the lease expire, requeue the job, and it runs again from scratch
    second = WorkerProcess(settings, tmp_path, name="second", beat=True).start()
    try:
        job = wait_finished(settings, job_id, second, timeout=150)
        assert job.status == "succeeded", (job.error, second.log_tail())
    finally:
        second.stop()
    assert job.attempts == 2 and job.lease_owner != killed_owner
    # exactly once: one new model version, one new dataset version, one certificate, trajectories purged once
    with session_scope(settings) as s:
        versions = s.execute(select(ModelVersion).where(ModelVersion.model_id == seeded.model_id)
                             .order_by(ModelVersion.version)).scalars().all()
        assert [(v.version, v.parent_version_id) for v in versions] == [(1, None), (2, versions[0].id)]
        assert versions[1].id == job.output_version_id and versions[1].created_by_job_id == job_id
        assert len(s.execute(select(DatasetVersion)).scalars().all()) == 2
        assert len(s.execute(select(Certificate)).scalars().all()) == 1
        deleted = s.execute(select(Trajectory).where(Trajectory.status == "deleted")).scalars().all()
        assert len(deleted) == 2 and {t.deleted_in_version_id for t in deleted} == {versions[1].dataset_version_id}
        assert verify_chain(s).ok
    events = _events(settings, job_id)
    types = [e.event_type for e in events]
    assert types.count("job.started") == 2 and types.count("unlearning.completed") == 1
    recovered = [e for e in events if e.event_type == "job.recovered"]
    assert len(recovered) == 1 and recovered[0].actor == "sweeper"
    assert recovered[0].payload["reason"] == "lease_expired"
    assert recovered[0].payload["previous_lease_owner"] == killed_owner and recovered[0].payload["attempts"] == 1
    assert types.index("job.recovered") < len(types) - 1 - types[::-1].index("job.started")  # recovered, then rerun
    assert [e.payload["attempt"] for e in events if e.event_type == "job.started"] == [1, 2]


def test_lost_broker_message_is_recovered_by_the_sweep_on_worker_start(pg_settings, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    settings = worker_settings(pg_settings, enqueue_grace_s=30)
    seeded = seed(settings)
    _, job_id = add_unlearn_job(settings, seeded, ["traj-07"], enqueued=False)
    with session_scope(settings) as s:
        s.get(Job, job_id).enqueued_at = utcnow() - timedelta(minutes=10)  # "enqueued" long ago, never delivered
    worker = WorkerProcess(settings, tmp_path).start()  # nothing is in Redis: only the start-up sweep can find it
    try:
        job = wait_finished(settings, job_id, worker)
    finally:
        worker.stop()
    assert job.status == "succeeded" and job.attempts == 1, (job.error, worker.log_tail())
    assert job.enqueued_at > utcnow() - timedelta(minutes=2)
    recovered = [e for e in _events(settings, job_id) if e.event_type == "job.recovered"]
    assert len(recovered) == 1 and recovered[0].payload["reason"] == "message_lost"
    assert "'message_lost': ['" + job_id + "']" in worker.log()  # the sweep task's logged report
    assert count(settings, ModelVersion) == 2
