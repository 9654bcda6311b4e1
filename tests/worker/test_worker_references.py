"""The reference-set follow-up (worker.references) on PostgreSQL + Redis: an unlearning result enqueues it, a real
worker runs it, and the next request on the new version only scores — plus, called directly, the claim's wait
rule, crash recovery by the sweeper, idempotent redelivery, and that a purged version never gets its set back.

Budgets are tiny (4 references × 2 steps, 1-episode evaluations); what is asserted is which set each audit used,
which evaluation was rolled out, and which rows and blobs exist — never how long anything took.
"""

from __future__ import annotations

import tempfile
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import select
from worker_harness import (
    TINY_AGENT,
    WorkerProcess,
    add_train_job,
    add_unlearn_job,
    job_row,
    seed,
    store_blobs,
    tiny_dataset,
    unlearn_config,
    wait_finished,
    wait_for,
    worker_settings,
)

from service.api.common import job_out
from service.db import session_scope
from service.lineage import materialize_dataset_version, materialize_model_version, referenced_blobs
from service.models import AuditEvent, AuditorReport, DatasetVersion, Evaluation, Job, JobStatus, ModelVersion, utcnow
from service.queue import enqueue_job
from service.storage import ArtifactStore
from worker.claim import claim_job
from worker.lease import LeaseLost
from worker.references import METHOD, REFERENCES, write_reference_results
from worker.runner import run_job
from worker.specs import reference_job_options
from worker.sweeper import sweep


def _follow_ups(settings, version_id: str) -> list[Job]:  # type: ignore[no-untyped-def]
    with session_scope(settings) as s:
        return list(s.execute(select(Job).where(Job.kind == REFERENCES, Job.base_version_id == version_id)
                              .order_by(Job.created_at)).scalars())


def _version(settings, version_id: str) -> ModelVersion:  # type: ignore[no-untyped-def]
    with session_scope(settings) as s:
        version = s.get(ModelVersion, version_id)
        assert version is not None
        return version


def _add_follow_up(settings, version_id: str) -> str:  # type: ignore[no-untyped-def]
    """A follow-up row as an unlearning result writes it (for versions the tests register directly)."""
    with session_scope(settings) as s:
        version = s.get(ModelVersion, version_id)
        job = Job(tenant_id=version.tenant_id, kind=REFERENCES, model_id=version.model_id,
                  base_version_id=version.id, dataset_version_id=version.dataset_version_id, method=METHOD,
                  config={"count": settings.audit_reference_count, "steps": settings.audit_reference_steps},
                  enqueued_at=utcnow())
        s.add(job)
        s.flush()
        return job.id


def _shadows_used(settings, job_id: str) -> list[dict]:  # type: ignore[no-untyped-def]
    """How the job's TrajAuditor reports had their shadows (one entry per subject)."""
    with session_scope(settings) as s:
        return [r["shadows"] for r in s.execute(select(AuditorReport.report).where(
            AuditorReport.job_id == job_id, AuditorReport.auditor == "trajauditor")).scalars()]


def test_the_follow_up_builds_the_new_versions_set_and_the_next_request_only_scores(pg_settings,
                                                                                      tmp_path: Path) -> None:
    settings = worker_settings(pg_settings)
    data = tiny_dataset(obs_dim=17, act_dim=6)  # HalfCheetah's dimensions: the evaluations roll out for real
    seeded = seed(settings, with_model_version=False, data=data)
    worker = WorkerProcess(settings, tmp_path).start()
    try:
        holdout_seed = next(k for k in range(100)
                            if not set(data.split_holdout(0.25, k).holdout_ids) & {"traj-01", "traj-02"})
        train_id = add_train_job(settings, seeded, {"steps": 3, "holdout": 0.25, "holdout_seed": holdout_seed,
                                                   "agent_overrides": {**TINY_AGENT, "eval_candidates": 2}})
        enqueue_job(settings, train_id)
        train = wait_finished(settings, train_id, worker, timeout=120)
        assert train.status == "succeeded", (train.error, worker.log_tail())
        v1 = train.output_version_id
        # the train job built version 1's set itself, TrajAuditor's shadows (RFF_AUDIT_SHADOW_DATA=version) with it
        assert {"referenceset.json", "shadowset.json"} <= set(_version(settings, v1).reference_bundle or {})
        assert _follow_ups(settings, v1) == []

        # --- the first request: scores against version 1's set; its result enqueues version 2's follow-up
        _, first_id = add_unlearn_job(settings, seeded, ["traj-01"], config=unlearn_config(eval_episodes=1))
        enqueue_job(settings, first_id)
        first = wait_finished(settings, first_id, worker, timeout=120)
        assert first.status == "succeeded", (first.error, worker.log_tail())
        v2 = first.output_version_id
        assert first.result["verdict"]["reference_set"]["built_in_this_job"] is False
        assert _shadows_used(settings, first_id) and all(
            s["data"] == "version" and s["built_in_this_job"] is False for s in _shadows_used(settings, first_id))
        [follow_up] = _follow_ups(settings, v2)
        assert first.result["reference_job_id"] == follow_up.id
        assert follow_up.method == METHOD and follow_up.dataset_version_id == _version(settings, v2).dataset_version_id
        follow_up = wait_finished(settings, follow_up.id, worker, timeout=120)  # sent by the worker, no test help
        assert follow_up.status == "succeeded", (follow_up.error, worker.log_tail())
        stored = _version(settings, v2).reference_bundle
        assert stored and {"referenceset.json", "shadowset.json"} <= set(stored)
        assert set(stored.values()) <= store_blobs(settings)
        # visible in the API like any job, with its phases and what it built
        view = job_out(follow_up)
        assert view.kind == "references" and view.output_version_id == v2 and view.progress == 1.0
        assert {"materializing", "loading", "references", "writing-results"} <= set(view.timings["phases_s"])
        fingerprint = follow_up.result["reference_set"]["fingerprint"]
        assert follow_up.result["reference_set"]["count"] == 4 and follow_up.result["reference_set"]["steps"] == 2
        with session_scope(settings) as s:
            assert s.execute(select(AuditEvent.event_type).where(AuditEvent.job_id == follow_up.id)
                             .order_by(AuditEvent.seq)).scalars().all() == [
                "job.created", "job.started", "model.reference_set_built"]

        # --- the later request on version 2: only scores (the follow-up's set), reuses the first's "after"
        _, second_id = add_unlearn_job(settings, seeded, ["traj-02"], config=unlearn_config(eval_episodes=1))
        enqueue_job(settings, second_id)
        second = wait_finished(settings, second_id, worker, timeout=120)
        assert second.status == "succeeded", (second.error, worker.log_tail())
        assert second.base_version_id == v2
        reference_set = second.result["verdict"]["reference_set"]
        assert reference_set["built_in_this_job"] is False and reference_set["fingerprint"] == fingerprint
        assert [s["built_in_this_job"] for s in _shadows_used(settings, second_id)] == [False, False]
        with session_scope(settings) as s:
            evaluations = {(e.job_id, e.subject): e.metrics for e in s.execute(select(Evaluation)).scalars()}
        before, earlier_after = evaluations[(second_id, "before")], evaluations[(first_id, "after")]
        assert before["reused"] is True and before["evaluated_by_job_id"] == first_id
        assert before["episode_returns"] == earlier_after["episode_returns"]
        assert "reused" not in evaluations[(second_id, "after")] and "reused" not in evaluations[(first_id, "before")]
        cert_evaluations = {e["subject"]: e for e in _certificate(settings, second_id)}  # the certificate says so
        assert cert_evaluations["before"]["reused"] is True and cert_evaluations["before"]["episodes"] == 1
        # the purge took version 2's set with its weights (its agents trained on traj-02); version 3 gets its own
        [third] = _follow_ups(settings, second.output_version_id)
        assert wait_finished(settings, third.id, worker, timeout=120).status == "succeeded"
        assert _version(settings, v2).reference_bundle is None
        with session_scope(settings) as s:
            gone = set(stored.values()) - referenced_blobs(s)  # (a file of equal content may live on in v3's set)
        assert gone and wait_for(lambda: not gone & store_blobs(settings), timeout=30,
                                 what="version 2's reference set to leave the store", on_timeout=worker.log_tail)
    finally:
        worker.stop()


def _certificate(settings, job_id: str) -> list[dict]:  # type: ignore[no-untyped-def]
    from service.models import Certificate

    with session_scope(settings) as s:
        return s.execute(select(Certificate).where(Certificate.job_id == job_id)).scalar_one().body["evaluations"]


@pytest.fixture
def settings(pg_settings):  # type: ignore[no-untyped-def]
    return worker_settings(pg_settings)


def test_a_request_waits_for_the_follow_up_then_is_woken_and_only_scores(settings) -> None:  # type: ignore[no-untyped-def]
    seeded = seed(settings)
    follow_up = _add_follow_up(settings, seeded.model_version_id)
    _, job_id = add_unlearn_job(settings, seeded, ["traj-01"])
    claim = claim_job(settings, job_id, "host:1:a")
    assert claim.action == "defer" and follow_up in claim.reason
    assert job_row(settings, job_id).status == "pending" and job_row(settings, job_id).attempts == 0
    # a request that does not run the membership audit has nothing to wait for (and is not run here)
    _, plain = add_unlearn_job(settings, seeded, ["traj-02"],
                               config=unlearn_config(audit_overrides={"membership": False}))
    assert claim_job(settings, plain, "host:1:a").action == "run"
    with session_scope(settings) as s:  # give the lease back: this test does not run it
        row = s.get(Job, plain)
        row.status, row.lease_owner, row.lease_expires_at, row.attempts = JobStatus.CANCELLED, None, None, 1

    outcome = run_job(settings, follow_up)
    assert outcome.action == "succeeded" and outcome.send == (job_id,)  # the waiting request is woken
    assert _version(settings, seeded.model_version_id).reference_bundle
    done = run_job(settings, job_id)
    assert done.action == "succeeded", job_row(settings, job_id).error
    assert job_row(settings, job_id).result["verdict"]["reference_set"]["built_in_this_job"] is False
    assert [j.id for j in _follow_ups(settings, done.output_version_id)] == list(done.send)


def test_a_crashed_follow_up_is_recovered_by_the_sweeper_and_redelivery_changes_nothing(settings) -> None:  # type: ignore[no-untyped-def]
    seeded = seed(settings)
    follow_up = _add_follow_up(settings, seeded.model_version_id)
    # a worker claims it and dies: its lease runs out with nothing written
    assert claim_job(settings, follow_up, "host:9:dead", now=utcnow() - timedelta(hours=1)).action == "run"
    sent: list[str] = []
    report = sweep(settings, enqueue=lambda _, j: sent.append(j))
    assert report.lease_expired == [follow_up] and sent == [follow_up]
    assert _version(settings, seeded.model_version_id).reference_bundle is None
    assert run_job(settings, follow_up).action == "succeeded"
    row = job_row(settings, follow_up)
    assert row.status == "succeeded" and row.attempts == 2
    bundle = _version(settings, seeded.model_version_id).reference_bundle
    assert bundle
    # redelivery of the finished job, and a second follow-up for the same version: no work, nothing changes
    assert run_job(settings, follow_up).action == "skip"
    duplicate = _add_follow_up(settings, seeded.model_version_id)
    assert run_job(settings, duplicate).action == "completed"
    assert job_row(settings, duplicate).status == "succeeded" and job_row(settings, duplicate).result["skipped"]
    assert _version(settings, seeded.model_version_id).reference_bundle == bundle


def test_a_superseded_or_purged_version_never_gets_its_set(settings) -> None:  # type: ignore[no-untyped-def]
    seeded = seed(settings)
    store = ArtifactStore.from_settings(settings)
    # the first request: version 2 and its follow-up
    _, first = add_unlearn_job(settings, seeded, ["traj-01"])
    outcome = run_job(settings, first)
    assert outcome.action == "succeeded"
    v2 = outcome.output_version_id
    [follow_up] = outcome.send
    # the follow-up is claimed and computed by a worker whose lease then runs out before it writes ...
    claim = claim_job(settings, follow_up, "host:9:slow", now=utcnow() - timedelta(hours=1))
    assert claim.action == "run" and claim.plan is not None
    from rff_core.jobs import ReferenceJobSpec, reference_set_job

    work = Path(tempfile.mkdtemp(dir=tmp_dir(settings)))
    with materialize_model_version(store, claim.plan.base_version) as checkpoint, \
            materialize_dataset_version(store, claim.plan.dataset_version) as data:
        references, shadows = reference_job_options(claim.plan.config)
        built = reference_set_job(ReferenceJobSpec(checkpoint_dir=checkpoint, dataset_dir=data, out_dir=work,
                                                   references=references, shadows=shadows,
                                                   holdout_ids=claim.plan.holdout_ids, device="cpu"))
    # ... meanwhile a request that does not wait (no membership audit) supersedes and purges version 2
    _, second = add_unlearn_job(settings, seeded, ["traj-02"],
                                config=unlearn_config(audit_overrides={"membership": False}))
    assert run_job(settings, second).action == "succeeded"
    row = job_row(settings, follow_up)
    assert row.status == "cancelled" and row.phase == "superseded" and second in row.result["reason"]
    with session_scope(settings) as s:
        version = s.get(ModelVersion, v2)
        assert version.bundle == {} and version.reference_bundle is None
        # the open follow-up did not keep version 2's data (with traj-02 in it) from the purge
        assert s.get(DatasetVersion, version.dataset_version_id).bundle is None
    blobs = store_blobs(settings)
    with pytest.raises(LeaseLost):
        write_reference_results(settings, store, claim.plan, built, [])
    assert _version(settings, v2).reference_bundle is None and store_blobs(settings) == blobs
    # a follow-up that reaches a purged version ends without building anything
    late = _add_follow_up(settings, v2)
    assert run_job(settings, late).action == "completed"
    row = job_row(settings, late)
    assert row.status == "cancelled" and "purged" in row.result["reason"]
    assert _version(settings, v2).reference_bundle is None and store_blobs(settings) == blobs


def tmp_dir(settings) -> Path:  # type: ignore[no-untyped-def]
    path = settings.resolved_artifact_root / "tmp"
    path.mkdir(parents=True, exist_ok=True)
    return path
