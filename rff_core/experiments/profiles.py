"""Named budgets of the paper-table experiments: one frozen :class:`ExperimentProfile` per scale.

A profile fixes every number that decides how much compute an experiment spends and how faithful it is: where
the data comes from, how long the base Diffusion-QL agent trains, how long Retrain retrains, each unlearning
method's config, the TrajAuditor's shadows, the policy audit, the evaluation episodes, the forget fractions and
the seeds. Its :meth:`~ExperimentProfile.to_dict` is part of every stage key (through the resolved pieces) and is
printed in every table, so a number is never separated from the budget that produced it.

``tiny``
    Seconds, for tests: the ``tiny`` collection (untrained SAC, 20-step episodes), a 16-unit agent trained 8
    steps, 4-step unlearning runs, 2 shadows × 2 steps, 10-step evaluation episodes. Checks plumbing only.

``small``
    What runs on this 2-core machine in well under an hour per table. Data: the ``small`` collection with more
    episodes (50 medium + 50 expert of 1000 steps on single-task suites, so that 1 % and 5 % of the training
    trajectories are 1 and 5 trajectories rather than both 1; 10 per task on multi-task suites). The agent
    has the reference architecture and batch (256 units, batch 256) but trains 15k steps instead of 100k, and
    **Retrain retrains for the same 15k steps** (the paper retrains at the full training budget; matching the
    base agent keeps that relation at a smaller scale; the tables say so). The other methods keep the paper's
    budgets (Fine-tuning and Random-reward 200 steps, TrajDeleter, EraseDiff and RFF 75): they are cheap. The
    TrajAuditor keeps the reference's 20 null lists (5 shadows × 4 noisy evaluations) but fine-tunes each
    shadow 500 steps instead of 5000. 5 evaluation episodes (3 per task on multi-task suites), one seed.

``paper``
    The paper's budgets, for a GPU: the ``bench`` collection (our largest; D4RL's files cannot be downloaded
    here, see :mod:`rff_core.collect.profiles`), 100k training steps, Retrain 100k (Table 2), the methods'
    default budgets, 5 shadows × 5000 steps (TrajDeleter's reference), 10 evaluation episodes (per task on the
    multi-task suites), seeds 0, 1, 2 (the paper does not state its seeds; three as TrajDeleter's code).
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["PROFILES", "ExperimentProfile", "get_profile"]


@dataclass(frozen=True)
class ExperimentProfile:
    """Compute budget and settings of one experiment scale."""

    name: str
    """Profile name, printed in every table."""

    data: str
    """A collection profile name (``tiny`` / ``small`` / ``bench``, collected per suite inside the experiment's
    output directory) or the path of an existing native dataset directory (e.g. a ``bench`` dataset collected
    earlier with ``rff data collect``)."""

    collect_overrides: dict[str, Any] = field(default_factory=dict)
    """Fields of the named :class:`~rff_core.collect.CollectProfile` replaced before collecting (ignored when
    ``data`` is a path)."""

    data_seed: int = 0
    """Seed of the collection. The dataset is fixed across replicate seeds, as the paper's D4RL data is."""

    holdout_fraction: float = 0.1
    """Trajectories never trained on (the audits' non-member reference)."""

    holdout_strategy: str = "stratified"
    """How they are drawn (:meth:`~rff_core.data.TrajectoryDataset.split_holdout`): ``stratified`` by source,
    task and return decile, whatever the file's order; ``tail`` (TrajDeleter keeps its last 10 %) reproduces
    the tables made before the stratified split."""

    holdout_seed: int = 0
    """Seed of the held-out draw, fixed across replicate seeds (the non-members are a property of the data)."""

    agent_overrides: dict[str, Any] = field(default_factory=dict)
    """:class:`~rff_core.agents.DiffusionQLConfig` fields replaced on top of
    :func:`rff_core.commands.config_for_dataset` (the reference config with its per-task gradient clip)."""

    train_steps: int = 100_000
    """Gradient steps of the base agent, the one every method starts from."""

    retrain_steps: int | None = None
    """Retrain's budget (``RetrainConfig.steps``); None = ``train_steps``, i.e. retraining at the full training
    budget as the paper does."""

    checkpoint_every: int = 5000
    """Base-agent training checkpoints every this many steps, so an interrupted training stage resumes."""

    method_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per-method config fields (method name → fields) on top of each method's defaults."""

    shadow_count: int = 5
    """TrajAuditor shadow agents per (base agent, D_r) (reference: 5)."""

    shadow_steps: int = 5000
    """Fine-tuning steps of each shadow on D_r (reference: 5000)."""

    trajauditor_overrides: dict[str, Any] = field(default_factory=dict)
    """:class:`~rff_core.audit.TrajAuditorConfig` fields other than ``shadows`` (e.g. ``window``)."""

    policy_audit_overrides: dict[str, Any] = field(default_factory=dict)
    """:class:`~rff_core.audit.PolicyAuditConfig` fields."""

    reference_count: int = 8
    """Reference agents of the calibrated membership audit (:mod:`rff_core.audit.membership`), each trained
    from scratch on a random half of the dataset (training and held-out trajectories)."""

    reference_steps: int = 1000
    """Gradient steps of each reference agent (a reduced budget)."""

    verdict_overrides: dict[str, Any] = field(default_factory=dict)
    """:class:`~rff_core.audit.verdict.VerdictConfig` fields (margin, alpha, …)."""

    control_seed_offset: int = 1000
    """The positive control — a second model trained on the same data — uses the replicate's seed plus this."""

    eval_episodes: int = 10
    """Evaluation episodes on a single-task suite."""

    eval_episodes_per_task: int = 10
    """Evaluation episodes per task on a multi-task suite."""

    eval_max_episode_steps: int | None = None
    """Evaluation episode cap; None keeps the suite's length (1000 / 200), which D4RL normalisation assumes."""

    eval_seed: int = 100
    """Episode k is reset with ``eval_seed + k`` (Diffusion-QL evaluates with seed + 100)."""

    trajectory_fractions: tuple[float, ...] = (0.01, 0.05)
    """Table 1's D_f sizes as fractions of the training trajectories."""

    large_fractions: tuple[float, ...] = (0.25, 0.5)
    """Table 4's D_f sizes."""

    seeds: tuple[int, ...] = (0,)
    """Replicates: each seed trains its own base agent, draws its own D_f (or forget task) and seeds the
    unlearning runs; tables report the mean (± std over seeds when there are several)."""

    def __post_init__(self) -> None:
        # private deep copies: a frozen profile must not change because a caller's dict did
        for name in ("collect_overrides", "agent_overrides", "method_overrides", "trajauditor_overrides",
                     "policy_audit_overrides", "verdict_overrides"):
            object.__setattr__(self, name, copy.deepcopy(dict(getattr(self, name))))
        object.__setattr__(self, "trajectory_fractions", tuple(float(f) for f in self.trajectory_fractions))
        object.__setattr__(self, "large_fractions", tuple(float(f) for f in self.large_fractions))
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        for name in ("train_steps", "checkpoint_every", "shadow_count", "eval_episodes", "eval_episodes_per_task"):
            if getattr(self, name) < 1:
                raise ValueError(f"ExperimentProfile.{name} must be >= 1, got {getattr(self, name)}")
        if self.shadow_steps < 0:
            raise ValueError(f"ExperimentProfile.shadow_steps must be >= 0, got {self.shadow_steps}")
        if self.retrain_steps is not None and self.retrain_steps < 1:
            raise ValueError(f"ExperimentProfile.retrain_steps must be >= 1 or None, got {self.retrain_steps}")
        if self.eval_max_episode_steps is not None and self.eval_max_episode_steps < 1:
            raise ValueError("ExperimentProfile.eval_max_episode_steps must be >= 1 or None")
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ValueError(f"ExperimentProfile.holdout_fraction must be in (0, 1), got {self.holdout_fraction}")
        for f in (*self.trajectory_fractions, *self.large_fractions):
            if not 0.0 < f < 1.0:
                raise ValueError(f"forget fractions must be in (0, 1), got {f}")
        if not self.seeds:
            raise ValueError("ExperimentProfile.seeds must name at least one seed")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"ExperimentProfile.seeds repeats a seed: {self.seeds}")
        if "shadows" in self.trajauditor_overrides:
            raise ValueError("set the shadows through shadow_count / shadow_steps, not trajauditor_overrides")

    @property
    def effective_retrain_steps(self) -> int:
        """Retrain's gradient steps under this profile."""
        return self.train_steps if self.retrain_steps is None else self.retrain_steps

    def method_config(self, method: str, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """The config overrides of ``method`` under this profile (Retrain gets its budget), plus ``extra``."""
        out: dict[str, Any] = {}
        if method == "retrain":
            out["steps"] = self.effective_retrain_steps
        out.update(self.method_overrides.get(method, {}))
        out.update(extra or {})
        return out

    def replace(self, **changes: Any) -> ExperimentProfile:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of every field."""
        out = dataclasses.asdict(self)
        for name in ("trajectory_fractions", "large_fractions", "seeds"):
            out[name] = list(out[name])
        return out


_TINY_METHODS: dict[str, dict[str, Any]] = {
    "finetune": {"steps": 4},
    "random_reward": {"steps": 4},
    "trajdeleter": {"stage1_steps": 4, "block_steps": 1, "stage2_steps": 2},
    "erasediff": {"steps": 4},
    "rff": {"steps": 4, "fisher_batches": 1, "fisher_batch_size": 32, "tau_batches": 1, "td_warmup_steps": 2},
}

PROFILES: dict[str, ExperimentProfile] = {
    "tiny": ExperimentProfile(
        name="tiny", data="tiny",
        collect_overrides={"sac_steps": 200, "eval_every": 100, "checkpoint_every": 100, "learning_starts": 50,
                           "medium_episodes": 5, "expert_episodes": 5, "episodes_per_task": 3,
                           "max_episode_steps": 20},
        agent_overrides={"hidden_dim": 16, "batch_size": 16, "ema_start_step": 0, "eval_candidates": 4},
        train_steps=8, checkpoint_every=4, method_overrides=_TINY_METHODS,
        shadow_count=2, shadow_steps=2, reference_count=4, reference_steps=2,
        trajauditor_overrides={"noisy_evals": 2, "window": 8},
        policy_audit_overrides={"noise_draws": 1},
        eval_episodes=1, eval_episodes_per_task=1, eval_max_episode_steps=10, seeds=(0,),
    ),
    "small": ExperimentProfile(
        name="small", data="small",
        collect_overrides={"medium_episodes": 50, "expert_episodes": 50, "episodes_per_task": 10},
        train_steps=15_000, retrain_steps=None, checkpoint_every=2500,
        shadow_count=5, shadow_steps=500,
        eval_episodes=5, eval_episodes_per_task=3, seeds=(0,),
    ),
    "paper": ExperimentProfile(
        name="paper", data="bench",
        train_steps=100_000, retrain_steps=100_000, checkpoint_every=5000,
        shadow_count=5, shadow_steps=5000,
        eval_episodes=10, eval_episodes_per_task=10, seeds=(0, 1, 2),
    ),
}


def get_profile(profile: str | ExperimentProfile) -> ExperimentProfile:
    """The named profile (an :class:`ExperimentProfile` passes through unchanged)."""
    if isinstance(profile, ExperimentProfile):
        return profile
    try:
        return PROFILES[profile]
    except KeyError:
        raise ValueError(
            f"unknown experiment profile {profile!r}; known profiles: {', '.join(sorted(PROFILES))}"
        ) from None
