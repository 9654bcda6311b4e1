"""The job functions the service's worker calls: train an agent, make an agent forget trajectories, or build the
membership audit's reference set of an existing model version (:func:`reference_set_job`).

Each takes a frozen spec of plain paths and JSON-able values, reports :class:`JobProgress` through an optional
callback, and returns a frozen output whose paths point at files it wrote under ``spec.out_dir``. Nothing here
knows about databases or queues; the worker turns the outputs into rows.

:func:`unlearn_job` on a dataset version ``D`` with held-out IDs ``H`` (never trained on) and forget IDs ``F``:

* the agent was trained on ``D_train = D ∖ H``; the method runs on ``D_train`` with ``D_f = F ∩ D_train``;
* named trajectories that were only ever held out (``F ∩ H``) need no unlearning, but are still removed
  from the retained data; when ``F ∩ D_train`` is empty the weights are carried over unchanged and the result
  says so (``result["unlearning_skipped"]``);
* the retained dataset ``D ∖ F`` is written in the native format for the new dataset version;
* audits (``spec.audit``) judge the agent *before* and *after*: the policy-only membership audit (D_f against
  the held-out trajectories, calibrated on a D_r sample) and, when ``audit_overrides["trajauditor"]`` is true,
  TrajAuditor with its shadows (below);
* with ``audit_overrides["membership"]`` true, the calibrated membership audit (``rff_core.audit.membership``):
  K reference agents trained from scratch on random halves of the whole dataset version (training and held-out
  trajectories; loaded from ``audit_overrides["reference_dir"]`` when a set covering the data is there, else
  built and saved there), the audit of D_f and a D_r sample against the held-out set before and after, and the
  verdict (``rff_core.audit.verdict``: the power control on the agent before, the equivalence rule on D_f
  after) in ``result["verdict"]["membership"]``;
* optional evaluations (``spec.eval_episodes`` > 0) roll both agents out in the dataset's environment (seed 100,
  ``eval_episodes`` per task; each reports its episodes, per-episode returns and a Student-t 95 % interval of the
  mean); the agent *before* is not rolled out again when ``spec.evaluation_before`` is that same computation (an
  earlier job's evaluation of the same weights: the previous request's "after"). The utility gate on their
  per-episode (normalised where defined) returns is ``result["verdict"]["utility"]``. When the request forgets
  whole tasks of a multi-task suite (a behaviour-level request, ``output.forget_tasks``), both agents are rolled
  out with the torso positions recorded (``output.visitation``, in memory only: the ``visitation`` evidence plot
  of :mod:`rff_core.evidence_plots`), so the "before" is rolled out again rather than reused;
* the numbers the evidence plots are drawn from stay in the output: the audits' per-trajectory scores (their
  reports), the evaluations' per-episode returns and tasks, and RFF's weight histogram
  (``result["fisher_summary"]["weights_histogram"]``);

TrajAuditor's shadows (``audit_overrides["trajauditor_shadow_data"]``):

* ``"retain"`` (the reference protocol, anchors §2.5; the default here and in experiments): copies of the agent
  before, fine-tuned on D_r = D_train ∖ D_f — they depend on D_f, so every request trains its own (cached under
  ``audit_overrides["shadow_dir"]`` if given);
* ``"version"`` (the service's default, ``RFF_AUDIT_SHADOW_DATA``): fine-tuned on the version's whole training
  data D_train, which does not depend on D_f, so they are built once per model version beside its reference set
  (:attr:`TrainJobSpec.shadows`, :attr:`ReferenceJobSpec.shadows`; stored in the same directory) and a request
  only scores. Departure: D_f's ``shadow_steps`` extra updates are in the shadows' data, so the shadows are, if
  anything, more familiar with D_f than the reference's, and an unlearned model's D_f values are likelier to fall
  outside their lists (TrajAuditor reads that as "unlearned"). TrajAuditor is the paper's metric, reported
  beside the calibrated membership audit, which alone decides the verdict; each TrajAuditor report's
  ``shadows`` entry names the data they were fine-tuned on and whether this job built them.

Audit reports name trajectories; ``spec.redact`` (e.g. a keyed hash) maps every trajectory ID appearing in the
returned JSON, so a caller that must not keep raw IDs (the audit log) never receives them.

Choices (documented config, not hidden): the audit defaults are the cheap ones a service can afford on every
request — :data:`DEFAULT_AUDIT`: the policy audit always, TrajAuditor with 2 shadows × 250 steps (the
reference's 5 × 5000 is an experiment budget; pass ``{"shadow_count": 5, "shadow_steps": 5000}`` to match it);
the membership audit is off unless asked for (``{"membership": True}``: 8 references × 1000 steps, built once per
model version when ``reference_dir`` is given; margin 0.1 and α 0.05 for the verdict, utility share 0.9).
TrajAuditor keeps the paper's decision rule (n = 20 null lists, α = 1e-4, G_crit ≈ 1.471) at any shadow count
that divides 20: ``trajauditor_noisy_evals`` None means ⌈20 / shadow_count⌉ noisy evaluations per shadow (10 for
2 shadows; 4 noisy evaluations with 2 shadows would be n = 8 and G_crit ≈ 5). Each report's ``decision_rule``
says which rule decided.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from rff_core.agents.checkpoint import load_agent, save_agent, weights_sha256
from rff_core.commands import TrainRequest, config_for_dataset
from rff_core.data.dataset import HoldoutStrategy, TrajectoryDataset
from rff_core.device import resolve_device
from rff_core.envs import get_suite
from rff_core.evaluation import EvaluationResult

if TYPE_CHECKING:
    from rff_core.audit import TrajAuditorConfig

__all__ = [
    "DEFAULT_AUDIT",
    "REFERENCE_DIR",
    "JobProgress",
    "ReferenceJobOutput",
    "ReferenceJobSpec",
    "TrainJobOutput",
    "TrainJobSpec",
    "UnlearnJobOutput",
    "UnlearnJobSpec",
    "reference_set_job",
    "train_job",
    "unlearn_job",
]

DEFAULT_AUDIT: dict[str, Any] = {
    "policy_audit": True,
    "trajauditor": True,
    "shadow_count": 2,
    "shadow_steps": 250,
    "shadow_dir": None,
    "membership": False,
    "reference_count": 8,
    "reference_steps": 1000,
    "reference_dir": None,
    "verdict_margin": 0.1,
    "verdict_alpha": 0.05,
    "utility_share": 0.9,
    "trajauditor_noisy_evals": None,
    "trajauditor_pairing": "original_critic",
    "trajauditor_shadow_data": "retain",
}
"""Audit options of :class:`UnlearnJobSpec` (``audit_overrides`` replaces any of them)."""

REFERENCE_DIR = "references"
"""Where :func:`train_job` saves the model version's reference set under its ``out_dir``."""

_EVAL_SEED = 100
"""Seed of every job evaluation (environment resets and the agent's sampling): the same weights evaluated by two
jobs give the same numbers, so one job's "after" is the next job's "before"."""


@dataclass(frozen=True)
class JobProgress:
    """One progress report: the phase, the fraction of the whole job done, and an ETA in seconds."""

    phase: str
    fraction: float
    eta_s: float | None
    message: str = ""


ProgressFn = Callable[[JobProgress], None]


class _Progress:
    """Maps phase-local progress onto the job's [0, 1] with weights per phase, and estimates the ETA."""

    def __init__(self, callback: ProgressFn | None, weights: Mapping[str, float]) -> None:
        self.callback = callback
        total = sum(weights.values())
        self.starts: dict[str, float] = {}
        acc = 0.0
        for name, w in weights.items():
            self.starts[name] = acc / total
            acc += w
        self.spans = {name: w / total for name, w in weights.items()}
        self.t0 = time.perf_counter()
        self.last = 0.0

    def __call__(self, phase: str, local: float = 0.0, message: str = "") -> None:
        if self.callback is None:
            return
        fraction = min(1.0, self.starts.get(phase, 0.0) + self.spans.get(phase, 0.0) * min(max(local, 0.0), 1.0))
        fraction = self.last = max(self.last, fraction)  # never report going backwards
        elapsed = time.perf_counter() - self.t0
        eta = elapsed * (1.0 - fraction) / fraction if fraction > 0.01 else None
        self.callback(JobProgress(phase, fraction, eta, message))


def _threads(threads: int) -> None:
    if threads > 0:
        torch.set_num_threads(threads)


def _suite_name(dataset: TrajectoryDataset) -> str | None:
    try:
        return get_suite(dataset.env_id).name
    except (KeyError, ValueError):
        return None


def _mean_ci95(values: Any) -> list[float] | None:
    """Student-t 95 % interval of the mean of ``values`` (None for fewer than 2)."""
    from rff_core.audit.intervals import mean_interval

    interval = mean_interval([v for v in values or () if v is not None])
    return None if interval is None else list(interval)


def _evaluation_key(dataset: TrajectoryDataset, episodes: int, seed: int) -> dict[str, Any]:
    """What makes two evaluations of the same weights the same computation: the suite, the episode count, the seed
    of the rollouts and the agent's sampling, and the return range normalising multi-task scores (fitted on the
    dataset, so it can change when trajectories leave it)."""
    from rff_core.commands import task_return_range

    suite = get_suite(dataset.env_id)
    return_range = dataclasses.asdict(task_return_range(dataset)) if suite.multi_task else None
    return {"suite": suite.name, "episodes": episodes, "seed": seed,
            "return_range": json.loads(json.dumps(return_range)) if return_range is not None else None}


def _evaluate(agent: Any, dataset: TrajectoryDataset, episodes: int, seed: int,
              positions: bool = False) -> tuple[dict[str, Any], EvaluationResult]:
    """Seeded rollouts of ``agent``: the returns per episode (with each episode's task), their mean and its 95 %
    interval (``episodes`` per task, so ``len(episode_returns)`` is the sample size of the interval); and the
    rollouts themselves (with the torso positions when ``positions``: the visitation densities)."""
    from rff_core.commands import evaluation_metrics, rollout_agent

    rollouts = rollout_agent(agent, dataset, episodes=episodes, generator_seed=seed, seed=seed,
                             record_positions=positions)
    metrics = {**_evaluation_key(dataset, episodes, seed), **evaluation_metrics(rollouts)}
    metrics["ci95_mean_return"] = _mean_ci95(metrics.get("episode_returns"))
    metrics["ci95_mean_normalized"] = _mean_ci95(metrics.get("episode_normalized"))
    return metrics, rollouts


def _forgotten_tasks(trained: TrajectoryDataset, forget_ids: tuple[str, ...]) -> tuple[int, ...]:
    """The tasks of a multi-task suite whose every training trajectory is forgotten: a behaviour-level request
    (however it named them), whose evidence includes the state-visitation densities."""
    suite = _suite_name(trained)
    if suite is None or not get_suite(trained.env_id).multi_task:
        return ()
    forget = set(forget_ids)
    named = {i.task for i in trained.infos if i.id in forget and i.task is not None}
    kept = {i.task for i in trained.infos if i.id not in forget}
    return tuple(sorted(int(t) for t in named - kept))


def _reusable(stored: Mapping[str, Any] | None, dataset: TrajectoryDataset, episodes: int,
              seed: int) -> bool:
    """Whether ``stored`` (an earlier evaluation of the same weights) is the evaluation :func:`_evaluate` would
    compute now: the same key (:func:`_evaluation_key`) and per-episode returns present."""
    if not stored or not stored.get("episode_returns"):
        return False
    key = _evaluation_key(dataset, episodes, seed)
    return all(stored.get(k) == v for k, v in key.items())


# ---------------------------------------------------------------------------------------------------- training
@dataclass(frozen=True)
class TrainJobSpec:
    dataset_dir: Path
    out_dir: Path
    steps: int
    seed: int = 0
    device: str = "auto"
    holdout: float = 0.1
    """Fraction of trajectories held out of training (the audits' non-members)."""
    holdout_strategy: HoldoutStrategy = "stratified"
    """How they are drawn (:meth:`TrajectoryDataset.split_holdout`): by source, task and return decile."""
    holdout_seed: int = 0
    agent_overrides: Mapping[str, Any] = field(default_factory=dict)
    """``DiffusionQLConfig`` fields to change (e.g. ``{"hidden_dim": 64}``)."""
    eval_episodes: int = 0
    threads: int = 0
    references: Mapping[str, Any] | None = None
    """When given, build the membership audit's reference set for the new model version (``ReferenceConfig``
    fields, e.g. ``{"count": 8, "steps": 1000}``) on the whole dataset, under ``out_dir/references``; unlearning
    jobs reuse it through ``audit_overrides["reference_dir"]``."""
    shadows: Mapping[str, Any] | None = None
    """With ``references``: also fine-tune TrajAuditor's shadows on the version's training data (``ShadowConfig``
    fields, e.g. ``{"count": 2, "steps": 250}``) and save them in the reference set's directory, for unlearning
    jobs with ``trajauditor_shadow_data="version"`` (see the module docstring)."""


@dataclass(frozen=True)
class TrainJobOutput:
    checkpoint_dir: Path
    config: dict[str, Any]
    holdout_ids: tuple[str, ...]
    evaluation: dict[str, Any] | None
    gradient_steps: int
    wall_time_s: float
    reference_dir: Path | None = None
    """The saved reference set (``spec.references``), else None."""
    reference_seconds: float = 0.0
    """Wall time of building it."""


def train_job(spec: TrainJobSpec, progress: ProgressFn | None = None) -> TrainJobOutput:
    """Train a Diffusion-QL agent on the dataset at ``spec.dataset_dir`` (resumes a run left in ``out_dir``)."""
    from rff_core.agents.training import CHECKPOINT_DIR, build_agent, train

    _threads(spec.threads)
    if spec.steps < 1:
        raise ValueError(f"steps must be >= 1, got {spec.steps}")
    start = time.perf_counter()
    report = _Progress(progress, {"loading": 1, "training": 97, "references": 40 if spec.references else 0,
                                  "evaluating": 2 if spec.eval_episodes else 0})
    report("loading")
    reference_config = None
    shadow_config = _version_shadow_config(spec.shadows)  # validates before any work
    if spec.references is not None:
        from rff_core.audit.membership import reference_config as make_reference_config

        reference_config = make_reference_config(**dict(spec.references))
    dataset = TrajectoryDataset.load(spec.dataset_dir)
    split = dataset.split_holdout(spec.holdout, spec.holdout_seed, strategy=spec.holdout_strategy)
    overrides = tuple(sorted(dict(spec.agent_overrides).items()))
    request = TrainRequest(data=spec.dataset_dir, out=spec.out_dir, steps=spec.steps, seed=spec.seed,
                           device=spec.device, holdout=spec.holdout, holdout_strategy=spec.holdout_strategy,
                           holdout_seed=spec.holdout_seed, overrides=overrides)
    run_dir = Path(spec.out_dir)
    agent = None
    if not (run_dir / CHECKPOINT_DIR).exists():
        agent = build_agent(split.train, config_for_dataset(dataset, request.overrides), seed=spec.seed,
                            device=spec.device)
    every = max(1, spec.steps // 100)
    agent, result = train(split.train, run_dir, spec.steps, agent=agent, seed=spec.seed, device=spec.device,
                          checkpoint_every=max(every, min(5000, spec.steps)), log_every=max(every, 100),
                          progress=False,
                          periodic=((every, lambda a: report("training", a.step / spec.steps, f"step {a.step}")),))
    reference_dir, reference_seconds = None, 0.0
    if reference_config is not None:
        from rff_core.audit.membership import ReferenceSet

        total = reference_config.count * reference_config.steps
        began = time.perf_counter()
        reference_dir = ReferenceSet.build(
            agent, dataset, reference_config,
            progress=lambda k, step: report("references", 0.9 * (k * reference_config.steps + step) / total,
                                            f"reference {k + 1}/{reference_config.count}"),
        ).save(run_dir / REFERENCE_DIR, overwrite=True)
        if shadow_config is not None:
            _save_version_shadows(agent, split.train, shadow_config, reference_dir, report)
        reference_seconds = time.perf_counter() - began
    evaluation = None
    if spec.eval_episodes > 0 and _suite_name(dataset) is not None:
        report("evaluating")
        evaluation = _evaluate(agent, dataset, spec.eval_episodes, seed=_EVAL_SEED)[0]
    checkpoint = run_dir / CHECKPOINT_DIR
    report("evaluating", 1.0, "done")
    return TrainJobOutput(checkpoint_dir=checkpoint, config=agent.config.to_dict(),
                          holdout_ids=tuple(split.holdout.ids), evaluation=evaluation, gradient_steps=result.steps,
                          wall_time_s=time.perf_counter() - start, reference_dir=reference_dir,
                          reference_seconds=reference_seconds)


# ----------------------------------------------------------------------------------------------- reference set
@dataclass(frozen=True)
class ReferenceJobSpec:
    """Build the membership audit's reference set for a model version that exists already (e.g. an unlearned one,
    whose parent's set trained on data it no longer holds): the population is the version's whole dataset version,
    the template the version's own agent (architecture and hyperparameters; its weights are not used)."""

    checkpoint_dir: Path
    dataset_dir: Path
    out_dir: Path
    references: Mapping[str, Any]
    """``ReferenceConfig`` fields, e.g. ``{"count": 8, "steps": 1000}`` (as :attr:`TrainJobSpec.references`)."""
    device: str = "auto"
    threads: int = 0
    shadows: Mapping[str, Any] | None = None
    """TrajAuditor's version shadows to add to the set (as :attr:`TrainJobSpec.shadows`), fine-tuned on the
    dataset without ``holdout_ids`` (the version's training data)."""
    holdout_ids: tuple[str, ...] = ()


@dataclass(frozen=True)
class ReferenceJobOutput:
    reference_dir: Path
    fingerprint: str
    count: int
    steps: int
    population_size: int
    train_seconds: float
    score_seconds: float
    wall_time_s: float


def reference_set_job(spec: ReferenceJobSpec, progress: ProgressFn | None = None) -> ReferenceJobOutput:
    """Train the reference agents from scratch on their halves of the dataset and save the set under
    ``spec.out_dir/references`` (replacing what a crashed attempt left there)."""
    from rff_core.audit.membership import ReferenceSet
    from rff_core.audit.membership import reference_config as make_reference_config

    _threads(spec.threads)
    start = time.perf_counter()
    config = make_reference_config(**dict(spec.references))  # validates before any work
    shadow_config = _version_shadow_config(spec.shadows)
    report = _Progress(progress, {"loading": 1, "references": 99})
    report("loading")
    dataset = TrajectoryDataset.load(spec.dataset_dir)
    agent, _, _ = load_agent(spec.checkpoint_dir, device=resolve_device(spec.device))
    total = config.count * config.steps

    def step(k: int, done: int) -> None:
        if done % max(1, config.steps // 20) == 0:
            report("references", 0.9 * (k * config.steps + done) / total, f"reference {k + 1}/{config.count}")

    report("references", 0.0, f"reference 1/{config.count}")
    references = ReferenceSet.build(agent, dataset, config, progress=step)
    path = references.save(Path(spec.out_dir) / REFERENCE_DIR, overwrite=True)
    if shadow_config is not None:
        holdout = tuple(i for i in spec.holdout_ids if i in dataset)
        _save_version_shadows(agent, dataset.without(holdout) if holdout else dataset, shadow_config, path, report)
    report("references", 1.0, "done")
    return ReferenceJobOutput(reference_dir=path, fingerprint=references.fingerprint, count=config.count,
                              steps=config.steps, population_size=len(references.population),
                              train_seconds=references.train_seconds, score_seconds=references.score_seconds,
                              wall_time_s=time.perf_counter() - start)


def _version_shadow_config(fields: Mapping[str, Any] | None) -> Any:
    """The ``ShadowConfig`` of a version's shadows (None: none to build); raises ValueError on a bad field."""
    if fields is None:
        return None
    from rff_core.audit import ShadowConfig

    try:
        return ShadowConfig(**dict(fields))
    except TypeError as exc:
        raise ValueError(f"bad shadow config {dict(fields)}: {exc}") from None


def _save_version_shadows(agent: Any, train_data: TrajectoryDataset, config: Any, directory: Path,
                          report: _Progress) -> None:
    """Fine-tune the version's TrajAuditor shadows on its training data and add them to its reference set."""
    from rff_core.audit import ShadowSet

    total = config.count * config.steps

    def step(j: int, done: int) -> None:
        if done % max(1, config.steps // 10) == 0:
            report("references", 0.9 + 0.1 * (j * config.steps + done) / max(1, total),
                   f"shadow {j + 1}/{config.count}")

    ShadowSet.train(agent, train_data, config, progress=step).save_into(directory)


# -------------------------------------------------------------------------------------------------- unlearning
@dataclass(frozen=True)
class UnlearnJobSpec:
    checkpoint_dir: Path
    dataset_dir: Path
    forget_ids: tuple[str, ...]
    holdout_ids: tuple[str, ...]
    method: str
    method_config: Mapping[str, Any]
    out_dir: Path
    seed: int = 0
    device: str = "auto"
    audit: bool = True
    audit_overrides: Mapping[str, Any] = field(default_factory=dict)
    """Replaces entries of :data:`DEFAULT_AUDIT`."""
    eval_episodes: int = 0
    threads: int = 0
    redact: Callable[[str], str] | None = None
    """Maps trajectory IDs in the returned JSON (reports, result record); None keeps them."""
    evaluation_before: Mapping[str, Any] | None = None
    """An earlier evaluation of the checkpoint's weights (e.g. the "after" of the job that produced them). Used as
    the "before" evaluation instead of rolling the agent out again when it is the same computation (same suite,
    episodes, seed and return range: ``_reusable``); its keys are kept, with ``"reused": True`` added."""


@dataclass(frozen=True)
class UnlearnJobOutput:
    checkpoint_dir: Path
    retained_dataset_dir: Path
    method: str
    method_config: dict[str, Any]
    result: dict[str, Any]
    fisher_layers: list[dict[str, Any]]
    audits: list[dict[str, Any]]
    evaluations: list[dict[str, Any]]
    weights_sha256_before: str
    weights_sha256_after: str
    wall_time_s: float
    forget_tasks: tuple[int, ...] = ()
    """The tasks forgotten whole (a behaviour-level request on a multi-task suite), else empty."""
    visitation: Mapping[str, EvaluationResult] | None = None
    """The before / after rollouts with the torso positions (behaviour-level requests with evaluations): the
    numbers of the ``visitation`` evidence plot (``rff_core.evidence_plots``), in memory only."""


def _redact_json(value: Any, ids: frozenset[str], redact: Callable[[str], str] | None) -> Any:
    if redact is None:
        return value
    if isinstance(value, str):
        return redact(value) if value in ids else value
    if isinstance(value, list | tuple):
        return [_redact_json(v, ids, redact) for v in value]
    if isinstance(value, dict):
        return {(redact(k) if k in ids else k): _redact_json(v, ids, redact) for k, v in value.items()}
    return value


def _finite(value: Any) -> Any:
    """JSON-safe numbers (NaN/inf → None), recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    return value


def _fisher_layers(summary: Mapping[str, Any] | None) -> list[dict[str, Any]]:
    if not summary:
        return []
    layers = summary.get("layers")
    if isinstance(layers, Mapping):
        rows = [{"layer": str(name), "stats": dict(stats)} for name, stats in layers.items()]
        if isinstance(summary.get("total"), Mapping):  # all parameters, with the estimate's split-half reliability
            rows.append({"layer": "all", "stats": {**summary["total"], **dict(summary.get("reliability") or {})}})
        return rows
    if isinstance(layers, list):
        return [{"layer": str(row.get("name", row.get("layer", i))), "stats": dict(row)} for i, row in
                enumerate(layers)]
    return [{"layer": "all", "stats": dict(summary)}]


def _reference_config(options: Mapping[str, Any]) -> Any:
    from rff_core.audit.membership import ReferenceConfig

    return ReferenceConfig(count=int(options["reference_count"]), steps=int(options["reference_steps"]))


def _verdict_config(options: Mapping[str, Any]) -> Any:
    from rff_core.audit.verdict import VerdictConfig

    return VerdictConfig(margin=float(options["verdict_margin"]), alpha=float(options["verdict_alpha"]),
                         utility_share=float(options["utility_share"]))


def _membership(agent_before: Any, agent_after: Any, population: TrajectoryDataset, forget: TrajectoryDataset,
                retain: TrajectoryDataset, holdout: TrajectoryDataset, options: Mapping[str, Any],
                report: _Progress) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The calibrated membership audit before and after, and the membership verdict (see the module docstring)."""
    from rff_core.audit.membership import MembershipAuditor, ReferenceSet
    from rff_core.audit.verdict import verdict_from_reports

    config = _reference_config(options)
    total = config.count * config.steps

    def progress(k: int, step: int) -> None:
        if step % max(1, config.steps // 10) == 0:
            report("auditing", 0.2 + 0.5 * (k * config.steps + step) / total, f"reference {k + 1}/{config.count}")

    start = time.perf_counter()
    built = True
    if options.get("reference_dir"):
        path = Path(options["reference_dir"])
        built = not path.exists()
        references = ReferenceSet.load_or_build(path, agent_before, population, config, progress=progress)
    else:
        references = ReferenceSet.build(agent_before, population, config, progress=progress)
    references_s = time.perf_counter() - start
    auditor = MembershipAuditor(references)
    sets = {"forget": forget, "members": auditor.member_sample(retain)}
    start = time.perf_counter()
    reports = {subject: auditor.audit(agent, sets, holdout)
               for subject, agent in (("before", agent_before), ("after", agent_after))}
    audit_s = time.perf_counter() - start
    verdict_config = _verdict_config(options)
    verdict = verdict_from_reports(reports["before"], reports["after"], verdict_config)
    out = []
    for subject, r in reports.items():
        forget_metrics = r.metrics("forget", verdict_config.score)
        out.append({"auditor": "membership", "subject": subject, "positive_rate": forget_metrics.tpr["0.05"],
                    "auc": forget_metrics.auc, "report": r.to_dict()})
    summary = {
        "membership": verdict.to_dict(),
        "reference_set": {"fingerprint": references.fingerprint, "count": config.count, "steps": config.steps,
                          "built_in_this_job": built, "train_seconds": references.train_seconds,
                          "score_seconds": references.score_seconds},
        "timings_s": {"references_s": references_s, "audit_s": audit_s},
    }
    return out, summary


def _utility(evaluations: list[dict[str, Any]], options: Mapping[str, Any]) -> dict[str, Any] | None:
    """The utility gate on the before/after evaluations (normalised returns where the suite has them)."""
    from rff_core.audit.verdict import utility_from_metrics

    by_subject = {e["subject"]: e["metrics"] for e in evaluations}
    return utility_from_metrics(by_subject.get("before"), by_subject.get("after"), _verdict_config(options))


def _trajauditor_config(options: Mapping[str, Any]) -> TrajAuditorConfig:
    """TrajAuditorConfig of the audit options (raises ValueError on a bad value, so a job can refuse it up front)."""
    from rff_core.audit import ShadowConfig, TrajAuditorConfig

    if options["trajauditor_shadow_data"] not in _SHADOW_DATA:
        raise ValueError(f"trajauditor_shadow_data must be one of {', '.join(_SHADOW_DATA)}, "
                         f"got {options['trajauditor_shadow_data']!r}")
    shadow_config = ShadowConfig(count=int(options["shadow_count"]), steps=int(options["shadow_steps"]))
    evals = options["trajauditor_noisy_evals"] or math.ceil(20 / shadow_config.count)
    return TrajAuditorConfig(shadows=shadow_config, noisy_evals=int(evals), pairing=options["trajauditor_pairing"])


_SHADOW_DATA = ("retain", "version")


def _shadows(agent_before: Any, trained: TrajectoryDataset, retain: TrajectoryDataset, config: Any,
             options: Mapping[str, Any], device: torch.device) -> tuple[Any, dict[str, Any]]:
    """TrajAuditor's shadows for this audit and how they were had (see the module docstring)."""
    from rff_core.audit import ShadowMismatchError, ShadowSet

    start = time.perf_counter()
    if options["trajauditor_shadow_data"] == "version":
        stored = options.get("reference_dir")
        note = None
        if stored and ShadowSet.present(stored):
            try:
                shadows = ShadowSet.load(stored, device=device)
                shadows.verify(agent_before, trained, config)
                return shadows, {"data": "version", "built_in_this_job": False,
                                 "train_seconds": shadows.train_seconds, "seconds": time.perf_counter() - start}
            except ShadowMismatchError as exc:  # made for another config or data: build this job's own
                note = str(exc)
        shadows = ShadowSet.train(agent_before, trained, config)
        return shadows, {"data": "version", "built_in_this_job": True, "train_seconds": shadows.train_seconds,
                         "seconds": time.perf_counter() - start, **({"stored_set_refused": note} if note else {})}
    if options.get("shadow_dir"):
        shadows = ShadowSet.load_or_train(Path(options["shadow_dir"]), agent_before, retain, config, device=device)
    else:
        shadows = ShadowSet.train(agent_before, retain, config)
    return shadows, {"data": "retain", "built_in_this_job": True, "train_seconds": shadows.train_seconds,
                     "seconds": time.perf_counter() - start}


def _audits(agent_before: Any, agent_after: Any, trained: TrajectoryDataset, forget: TrajectoryDataset,
            retain: TrajectoryDataset, holdout: TrajectoryDataset, options: Mapping[str, Any], device: torch.device,
            report: _Progress) -> list[dict[str, Any]]:
    from rff_core.audit import PolicyMembershipAuditor, TrajAuditor

    out: list[dict[str, Any]] = []
    if options["policy_audit"] and holdout.num_trajectories > 0 and retain.num_trajectories > 0:
        auditor = PolicyMembershipAuditor()
        for subject, agent in (("before", agent_before), ("after", agent_after)):
            r = auditor.audit(agent, forget, retain, holdout)
            out.append({"auditor": "policy_membership", "subject": subject,
                        "positive_rate": r.forget_positive_rate, "auc": r.forget_auc, "report": r.to_dict()})
    report("auditing", 0.2, "policy audit done")
    if options["trajauditor"] and retain.num_trajectories > 0:
        traj_config = _trajauditor_config(options)
        shadows, how = _shadows(agent_before, trained, retain, traj_config.shadows, options, device)
        report("auditing", 0.8, "shadows ready")
        traj = TrajAuditor(agent_before, shadows, traj_config)
        for subject, agent in (("before", agent_before), ("after", agent_after)):
            r = traj.audit(agent, forget, retain, shadow_data=trained if how["data"] == "version" else None)
            out.append({"auditor": "trajauditor", "subject": subject, "positive_rate": r.forget_positive_rate,
                        "auc": None, "report": {**r.to_dict(), "shadows": how}})
    return out


def unlearn_job(spec: UnlearnJobSpec, progress: ProgressFn | None = None) -> UnlearnJobOutput:
    """Run ``spec.method`` on the checkpoint so it forgets ``spec.forget_ids``; write the new checkpoint and the
    retained dataset under ``spec.out_dir`` (which must not exist: a crashed attempt's directory is replaced)."""
    from rff_core.unlearning import build_config, get_method, unlearn

    _threads(spec.threads)
    start = time.perf_counter()
    options = {**DEFAULT_AUDIT, **dict(spec.audit_overrides)}
    unknown = sorted(set(options) - set(DEFAULT_AUDIT))
    if unknown:
        raise ValueError(f"unknown audit option(s): {', '.join(unknown)}; valid: {', '.join(sorted(DEFAULT_AUDIT))}")
    resolved = build_config(get_method(spec.method), dict(spec.method_config))  # validates before any work
    if options["membership"]:
        _reference_config(options)
        _verdict_config(options)
    if spec.audit and options["trajauditor"]:
        _trajauditor_config(options)
    report = _Progress(progress, {"loading": 2, "unlearning": 60, "auditing": 30 if spec.audit else 0,
                                  "evaluating": 6 if spec.eval_episodes else 0, "writing": 2})
    report("loading")
    out = Path(spec.out_dir)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    dataset = TrajectoryDataset.load(spec.dataset_dir)
    forget_all = tuple(dict.fromkeys(spec.forget_ids))
    if not forget_all:
        raise ValueError("unlearn_job needs at least one trajectory ID to forget")
    dataset.subset(forget_all)  # names unknown IDs
    holdout_ids = tuple(i for i in spec.holdout_ids if i in dataset)
    trained = dataset.without(holdout_ids) if holdout_ids else dataset
    forget_trained = tuple(i for i in forget_all if i in trained)
    device = resolve_device(spec.device)
    agent_before, _, _ = load_agent(spec.checkpoint_dir, device=device)
    sha_before = weights_sha256(spec.checkpoint_dir)

    if forget_trained and len(forget_trained) < trained.num_trajectories:
        total = max(1, int(resolved.total_gradient_steps()))
        agent_after, result_obj = unlearn(
            agent_before, trained, forget_ids=forget_trained, method=spec.method, config=resolved, seed=spec.seed,
            progress=lambda e: report("unlearning", e.step / total, f"{e.phase} step {e.step}/{total}"))
        result = result_obj.to_dict()
        result["unlearning_skipped"] = False
    elif forget_trained:
        raise ValueError("the request names every trajectory the model was trained on; retrain from scratch on "
                         "other data instead of unlearning")
    else:
        agent_after = agent_before
        result = {"method": spec.method, "config": dataclasses.asdict(resolved),
                  "gradient_steps": 0, "wall_time_s": 0.0, "losses": [], "fisher_summary": None, "adjustments": [],
                  "unlearning_skipped": True,
                  "reason": "none of the named trajectories was trained on (all were held out); weights unchanged"}
    result["forget_trained_count"] = len(forget_trained)
    result["forget_holdout_count"] = len(forget_all) - len(forget_trained)

    audits: list[dict[str, Any]] = []
    if spec.audit and forget_trained:
        report("auditing")
        forget_set = trained.subset(forget_trained)
        retain_set = trained.without(forget_trained)
        holdout_set = dataset.subset(tuple(i for i in holdout_ids if i not in set(forget_all)))
        audits = _audits(agent_before, agent_after, trained, forget_set, retain_set, holdout_set, options, device,
                         report)
        if options["membership"]:
            if holdout_set.num_trajectories < 2 or retain_set.num_trajectories < 2:
                verdict = {"membership": {"verdict": "inconclusive", "label": "inconclusive (no audit power)",
                                          "reason": "the membership audit needs at least 2 held-out and 2 retained "
                                                    "trajectories"}}
            else:
                membership, verdict = _membership(agent_before, agent_after, dataset, forget_set, retain_set,
                                                  holdout_set, options, report)
                audits.extend(membership)
            result["verdict"] = verdict
    evaluations: list[dict[str, Any]] = []
    forget_tasks = _forgotten_tasks(trained, forget_trained)
    visitation: dict[str, EvaluationResult] | None = None
    if spec.eval_episodes > 0 and _suite_name(dataset) is not None:
        report("evaluating")
        positions = bool(forget_tasks)  # the visitation densities need both sides' positions: no reuse then
        rollouts: dict[str, EvaluationResult] = {}
        if not positions and _reusable(spec.evaluation_before, dataset, spec.eval_episodes, _EVAL_SEED):
            assert spec.evaluation_before is not None
            evaluations.append({"subject": "before", "metrics": {**dict(spec.evaluation_before), "reused": True}})
        else:
            report("evaluating", 0.0, "rolling out the agent before")
            metrics, rollouts["before"] = _evaluate(agent_before, dataset, spec.eval_episodes, _EVAL_SEED, positions)
            evaluations.append({"subject": "before", "metrics": metrics})
        report("evaluating", 0.5, "rolling out the agent after")
        metrics, rollouts["after"] = _evaluate(agent_after, dataset, spec.eval_episodes, _EVAL_SEED, positions)
        evaluations.append({"subject": "after", "metrics": metrics})
        result.setdefault("verdict", {})["utility"] = _utility(evaluations, options)
        if positions:
            visitation = rollouts

    report("writing")
    checkpoint = save_agent(agent_after, out / "checkpoint")
    retained = dataset.without(forget_all).save(out / "retained")
    ids = frozenset(dataset.ids)
    fisher = _fisher_layers(result.get("fisher_summary"))
    report("writing", 1.0, "done")
    return UnlearnJobOutput(
        checkpoint_dir=checkpoint,
        retained_dataset_dir=retained,
        method=spec.method,
        method_config=_finite(json.loads(json.dumps(result.get("config", {}), default=str))),
        result=_finite(_redact_json(result, ids, spec.redact)),
        fisher_layers=_finite(fisher),
        audits=_finite(_redact_json(audits, ids, spec.redact)),
        evaluations=_finite(evaluations),
        weights_sha256_before=sha_before,
        weights_sha256_after=weights_sha256(checkpoint),
        wall_time_s=time.perf_counter() - start,
        forget_tasks=forget_tasks,
        visitation=visitation,
    )
