"""The claim transaction and the lease, called directly on PostgreSQL (no worker process): idempotent redelivery,
poison jobs, per-model deferral, rebase, merge, the nothing-left-to-erase path, purged training data, and what
happens to a holder that lost its lease."""

from __future__ import annotations

import dataclasses
import time
from datetime import timedelta

import pytest
from sqlalchemy import func, select
from worker_harness import (
    TINY_RFF,
    add_unlearn_job,
    job_row,
    seed,
    tiny_dataset,
    trained_checkpoint,
    unlearn_config,
    worker_settings,
)

from rff_core.jobs import JobProgress
from service.db import session_scope
from service.lineage import register_dataset_version, register_model_version
from service.models import (
    AuditEvent,
    Certificate,
    Dataset,
    DatasetVersion,
    Job,
    Model,
    ModelVersion,
    Trajectory,
    utcnow,
)
from service.storage import ArtifactStore
from worker.certificate import body_sha256
from worker.claim import claim_job, defer_delay_s
from worker.lease import Heartbeat, LeaseLost, renew
from worker.progress import ProgressRecorder
from worker.results import fail_run


def _events(settings) -> int:  # type: ignore[no-untyped-def]
    with session_scope(settings) as s:
        return int(s.execute(select(func.count()).select_from(AuditEvent)).scalar_one())


def _set(settings, job_id: str, **fields) -> None:  # type: ignore[no-untyped-def]
    with session_scope(settings) as s:
        job = s.get(Job, job_id)
        for k, v in fields.items():
            setattr(job, k, v)


def _row(job: Job) -> dict:
    return {c: getattr(job, c) for c in ("status", "attempts", "lease_owner", "lease_expires_at", "phase",
                                         "merged_into_job_id", "base_version_id", "error")}


@pytest.fixture
def settings(pg_settings):  # type: ignore[no-untyped-def]
    return worker_settings(pg_settings)


def test_redelivery_of_finished_merged_or_leased_jobs_does_nothing(settings) -> None:  # type: ignore[no-untyped-def]
    seeded = seed(settings)
    _, done = add_unlearn_job(settings, seeded, ["traj-00"])
    _, merged = add_unlearn_job(settings, seeded, ["traj-01"])
    _, leased = add_unlearn_job(settings, seeded, ["traj-02"])
    _set(settings, done, status="succeeded", finished_at=utcnow())
    _set(settings, merged, status="running", merged_into_job_id=leased)
    _set(settings, leased, status="running", attempts=1, lease_owner="host:1:a",
         lease_expires_at=utcnow() + timedelta(seconds=60))
    before = {j: _row(job_row(settings, j)) for j in (done, merged, leased)}
    events = _events(settings)
    decisions = {j: claim_job(settings, j, "host:2:b") for j in (done, merged, leased)}
    assert {j: c.action for j, c in decisions.items()} == {done: "skip", merged: "skip", leased: "skip"}
    assert decisions[done].reason == "job is already succeeded"
    assert decisions[merged].reason == f"job is merged into job {leased}"
    assert decisions[leased].reason == "job is running under a live lease held by host:1:a"
    assert {j: _row(job_row(settings, j)) for j in before} == before
    assert _events(settings) == events
    assert claim_job(settings, "00000000-0000-4000-8000-000000000000", "host:2:b").action == "skip"


def test_expired_lease_is_taken_over_until_the_attempts_run_out(settings) -> None:  # type: ignore[no-untyped-def]
    seeded = seed(settings)
    _, job_id = add_unlearn_job(settings, seeded, ["traj-00"])
    expired = utcnow() - timedelta(seconds=1)
    _set(settings, job_id, status="running", attempts=1, lease_owner="dead:1:a", lease_expires_at=expired)
    claim = claim_job(settings, job_id, "host:2:b")
    assert claim.action == "run" and claim.plan is not None and claim.plan.attempt == 2
    job = job_row(settings, job_id)
    assert job.attempts == 2 and job.lease_owner == "host:2:b" and job.lease_expires_at > utcnow()

    _set(settings, job_id, lease_owner="dead:2:b", lease_expires_at=expired, attempts=settings.max_attempts)
    assert claim_job(settings, job_id, "host:3:c").action == "failed"
    job = job_row(settings, job_id)
    assert job.status == "failed" and job.attempts == settings.max_attempts and job.lease_expires_at is None
    assert job.error["type"] == "/problems/job-lease-expired"
    assert job.error["detail"] == (f"the job's lease expired {settings.max_attempts} time(s) (limit "
                                   f"{settings.max_attempts}): its worker was killed or stopped each time, so it is "
                                   "not retried again")
    assert job.error["last_lease_owner"] == "dead:2:b"
    with session_scope(settings) as s:
        last = s.execute(select(AuditEvent).order_by(AuditEvent.seq.desc()).limit(1)).scalar_one()
        assert (last.event_type, last.job_id, last.payload["error"]) == ("job.failed", job_id, job.error)


def test_a_busy_model_defers_the_job_without_touching_it(settings) -> None:  # type: ignore[no-untyped-def]
    seeded = seed(settings)
    _, holder = add_unlearn_job(settings, seeded, ["traj-00"])
    _, job_id = add_unlearn_job(settings, seeded, ["traj-01"])
    _set(settings, holder, status="running", attempts=1, lease_owner="host:1:a",
         lease_expires_at=utcnow() + timedelta(seconds=60))
    _set(settings, job_id, enqueued_at=utcnow() - timedelta(hours=1))
    claim = claim_job(settings, job_id, "host:2:b")
    assert (claim.action, claim.retry_in_s) == ("defer", defer_delay_s(settings))
    assert claim.reason == f"model {seeded.model_id} is busy with job {holder}"
    job = job_row(settings, job_id)
    assert job.status == "pending" and job.attempts == 0 and job.lease_owner is None
    assert job.enqueued_at > utcnow() - timedelta(minutes=1)  # the countdown message counts as its enqueue
    # once the holder's lease has expired, the model is free again
    _set(settings, holder, lease_expires_at=utcnow() - timedelta(seconds=1))
    assert claim_job(settings, job_id, "host:2:b").action == "run"


def test_claim_rebases_on_the_newest_version_and_merges_identical_requests(settings) -> None:  # type: ignore[no-untyped-def]
    seeded = seed(settings)
    store = ArtifactStore(settings.resolved_artifact_root)
    with session_scope(settings) as s:  # the model moved on to version 2 since the requests were made
        model = s.get(Model, seeded.model_id)
        v1 = s.get(ModelVersion, seeded.model_version_id)
        dv = s.get(DatasetVersion, seeded.dataset_version_id)
        v2 = register_model_version(s, store, settings, tenant_id=seeded.tenant_id, model=model,
                                    checkpoint_dir=trained_checkpoint().path, parent=v1, dataset_version=dv,
                                    method="finetune", config={}, holdout_ids=seeded.holdout_ids, job_id=None,
                                    actor="test")
        v2_id = v2.id
    _, a = add_unlearn_job(settings, seeded, ["traj-04", "traj-09"])  # traj-09 is held out of training
    _, b = add_unlearn_job(settings, seeded, ["traj-01", "traj-04"])
    _, c = add_unlearn_job(settings, seeded, ["traj-02"], config=unlearn_config({**TINY_RFF, "steps": 3}))
    _set(settings, a, base_version_id=seeded.model_version_id)  # what the API recorded at request time
    claim = claim_job(settings, a, "host:1:x")
    assert claim.action == "run" and claim.merged == (b,)
    plan = claim.plan
    assert plan is not None and plan.group == (a, b)
    assert plan.base_version is not None and plan.base_version.id == v2_id
    assert plan.dataset_version.id == seeded.dataset_version_id
    assert plan.forget_ids == ("traj-04", "traj-09", "traj-01")  # the union, each request in dataset order
    assert plan.holdout_ids == ("traj-10", "traj-11")  # the forgotten holdout trajectory is not a non-member
    ja, jb, jc = (job_row(settings, j) for j in (a, b, c))
    assert (ja.status, ja.base_version_id, ja.attempts, ja.phase) == ("running", v2_id, 1, "starting")
    assert (jb.status, jb.merged_into_job_id, jb.lease_owner, jb.phase) == ("running", a, "host:1:x", "merged")
    assert jb.base_version_id == v2_id and jb.lease_expires_at == ja.lease_expires_at
    assert (jc.status, jc.merged_into_job_id, jc.attempts) == ("pending", None, 0)  # another config: not merged
    with session_scope(settings) as s:
        started = s.execute(select(AuditEvent).where(AuditEvent.event_type == "job.started")).scalar_one()
        assert started.job_id == a and started.payload["merged_job_ids"] == [b]
        assert started.model_version_id == v2_id and started.payload["lease_owner"] == "host:1:x"
        merged = s.execute(select(AuditEvent).where(AuditEvent.event_type == "job.merged")).scalar_one()
        assert merged.job_id == b and merged.payload["merged_into_job_id"] == a
    # c now waits for the run of a and b
    assert claim_job(settings, c, "host:2:y").action == "defer"


def test_request_for_data_the_model_does_not_hold_completes_with_a_certificate(settings) -> None:  # type: ignore[no-untyped-def]
    seeded = seed(settings)
    store = ArtifactStore(settings.resolved_artifact_root)
    with session_scope(settings) as s:  # the tenant's other dataset, which the model was never trained on
        other = Dataset(tenant_id=seeded.tenant_id, name="other")
        s.add(other)
        s.flush()
        register_dataset_version(s, store, settings, tenant_id=seeded.tenant_id, dataset=other,
                                 data=tiny_dataset(seed=3), source_format="native", parent=None, job_id=None,
                                 actor="test")
        other_seeded = dataclasses.replace(seeded, dataset_id=other.id)
    _, job_id = add_unlearn_job(settings, other_seeded, ["traj-03"])
    claim = claim_job(settings, job_id, "host:1:x")
    assert claim.action == "completed"
    job = job_row(settings, job_id)
    assert job.status == "succeeded" and job.attempts == 0 and job.output_version_id == seeded.model_version_id
    assert job.result["unchanged"] is True and job.progress == 1.0
    with session_scope(settings) as s:
        cert = s.execute(select(Certificate).where(Certificate.job_id == job_id)).scalar_one()
        assert cert.body_sha256 == body_sha256(cert.body)
        assert cert.body["unlearning"]["skipped"] is True and cert.body["trajectories"]["erased_by_this_job"] == []
        assert cert.body["model"]["before"] == cert.body["model"]["after"]
        event = s.get(AuditEvent, cert.audit_seq)
        assert event.hash == cert.audit_hash and event.payload["unchanged"] is True
        assert s.execute(select(func.count()).select_from(ModelVersion)).scalar_one() == 1


def test_purged_training_data_fails_instead_of_certifying(settings) -> None:  # type: ignore[no-untyped-def]
    seeded = seed(settings)
    _, job_id = add_unlearn_job(settings, seeded, ["traj-00"])
    with session_scope(settings) as s:  # e.g. another model's job on the same dataset purged version 1
        dv = s.get(DatasetVersion, seeded.dataset_version_id)
        dv.bundle, dv.purged_at = None, utcnow()
    assert claim_job(settings, job_id, "host:1:x").action == "failed"
    job = job_row(settings, job_id)
    assert job.status == "failed" and job.attempts == 0
    assert job.error["type"] == "/problems/training-data-purged"
    assert f"dataset version {seeded.dataset_version_id} (version 1)" in job.error["detail"]
    assert "cannot be unlearned" in job.error["detail"]


def test_a_holder_that_lost_its_lease_stops_and_writes_nothing(settings) -> None:  # type: ignore[no-untyped-def]
    seeded = seed(settings)
    _, job_id = add_unlearn_job(settings, seeded, ["traj-00"])
    claim = claim_job(settings, job_id, "me:1:a")
    plan = claim.plan
    assert plan is not None
    heartbeat = Heartbeat(settings, plan.group, plan.owner)
    clock = [100.0]
    recorder = ProgressRecorder(settings, plan.group, plan.owner, heartbeat.lost, clock=lambda: clock[0])
    first_expiry = job_row(settings, job_id).lease_expires_at
    time.sleep(0.05)
    recorder(JobProgress("unlearning", 0.5, 3.0))
    job = job_row(settings, job_id)
    assert (job.phase, job.eta_s) == ("unlearning", 3.0) and job.progress == pytest.approx(0.02 + 0.95 * 0.5)
    assert job.lease_expires_at > first_expiry  # a progress write renews the lease
    clock[0] += 0.1
    recorder(JobProgress("unlearning", 0.6, 2.0))  # within 0.5 s and same phase: throttled, not written
    assert job_row(settings, job_id).progress == pytest.approx(0.02 + 0.95 * 0.5)
    clock[0] += 1.0
    recorder(JobProgress("unlearning", 0.7, 1.0))
    assert job_row(settings, job_id).progress == pytest.approx(0.02 + 0.95 * 0.7)

    heartbeat.start()
    try:
        before = job_row(settings, job_id).lease_expires_at
        deadline = time.monotonic() + 10
        while job_row(settings, job_id).lease_expires_at == before and time.monotonic() < deadline:
            time.sleep(0.1)
        assert job_row(settings, job_id).lease_expires_at > before  # the heartbeat renews on its own
        _set(settings, job_id, lease_owner="thief:9:z")  # another worker took the job over
        assert heartbeat.lost.wait(settings.lease_s)
    finally:
        heartbeat.stop()
    assert renew(settings, plan.group, plan.owner) is False
    with pytest.raises(LeaseLost, match="the lease was lost"):
        recorder(JobProgress("auditing", 0.8, 1.0))
    events = _events(settings)
    assert fail_run(settings, plan, {"type": "/problems/job-error", "title": "x", "detail": "y"}) is False
    job = job_row(settings, job_id)
    assert job.status == "running" and job.lease_owner == "thief:9:z" and job.error is None
    assert _events(settings) == events
    assert recorder.history == [{"phase": "unlearning", "at_s": 0.0, "progress": pytest.approx(0.495, abs=1e-4)}]


def test_trajectories_purged_under_another_model_fail_instead_of_certifying(settings) -> None:  # type: ignore[no-untyped-def]
    """The model is still on dataset version 1, but another job already purged traj-00's row (version 2): its
    raw ID is gone, so this model can be neither unlearned of it nor certified as not holding it."""
    seeded = seed(settings)
    store = ArtifactStore(settings.resolved_artifact_root)
    _, job_id = add_unlearn_job(settings, seeded, ["traj-00", "traj-01"])
    with session_scope(settings) as s:
        dataset = s.get(Dataset, seeded.dataset_id)
        dv1 = s.get(DatasetVersion, seeded.dataset_version_id)
        dv2 = register_dataset_version(s, store, settings, tenant_id=seeded.tenant_id, dataset=dataset,
                                       data=tiny_dataset().without(["traj-00"]), source_format="native", parent=dv1,
                                       job_id=None, actor="test")
        row = s.execute(select(Trajectory).where(Trajectory.dataset_id == seeded.dataset_id,
                                                 Trajectory.external_id == "traj-00")).scalar_one()
        row.status, row.external_id, row.deleted_in_version_id, row.deleted_at = "deleted", None, dv2.id, utcnow()
        purged_key = row.id_key
    assert claim_job(settings, job_id, "host:1:x").action == "failed"
    job = job_row(settings, job_id)
    assert job.status == "failed" and job.attempts == 0 and job.error["type"] == "/problems/training-data-purged"
    assert job.error["trajectory_keys"] == [purged_key]
    assert job.error["detail"].startswith("1 of the named trajectories are in dataset version "
                                          f"{seeded.dataset_version_id} (version 1)")
    with session_scope(settings) as s:
        assert s.execute(select(func.count()).select_from(Certificate)).scalar_one() == 0
