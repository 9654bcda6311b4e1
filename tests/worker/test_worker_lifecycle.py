"""A real prefork worker on PostgreSQL + Redis runs a training job and then an unlearning job end to end.

The training job proves a prefork child runs torch (no libgomp hang: it finishes within the timeout) and
registers version 1 with the ``production`` alias. The unlearning job then checks every row the issue lists:
lineage, the new dataset version without the forgotten IDs, purged trajectory rows and blobs, evidence, the
certificate (its body hash and its audit anchor), the audit chain, progress and the phase history — and a
redelivered message of the finished job changes nothing.
"""

from __future__ import annotations

import json
from pathlib import Path

import rfc8785
from sqlalchemy import select
from worker_harness import (
    IDS,
    TINY_AGENT,
    WorkerProcess,
    add_train_job,
    add_unlearn_job,
    count,
    job_row,
    seed,
    store_blobs,
    tiny_dataset,
    unlearn_config,
    wait_finished,
    wait_for,
    worker_settings,
)

from rff_core.data import TrajectoryDataset
from service.audit_log import verify_chain
from service.db import session_scope
from service.lineage import materialize_dataset_version
from service.models import (
    AuditEvent,
    AuditorReport,
    Certificate,
    DatasetVersion,
    Evaluation,
    FisherStat,
    Job,
    ModelAlias,
    ModelVersion,
    Trajectory,
)
from service.queue import enqueue_job
from service.security import trajectory_key
from service.storage import ArtifactStore
from worker.certificate import body_sha256

FORGET = ("traj-01", "traj-04")


def _snapshot(settings, job_id: str) -> dict:  # type: ignore[no-untyped-def]
    with session_scope(settings) as s:
        job = s.get(Job, job_id)
        counts = {m.__name__: len(s.execute(select(m)).scalars().all())
                  for m in (ModelVersion, DatasetVersion, Certificate, FisherStat, AuditorReport, AuditEvent)}
        return {"counts": counts, "job": {c: getattr(job, c) for c in ("status", "attempts", "lease_owner",
                                                                       "finished_at", "result", "output_version_id")}}


def test_train_then_unlearn_end_to_end(pg_settings, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    settings = worker_settings(pg_settings)
    # HalfCheetah's dimensions, so the before/after evaluation can roll the agents out in the real environment
    data = tiny_dataset(obs_dim=17, act_dim=6)
    seeded = seed(settings, with_model_version=False, data=data)
    worker = WorkerProcess(settings, tmp_path).start()
    try:
        # --- training through the worker: a prefork child runs torch and finishes (no libgomp hang)
        # a held-out draw that keeps FORGET in training (the job's holdout_seed reaches the split)
        holdout_seed = next(k for k in range(100) if not set(data.split_holdout(0.25, k).holdout_ids) & set(FORGET))
        train_id = add_train_job(settings, seeded, {"steps": 3, "holdout": 0.25, "holdout_seed": holdout_seed,
                                                   "agent_overrides": {**TINY_AGENT, "eval_candidates": 2}})
        enqueue_job(settings, train_id)
        train = wait_finished(settings, train_id, worker, timeout=120)
        assert train.status == "succeeded", (train.error, worker.log_tail())
        assert train.progress == 1.0 and train.attempts == 1 and train.lease_expires_at is None
        with session_scope(settings) as s:
            v1 = s.get(ModelVersion, train.output_version_id)
            assert v1 is not None and v1.version == 1 and v1.parent_version_id is None and v1.method == "train"
            assert v1.dataset_version_id == seeded.dataset_version_id and v1.created_by_job_id == train_id
            assert v1.config["train"]["steps"] == 3 and v1.config["agent"]["hidden_dim"] == 16
            # the default held-out draw: stratified, seeded, recorded with the version
            assert v1.config["train"]["holdout_strategy"] == "stratified"
            assert v1.config["train"]["holdout_seed"] == holdout_seed
            held = data.split_holdout(0.25, holdout_seed).holdout_ids
            assert len(held) == 3
            assert set(v1.holdout_ids_sha) == {trajectory_key(settings.secret_key, seeded.dataset_id, i) for i in held}
            alias = s.get(ModelAlias, (seeded.model_id, "production"))
            assert alias is not None and alias.model_version_id == v1.id
            assert [e.event_type for e in s.execute(select(AuditEvent).where(AuditEvent.job_id == train_id)
                                                    .order_by(AuditEvent.seq)).scalars()] == [
                "job.started", "model.version_created", "model.alias_moved", "training.completed"]
        assert [p["phase"] for p in train.result["phases"]][:2] == ["materializing", "loading"]
        assert train.result["phases"][-1]["phase"] == "writing-results"

        # --- unlearning
        blobs_before = store_blobs(settings)
        with session_scope(settings) as s:
            dv1 = s.get(DatasetVersion, seeded.dataset_version_id)
            old_dataset_blobs = set(dv1.bundle.values())
            old_model_blobs = set(v1.bundle.values())
            # the train job built the membership audit's reference set and stored it with the version
            assert v1.reference_bundle and "referenceset.json" in v1.reference_bundle
            old_model_blobs |= set(v1.reference_bundle.values())
        request_id, job_id = add_unlearn_job(settings, seeded, FORGET, config=unlearn_config(eval_episodes=1))
        enqueue_job(settings, job_id)
        observed = []

        def finished() -> Job | None:
            job = job_row(settings, job_id)
            observed.append((job.status, job.phase, job.progress))
            return job if job.status in ("succeeded", "failed") else None

        job = wait_for(finished, timeout=120, interval=0.02, what="the unlearning job", on_timeout=worker.log_tail)
        assert job.status == "succeeded", (job.error, worker.log_tail())
        # progress was written while it ran, and only ever went up
        running = [(ph, p) for st, ph, p in observed if st == "running"]
        assert running and any(0.0 < p < 1.0 for _, p in running), observed
        progress_seen = [p for _, _, p in observed]
        assert progress_seen == sorted(progress_seen)
        phases = [p["phase"] for p in job.result["phases"]]
        assert phases[0] == "materializing" and phases[-1] == "writing-results"
        assert {"loading", "unlearning", "auditing", "writing"} <= set(phases)
        assert job.progress == 1.0 and job.phase == "completed" and job.attempts == 1
        assert job.base_version_id == v1.id and job.dataset_version_id == seeded.dataset_version_id
        # the result enqueued the new version's reference-set follow-up, which the worker runs next
        follow_up = wait_finished(settings, job.result["reference_job_id"], worker, timeout=120)
        assert follow_up.kind == "references" and follow_up.status == "succeeded", (follow_up.error,
                                                                                    worker.log_tail())

        store = ArtifactStore(settings.resolved_artifact_root)
        forget_keys = sorted(trajectory_key(settings.secret_key, seeded.dataset_id, i) for i in FORGET)
        with session_scope(settings) as s:
            v2 = s.get(ModelVersion, job.output_version_id)
            assert v2 is not None and v2.version == 2 and v2.parent_version_id == v1.id and v2.method == "rff"
            assert v2.config["unlearning"]["config"]["steps"] == 4  # resolved method config
            assert v2.config["agent"] == v1.config["agent"]
            assert s.get(ModelAlias, (seeded.model_id, "production")).model_version_id == v2.id
            dv2 = s.get(DatasetVersion, v2.dataset_version_id)
            assert dv2.version == 2 and dv2.parent_version_id == seeded.dataset_version_id
            assert dv2.num_trajectories == len(IDS) - len(FORGET) and dv2.created_by_job_id == job_id
            with materialize_dataset_version(store, dv2) as path:
                retained = TrajectoryDataset.load(path)
            assert retained.ids == tuple(i for i in IDS if i not in FORGET)
            assert retained.fingerprint() == data.without(FORGET).fingerprint()
            # trajectory rows: raw IDs gone, keyed hashes kept, deleted in version 2
            gone = s.execute(select(Trajectory).where(Trajectory.dataset_id == seeded.dataset_id,
                                                      Trajectory.status == "deleted")).scalars().all()
            assert sorted(t.id_key for t in gone) == forget_keys
            assert all(t.external_id is None and t.deleted_in_version_id == dv2.id for t in gone)
            assert count(settings, Trajectory, Trajectory.status == "active") == len(IDS) - len(FORGET)
            # version 1's data and the weights trained on it are purged, their blobs gone from the store
            dv1 = s.get(DatasetVersion, seeded.dataset_version_id)
            assert dv1.bundle is None and dv1.purged_at is not None
            assert s.get(ModelVersion, v1.id).bundle == {}
            live_blobs = set(dv2.bundle.values()) | set(v2.bundle.values()) | set(v2.reference_bundle.values())
            purged_blobs = (old_dataset_blobs | old_model_blobs) - live_blobs
            # deleted right after the commit, by the same delivery (which may still be at it)
            assert purged_blobs and wait_for(lambda: not purged_blobs & store_blobs(settings), timeout=30,
                                             what="the purged blobs to be deleted", on_timeout=worker.log_tail)
            assert live_blobs <= store_blobs(settings)
            # what else the job stored: its evidence pictures, named by its result
            plots = set(s.get(Job, job_id).result["plots"].values())
            assert plots and plots <= store_blobs(settings)
            assert store_blobs(settings) - blobs_before <= live_blobs | plots
            # evidence
            fisher = s.execute(select(FisherStat).where(FisherStat.job_id == job_id)).scalars().all()
            assert fisher and all(f.model_version_id == v2.id and "forget" in f.stats for f in fisher)
            reports = s.execute(select(AuditorReport).where(AuditorReport.job_id == job_id)).scalars().all()
            assert {(r.auditor, r.subject) for r in reports} == {
                ("policy_membership", "before"), ("policy_membership", "after"),
                ("trajauditor", "before"), ("trajauditor", "after"), ("membership", "before"),
                ("membership", "after")}
            # the verdict, from the version's stored reference set (reused, not rebuilt), which the purge took
            # with the weights it audited: its agents trained on the erased trajectories
            verdict = job.result["verdict"]
            assert verdict["reference_set"]["built_in_this_job"] is False
            assert verdict["membership"]["verdict"] in {"forgotten", "over_forgotten", "not_forgotten",
                                                        "inconclusive"}
            assert verdict["membership"]["power"]["passed"] or verdict["membership"]["verdict"] == "inconclusive"
            # version 2's own set is the follow-up's, on the data without the forgotten trajectories
            assert s.get(ModelVersion, v1.id).reference_bundle is None
            assert v2.reference_bundle and follow_up.output_version_id == v2.id
            assert {r.model_version_id for r in reports if r.subject == "before"} == {v1.id}
            assert "traj-01" not in json.dumps([r.report for r in reports])  # reports carry keyed hashes only
            evaluations = s.execute(select(Evaluation).where(Evaluation.job_id == job_id)).scalars().all()
            assert {(e.subject, e.model_version_id) for e in evaluations} == {("before", v1.id), ("after", v2.id)}
            assert all(e.metrics["episodes"] == 1 and "mean_return" in e.metrics for e in evaluations)
            # the certificate
            cert = s.execute(select(Certificate).where(Certificate.job_id == job_id)).scalar_one()
            assert job.result["certificate_id"] == cert.id and job.result["output_version_id"] == v2.id
            assert cert.deletion_request_id == request_id
            assert cert.body_sha256 == body_sha256(cert.body)
            assert cert.body_sha256 == __import__("hashlib").sha256(rfc8785.dumps(cert.body)).hexdigest()
            body = cert.body
            assert body["deletion_request"]["id"] == request_id
            assert body["deletion_request"]["reason"] == "GDPR Art. 17 request"
            assert body["trajectories"]["keyed_hashes"] == forget_keys
            assert body["trajectories"]["erased_by_this_job"] == forget_keys
            assert body["model"]["before"] == {"version_id": v1.id, "version": 1, "weights_sha256": v1.weights_sha256}
            assert body["model"]["after"]["weights_sha256"] == v2.weights_sha256 != v1.weights_sha256
            assert body["dataset"]["before"]["version_id"] == dv1.id
            assert body["dataset"]["after"]["version_id"] == dv2.id
            assert body["dataset"]["purged_dataset_version_ids"] == [dv1.id]
            assert body["method"]["name"] == "rff" and body["method"]["config"]["fisher_batches"] == 1
            assert {row["layer"] for row in body["fisher"]} == {f.layer for f in fisher}
            overall = {row["layer"]: row for row in body["fisher"]}["all"]  # how far to trust the Fisher estimate
            assert overall["retain_samples"] == 32 and {"spearman_retain", "spearman_weights"} <= set(overall)
            rules = [a["decision_rule"] for a in body["auditors"] if a["auditor"] == "trajauditor"]
            assert len(rules) == 2 and all(r["null_size"] == 20 and r["paper_rule"] for r in rules)
            assert {(a["auditor"], a["subject"]) for a in body["auditors"]} == {(r.auditor, r.subject)
                                                                             for r in reports}
            assert {e["subject"]: e["mean_return"] for e in body["evaluations"]} == {
                e.subject: e.metrics["mean_return"] for e in evaluations}
            assert body["verdict"] == verdict  # the certificate carries the verdict with its numbers
            assert "traj-01" not in json.dumps(body) and "traj-04" not in json.dumps(body)
            event = s.get(AuditEvent, cert.audit_seq)
            assert event is not None and event.hash == cert.audit_hash
            assert event.event_type == "unlearning.completed" and event.job_id == job_id
            assert event.trajectory_keys == forget_keys and event.request_id == request_id
            assert event.payload["weights_sha256_before"] == v1.weights_sha256
            assert event.payload["weights_sha256_after"] == v2.weights_sha256
            assert event.payload["certificate_id"] == cert.id
            assert event.payload["certificate_sha256"] == cert.body_sha256  # the log commits to the body
            assert "audit_event" not in body and body["format"] == "rff-deletion-certificate/2"
            types = [e.event_type for e in s.execute(select(AuditEvent).where(AuditEvent.job_id == job_id)
                                                     .order_by(AuditEvent.seq)).scalars()]
            assert types == ["job.started", "dataset.version_created", "model.version_created", "model.alias_moved",
                             "trajectories.purged", "unlearning.completed"]
            assert verify_chain(s).ok
        assert not list((settings.resolved_artifact_root / "tmp").iterdir())  # temporary directories removed

        # --- a redelivered message of the finished job does nothing
        before = _snapshot(settings, job_id)
        done = len(worker.task_results())
        enqueue_job(settings, job_id)
        wait_for(lambda: len(worker.task_results()) > done, timeout=30, what="the redelivery to be consumed",
                 on_timeout=worker.log_tail)
        assert "'action': 'skip'" in worker.task_results()[-1] and "already succeeded" in worker.task_results()[-1]
        assert _snapshot(settings, job_id) == before
    finally:
        worker.stop()
