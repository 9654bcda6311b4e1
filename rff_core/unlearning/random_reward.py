"""``random_reward`` — relabel the rewards of D_f with uninformative values, then fine-tune on D_r ∪ D_f′.

Paper §4.1 ("replace rewards in D_f with random values sampled from the dataset's reward range, followed by
fine-tuning on the modified data"); TrajDeleter's random-reward baseline (anchors §2.4):

    [r_lo, r_hi] = reward range (of D, or of each forget episode)
    uniform:   r′_t ~ U[r_lo, r_hi]  i.i.d. per transition of D_f                      (the paper)
    linspace:  r′_{0..L−1} = linspace(r_lo, r_hi, L)  per forget episode of length L   (TrajDeleter's code)
    D_f′ = D_f with r ← r′;   repeat `steps` times: (θ, φ) ← DiffusionQL.update((θ, φ); B),  B ~ U(D_r ∪ D_f′)

Paper / reference symbol ↔ code name:

    =====================================  ============================================
    D_f, D_r                               ``split.forget``, ``split.retain``
    reward range                           ``RandomRewardConfig.range_scope`` (:func:`relabel_range`)
    random values / linspace               ``RandomRewardConfig.relabel`` (:func:`relabelled_rewards`)
    fine-tuning iterations (Table 2: 200)  ``RandomRewardConfig.steps``
    =====================================  ============================================

Departures / gap-fills:

1. ``relabel="uniform"`` (default) follows the paper's words; ``"linspace"`` is what the TrajDeleter code does
   (deterministic, not random).
2. The paper's "dataset's reward range" is the per-transition min and max over D = D_r ∪ D_f
   (``range_scope="dataset"``, default); TrajDeleter's code uses each forget episode's own min and max
   (``range_scope="episode"``).
3. Budget: 200 gradient steps by default (the paper's Table 2); TrajDeleter's repo fine-tunes for 10,000.
4. Batches are drawn uniformly from the transitions of D_r ∪ D_f′ (as fine-tuning on the concatenated episode
   list does in the reference); the observation normaliser, fitted on D, is kept (see ``finetune``).
5. The uniform draws come from a NumPy generator seeded by the request's seed (stream
   ``"random_reward/relabel"``), so a run is reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.data.dataset import ForgetRetainSplit, TrajectoryDataset
from rff_core.unlearning.base import ProgressReporter
from rff_core.unlearning.primitives import derive_seed, finetune_loop, make_sampler, reward_range, with_rewards
from rff_core.unlearning.registry import MethodOutput, register_method

__all__ = ["RandomRewardConfig", "random_reward", "relabel_range", "relabelled_rewards"]

RelabelMode = Literal["uniform", "linspace"]
RangeScope = Literal["dataset", "episode"]


@dataclass(frozen=True)
class RandomRewardConfig:
    """How D_f's rewards are replaced, and the fine-tuning budget that follows."""

    steps: int = 200
    """Gradient steps (Diffusion-QL updates) on D_r ∪ D_f′; the paper's Table 2 reports 200."""
    relabel: RelabelMode = "uniform"
    """``uniform``: r′ ~ U[r_lo, r_hi] per transition (paper); ``linspace``: linspace(r_lo, r_hi, L) per episode
    (TrajDeleter code)."""
    range_scope: RangeScope = "dataset"
    """``dataset``: [r_lo, r_hi] = min/max reward over D (paper); ``episode``: each forget episode's own min/max
    (TrajDeleter code)."""
    batch_size: int | None = None
    """Transitions per step; ``None`` uses the agent's Diffusion-QL batch size."""

    def __post_init__(self) -> None:
        if self.steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.steps}")
        if self.relabel not in ("uniform", "linspace"):
            raise ValueError(f"relabel must be 'uniform' or 'linspace', got {self.relabel!r}")
        if self.range_scope not in ("dataset", "episode"):
            raise ValueError(f"range_scope must be 'dataset' or 'episode', got {self.range_scope!r}")
        if self.batch_size is not None and self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1 or None, got {self.batch_size}")

    def total_gradient_steps(self) -> int:
        return self.steps


def relabel_range(split: ForgetRetainSplit, scope: RangeScope) -> list[tuple[float, float]]:
    """[r_lo, r_hi] for each forget episode (dataset order): D's range for every one, or its own."""
    if scope == "dataset":
        lo_f, hi_f = reward_range(split.forget)
        lo_r, hi_r = reward_range(split.retain) if split.retain.num_trajectories else (lo_f, hi_f)
        return [(min(lo_f, lo_r), max(hi_f, hi_r))] * split.forget.num_trajectories
    rewards = split.forget.transitions().rewards
    b = split.forget.boundaries
    return [(float(rewards[b[k]:b[k + 1]].min()), float(rewards[b[k]:b[k + 1]].max()))
            for k in range(split.forget.num_trajectories)]


def relabelled_rewards(
    forget: TrajectoryDataset, ranges: list[tuple[float, float]], mode: RelabelMode, rng: np.random.Generator
) -> np.ndarray:
    """New float32 rewards for every transition of ``forget``; ``ranges[k]`` bounds episode k."""
    out = np.empty(forget.num_transitions, dtype=np.float32)
    b = forget.boundaries
    for k, (lo, hi) in enumerate(ranges):
        start, end = int(b[k]), int(b[k + 1])
        if mode == "linspace":
            out[start:end] = np.linspace(lo, hi, end - start)
        else:
            # U[lo, hi) in float64, then float32 rounding could reach hi exactly: clip keeps [lo, hi].
            out[start:end] = np.clip(rng.uniform(lo, hi, end - start), lo, hi)
    return out


@register_method("random_reward", RandomRewardConfig, uses_forget_data=True)
def random_reward(
    agent: DiffusionQL, split: ForgetRetainSplit, config: RandomRewardConfig, *, seed: int,
    reporter: ProgressReporter,
) -> MethodOutput:
    """Relabel D_f's rewards, then fine-tune ``agent`` on D_r ∪ D_f′."""
    reporter.phase("relabel")
    ranges = relabel_range(split, config.range_scope)
    rng = np.random.default_rng(derive_seed(seed, "random_reward/relabel"))
    forget = with_rewards(split.forget, relabelled_rewards(split.forget, ranges, config.relabel, rng))
    data = forget if split.retain.num_trajectories == 0 else TrajectoryDataset.concat([split.retain, forget])
    sampler = make_sampler(agent, data, config.batch_size, seed=seed, label="random_reward/data")
    finetune_loop(agent, sampler, config.steps, reporter, phase="finetune")
    lo, hi = min(r[0] for r in ranges), max(r[1] for r in ranges)
    return MethodOutput(agent=agent, extra={"relabel_low": lo, "relabel_high": hi, "relabel": config.relabel,
                                            "range_scope": config.range_scope})
