"""``finetune`` — continue normal Diffusion-QL training of the trained agent on D_r only.

Paper §4.1 ("continue training on D_r with a limited number of iterations"); TrajDeleter's fine-tuning
baseline (anchors §2.4):

    (θ, φ) ← trained agent;   repeat `steps` times:  (θ, φ) ← DiffusionQL.update((θ, φ); B),  B ~ U(D_r)

The hope is that the influence of D_f fades as training continues without it ("catastrophic forgetting").

Paper / reference symbol ↔ code name:

    =====================================  ============================================
    D_r                                    ``split.retain``
    iterations (Table 2: 200)              ``FinetuneConfig.steps``
    one training iteration                 :meth:`DiffusionQL.update` (critic step + actor step)
    =====================================  ============================================

Departures / gap-fills:

1. Budget: 200 gradient steps by default (the paper's Table 2); TrajDeleter's repo fine-tunes for 10,000.
2. The agent keeps its observation normaliser (fitted on D, so it carries D_f's mean and std): the weights
   were trained for that input scaling, and fine-tuning changes weights, not the input space. ``retrain``
   is the method that re-fits it.
3. Optimisers are fresh Adam instances (:func:`clone_agent`), not the training run's moments; the step
   counter, EMA schedule and every other Diffusion-QL setting continue from the trained agent.
4. D_f is never read (``uses_forget_data=False``; checked by the contract tests).
"""

from __future__ import annotations

from dataclasses import dataclass

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.data.dataset import ForgetRetainSplit
from rff_core.unlearning.base import ProgressReporter
from rff_core.unlearning.primitives import StepBudget, finetune_loop, make_sampler
from rff_core.unlearning.registry import MethodOutput, register_method

__all__ = ["FinetuneConfig", "finetune"]


@dataclass(frozen=True)
class FinetuneConfig(StepBudget):
    """Budget of fine-tuning on D_r."""

    steps: int = 200
    """Gradient steps (Diffusion-QL updates) on D_r; the paper's Table 2 reports 200 (TrajDeleter's code 10k)."""


@register_method("finetune", FinetuneConfig, uses_forget_data=False)
def finetune(
    agent: DiffusionQL, split: ForgetRetainSplit, config: FinetuneConfig, *, seed: int, reporter: ProgressReporter
) -> MethodOutput:
    """``agent`` (a private clone) after ``config.steps`` Diffusion-QL updates on ``split.retain``."""
    sampler = make_sampler(agent, split.retain, config.batch_size, seed=seed, label="finetune/retain")
    finetune_loop(agent, sampler, config.steps, reporter, phase="finetune")
    return MethodOutput(agent=agent)
