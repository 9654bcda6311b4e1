"""The job lifecycle, run in a prefork child: claim → materialise → compute → write results (or fail).

::

    claim_job (one transaction: idempotence, per-model serialisation, rebase, merge, lease)
      │ purge → worker.purge.run_purge (one transaction, no lease; blobs deleted after it)
      │ run
      ├─ Heartbeat thread renews the lease every lease_s / 3
      ├─ materialise the base checkpoint and the dataset version into temporary directories
      ├─ rff_core.jobs.unlearn_job / train_job / reference_set_job, with a ProgressRecorder writing phase /
      │  progress / ETA; an unlearning run's evidence plots drawn (rff_core.evidence_plots; one that cannot be
      │  drawn is left out, never a failure) and stored as PNGs with its results
      ├─ success → results.write_*_results / references.write_reference_results (ONE transaction), then the
      │  purged blobs it recorded are deleted; the jobs it created (an unlearned version's reference-set
      │  follow-up) or that wait for it (:mod:`worker.references`) are sent (``Outcome.send``)
      │  (a run the utility gate holds writes its held version and ends ``needs_attention``)
      ├─ exception → results.fail_run: job failed with a problem, ``job.failed``, nothing else
      └─ lease lost → nothing written (the new holder decides)

A claim answered ``accept`` (an operator accepted a held run) runs no computation: ``results.write_accepted`` makes
the held version live in one transaction, or hands the jobs back to the operator when it no longer can.

A crash (the child or the whole worker killed) writes nothing either: the lease expires and the sweeper
re-enqueues the job or, after ``max_attempts``, fails it; a crash after the commit leaves the purged blobs to the
sweeper (``blob_deletions``). A run whose result cannot go on the dataset's line any more (another model's job
dropped data this model holds, :class:`~service.lineage.LineMoved`) or whose base was superseded is requeued.
Temporary directories live under the artifact store's local scratch directory (its ``tmp/``, or this machine's
``RFF_SCRATCH_DIR`` when the store is remote) and are removed on every path that returns.

``RFF_TEST_PAUSE_AFTER_COMMIT`` (a file path; tests only) makes the child create that file right after a
successful result commit and wait there, so a test can SIGKILL the worker between the commit and the blob
deletion.

Torch is imported here only through ``rff_core.jobs``, inside :func:`_compute_unlearn` / :func:`_compute_train`,
i.e. in the child that runs the job.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import select

from service.db import session_scope
from service.lineage import LineMoved, drain_blob_deletions, materialize_dataset_version, materialize_model_version
from service.models import Evaluation
from service.reference_sets import materialize_reference_set
from service.security import trajectory_key
from service.settings import Settings
from service.storage import ArtifactStore
from worker.claim import REFERENCES, TRAIN, Claim, RunPlan, claim_job
from worker.eta import PhaseTimings, load_phase_timings
from worker.lease import Heartbeat, LeaseLost, make_owner
from worker.problems import problem_for_exception
from worker.progress import ProgressRecorder
from worker.purge import run_purge
from worker.references import write_reference_results
from worker.results import (
    AcceptanceFailed,
    BaseSuperseded,
    Written,
    acceptance_failed,
    fail_run,
    requeue_run,
    write_accepted,
    write_train_results,
    write_unlearn_results,
)
from worker.specs import (
    reference_job_options,
    reference_options,
    train_options,
    unlearn_options,
    version_shadow_options,
)

__all__ = ["Outcome", "run_claimed", "run_job"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Outcome:
    """What one delivery did: ``skip`` | ``defer`` | ``failed`` | ``completed`` | ``succeeded`` | ``lost`` |
    ``requeued``."""

    action: str
    job_id: str
    reason: str
    retry_in_s: float | None = None
    output_version_id: str | None = None
    merged: tuple[str, ...] = ()
    send: tuple[str, ...] = ()
    """Jobs to send now: the follow-ups the result created, or the jobs waiting for the set a follow-up built."""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@contextmanager
def _work_dir(store: ArtifactStore, job_id: str) -> Iterator[Path]:
    path = Path(tempfile.mkdtemp(prefix=f"job-{job_id}-", dir=store.root / "tmp"))
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def _timings(settings: Settings, plan: RunPlan) -> PhaseTimings | None:
    """Earlier jobs' phase durations for this job's ETA (see :mod:`worker.eta`)."""
    with session_scope(settings) as session:
        return load_phase_timings(session, kind=plan.kind, method=plan.method,
                                  size=plan.dataset_version.num_transitions)


def run_job(settings: Settings, job_id: str, *, task_id: str | None = None) -> Outcome:
    """Run (or decline) one delivery of job ``job_id``."""
    claim: Claim = claim_job(settings, job_id, make_owner(task_id))
    if claim.action == "accept":
        return _apply_acceptance(settings, job_id)
    if claim.action == "purge":
        done = run_purge(settings, job_id)
        log.info("purge job %s: %s (%s)", job_id, done.action, done.reason)
        if done.blobs_scheduled:
            _pause_after_commit()
            _delete_purged(settings, ArtifactStore.from_settings(settings), job_id)
        return Outcome(done.action, job_id, done.reason, retry_in_s=done.retry_in_s)
    if claim.action != "run":
        log.info("job %s: %s (%s)", job_id, claim.action, claim.reason)
        return Outcome(claim.action, job_id, claim.reason, retry_in_s=claim.retry_in_s, merged=claim.merged)
    assert claim.plan is not None
    return run_claimed(settings, claim.plan)


def run_claimed(settings: Settings, plan: RunPlan) -> Outcome:
    """Run a claimed plan (lease held): compute, write the results or fail, as the module docstring says."""
    job_id = plan.job_id
    store = ArtifactStore.from_settings(settings)
    heartbeat = Heartbeat(settings, plan.group, plan.owner).start()
    recorder = ProgressRecorder(settings, plan.group, plan.owner, heartbeat.lost, timings=_timings(settings, plan))
    try:
        with _work_dir(store, job_id) as work:
            recorder.phase("materializing", 0.0)
            if plan.kind == REFERENCES:
                references = _compute_references(settings, store, plan, work, recorder)
                recorder.phase("writing-results", 0.98)
                heartbeat.stop()
                done = write_reference_results(settings, store, plan, references, recorder.history)
                return Outcome("succeeded" if done.action == "stored" else "completed", job_id, done.reason,
                               output_version_id=done.version_id, send=done.wake)
            if plan.kind == TRAIN:
                options = train_options(plan.config)
                output = _compute_train(settings, store, plan, options, work, recorder)
                recorder.phase("writing-results", 0.98)
                heartbeat.stop()  # from here the result transaction's row locks protect the job
                written = write_train_results(settings, store, plan, output, asdict(options), recorder.history)
            else:
                output = _compute_unlearn(settings, store, plan, work, recorder)
                recorder.phase("writing-results", 0.98)
                plots = _render_plots(job_id, output)  # under the heartbeat: it takes a second or two
                heartbeat.stop()
                written = write_unlearn_results(settings, store, plan, output, recorder.history, plots)
        _pause_after_commit()
        if written.doomed_blobs:
            _delete_purged(settings, store, plan.job_id)
        return _succeeded(plan, written)
    except LeaseLost as exc:
        log.warning("job %s: %s; writing nothing", job_id, exc)
        return Outcome("lost", job_id, str(exc))
    except (BaseSuperseded, LineMoved) as exc:
        log.warning("job %s: %s; requeueing it to rebase", job_id, exc)
        requeued = requeue_run(settings, plan, str(exc))
        return Outcome("requeued" if requeued else "lost", job_id, str(exc), retry_in_s=0.0 if requeued else None,
                       merged=plan.group[1:])
    except Exception as exc:  # the job failed; SystemExit/KeyboardInterrupt (shutdown) leave it to the lease
        log.exception("job %s failed in phase %s", job_id, recorder.current_phase)
        error = problem_for_exception(exc, phase=recorder.current_phase,
                                      time_limit_s=int(settings.job_time_limit_s * 0.95))
        heartbeat.stop()
        if fail_run(settings, plan, error):
            return Outcome("failed", job_id, str(error["detail"]))
        return Outcome("lost", job_id, "failed after the lease was lost; the new holder decides")
    finally:
        heartbeat.stop()


def _apply_acceptance(settings: Settings, job_id: str) -> Outcome:
    """An operator accepted a held run: make it live (one transaction), then delete what its purge doomed; if it
    cannot go live any more, its jobs go back to the operator."""
    store = ArtifactStore.from_settings(settings)
    try:
        written = write_accepted(settings, store, job_id)
    except AcceptanceFailed as exc:
        log.warning("job %s: the accepted run cannot go live: %s", job_id, exc)
        acceptance_failed(settings, job_id, str(exc))
        return Outcome("failed", job_id, f"acceptance could not be applied: {exc}")
    if written is None:
        return Outcome("skip", job_id, "the acceptance was already applied")
    if written.doomed_blobs:
        _delete_purged(settings, store, job_id)
    return Outcome("succeeded", job_id, "accepted held version made live", output_version_id=written.output_version_id,
                   send=written.followups)


def _delete_purged(settings: Settings, store: ArtifactStore, job_id: str) -> None:
    """Delete the blobs the committed purge recorded; if that fails, the sweeper's next sweep does it."""
    try:
        with session_scope(settings) as session:
            removed = drain_blob_deletions(session, store, job_id=job_id)
    except Exception:
        log.exception("job %s: could not delete the purged blobs; the sweeper will", job_id)
        return
    log.info("job %s: deleted %d purged blob(s) from the artifact store", job_id, len(removed))


def _pause_after_commit() -> None:
    """The test hook of the module docstring: announce the commit, then wait to be killed."""
    marker = os.environ.get("RFF_TEST_PAUSE_AFTER_COMMIT")
    if not marker:
        return
    with open(marker, "w") as f:
        f.write(str(os.getpid()))
    while True:
        time.sleep(3600)


def _succeeded(plan: RunPlan, written: Written) -> Outcome:
    return Outcome("succeeded", plan.job_id, "results written", output_version_id=written.output_version_id,
                   merged=plan.group[1:], send=written.followups)


def _compute_unlearn(settings: Settings, store: ArtifactStore, plan: RunPlan, work: Path,
                     recorder: ProgressRecorder) -> Any:
    from rff_core.jobs import UnlearnJobSpec, unlearn_job  # torch: only here, in the child

    assert plan.base_version is not None
    options = unlearn_options(plan.config, settings)
    dataset_id = plan.dataset_version.dataset_id
    secret = settings.secret_key

    def redact(trajectory_id: str) -> str:
        # Reports name trajectories; the database and the log keep only keyed hashes.
        return trajectory_key(secret, dataset_id, trajectory_id)

    with ExitStack() as stack:
        checkpoint = stack.enter_context(materialize_model_version(store, plan.base_version))
        data = stack.enter_context(materialize_dataset_version(store, plan.dataset_version))
        audit_overrides = dict(options.audit_overrides)
        if audit_overrides.get("membership") and not audit_overrides.get("reference_dir"):
            # the base version's stored set, else one built here for this job (the base is superseded by it)
            bundle = plan.base_version.reference_bundle
            audit_overrides["reference_dir"] = str(
                stack.enter_context(materialize_reference_set(store, bundle, work)) if bundle
                else work / "references")
        spec = UnlearnJobSpec(checkpoint_dir=checkpoint, dataset_dir=data, forget_ids=plan.forget_ids,
                              holdout_ids=plan.holdout_ids, method=plan.method, method_config=options.method_config,
                              out_dir=work / "out", seed=options.seed, device=settings.device, audit=options.audit,
                              audit_overrides=audit_overrides, eval_episodes=options.eval_episodes,
                              threads=settings.worker_threads, redact=redact,
                              evaluation_before=_stored_evaluation(settings, plan, options.eval_episodes))
        return unlearn_job(spec, progress=recorder)


def _render_plots(job_id: str, output: Any) -> dict[str, bytes]:
    """The run's evidence plots as PNG bytes (:mod:`rff_core.evidence_plots`); whatever cannot be drawn is logged
    and left out — never a failed job."""
    try:
        from rff_core.evidence_plots import job_figures, render_pngs

        plots = render_pngs(job_figures(output))
    except Exception:
        log.exception("job %s: the evidence plots could not be drawn; the job goes on without them", job_id)
        return {}
    log.info("job %s: evidence plots %s", job_id, ", ".join(plots) or "none")
    return plots


def _stored_evaluation(settings: Settings, plan: RunPlan, episodes: int) -> dict[str, Any] | None:
    """The newest stored evaluation of the run's base version with ``episodes`` episodes — typically the "after"
    of the job that produced it — as a candidate for this run's "before" (rff_core reuses it only when it is the
    same computation, ``UnlearnJobSpec.evaluation_before``), naming the job that rolled it out."""
    if episodes <= 0 or plan.base_version is None:
        return None
    with session_scope(settings) as session:
        rows = session.execute(select(Evaluation.metrics, Evaluation.job_id).where(
            Evaluation.model_version_id == plan.base_version.id, Evaluation.tenant_id == plan.tenant_id)
            .order_by(Evaluation.id.desc())).all()
    for metrics, job_id in rows:
        if (metrics or {}).get("episodes") == episodes:
            return {"evaluated_by_job_id": job_id, **metrics}
    return None


def _compute_references(settings: Settings, store: ArtifactStore, plan: RunPlan, work: Path,
                        recorder: ProgressRecorder) -> Any:
    from rff_core.jobs import ReferenceJobSpec, reference_set_job  # torch: only here, in the child

    assert plan.base_version is not None
    with ExitStack() as stack:
        checkpoint = stack.enter_context(materialize_model_version(store, plan.base_version))
        data = stack.enter_context(materialize_dataset_version(store, plan.dataset_version))
        references, shadows = reference_job_options(plan.config)
        spec = ReferenceJobSpec(checkpoint_dir=checkpoint, dataset_dir=data, out_dir=work / "out",
                                references=references, device=settings.device, threads=settings.worker_threads,
                                shadows=shadows, holdout_ids=plan.holdout_ids)
        return reference_set_job(spec, progress=recorder)


def _compute_train(settings: Settings, store: ArtifactStore, plan: RunPlan, options: Any, work: Path,
                   recorder: ProgressRecorder) -> Any:
    from rff_core.jobs import TrainJobSpec, train_job  # torch: only here, in the child

    with materialize_dataset_version(store, plan.dataset_version) as data:
        spec = TrainJobSpec(dataset_dir=data, out_dir=work / "train", steps=options.steps, seed=options.seed,
                            device=settings.device, holdout=options.holdout,
                            holdout_strategy=options.holdout_strategy, holdout_seed=options.holdout_seed,
                            agent_overrides=options.agent_overrides, eval_episodes=options.eval_episodes,
                            threads=settings.worker_threads, references=reference_options(settings),
                            shadows=version_shadow_options(settings))
        return train_job(spec, progress=recorder)
