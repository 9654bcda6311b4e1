"""Writing a finished run's results: everything in ONE transaction, blob deletion after it commits.

For an unlearning run, under the model lock and the job-row locks (ownership re-checked: a worker whose lease was
taken away writes nothing, :class:`~worker.lease.LeaseLost`; a run whose base is no longer the model's newest
version writes nothing either, :class:`BaseSuperseded`):

1. the line's next dataset version: its newest version without the forgotten trajectories
   (``derive_dataset_version``, under the dataset row's lock; the newest version itself when it already lacks
   them; :class:`~service.lineage.LineMoved` when the line dropped something the model still holds);
2. the new model version (``register_model_version``: parent = base, method, resolved config, weights SHA-256;
   aliases that pointed at the base move to it) — registered *before* the purge, so blobs it shares with the
   purged versions are seen as still in use; with it the follow-up job that builds its reference set
   (:mod:`worker.references`, sent after the commit), and the open follow-ups of the versions it supersedes end;
3. the purge, once per deletion request of the run (``purge_trajectories``): trajectory rows marked deleted
   (raw ID nulled), the bundles of the older dataset versions and of the model versions trained on the data
   (the base and its ancestors on this dataset) emptied; it returns the blob digests to delete;
4. evidence rows (Fisher statistics, auditor reports, evaluations), one ``unlearning.completed`` audit event
   and one certificate per job of the run (merged jobs included), the jobs succeeded with their result links
   and the run's evidence plots (PNGs rendered before the transaction, stored in it: ``result["plots"]``).

Before step 1 the **utility gate** judges the run (:mod:`worker.gate`: the return after vs the share of the base's and
of the lineage's original version's). When it flags a utility loss the run is *held* instead (:func:`_hold`): the
new weights are registered as a ``held`` version (no alias moves, no dataset version derived, nothing purged: the
base stays live and still needs its weights and data), the evidence rows are written, no certificate is issued,
and every job of the run ends ``needs_attention`` (``Job.attention``: the gate's numbers and the decisions
``POST /v1/jobs/{id}/decision`` takes; the primary job's result keeps what the certificate will say). An operator's
``accept`` is applied by :func:`write_accepted`, one transaction doing steps 1 and 3–4 for the held version
(derived from the line's newest dataset version, since the run's files are gone) exactly as for a run that passed,
the certificates recording the acceptance; a ``retry`` is the API's (:mod:`service.attention`).

Only after the commit are the returned blobs removed from the store: the transaction records them in
``blob_deletions`` and :func:`service.lineage.drain_blob_deletions` removes them, so a crash between the two leaves
rows the sweeper finishes at its next sweep, never a database row pointing at a deleted file. A write that fails
removes the blobs it stored that no committed row references, before its transaction lets go of its locks (a
concurrent write of the same content waits on them, so it cannot lose a blob it deduplicated onto).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.audit_log import append_event
from service.db import autocommit_connection, session_scope
from service.lineage import (
    LineMoved,
    derive_dataset_version,
    left_line,
    newest_model_version,
    purge_trajectories,
    referenced_blobs,
    register_model_version,
    release_model_version,
    schedule_blob_deletions,
)
from service.models import (
    AuditorReport,
    Certificate,
    Dataset,
    DatasetVersion,
    DeletionRequest,
    DeletionRequestTrajectory,
    Evaluation,
    FisherStat,
    Job,
    JobStatus,
    Model,
    ModelVersion,
    Trajectory,
    TrajectoryStatus,
    VersionStatus,
    new_id,
    utcnow,
)
from service.notify.outbox import request_changed
from service.reference_sets import put_reference_set
from service.security import trajectory_key
from service.settings import Settings
from service.storage import ArtifactError, ArtifactStore
from worker.certificate import (
    auditor_summary,
    body_sha256,
    certificate_head,
    evaluation_summary,
    fisher_summary,
    normalise,
)
from worker.claim import RunPlan, fail_in_session, job_actor, lock_jobs
from worker.gate import GateDecision, judge
from worker.lease import LeaseLost
from worker.specs import unlearn_options

__all__ = [
    "ATTENTION_UTILITY_LOSS",
    "AcceptanceFailed",
    "BaseSuperseded",
    "Written",
    "acceptance_failed",
    "complete_unchanged",
    "discard_written",
    "fail_run",
    "requeue_run",
    "write_accepted",
    "write_train_results",
    "write_unlearn_results",
]

log = logging.getLogger(__name__)

KEY_SCHEME = "HMAC-SHA256(secret_key, 'trajectory' 0x00 dataset_id 0x00 trajectory_id), hex"


class BaseSuperseded(RuntimeError):
    """The model got a newer version while this run computed (a stale lease's holder finished first)."""


@dataclass(frozen=True)
class Written:
    """What a successful result transaction committed."""

    output_version_id: str
    output_dataset_version_id: str | None
    certificate_ids: tuple[str, ...]
    doomed_blobs: tuple[str, ...]
    followups: tuple[str, ...] = ()
    """Jobs this transaction created, to send after the commit (the new version's reference set)."""


def _locked_run(session: Session, plan: RunPlan) -> list[Job]:
    """Lock the model, then the run's jobs, and check this process still holds all of them."""
    session.execute(select(Model.id).where(Model.id == plan.model_id).with_for_update())
    jobs = lock_jobs(session, plan.group)
    lost = [j.id for j in jobs if j.status != JobStatus.RUNNING or j.lease_owner != plan.owner]
    if lost or len(jobs) != len(plan.group):
        raise LeaseLost(f"job(s) {', '.join(lost) or plan.job_id} are no longer leased to {plan.owner}")
    return jobs


def _request_rows(session: Session, job: Job, dataset_id: str) -> list[Trajectory]:
    if job.deletion_request_id is None:
        return []
    return list(session.execute(select(Trajectory).join(
        DeletionRequestTrajectory, DeletionRequestTrajectory.trajectory_id == Trajectory.id).where(
        DeletionRequestTrajectory.request_id == job.deletion_request_id, Trajectory.dataset_id == dataset_id)
        .order_by(Trajectory.position)).scalars().all())


def _ancestors_on(session: Session, version: ModelVersion, dataset_id: str) -> list[ModelVersion]:
    """``version`` and its ancestors trained on ``dataset_id`` that still hold weights: the weights that were
    trained on the forgotten trajectories."""
    out: list[ModelVersion] = []
    current: ModelVersion | None = version
    seen: set[str] = set()
    while current is not None and current.id not in seen:
        seen.add(current.id)
        dv = session.get(DatasetVersion, current.dataset_version_id) if current.dataset_version_id else None
        if dv is not None and dv.dataset_id == dataset_id and current.bundle:
            out.append(current)
        current = session.get(ModelVersion, current.parent_version_id) if current.parent_version_id else None
    return out


def _version_ref(version: ModelVersion) -> dict[str, Any]:
    return {"version_id": version.id, "version": version.version, "weights_sha256": version.weights_sha256}


def _dataset_ref(version: DatasetVersion) -> dict[str, Any]:
    return {"version_id": version.id, "version": version.version, "fingerprint": version.fingerprint,
            "num_trajectories": version.num_trajectories}


def _certify(session: Session, *, job: Job, run_job_id: str, now: datetime, model: Model, dataset: Dataset,
             before: ModelVersion, after: ModelVersion, dv_before: DatasetVersion, dv_after: DatasetVersion,
             all_keys: Sequence[str], erased_keys: Sequence[str], earlier_keys: Sequence[str],
             method: str, method_config: dict[str, Any], unlearning: dict[str, Any], evidence: dict[str, Any],
             purged: dict[str, list[str]]) -> Certificate:
    """The job's certificate body, then its ``unlearning.completed`` event committing to the body's hash."""
    request = session.get(DeletionRequest, job.deletion_request_id) if job.deletion_request_id else None
    certificate_id = new_id()
    body = normalise({
        **certificate_head(certificate_id, now, job, request, run_job_id=run_job_id,
                           merged_into_job_id=job.merged_into_job_id),
        "trajectories": {"dataset_id": dataset.id, "key_scheme": KEY_SCHEME, "keyed_hashes": sorted(all_keys),
                         "erased_by_this_job": sorted(erased_keys), "erased_earlier": sorted(earlier_keys)},
        "model": {"id": model.id, "name": model.name, "before": _version_ref(before), "after": _version_ref(after)},
        "dataset": {"id": dataset.id, "name": dataset.name, "before": _dataset_ref(dv_before),
                    "after": _dataset_ref(dv_after), **purged},
        "method": {"name": method, "config": method_config},
        "unlearning": unlearning,
        **evidence,
    })
    digest = body_sha256(body)
    event = append_event(
        session, tenant_id=job.tenant_id, event_type="unlearning.completed", actor=job_actor(job.id),
        trajectory_keys=erased_keys, model_id=model.id, model_version_id=after.id,
        request_id=job.deletion_request_id, job_id=job.id,
        payload={"run_job_id": run_job_id, "certificate_id": certificate_id, "certificate_sha256": digest,
                 "method": method, "method_config_sha256": body_sha256({"config": method_config}),
                 "model_version_before": before.id, "model_version_after": after.id,
                 "weights_sha256_before": before.weights_sha256, "weights_sha256_after": after.weights_sha256,
                 "dataset_id": dataset.id, "dataset_version_before": dv_before.id,
                 "dataset_version_after": dv_after.id, "erased_count": len(erased_keys),
                 "erased_earlier_count": len(earlier_keys), "unchanged": after.id == before.id, **purged})
    certificate = Certificate(id=certificate_id, tenant_id=job.tenant_id,
                              deletion_request_id=job.deletion_request_id, job_id=job.id, body=body,
                              body_sha256=digest, audit_seq=event.seq, audit_hash=event.hash, created_at=now)
    session.add(certificate)
    return certificate


def _succeed(job: Job, now: datetime, result: dict[str, Any], output_version_id: str) -> None:
    job.status = JobStatus.SUCCEEDED
    job.phase = "completed"
    job.progress = 1.0
    job.eta_s = 0.0
    job.finished_at = now
    job.lease_expires_at = None
    job.output_version_id = output_version_id
    job.error = None
    job.result = normalise(result)
    request_changed(job)  # its request's status callback, written with this transaction (service.notify.outbox)


def write_unlearn_results(settings: Settings, store: ArtifactStore, plan: RunPlan, output: Any,
                          phases: list[dict[str, Any]], plots: Mapping[str, bytes] | None = None) -> Written:
    """Commit an ``rff_core.jobs.UnlearnJobOutput`` for the run (see the module docstring), with its rendered
    evidence plots (``{name: PNG bytes}``, stored and named in every job's ``result["plots"]``)."""
    result = _transaction(settings, store, lambda session, written: _write_unlearn(
        session, settings, store, plan, output, phases, written, plots or {}))
    log.info("job %s: model version %s, dataset version %s, %d certificate(s), %d blob(s) to delete",
             plan.job_id, result.output_version_id, result.output_dataset_version_id,
             len(result.certificate_ids), len(result.doomed_blobs))
    return result


def _transaction(settings: Settings, store: ArtifactStore,
                 write: Callable[[Session, set[str]], Written]) -> Written:
    """Run ``write`` in one transaction; if it fails, remove the blobs it stored that no committed row references
    (see the module docstring): while the transaction still holds its locks when ``write`` raises, after the
    rollback when the commit itself fails."""
    written: set[str] = set()
    discarded = False
    try:
        with session_scope(settings) as session:
            try:
                return write(session, written)
            except BaseException:
                discarded = True
                discard_written(settings, store, written)
                raise
    except BaseException:
        if not discarded:
            discard_written(settings, store, written)
        raise


def _store_plots(store: ArtifactStore, plots: Mapping[str, bytes], written: set[str]) -> dict[str, str]:
    """Put the evidence plots in the store (each checked to be a PNG); ``{name: sha256}`` of those stored. A plot
    the store refuses is logged and left out: a picture never fails the job it illustrates."""
    out: dict[str, str] = {}
    for name, png in plots.items():
        try:
            digest = store.put_png(png)
        except (ArtifactError, OSError):
            log.exception("evidence plot %r could not be stored; it is left out", name)
            continue
        written.add(digest)
        out[name] = digest
    return out


def _write_unlearn(session: Session, settings: Settings, store: ArtifactStore, plan: RunPlan, output: Any,
                   phases: list[dict[str, Any]], written: set[str], plots: Mapping[str, bytes]) -> Written:
    assert plan.base_version is not None
    now = utcnow()
    jobs = _locked_run(session, plan)
    newest = newest_model_version(session, plan.model_id)
    if newest is None or newest.id != plan.base_version.id:
        raise BaseSuperseded(f"model {plan.model_id} now has version {getattr(newest, 'id', None)}, not the "
                             f"base {plan.base_version.id} this run started from")
    primary = jobs[0]
    actor = job_actor(primary.id)
    model = session.get(Model, plan.model_id)
    base = session.get(ModelVersion, plan.base_version.id)
    dv_before = session.get(DatasetVersion, plan.dataset_version.id)
    assert model is not None and base is not None and dv_before is not None
    dataset = session.get(Dataset, dv_before.dataset_id)
    assert dataset is not None
    per_job = _per_job(session, jobs, dataset.id, set(plan.forget_ids))  # before the purge nulls the raw IDs
    options = unlearn_options(plan.config, settings)
    gate = judge(session, base, output.evaluations,
                 share=float(options.audit_overrides.get("utility_share", settings.utility_share)),
                 alpha=options.audit_overrides.get("verdict_alpha"))

    options_config = dict(base.config or {})
    config = {"agent": options_config.get("agent", options_config),
              "unlearning": {"method": output.method, "config": output.method_config,
                             "base_version_id": base.id, "job_id": primary.id,
                             "forget_count": len(plan.forget_ids)}}
    plot_digests = _store_plots(store, plots, written)
    if gate.hold:
        return _hold(session, settings, store, plan, output, phases, written, jobs=jobs, model=model, base=base,
                     dv_before=dv_before, config=config, gate=gate, now=now, plots=plot_digests)
    caught_up = [t.id_key for t in left_line(session, dv_before) if t.external_id in set(plan.forget_ids)]
    dv_after = derive_dataset_version(session, store, settings, tenant_id=plan.tenant_id, dataset=dataset,
                                      base=dv_before, retained=output.retained_dataset_dir,
                                      forget_ids=plan.forget_ids, job_id=primary.id, actor=actor,
                                      written=written)
    superseded = _ancestors_on(session, base, dataset.id)
    after = register_model_version(session, store, settings, tenant_id=plan.tenant_id, model=model,
                                   checkpoint_dir=output.checkpoint_dir, parent=base, dataset_version=dv_after,
                                   method=output.method, config=normalise(config),
                                   holdout_ids=plan.holdout_ids, job_id=primary.id, actor=actor,
                                   written=written)
    _evidence_rows(session, plan.tenant_id, primary.id, base, after, output)
    run = _run_record(plan, output, phases, gate, plot_digests)
    return _finish(session, store, settings, jobs=jobs, model=model, dataset=dataset, base=base, after=after,
                   dv_before=dv_before, dv_after=dv_after, per_job=per_job, superseded=superseded, run=run,
                   caught_up=caught_up, now=now, acceptance=None)


def _per_job(session: Session, jobs: Sequence[Job], dataset_id: str, forget: set[str]) -> dict[str, dict[str, Any]]:
    """Who asked for what: every keyed hash a job's request names, those this run erases, those erased earlier,
    and the rows this job's purge takes (each row once over the run)."""
    per_job: dict[str, dict[str, Any]] = {}
    assigned: set[str] = set()
    for job in jobs:
        rows = _request_rows(session, job, dataset_id)
        live = [r for r in rows if r.status == TrajectoryStatus.ACTIVE and r.external_id in forget]
        per_job[job.id] = {
            "all": [r.id_key for r in rows],
            "erased": [r.id_key for r in live],
            "earlier": [r.id_key for r in rows if r.status == TrajectoryStatus.DELETED],
            "purge": [r for r in live if r.id not in assigned],
        }
        assigned.update(r.id for r in live)
    return per_job


def _evidence_rows(session: Session, tenant_id: str, job_id: str, base: ModelVersion, after: ModelVersion,
                   output: Any) -> None:
    for layer in output.fisher_layers:
        session.add(FisherStat(tenant_id=tenant_id, job_id=job_id, model_version_id=after.id,
                               layer=str(layer["layer"])[:200], stats=normalise(layer.get("stats", {}))))
    subject_version = {"before": base.id, "after": after.id}
    for audit in output.audits:
        session.add(AuditorReport(tenant_id=tenant_id, job_id=job_id,
                                  model_version_id=subject_version[audit["subject"]],
                                  auditor=str(audit["auditor"]), subject=str(audit["subject"]),
                                  positive_rate=audit.get("positive_rate"), auc=audit.get("auc"),
                                  report=normalise(audit.get("report", {}))))
    for evaluation in output.evaluations:
        session.add(Evaluation(tenant_id=tenant_id, job_id=job_id,
                               model_version_id=subject_version[evaluation["subject"]],
                               subject=str(evaluation["subject"]), metrics=normalise(evaluation["metrics"])))


def _run_record(plan: RunPlan, output: Any, phases: list[dict[str, Any]], gate: GateDecision,
                plots: Mapping[str, str]) -> dict[str, Any]:
    """Everything about the computation that the certificate and the job result say, as JSON: kept on the
    primary job of a held run, so an acceptance certifies exactly what was computed. The job result names the
    stored evidence plots (``plots``: ``{name: sha256}``); the certificate does not (pictures are not evidence a
    verifier recomputes)."""
    result = output.result
    verdict = {**(result.get("verdict") or {"membership": None, "reason": "not audited"}),
               "utility_gate": gate.to_dict()}
    evidence = {"fisher": fisher_summary(output.fisher_layers), "auditors": auditor_summary(output.audits),
                "evaluations": evaluation_summary(output.evaluations), "verdict": verdict}
    return normalise({
        "method": output.method, "method_config": output.method_config,
        "unlearning": {"gradient_steps": result.get("gradient_steps"), "wall_time_s": output.wall_time_s,
                       "skipped": bool(result.get("unlearning_skipped")),
                       "adjustments": result.get("adjustments", []), "forget_count": len(plan.forget_ids)},
        "evidence": evidence,
        "job_result": {"weights_sha256_before": output.weights_sha256_before,
                       "weights_sha256_after": output.weights_sha256_after,
                       "gradient_steps": result.get("gradient_steps"),
                       "unlearning_skipped": bool(result.get("unlearning_skipped")),
                       "wall_time_s": output.wall_time_s, "phases": phases, "verdict": verdict,
                       "plots": dict(plots)},
    })


def _finish(session: Session, store: ArtifactStore, settings: Settings, *, jobs: Sequence[Job], model: Model,
            dataset: Dataset, base: ModelVersion,
            after: ModelVersion, dv_before: DatasetVersion, dv_after: DatasetVersion,
            per_job: dict[str, dict[str, Any]], superseded: Sequence[ModelVersion], run: dict[str, Any],
            caught_up: Sequence[str], now: datetime, acceptance: dict[str, Any] | None) -> Written:
    """The live version is registered: purge (once per request of the run), one certificate per job, the jobs
    succeeded, the doomed blobs recorded — the same for a run that passed the gate and a held run accepted."""
    primary = jobs[0]
    actor = job_actor(primary.id)
    # the new version's reference set: a follow-up job (worker.references); the open follow-ups of the versions
    # superseded here end first, so that no pending job keeps their data from the purge
    from worker.references import create_reference_job, supersede_reference_jobs

    supersede_reference_jobs(session, [base.id, *(m.id for m in superseded)], by_job_id=primary.id, now=now)
    followup = create_reference_job(session, settings, version=after, dataset_version=dv_after, created_by=primary,
                                    now=now)
    holding = list(session.execute(select(DatasetVersion).where(
        DatasetVersion.dataset_id == dataset.id, DatasetVersion.version < dv_after.version,
        DatasetVersion.bundle.is_not(None)).order_by(DatasetVersion.version)).scalars())
    doomed: set[str] = set()
    finishing = [j.id for j in jobs]
    for index, job in enumerate(jobs):
        if index > 0 and not per_job[job.id]["purge"]:
            continue
        doomed.update(purge_trajectories(
            session, store, settings, tenant_id=primary.tenant_id, dataset=dataset,
            trajectories=per_job[job.id]["purge"], new_version=dv_after, request_id=job.deletion_request_id,
            job_id=job.id, actor=actor, superseded_models=superseded if index == 0 else (),
            finishing_jobs=finishing))
    # What the purge really removed: a version another model still trains on stays until its own job.
    purged = {
        "purged_dataset_version_ids": [dv.id for dv in holding if dv.bundle is None],
        "retained_dataset_version_ids": [dv.id for dv in holding if dv.bundle is not None],
        "purged_model_version_ids": [m.id for m in superseded if not m.bundle],
    }
    # trajectories forgotten on other models that this model's old version still held: they had left the
    # dataset's line, so moving the model onto it unlearned them too
    unlearning = {**run["unlearning"], "caught_up_keyed_hashes": sorted(caught_up)}
    evidence = dict(run["evidence"])
    if acceptance is not None:
        evidence["acceptance"] = acceptance
    certificate_ids = []
    for job in jobs:
        info = per_job[job.id]
        certificate = _certify(session, job=job, run_job_id=primary.id, now=now, model=model, dataset=dataset,
                               before=base, after=after, dv_before=dv_before, dv_after=dv_after,
                               all_keys=info["all"], erased_keys=info["erased"], earlier_keys=info["earlier"],
                               method=run["method"], method_config=run["method_config"],
                               unlearning=unlearning, evidence=evidence, purged=purged)
        certificate_ids.append(certificate.id)
        _succeed(job, now, {
            "output_version_id": after.id, "output_version": after.version,
            "output_dataset_version_id": dv_after.id, "certificate_id": certificate.id,
            "run_job_id": primary.id, "merged_job_ids": [j.id for j in jobs[1:]] if job is primary else [],
            **run["job_result"], "blobs_purged": len(doomed),
            "reference_job_id": followup.id if followup is not None else None,
            **({"accepted": acceptance} if acceptance is not None else {}),
        }, after.id)
    schedule_blob_deletions(session, sorted(doomed), job_id=primary.id)
    session.flush()
    return Written(after.id, dv_after.id, tuple(certificate_ids), tuple(sorted(doomed)),
                   (followup.id,) if followup is not None else ())


# ---------------------------------------------------------------------------------------------- held runs
ATTENTION_UTILITY_LOSS = "utility_loss"


def _attention_actions(job: Job, held: ModelVersion) -> list[dict[str, Any]]:
    url = f"/v1/jobs/{job.id}/decision"
    return [
        {"action": "accept", "method": "POST", "href": url, "body": {"action": "accept"},
         "effect": f"version {held.version} goes live as a normal success would: the aliases move to it, the "
                   "forgotten trajectories are purged, and each request gets a certificate recording the "
                   "acceptance"},
        {"action": "retry", "method": "POST", "href": url,
         "body": {"action": "retry", "method": "<another method>", "method_config": {"...": "..."}},
         "effect": f"version {held.version} is discarded (its weights deleted) and a new job per request runs on "
                   "the same base with the method and/or config given; the request stays open until a run "
                   "passes the gate or is accepted"},
    ]


def _hold(session: Session, settings: Settings, store: ArtifactStore, plan: RunPlan, output: Any,
          phases: list[dict[str, Any]], written: set[str], *, jobs: Sequence[Job], model: Model,
          base: ModelVersion, dv_before: DatasetVersion, config: dict[str, Any], gate: GateDecision,
          now: datetime, plots: Mapping[str, str]) -> Written:
    """The gate flagged a utility loss: the new weights are registered as a ``held`` version (no alias moves,
    no dataset version, nothing purged: the base stays the live model and still needs its data); evidence rows
    are written; the run's jobs end ``needs_attention`` with the gate's numbers and the operator's choices."""
    primary = jobs[0]
    actor = job_actor(primary.id)
    held = register_model_version(session, store, settings, tenant_id=plan.tenant_id, model=model,
                                  checkpoint_dir=output.checkpoint_dir, parent=base, dataset_version=dv_before,
                                  method=output.method, config=normalise(config), holdout_ids=plan.holdout_ids,
                                  job_id=primary.id, actor=actor, written=written, held=True)
    _evidence_rows(session, plan.tenant_id, primary.id, base, held, output)
    run = _run_record(plan, output, phases, gate, plots)
    forget_keys = sorted(trajectory_key(settings.secret_key, dv_before.dataset_id, i) for i in plan.forget_ids)
    flagged = " and ".join(f"{name} version {gate_dict['version']}" for name, gate_dict in
                           (("the base", gate.base), ("the original", gate.original))
                           if gate_dict is not None and gate_dict.get("flag"))
    detail = (f"The return after unlearning is significantly below {gate.share:.0%} of the return of {flagged}; "
              f"model version {held.version} is held (not live), version {base.version} still serves.")
    for job in jobs:
        job.status, job.phase, job.progress, job.eta_s = JobStatus.NEEDS_ATTENTION, "needs-attention", 1.0, None
        job.finished_at, job.lease_expires_at, job.error = None, None, None
        request_changed(job)  # the request now needs attention: its status callback, in this transaction
        job.output_version_id = held.id
        job.attention = normalise({
            "reason": ATTENTION_UTILITY_LOSS, "detail": detail, "since": now.isoformat(),
            "held_version_id": held.id, "held_version": held.version, "base_version_id": base.id,
            "run_job_id": primary.id, "group": [j.id for j in jobs], "utility_gate": gate.to_dict(),
            "actions": _attention_actions(job, held), "decision": None})
        job.result = normalise({"held_version_id": held.id, "held_version": held.version, "run_job_id": primary.id,
                                "merged_job_ids": [j.id for j in jobs[1:]] if job is primary else [],
                                **run["job_result"],
                                **({"held_run": {**run, "forget_keys": forget_keys}} if job is primary else {})})
        append_event(session, tenant_id=job.tenant_id, event_type="job.needs_attention", actor=actor,
                     model_id=model.id, model_version_id=held.id, request_id=job.deletion_request_id, job_id=job.id,
                     payload={"reason": ATTENTION_UTILITY_LOSS, "run_job_id": primary.id,
                              "held_version_id": held.id, "base_version_id": base.id,
                              "utility_gate": normalise(gate.to_dict())})
    session.flush()
    return Written(held.id, None, (), ())


class AcceptanceFailed(RuntimeError):
    """An accepted held run cannot go live any more (the message says why); its jobs go back to the operator."""


def write_accepted(settings: Settings, store: ArtifactStore, job_id: str) -> Written | None:
    """Apply an operator's ``accept`` of a held run (``job_id``: the run's primary job, pending with the decision
    recorded): the held version becomes live exactly as a normal success would (dataset version derived from the
    line, aliases moved, purge, certificates that record the acceptance, jobs succeeded), in one transaction.
    None when there is nothing to apply (already applied: a redelivery). Raises :class:`AcceptanceFailed` when the
    run cannot go live (then nothing is written; see :func:`acceptance_failed`)."""
    return _transaction(settings, store, lambda session, written: _write_accepted(
        session, settings, store, job_id, written))


def _accepted_group(session: Session, job_id: str) -> tuple[Job, list[Job], dict[str, Any]] | None:
    peek = session.get(Job, job_id)
    if peek is None or peek.model_id is None:
        return None
    session.execute(select(Model.id).where(Model.id == peek.model_id).with_for_update())
    primary = lock_jobs(session, [job_id])[0]
    attention = dict(primary.attention or {})
    decision = attention.get("decision") or {}
    if primary.status != JobStatus.PENDING or decision.get("action") != "accept":
        return None
    group = lock_jobs(session, [i for i in attention.get("group", [job_id])])
    return primary, [j for j in group if j.status == JobStatus.PENDING], decision


def _write_accepted(session: Session, settings: Settings, store: ArtifactStore, job_id: str,
                    written: set[str]) -> Written | None:
    found = _accepted_group(session, job_id)
    if found is None:
        return None
    primary, jobs, decision = found
    now = utcnow()
    attention = dict(primary.attention or {})
    held = session.get(ModelVersion, attention.get("held_version_id"))
    if held is None or held.status != VersionStatus.HELD:
        raise AcceptanceFailed(f"model version {attention.get('held_version_id')} is no longer held")
    base = session.get(ModelVersion, held.parent_version_id) if held.parent_version_id else None
    current = newest_model_version(session, held.model_id)
    if base is None or current is None or current.id != base.id:
        raise AcceptanceFailed(f"the held version's base {held.parent_version_id} is no longer the model's current "
                               f"version ({getattr(current, 'id', None)})")
    model = session.get(Model, held.model_id)
    dv_before = session.get(DatasetVersion, primary.dataset_version_id) if primary.dataset_version_id else None
    assert model is not None
    if dv_before is None or dv_before.bundle is None:
        raise AcceptanceFailed("the base's dataset version is gone; retry instead")
    dataset = session.get(Dataset, dv_before.dataset_id)
    assert dataset is not None
    run = dict((primary.result or {}).get("held_run") or {})
    forget_rows = list(session.execute(select(Trajectory).where(
        Trajectory.dataset_id == dataset.id, Trajectory.id_key.in_(list(run.get("forget_keys", []))))).scalars())
    forget_ids = [t.external_id for t in forget_rows if t.external_id is not None]
    if len(forget_ids) != len(run.get("forget_keys", [])):
        raise AcceptanceFailed("some trajectories the held run forgot were purged meanwhile; retry instead")
    per_job = _per_job(session, jobs, dataset.id, set(forget_ids))
    caught_up = [t.id_key for t in left_line(session, dv_before) if t.external_id in set(forget_ids)]
    try:
        dv_after = derive_dataset_version(session, store, settings, tenant_id=primary.tenant_id, dataset=dataset,
                                          base=dv_before, retained=None, forget_ids=forget_ids, job_id=primary.id,
                                          actor=job_actor(primary.id), written=written)
    except LineMoved as exc:
        raise AcceptanceFailed(f"{exc}; the held weights still hold those trajectories: retry instead") from exc
    superseded = _ancestors_on(session, base, dataset.id)
    release_model_version(session, model=model, version=held, dataset_version=dv_after,
                          actor=str(decision.get("actor") or job_actor(primary.id)), job_id=primary.id)
    acceptance = {"accepted_by_key_id": decision.get("key_id"), "actor": decision.get("actor"),
                  "accepted_at": decision.get("at"), "note": decision.get("note"),
                  "reason": attention.get("reason"), "utility_gate": attention.get("utility_gate"),
                  "held_version_id": held.id}
    return _finish(session, store, settings, jobs=jobs, model=model, dataset=dataset, base=base, after=held,
                   dv_before=dv_before, dv_after=dv_after, per_job=per_job, superseded=superseded, run=run,
                   caught_up=caught_up, now=now, acceptance=normalise(acceptance))


def acceptance_failed(settings: Settings, job_id: str, reason: str) -> None:
    """An accepted run could not go live: its jobs go back to ``needs_attention`` (decision cleared, the failure
    recorded) so the operator can retry."""
    with session_scope(settings) as session:
        found = _accepted_group(session, job_id)
        if found is None:
            return
        primary, jobs, decision = found
        for job in jobs:
            attention = dict(job.attention or {})
            attention["decision"] = None
            attention["accept_failed"] = {"decision": decision, "reason": reason, "at": utcnow().isoformat()}
            attention["actions"] = [a for a in attention.get("actions", []) if a.get("action") != "accept"]
            job.attention = normalise(attention)
            job.status, job.phase = JobStatus.NEEDS_ATTENTION, "needs-attention"
            request_changed(job)
            append_event(session, tenant_id=job.tenant_id, event_type="job.decision_failed",
                         actor=job_actor(primary.id), model_id=job.model_id, request_id=job.deletion_request_id,
                         job_id=job.id, payload={"action": "accept", "reason": reason})


def write_train_results(settings: Settings, store: ArtifactStore, plan: RunPlan, output: Any,
                        train_config: dict[str, Any], phases: list[dict[str, Any]]) -> Written:
    """Commit an ``rff_core.jobs.TrainJobOutput``: the model's new version (parent None, method ``train``, the
    held-out IDs), its evaluation, a ``training.completed`` event, the job succeeded."""
    return _transaction(settings, store, lambda session, written: _write_train(
        session, settings, store, plan, output, train_config, phases, written))


def _write_train(session: Session, settings: Settings, store: ArtifactStore, plan: RunPlan, output: Any,
                 train_config: dict[str, Any], phases: list[dict[str, Any]], written: set[str]) -> Written:
    now = utcnow()
    jobs = _locked_run(session, plan)
    job = jobs[0]
    model = session.get(Model, plan.model_id)
    dv = session.get(DatasetVersion, plan.dataset_version.id)
    assert model is not None and dv is not None
    version = register_model_version(session, store, settings, tenant_id=plan.tenant_id, model=model,
                                     checkpoint_dir=output.checkpoint_dir, parent=None, dataset_version=dv,
                                     method="train", config=normalise({"agent": output.config,
                                                                       "train": train_config}),
                                     holdout_ids=output.holdout_ids, job_id=job.id, actor=job_actor(job.id),
                                     written=written)
    if output.reference_dir is not None:  # the membership audit's references, reused by every request on it
        version.reference_bundle = put_reference_set(store, output.reference_dir)
        written.update(version.reference_bundle.values())
    if output.evaluation is not None:
        session.add(Evaluation(tenant_id=plan.tenant_id, job_id=job.id, model_version_id=version.id,
                               subject="after", metrics=normalise(output.evaluation)))
    append_event(session, tenant_id=plan.tenant_id, event_type="training.completed", actor=job_actor(job.id),
                 model_id=model.id, model_version_id=version.id, job_id=job.id,
                 payload={"dataset_version_id": dv.id, "weights_sha256": version.weights_sha256,
                          "gradient_steps": output.gradient_steps, "holdout_count": len(output.holdout_ids),
                          "config_sha256": body_sha256(version.config)})
    _succeed(job, now, {"output_version_id": version.id, "output_version": version.version,
                        "dataset_version_id": dv.id, "weights_sha256": version.weights_sha256,
                        "gradient_steps": output.gradient_steps, "wall_time_s": output.wall_time_s,
                        "holdout_count": len(output.holdout_ids), "evaluation": output.evaluation,
                        "reference_set_s": output.reference_seconds if output.reference_dir else None,
                        "phases": phases}, version.id)
    session.flush()
    return Written(version.id, None, (), ())


def complete_unchanged(session: Session, settings: Settings, group: Sequence[Job], base: ModelVersion,
                       dv: DatasetVersion, now: datetime) -> None:
    """Complete jobs whose requests name nothing the model's current data holds (an earlier job erased it, or
    it was never in this model's dataset): no computation, the current version is the output, and each request
    still gets its certificate saying so (in the caller's transaction)."""
    model = session.get(Model, base.model_id)
    dataset = session.get(Dataset, dv.dataset_id)
    assert model is not None and dataset is not None
    method_config = dict(group[0].config or {})
    for job in group:
        rows = _request_rows(session, job, dataset.id)
        certificate = _certify(
            session, job=job, run_job_id=group[0].id, now=now, model=model, dataset=dataset, before=base,
            after=base, dv_before=dv, dv_after=dv, all_keys=[r.id_key for r in rows], erased_keys=[],
            earlier_keys=[r.id_key for r in rows if r.status == TrajectoryStatus.DELETED],
            method=job.method, method_config=method_config,
            unlearning={"gradient_steps": 0, "wall_time_s": 0.0, "skipped": True, "adjustments": [],
                        "forget_count": 0,
                        "reason": "the model's current dataset version holds none of the named trajectories"},
            evidence={"fisher": [], "auditors": [], "evaluations": [],
                      "verdict": {"membership": None, "reason": "nothing to erase: no audit"}},
            purged={"purged_dataset_version_ids": [], "purged_model_version_ids": []})
        if job is not group[0]:
            job.merged_into_job_id = group[0].id
        _succeed(job, now, {"output_version_id": base.id, "output_version": base.version,
                            "output_dataset_version_id": dv.id, "certificate_id": certificate.id,
                            "run_job_id": group[0].id, "unchanged": True, "phases": []}, base.id)
    session.flush()


def fail_run(settings: Settings, plan: RunPlan, error: dict[str, Any]) -> bool:
    """Fail the run's jobs with ``error`` (``job.failed`` each) if this process still holds them; nothing else is
    written. False if the lease was already gone (then the new holder owns the job's fate)."""
    now = utcnow()
    with session_scope(settings) as session:
        try:
            jobs = _locked_run(session, plan)
        except LeaseLost:
            return False
        for job in jobs:
            fail_in_session(session, job, error if job.id == plan.job_id else {**error, "run_job_id": plan.job_id},
                            now)
    return True


def requeue_run(settings: Settings, plan: RunPlan, reason: str) -> bool:
    """Give the run's jobs back as pending (lease released, merges undone), e.g. after :class:`BaseSuperseded` or
    :class:`~service.lineage.LineMoved`; the caller re-enqueues them. The claim's attempt is given back too: a rebase
    is not a crash, and counting it let jobs of a busy model reach ``max_attempts`` and fail as poison jobs (seen
    under load with two models on one dataset). False if the lease was already gone."""
    now = utcnow()
    with session_scope(settings) as session:
        try:
            jobs = _locked_run(session, plan)
        except LeaseLost:
            return False
        for job in jobs:
            job.status, job.phase, job.lease_expires_at, job.lease_owner = JobStatus.PENDING, "requeued", None, None
            job.merged_into_job_id, job.enqueued_at, job.eta_s = None, now, None
            job.attempts = max(0, job.attempts - 1)
            append_event(session, tenant_id=job.tenant_id, event_type="job.requeued", actor=job_actor(job.id),
                         model_id=job.model_id, request_id=job.deletion_request_id, job_id=job.id,
                         payload={"reason": reason, "attempts": job.attempts})
    return True


def discard_written(settings: Settings, store: ArtifactStore, written: set[str]) -> list[str]:
    """Remove the blobs a failed result write stored that no committed row references (read on a connection of
    its own, outside the failed transaction): a rolled-back write leaves no personal data behind."""
    if not written:
        return []
    try:
        with autocommit_connection(settings) as conn:
            used = referenced_blobs(conn)
        removed = store.delete(sorted(written - used))
    except Exception:  # the write's own error matters more; the sweeper's collection is the safety net
        log.exception("could not remove the %d blob(s) of a failed result write", len(written))
        return []
    if removed:
        log.info("removed %d blob(s) of a failed result write", len(removed))
    return removed
