"""``retrain`` — exact unlearning: a fresh Diffusion-QL agent trained from scratch on D_r only.

The reference point of every comparison (paper §4.1, "training the agent from scratch on D_r"; TrajDeleter's
exact-unlearning baseline, anchors §2.4). The trained agent contributes nothing but its hyperparameters:

    θ₀, φ₀ ~ init(seed)                   (same DiffusionQLConfig as the trained agent)
    normaliser = fit(D_r)
    repeat `steps` times:  (θ, φ) ← DiffusionQL.update((θ, φ); B),  B ~ U(D_r)

Paper / reference symbol ↔ code name:

    =====================================  ============================================
    D_r                                    ``split.retain``
    gradient steps (Table 2: 100k)         ``RetrainConfig.steps``
    the training algorithm R               :meth:`DiffusionQL.update` (one critic + one actor step)
    =====================================  ============================================

Departures / gap-fills:

1. Budget: 100,000 gradient steps by default, the paper's Table 2 figure for Ant-Dir. TrajDeleter retrains for
   1,000,000 steps and Diffusion-QL trains for 1–2M; pass ``steps`` to match the original training run.
2. The observation normaliser is re-fitted on D_r (its mean and std would otherwise carry statistics of D_f),
   when the agent's config normalises observations at all.
3. Randomness: the new agent is built by :func:`build_agent` with the request's seed and batches are drawn
   from the stream ``seed + 3``, exactly as :func:`rff_core.agents.training.train` does — so ``retrain`` with
   seed s is bit-identical to training from scratch on D_r with seed s (tested). The EMA quirk and all other
   Diffusion-QL settings are those of the agent's config.
4. D_f is never read (``uses_forget_data=False``; the contract tests poison D_f to check it).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.agents.training import build_agent
from rff_core.data.dataset import ForgetRetainSplit
from rff_core.data.sampler import TransitionSampler
from rff_core.unlearning.base import ProgressReporter
from rff_core.unlearning.primitives import StepBudget, finetune_loop, resolve_batch_size
from rff_core.unlearning.registry import MethodOutput, register_method

__all__ = ["RetrainConfig", "retrain"]

# rff_core.agents.training.train draws its batches from the stream (agent seed + 3); retrain uses the same.
_TRAIN_SAMPLER_OFFSET = 3


@dataclass(frozen=True)
class RetrainConfig(StepBudget):
    """Budget of exact retraining on D_r."""

    steps: int = 100_000
    """Gradient steps (Diffusion-QL updates) from scratch on D_r; the paper's Table 2 reports 100k."""


@register_method("retrain", RetrainConfig, uses_forget_data=False)
def retrain(
    agent: DiffusionQL, split: ForgetRetainSplit, config: RetrainConfig, *, seed: int, reporter: ProgressReporter
) -> MethodOutput:
    """A new agent trained on ``split.retain`` only; ``agent`` supplies its config and device."""
    reporter.phase("init")
    fresh = build_agent(split.retain, agent.config, seed=seed, device=agent.device)
    generator = torch.Generator(device=fresh.device).manual_seed(seed + _TRAIN_SAMPLER_OFFSET)
    sampler = TransitionSampler(split.retain, resolve_batch_size(agent, config.batch_size), generator,
                                device=fresh.device)
    finetune_loop(fresh, sampler, config.steps, reporter, phase="retrain")
    return MethodOutput(agent=fresh, extra={"normalizer_refit_on": "retain" if fresh.normalizer is not None else None})
