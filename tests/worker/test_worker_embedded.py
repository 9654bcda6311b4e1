"""The embedded default: the same worker on SQLite with kombu's serverless ``sqla+sqlite`` broker runs an
unlearning job to the end (WAL + busy timeout let the heartbeat thread, the job and the test write one file)."""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import select
from worker_harness import WorkerProcess, add_unlearn_job, seed, wait_finished, worker_settings

from service.audit_log import verify_chain
from service.db import session_scope
from service.models import Certificate, ModelVersion
from service.queue import enqueue_job


def test_unlearning_job_on_sqlite_and_the_serverless_broker(sqlite_settings, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    settings = worker_settings(sqlite_settings)
    assert settings.embedded_broker and settings.resolved_database_url.startswith("sqlite")
    seeded = seed(settings)
    _, job_id = add_unlearn_job(settings, seeded, ["traj-02"])
    worker = WorkerProcess(settings, tmp_path).start()
    try:
        enqueue_job(settings, job_id)
        job = wait_finished(settings, job_id, worker)
    finally:
        worker.stop()
    assert job.status == "succeeded" and job.attempts == 1, (job.error, worker.log_tail())
    with session_scope(settings) as s:
        v2 = s.get(ModelVersion, job.output_version_id)
        assert v2 is not None and v2.version == 2 and v2.parent_version_id == seeded.model_version_id
        cert = s.execute(select(Certificate).where(Certificate.job_id == job_id)).scalar_one()
        assert cert.body["model"]["after"]["version_id"] == v2.id
        assert verify_chain(s).ok
