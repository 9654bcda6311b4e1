"""Shared building blocks of the unlearning methods: seeded samplers, Diffusion-QL steps, reward relabelling.

Every method module composes these; none imports another method. What lives here:

* **Randomness** — :func:`derive_seed` turns the request's seed and a label ("finetune/retain", …) into an
  independent stream, so each sampler / relabelling draw of a run is a function of the seed alone, and
  adding a stream to one method never shifts the draws of another.
* **Samplers** — :func:`make_sampler` builds a :class:`TransitionSampler` over a dataset view with such a
  stream. Batches are RAW (the agent normalises them with its own normaliser).
* **Steps** — :func:`finetune_loop` runs ``agent.update`` (one full Diffusion-QL step) per batch and reports
  it. :func:`custom_step` is the same step with the critic and/or actor loss replaced, for methods that change
  a loss (TrajDeleter's forget and convergence steps); it is composed of the agent's own
  ``optimize_critic`` / ``optimize_actor`` / ``advance_targets``, the pieces ``DiffusionQL.update`` is made of.
* **The original agent** — :func:`frozen_copy` keeps a gradient-free copy of the agent as it was before
  unlearning (TrajDeleter's "original" target network).
* **Reward relabelling** — :func:`with_rewards` returns a dataset view with new rewards (content hashes
  recomputed, so the relabelled data can never be mistaken for the original trajectories);
  :func:`reward_range` is the per-transition reward range of a dataset.

Unit of the budget: one *gradient step* is one iteration on one batch — a critic step followed by an actor
step for Diffusion-QL-style updates (as ``DiffusionQL.update`` and the references' step counters count
it), an actor step alone for actor-only methods. Every helper here reports ``gradient_steps=1`` per
iteration, so a method's ``total_gradient_steps()`` is its number of iterations.

:func:`custom_step` follows the order of ``DiffusionQL.update`` (critic step, actor step, EMA, Polyak,
schedulers) with the same building blocks; the test suite checks that ``custom_step`` with the standard
losses is bit-identical to ``update``.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace

import numpy as np
import torch

from rff_core.agents.diffusion_ql import DiffusionQL, UpdateMetrics
from rff_core.data.dataset import TrajectoryDataset, TransitionArrays
from rff_core.data.hashing import trajectory_content_hash
from rff_core.data.sampler import TransitionBatch, TransitionSampler
from rff_core.unlearning.base import ProgressReporter, clone_agent

__all__ = [
    "LossFunction",
    "StepBudget",
    "custom_step",
    "derive_seed",
    "finetune_loop",
    "frozen_copy",
    "make_sampler",
    "metrics_dict",
    "resolve_batch_size",
    "reward_range",
    "with_rewards",
]

LossFunction = Callable[[TransitionBatch], tuple[torch.Tensor, Mapping[str, float]]]
"""A loss on an already-normalised batch: (scalar loss tensor, extra metrics to report)."""


@dataclass(frozen=True)
class StepBudget:
    """A plain budget: ``steps`` gradient steps of ``batch_size`` transitions each.

    Methods whose config is just a budget subclass it and re-declare ``steps`` with their own default.
    """

    steps: int = 0
    """Gradient steps (Diffusion-QL iterations)."""
    batch_size: int | None = None
    """Transitions per step; ``None`` uses the agent's Diffusion-QL batch size."""

    def __post_init__(self) -> None:
        if self.steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.steps}")
        if self.batch_size is not None and self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1 or None, got {self.batch_size}")

    def total_gradient_steps(self) -> int:
        return self.steps


def derive_seed(seed: int, label: str) -> int:
    """A 63-bit seed for the stream ``label`` of a run with seed ``seed`` (SHA-256, so streams never collide)."""
    digest = hashlib.sha256(f"rff-unlearning:{int(seed)}:{label}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & ((1 << 63) - 1)


def resolve_batch_size(agent: DiffusionQL, batch_size: int | None) -> int:
    """``batch_size``, or the agent's own Diffusion-QL batch size when ``None``."""
    return agent.config.batch_size if batch_size is None else int(batch_size)


def make_sampler(
    agent: DiffusionQL, dataset: TrajectoryDataset, batch_size: int | None, *, seed: int, label: str
) -> TransitionSampler:
    """A uniform sampler of RAW batches over ``dataset`` on the agent's device, seeded by (seed, label)."""
    generator = torch.Generator(device=agent.device).manual_seed(derive_seed(seed, label))
    return TransitionSampler(dataset, resolve_batch_size(agent, batch_size), generator, device=agent.device)


def metrics_dict(metrics: UpdateMetrics) -> dict[str, float]:
    """An update's loss breakdown for :meth:`ProgressReporter.step` (the agent's own step counter dropped:
    the reporter numbers steps itself)."""
    out = metrics.to_dict()
    out.pop("step", None)
    return out


def finetune_loop(
    agent: DiffusionQL, sampler: TransitionSampler, steps: int, reporter: ProgressReporter, *, phase: str
) -> None:
    """``steps`` normal Diffusion-QL updates on batches of ``sampler``, each reported as one gradient step."""
    reporter.phase(phase)
    for _ in range(steps):
        reporter.step(metrics_dict(agent.update(sampler.sample())), phase=phase)


def custom_step(
    agent: DiffusionQL,
    batch: TransitionBatch,
    *,
    critic_loss: LossFunction | None,
    actor_loss: LossFunction | None,
) -> dict[str, float]:
    """One Diffusion-QL step on the RAW ``batch`` with the critic and/or actor loss replaced.

    ``None`` skips that network's step; the target critic follows the critic only when the critic was
    stepped. Gradients are clipped to the agent's ``grad_norm`` as in ``update``. Returns the metrics
    (``critic_loss``, ``critic_grad_norm``, ``actor_loss``, ``actor_grad_norm`` and whatever the loss
    functions add).
    """
    normalized = agent._normalized(batch)
    metrics: dict[str, float] = {}
    if critic_loss is not None:
        loss, extra = critic_loss(normalized)
        metrics["critic_grad_norm"] = agent.optimize_critic(loss)
        metrics["critic_loss"] = loss.item()
        metrics.update({k: float(v) for k, v in extra.items()})
    if actor_loss is not None:
        loss, extra = actor_loss(normalized)
        metrics["actor_grad_norm"] = agent.optimize_actor(loss)
        metrics["actor_loss"] = loss.item()
        metrics.update({k: float(v) for k, v in extra.items()})
    agent.advance_targets(polyak_critic=critic_loss is not None)
    return metrics


def frozen_copy(agent: DiffusionQL, *, seed: int) -> DiffusionQL:
    """A copy of ``agent`` whose networks take no gradients, with its own RNG streams (from ``seed``).

    Used as "the original agent" (e.g. TrajDeleter's original target network): later updates of the agent
    being unlearned never reach it.
    """
    original = clone_agent(agent, seed=seed)
    for module in original.modules().values():
        module.requires_grad_(False)
    original.train_generator = torch.Generator(device=agent.device).manual_seed(derive_seed(seed, "original/train"))
    original.act_generator = torch.Generator(device=agent.device).manual_seed(derive_seed(seed, "original/act"))
    return original


def reward_range(dataset: TrajectoryDataset) -> tuple[float, float]:
    """(min r, max r) over every transition of ``dataset``."""
    rewards = dataset.transitions().rewards
    return float(rewards.min()), float(rewards.max())


def with_rewards(dataset: TrajectoryDataset, rewards: np.ndarray, *, name: str | None = None) -> TrajectoryDataset:
    """``dataset`` with its per-transition rewards replaced by ``rewards`` ([N], finite).

    Everything else (IDs, labels, boundaries, other arrays) is kept; content hashes are recomputed, since
    the relabelled trajectories are different data.
    """
    new = np.ascontiguousarray(np.asarray(rewards, dtype=np.float32).reshape(-1))
    arrays = dataset.transitions()
    if new.shape[0] != len(arrays):
        raise ValueError(f"need {len(arrays)} rewards for dataset {dataset.name!r}, got {new.shape[0]}")
    if not np.isfinite(new).all():
        raise ValueError("relabelled rewards must be finite")
    relabelled = TransitionArrays(
        arrays.observations, arrays.actions, new, arrays.next_observations, arrays.terminals, arrays.timeouts
    )
    bounds = dataset.boundaries
    infos = [
        replace(info, content_hash=trajectory_content_hash(
            *(a[int(bounds[k]):int(bounds[k + 1])] for a in relabelled.as_tuple())
        ))
        for k, info in enumerate(dataset.infos)
    ]
    return TrajectoryDataset(
        name or dataset.name, dataset.env_id, relabelled, bounds, infos, dataset.metadata, check_values=False
    )
