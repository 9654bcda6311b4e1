"""The stages every experiment is built from, over one suite and one profile: :class:`ExperimentContext`.

Each method below is one stage of :class:`~rff_core.experiments.stages.StageRunner`, keyed by its config and
by the digests of the stages it reads:

=================  ==============================================  ==========================================
stage (kind)       key                                             writes
=================  ==============================================  ==========================================
``data``           suite, resolved CollectProfile, data seed,      ``collect/`` (the resumable collection run,
                   kind                                            ``collect/dataset`` the dataset)
``agent``          training-split fingerprint, DiffusionQLConfig,  ``run/`` (a resumable ``train`` run dir)
                   steps, seed
``unlearn``        base digest, split, forget IDs, method,         ``agent/`` checkpoint, ``result.json``,
                   resolved method config, seed                    ``losses.jsonl``
``shadows``        base digest, D_r fingerprint, ShadowConfig      ``shadows/`` (a ShadowSet)
``trajaudit``      audited/base/shadow digests, D_f, D_r,          ``report.json`` (TrajAuditReport)
                   TrajAuditorConfig
``policyaudit``    audited digest, D_f, D_r, held-out,             ``report.json`` (PolicyAuditReport)
                   PolicyAuditConfig
``references``     dataset fingerprint, base agent's config,       ``references/`` (the membership audit's
                   ReferenceConfig                                  ReferenceSet)
``membership``     audited/reference digests, D_f, D_r, held-out,  ``report.json`` (MembershipReport); the
                   MembershipAuditConfig, VerdictConfig             result keeps the scores the verdict reads
``eval``           agent digest, suite, episodes, seeds, cap,      ``evaluation.json``, ``positions.npz``
                   return range
=================  ==============================================  ==========================================

Agents, shadow sets and auditors are loaded lazily and cached, so a call whose stages all exist loads no
model at all. Choices:

1. A profile's ``data`` that names a collection profile is collected inside the experiment's directory
   (stage ``data``); a path is read as it is (not copied) and must belong to the suite.
2. Evaluation acts with its own generator seeded with the profile's ``eval_seed`` (never the agent's act
   stream), so an evaluation depends on the checkpoint and the seed only, not on what ran before it.
3. Multi-task evaluations are normalised by the per-task return ranges of the *whole* behaviour dataset
   (the README's convention for ``rff eval``), single-task ones by D4RL's reference scores.
4. Every method starts from the same base agent and gets the replicate's seed (paper §4.1: "all methods start
   from the same pre-trained diffusion policy and critic").
5. Retrain's full per-step loss history (100k records in the paper profile) goes to ``losses.jsonl``, not into
   ``result.json``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rff_core.agents.checkpoint import load_agent, save_agent
from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.agents.training import build_agent, train
from rff_core.audit import (
    PolicyAuditConfig,
    PolicyMembershipAuditor,
    ShadowConfig,
    ShadowSet,
    TrajAuditor,
    TrajAuditorConfig,
)
from rff_core.audit.membership import MembershipAuditConfig, MembershipAuditor, ReferenceConfig, ReferenceSet
from rff_core.audit.verdict import VerdictConfig
from rff_core.collect import PROFILES as COLLECT_PROFILES
from rff_core.collect import collect_dataset, default_kind
from rff_core.collect import get_profile as get_collect_profile
from rff_core.commands import config_for_dataset
from rff_core.data.dataset import HoldoutSplit, TrajectoryDataset
from rff_core.envs import TaskReturnRange, TaskSuite, get_suite
from rff_core.evaluation import EpisodeRecord, EvaluationResult, evaluate_policy
from rff_core.experiments.profiles import ExperimentProfile
from rff_core.experiments.stages import StageRecord, StageRunner, atomic_write_text, key_digest
from rff_core.unlearning import build_config, get_method, unlearn

__all__ = ["ExperimentContext", "Variant", "ids_digest"]


@dataclass(frozen=True)
class Variant:
    """One column of a table: a registered method under a label, with config fields on top of the profile's."""

    label: str
    """Name in tables and stage labels (``rff``, ``rff_actor_only``, …)."""
    method: str
    """Registered unlearning method (:func:`rff_core.unlearning.available_methods`)."""
    config: dict[str, Any] = field(default_factory=dict)
    """Config fields of this variant (e.g. ``{"critic": False}``), applied after the profile's overrides."""


def ids_digest(ids: Sequence[str]) -> str:
    """SHA-256 of the newline-joined IDs (their order matters: callers pass dataset order)."""
    return hashlib.sha256("\n".join(ids).encode("utf-8")).hexdigest()


def _write_json(path: Path, payload: Any) -> None:
    atomic_write_text(path, json.dumps(payload, indent=2, sort_keys=True, default=str) + "\n")


class ExperimentContext:
    """Stages of one suite under one profile, stored under ``out/stages``."""

    def __init__(
        self,
        out: str | Path,
        profile: ExperimentProfile,
        suite: str,
        *,
        device: str = "auto",
        progress: bool = False,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.out = Path(out)
        self.profile = profile
        self.suite: TaskSuite = get_suite(suite)
        self.device = device
        self.progress = progress
        self.runner = StageRunner(self.out / "stages", log=log)
        self._dataset: TrajectoryDataset | None = None
        self._agents: dict[str, DiffusionQL] = {}
        self._shadow_sets: dict[str, ShadowSet] = {}
        self._auditors: dict[tuple[str, str], TrajAuditor] = {}
        self.data_source: dict[str, Any] = {}

    # ------------------------------------------------------------------ data
    def dataset(self) -> TrajectoryDataset:
        """The behaviour dataset (collected by the ``data`` stage, or read from the profile's path)."""
        if self._dataset is not None:
            return self._dataset
        source = self.profile.data
        if source in COLLECT_PROFILES:
            collect = get_collect_profile(source).replace(**self.profile.collect_overrides)
            kind = default_kind(self.suite.name)
            key = {"suite": self.suite.name, "collect_profile": collect.to_dict(), "seed": self.profile.data_seed,
                   "kind": kind}

            def compute(work: Path) -> dict[str, Any]:
                ds = collect_dataset(self.suite.name, collect, out_dir=work / "collect", seed=self.profile.data_seed,
                                     kind=kind, progress=self.progress)
                return {"dataset": "collect/dataset", "name": ds.name, "trajectories": ds.num_trajectories,
                        "transitions": ds.num_transitions, "fingerprint": ds.fingerprint()}

            record = self.runner.run("data", f"{self.suite.name}-{source}", key, compute)
            dataset = TrajectoryDataset.load(record.path / record.result["dataset"])
            self.data_source = {"collect_profile": source, "collect_overrides": dict(self.profile.collect_overrides),
                                "kind": kind, "path": str(record.path / record.result["dataset"])}
        else:
            path = Path(source)
            if not path.exists():
                raise FileNotFoundError(
                    f"profile data {source!r} is neither a collection profile ({', '.join(sorted(COLLECT_PROFILES))}) "
                    "nor an existing dataset directory"
                )
            dataset = TrajectoryDataset.load(path)
            self.data_source = {"path": str(path.resolve())}
        found = get_suite(dataset.env_id).name
        if found != self.suite.name:
            raise ValueError(
                f"dataset {dataset.name!r} belongs to suite {found!r}, the experiment runs {self.suite.name!r}"
            )
        self.data_source.update({"name": dataset.name, "trajectories": dataset.num_trajectories,
                                 "transitions": dataset.num_transitions, "fingerprint": dataset.fingerprint()})
        self._dataset = dataset
        return dataset

    def holdout(self, dataset: TrajectoryDataset) -> HoldoutSplit:
        """Training split and never-trained-on trajectories, stratified by source, task and return decile."""
        return dataset.split_holdout(self.profile.holdout_fraction, self.profile.holdout_seed,
                                     strategy=self.profile.holdout_strategy,
                                     stratify_by="task" if self.suite.multi_task else None)

    def return_range(self, dataset: TrajectoryDataset) -> TaskReturnRange | None:
        """Per-task return ranges of the behaviour data for multi-task suites (None: D4RL scores apply)."""
        if not self.suite.multi_task:
            return None
        returns: dict[int, list[float]] = {}
        for info, value in zip(dataset.infos, dataset.returns_array(), strict=True):
            if info.task is not None:
                returns.setdefault(int(info.task), []).append(float(value))
        return TaskReturnRange.from_returns(returns)

    # ------------------------------------------------------------------ agents
    def agent(self, record: StageRecord) -> DiffusionQL:
        """The agent a stage (``agent`` or ``unlearn``) saved, loaded once per call."""
        if record.digest not in self._agents:
            agent, _, _ = load_agent(record.path / record.result["checkpoint"], device=self.device)
            self._agents[record.digest] = agent
        return self._agents[record.digest]

    def base_agent(self, train_set: TrajectoryDataset, seed: int) -> StageRecord:
        """The Diffusion-QL agent every method starts from, trained ``train_steps`` on ``train_set``."""
        config = config_for_dataset(train_set, tuple(self.profile.agent_overrides.items()))
        steps = self.profile.train_steps
        key = {"train": train_set.fingerprint(), "config": config.to_dict(), "steps": steps, "seed": seed}

        def compute(work: Path) -> dict[str, Any]:
            agent = build_agent(train_set, config, seed=seed, device=self.device)
            agent, result = train(train_set, work / "run", steps, agent=agent, seed=seed, device=self.device,
                                  checkpoint_every=self.profile.checkpoint_every, log_every=min(1000, steps),
                                  progress=self.progress)
            self._agents[key_digest(key)] = agent
            return {"checkpoint": "run/checkpoint", "steps": result.steps, "resumed_from": result.resumed_from,
                    "wall_time_s": result.wall_time_s, "steps_per_second": result.steps_per_second,
                    "final_metrics": result.final_metrics}

        return self.runner.run("agent", f"{self.suite.name}-s{seed}", key, compute)

    def method_config(self, variant: Variant) -> Any:
        """The resolved config dataclass of ``variant`` under this profile."""
        spec = get_method(variant.method)
        return build_config(spec, self.profile.method_config(spec.name, variant.config))

    def unlearning(
        self, base: StageRecord, train_set: TrajectoryDataset, forget_ids: Sequence[str], variant: Variant, seed: int
    ) -> StageRecord:
        """One unlearning run of ``variant`` from the base agent, forgetting ``forget_ids`` of ``train_set``."""
        config = self.method_config(variant)
        forget_ids = tuple(forget_ids)
        key = {"base": base.digest, "train": train_set.fingerprint(), "forget_ids": ids_digest(forget_ids),
               "num_forget": len(forget_ids), "method": variant.method, "config": dataclasses.asdict(config),
               "seed": seed}

        def compute(work: Path) -> dict[str, Any]:
            agent, result = unlearn(self.agent(base), train_set, forget_ids=forget_ids, method=variant.method,
                                    config=config, seed=seed)
            save_agent(agent, work / "agent", extra={"unlearning": {"method": variant.method, "label": variant.label}})
            self._agents[key_digest(key)] = agent
            full = result.to_dict()
            losses = full.pop("losses")
            atomic_write_text(work / "losses.jsonl", "".join(json.dumps(r) + "\n" for r in losses))
            _write_json(work / "result.json", full)
            return {"checkpoint": "agent", "label": variant.label, "method": result.method,
                    "gradient_steps": result.gradient_steps, "wall_time_s": result.wall_time_s,
                    "phase_seconds": result.phase_seconds, "num_forget_transitions": result.num_forget_transitions,
                    "num_retain_transitions": result.num_retain_transitions,
                    "num_adjustments": len(result.adjustments)}

        return self.runner.run("unlearn", f"{self.suite.name}-s{seed}-{variant.label}", key, compute)

    # ------------------------------------------------------------------ audits
    def shadow_config(self, seed: int) -> ShadowConfig:
        return ShadowConfig(count=self.profile.shadow_count, steps=self.profile.shadow_steps, seed=seed)

    def trajauditor_config(self, seed: int) -> TrajAuditorConfig:
        return TrajAuditorConfig(shadows=self.shadow_config(seed), **self.profile.trajauditor_overrides)

    def policy_audit_config(self) -> PolicyAuditConfig:
        return PolicyAuditConfig(**self.profile.policy_audit_overrides)

    def shadows(self, base: StageRecord, retain: TrajectoryDataset, seed: int) -> StageRecord:
        """TrajAuditor's shadow agents for (base agent, D_r)."""
        config = self.shadow_config(seed)
        key = {"base": base.digest, "retain": retain.fingerprint(), "shadows": config.to_dict()}

        def compute(work: Path) -> dict[str, Any]:
            shadows = ShadowSet.load_or_train(work / "shadows", self.agent(base), retain, config, device=self.device)
            self._shadow_sets[key_digest(key)] = shadows
            return {"shadows": "shadows", "train_seconds": shadows.train_seconds, "fingerprint": shadows.fingerprint}

        return self.runner.run("shadows", f"{self.suite.name}-s{seed}-n{retain.num_trajectories}", key, compute)

    def _auditor(self, base: StageRecord, shadows: StageRecord, config: TrajAuditorConfig) -> TrajAuditor:
        slot = (base.digest, shadows.digest)
        if slot not in self._auditors:
            if shadows.digest not in self._shadow_sets:
                self._shadow_sets[shadows.digest] = ShadowSet.load(shadows.path / shadows.result["shadows"],
                                                                   device=self.device)
            self._auditors[slot] = TrajAuditor(self.agent(base), self._shadow_sets[shadows.digest], config)
        return self._auditors[slot]

    def traj_audit(
        self, target: StageRecord, base: StageRecord, shadows: StageRecord, forget: TrajectoryDataset,
        retain: TrajectoryDataset, seed: int, label: str,
    ) -> StageRecord:
        """TrajAuditor positive rates of ``target`` on D_f and on the retain sample."""
        config = self.trajauditor_config(seed)
        key = {"target": target.digest, "base": base.digest, "shadows": shadows.digest,
               "forget": forget.fingerprint(), "retain": retain.fingerprint(), "config": config.to_dict()}

        def compute(work: Path) -> dict[str, Any]:
            report = self._auditor(base, shadows, config).audit(self.agent(target), forget, retain)
            _write_json(work / "report.json", report.to_dict())
            return {"forget_positive_rate": report.forget_positive_rate,
                    "retain_positive_rate": report.retain_positive_rate, "critical_value": report.critical_value,
                    "null_size": report.null_size, "forget_trajectories": len(report.forget),
                    "retain_trajectories": len(report.retain)}

        return self.runner.run("trajaudit", label, key, compute)

    def policy_audit(
        self, target: StageRecord, forget: TrajectoryDataset, retain: TrajectoryDataset,
        holdout: TrajectoryDataset, label: str,
    ) -> StageRecord:
        """Policy-only membership audit of ``target``: positive rate and AUC of D_f against the held-out set."""
        config = self.policy_audit_config()
        key = {"target": target.digest, "forget": forget.fingerprint(), "retain": retain.fingerprint(),
               "holdout": holdout.fingerprint(), "config": config.to_dict()}

        def compute(work: Path) -> dict[str, Any]:
            report = PolicyMembershipAuditor(config).audit(self.agent(target), forget, retain, holdout)
            _write_json(work / "report.json", report.to_dict())
            return {"forget_positive_rate": report.forget_positive_rate,
                    "member_positive_rate": report.member_positive_rate,
                    "holdout_positive_rate": report.holdout_positive_rate, "forget_auc": report.forget_auc,
                    "member_auc": report.member_auc, "forget_vs_member_auc": report.forget_vs_member_auc,
                    "threshold": report.threshold}

        return self.runner.run("policyaudit", label, key, compute)

    # ------------------------------------------------------------------ calibrated membership audit
    def reference_config(self) -> ReferenceConfig:
        return ReferenceConfig(count=self.profile.reference_count, steps=self.profile.reference_steps)

    def verdict_config(self) -> VerdictConfig:
        return VerdictConfig(**self.profile.verdict_overrides)

    def references(self, base: StageRecord, population: TrajectoryDataset) -> StageRecord:
        """The membership audit's reference agents, trained from scratch on random halves of ``population`` (the
        whole dataset: every trajectory is IN for about half of them), built once and shared by every audit."""
        config = self.reference_config()
        agent_config = self.agent(base).config
        key = {"population": population.fingerprint(), "agent_config": agent_config.to_dict(),
               "references": config.to_dict()}

        def compute(work: Path) -> dict[str, Any]:
            built = ReferenceSet.build(agent_config, population, config, device=self.device)
            built.save(work / "references")
            return {"references": "references", "fingerprint": built.fingerprint, "train_seconds": built.train_seconds,
                    "score_seconds": built.score_seconds, "count": config.count, "steps": config.steps}

        return self.runner.run("references", f"{self.suite.name}-k{config.count}", key, compute)

    def membership_audit(
        self, target: StageRecord, references: StageRecord, forget: TrajectoryDataset, retain: TrajectoryDataset,
        holdout: TrajectoryDataset, label: str,
    ) -> StageRecord:
        """The calibrated audit of ``target``: D_f and a D_r sample against the held-out set (AUC, TPR at low FPR,
        bootstrap intervals); the result keeps the score arrays :mod:`rff_core.audit.verdict` decides on."""
        audit_config, verdict_config = MembershipAuditConfig(), self.verdict_config()
        key = {"target": target.digest, "references": references.digest, "forget": forget.fingerprint(),
               "retain": retain.fingerprint(), "holdout": holdout.fingerprint(), "config": audit_config.to_dict(),
               "score": verdict_config.score}

        def compute(work: Path) -> dict[str, Any]:
            refs = ReferenceSet.load(references.path / references.result["references"], agents=False)
            auditor = MembershipAuditor(refs, audit_config)
            report = auditor.audit(self.agent(target), {"forget": forget, "members": auditor.member_sample(retain)},
                                   holdout)
            _write_json(work / "report.json", report.to_dict())
            out: dict[str, Any] = {"score": verdict_config.score}
            for group in ("forget", "members"):
                m = report.metrics(group, verdict_config.score)
                out[group] = {"auc": m.auc, "auc_ci": list(m.auc_ci), "n": m.n, "n_holdout": m.n_holdout,
                              "tpr": m.tpr, "tpr_ci": {k: list(v) for k, v in m.tpr_ci.items()}}
            out["scores"] = {g: report.scores(g, verdict_config.score).tolist() for g in ("forget", "holdout")}
            return out

        return self.runner.run("membership", label, key, compute)

    # ------------------------------------------------------------------ evaluation
    def episodes(self) -> int:
        return self.profile.eval_episodes_per_task if self.suite.multi_task else self.profile.eval_episodes

    def evaluation(self, target: StageRecord, return_range: TaskReturnRange | None, label: str) -> StageRecord:
        """Seeded rollouts of ``target`` on every task of the suite, with the torso positions recorded."""
        p = self.profile
        key = {"agent": target.digest, "suite": self.suite.name, "episodes": self.episodes(), "seed": p.eval_seed,
               "max_episode_steps": p.eval_max_episode_steps,
               "return_range": None if return_range is None else return_range.to_dict()}

        def compute(work: Path) -> dict[str, Any]:
            agent = self.agent(target)
            generator = torch.Generator(device=agent.device).manual_seed(p.eval_seed)
            result = evaluate_policy(lambda obs: agent.act(obs, generator=generator), self.suite.name,
                                     episodes=self.episodes(), seed=p.eval_seed,
                                     max_episode_steps=p.eval_max_episode_steps, record_positions=True,
                                     return_range=return_range)
            _write_json(work / "evaluation.json", result.to_dict())
            lengths = np.array([len(e.positions or []) for e in result.episodes], dtype=np.int64)
            points = result.positions() if lengths.sum() else np.zeros((0, 2))
            with (work / "positions.npz").open("wb") as fh:
                np.savez(fh, positions=points, lengths=lengths)
            return {"mean_return": result.mean_return, "std_return": result.std_return,
                    "mean_normalized": result.mean_normalized, "std_normalized": result.std_normalized,
                    "per_task": {str(k): v for k, v in result.per_task.items()},
                    "per_task_normalized": {str(k): v for k, v in result.per_task_normalized.items()},
                    "episodes": len(result.episodes)}

        return self.runner.run("eval", label, key, compute)

    @staticmethod
    def evaluation_result(record: StageRecord) -> EvaluationResult:
        """The stored :class:`EvaluationResult` of an ``eval`` stage, positions included."""
        doc = json.loads((record.path / "evaluation.json").read_text())
        with np.load(record.path / "positions.npz") as stored:
            points, lengths = stored["positions"], stored["lengths"]
        offsets = np.concatenate([[0], np.cumsum(lengths)])
        episodes = tuple(
            EpisodeRecord(**{**e, "positions": points[offsets[i]:offsets[i + 1]].tolist() if lengths[i] else None})
            for i, e in enumerate(doc["episodes"])
        )
        return EvaluationResult(
            suite=doc["suite"], episodes=episodes, mean_return=doc["mean_return"], std_return=doc["std_return"],
            mean_normalized=doc["mean_normalized"], std_normalized=doc["std_normalized"],
            per_task={int(k): v for k, v in doc["per_task"].items()},
            per_task_normalized={int(k): v for k, v in doc["per_task_normalized"].items()},
        )

    @staticmethod
    def task_means(values: Mapping[str, float], tasks: Sequence[int]) -> float | None:
        """Mean of a stored per-task mapping (string task keys) over ``tasks``; None if any is missing."""
        picked = [values.get(str(t)) for t in tasks]
        if not picked or any(v is None for v in picked):
            return None
        return float(np.mean(picked))
