"""A job that rff_core rejects fails with a precise problem, a ``job.failed`` event, and nothing else written;
a malformed job config is refused at claim time without leasing anything."""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import select
from worker_harness import (
    IDS,
    TINY_RFF,
    WorkerProcess,
    add_unlearn_job,
    count,
    seed,
    store_blobs,
    unlearn_config,
    wait_finished,
    worker_settings,
)

from service.audit_log import verify_chain
from service.db import session_scope
from service.models import (
    AuditEvent,
    AuditorReport,
    Certificate,
    DatasetVersion,
    Evaluation,
    FisherStat,
    ModelAlias,
    ModelVersion,
    Trajectory,
)
from service.queue import enqueue_job

_WRITTEN = (ModelVersion, DatasetVersion, Certificate, FisherStat, AuditorReport, Evaluation)


def _counts(settings) -> dict[str, int]:  # type: ignore[no-untyped-def]
    return {m.__name__: count(settings, m) for m in _WRITTEN}


def test_bad_method_config_fails_with_a_precise_problem_and_writes_nothing(pg_settings, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    settings = worker_settings(pg_settings)
    seeded = seed(settings)
    bad_request, bad_job = add_unlearn_job(settings, seeded, ["traj-02"],
                                           config=unlearn_config({**TINY_RFF, "fisher_batchez": 2}))
    _, typo_job = add_unlearn_job(settings, seeded, ["traj-03"], config={"method_config": TINY_RFF, "sead": 1})
    before, blobs, events = _counts(settings), store_blobs(settings), count(settings, AuditEvent)
    worker = WorkerProcess(settings, tmp_path).start()
    try:
        enqueue_job(settings, bad_job)
        enqueue_job(settings, typo_job)
        job = wait_finished(settings, bad_job, worker)
        typo = wait_finished(settings, typo_job, worker)
    finally:
        worker.stop()

    # rff_core's message names the unknown field and lists the valid ones
    assert job.status == "failed", worker.log_tail()
    assert job.error["type"] == "/problems/job-input-rejected"
    assert job.error["title"] == "The job's inputs were rejected"
    assert "unknown rff config field(s): fisher_batchez" in job.error["detail"]
    assert "fisher_batch_size" in job.error["detail"]  # the valid fields are listed
    assert job.error["exception"] == "ValueError" and job.error["phase"] == "materializing"
    assert job.finished_at is not None and job.lease_expires_at is None and job.attempts == 1
    assert job.output_version_id is None and job.result is None and job.progress < 1.0
    # the worker-side config check refuses the typo before leasing: no attempt is spent
    assert typo.status == "failed" and typo.attempts == 0
    assert typo.error["type"] == "/problems/invalid-job-config"
    assert typo.error["detail"] == ("unknown unlearn job config field(s): sead; valid: method_config, seed, audit, "
                                    "audit_overrides, eval_episodes")

    # nothing but the two job rows and their events changed
    assert _counts(settings) == before
    assert store_blobs(settings) == blobs
    assert not list((settings.resolved_artifact_root / "tmp").iterdir())
    assert count(settings, Trajectory, Trajectory.status == "active") == len(IDS)
    with session_scope(settings) as s:
        alias = s.get(ModelAlias, (seeded.model_id, "production"))
        assert alias is not None and alias.model_version_id == seeded.model_version_id
        new_events = s.execute(select(AuditEvent).order_by(AuditEvent.seq).offset(events)).scalars().all()
        assert [(e.event_type, e.job_id) for e in new_events if e.job_id == bad_job] == [
            ("job.started", bad_job), ("job.failed", bad_job)]
        assert [(e.event_type, e.job_id) for e in new_events if e.job_id == typo_job] == [("job.failed", typo_job)]
        assert len(new_events) == 3
        failed = next(e for e in new_events if e.event_type == "job.failed" and e.job_id == bad_job)
        assert failed.request_id == bad_request and failed.payload["error"] == job.error
        assert verify_chain(s).ok
