"""``trajdeleter`` — TrajDeleter (Gong et al. 2024) as its reference code runs it, adapted to Diffusion-QL.

The code (anchors §2.3) makes the critic learn low values on D_f by training on D_f with negated rewards, while
alternating with normal training on D_r, then "converges" on D_r with a critic anchored to the original agent:

    D_f⁻ = D_f with r ← −r;   original agent (θ°, φ°, φ̂°, θ°_EMA) frozen
    stage 1 (forgetting), blocks of `block_steps` alternating, starting with D_r:
        retain block:  (θ, φ) ← DiffusionQL.update((θ, φ); B_r),  B_r ~ U(D_r)
        forget block:  φ ← φ − ∇ L_Q(φ; B_f)                      B_f ~ U(D_f⁻)   (normal TD, negated rewards)
                       θ ← θ − ∇ λ·L_π(θ; B_f)                    (λ · the normal actor loss L_bc + η·L_q)
    stage 2 (convergence training), on D_r only:
        y°  = r + (1−d)·γ·min_k Q̂°_k(s′, a′°),  a′° ~ π°_EMA(·|s′)     (the ORIGINAL agent's target)
        y   = r + (1−d)·γ·min_k Q̂_k(s′, a′),    a′ ~ π_EMA(·|s′)      (own target)
        L_Q = w°·Σ_k MSE(Q_k(s, a), y°) + w·Σ_k MSE(Q_k(s, a), y),   w° = 0.1, w = 1.0
        actor: the normal Diffusion-QL actor step.

Paper / reference symbol ↔ code name:

    ==========================================  ==========================================================
    λ ("lamda", the ``alpha`` argument)         ``TrajDeleterConfig.forget_actor_weight``
    stage1_step (8000) / stage 2 (2000)         ``stage1_steps`` / ``stage2_steps``
    unlearn_freq = steps per epoch (1000)       ``block_steps``
    0.1·TD(original target) + 1.0·TD(own)       ``stage2_original_weight``, ``stage2_own_weight``
    original agent / ``compute_target``         :func:`frozen_copy` / ``DiffusionQL.critic_loss``'s target
    negated forget rewards                      :func:`negated_rewards`
    ==========================================  ==========================================================

Departures / gap-fills:

1. Budget mapping. The reference runs 8000 + 2000 = 10,000 steps with blocks of 1000 (4 × [1000 D_r, 1000 D_f]
   then 2000 on D_r). The paper matches budgets at 75 steps (Table 2), so the stages scale by 75/10,000:
   stage 1 = 60 and stage 2 = 15 exactly. The block scales to 7.5, which cannot split 60 steps into equal
   D_r / D_f blocks; we use 6 (5 × [6 D_r, 6 D_f]), the nearest block length that keeps the reference's
   exact 1:1 D_r / D_f balance. ``stage1_steps`` must be a multiple of 2·``block_steps``.
2. Diffusion-QL in place of d3rlpy's TD3+BC & co.: the "normal actor loss" is Diffusion-QL's
   L_bc + η·L_q (ε-MSE plus the |Q|-normalised Q term through the reverse chain); the "normal update" is
   :meth:`DiffusionQL.update`; the target networks (EMA actor, Polyak critic) move after every step, forget
   steps included, as the algorithm's own updates do in the reference.
3. The original agent's target uses its EMA actor and target critic (Diffusion-QL's ``compute_target``), drawn
   with the original's own RNG stream; its networks never change.
4. The stage-2 TD terms are Diffusion-QL's MSE summed over the two heads (the reference uses the algorithm's
   own TD error), and the whole stage-2 critic loss is clipped to the agent's ``grad_norm`` as usual.
5. The observation normaliser (fitted on D) is kept, as in ``finetune``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.data.dataset import ForgetRetainSplit, TrajectoryDataset
from rff_core.data.sampler import TransitionBatch
from rff_core.unlearning.base import ProgressReporter
from rff_core.unlearning.primitives import (
    custom_step,
    finetune_loop,
    frozen_copy,
    make_sampler,
    with_rewards,
)
from rff_core.unlearning.registry import MethodOutput, register_method

__all__ = ["TrajDeleterConfig", "convergence_critic_loss", "negated_rewards", "stage1_schedule", "trajdeleter"]


@dataclass(frozen=True)
class TrajDeleterConfig:
    """TrajDeleter's two stages, scaled to the paper's 75-step budget (departure 1)."""

    stage1_steps: int = 60
    """Stage-1 ("forgetting") steps: alternating D_r / D_f blocks (reference 8000 of 10,000 → 60 of 75)."""
    stage2_steps: int = 15
    """Stage-2 ("convergence training") steps on D_r (reference 2000 of 10,000 → 15 of 75)."""
    block_steps: int = 6
    """Length of each D_r and each D_f block in stage 1 (reference 1000; 7.5 scaled, 6 keeps D_r:D_f = 1:1)."""
    forget_actor_weight: float = 1.0
    """λ: the forget step's actor loss is λ·(L_bc + η·L_q) on the negated-reward forget batch."""
    stage2_original_weight: float = 0.1
    """w°: weight of TD(Q; target from the original agent) in the stage-2 critic loss."""
    stage2_own_weight: float = 1.0
    """w: weight of TD(Q; own target) in the stage-2 critic loss."""
    batch_size: int | None = None
    """Transitions per step (D_r and D_f batches alike); ``None`` uses the agent's Diffusion-QL batch size."""

    def __post_init__(self) -> None:
        if self.stage1_steps < 0 or self.stage2_steps < 0:
            raise ValueError("stage1_steps and stage2_steps must be >= 0")
        if self.block_steps < 1:
            raise ValueError(f"block_steps must be >= 1, got {self.block_steps}")
        if self.stage1_steps % (2 * self.block_steps):
            raise ValueError(
                f"stage1_steps ({self.stage1_steps}) must be a multiple of 2·block_steps ({2 * self.block_steps}) "
                "so that stage 1 has equal D_r and D_f blocks"
            )
        if self.batch_size is not None and self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1 or None, got {self.batch_size}")

    def total_gradient_steps(self) -> int:
        return self.stage1_steps + self.stage2_steps


def stage1_schedule(config: TrajDeleterConfig) -> list[str]:
    """The data source of each stage-1 block, in order: ``retain``, ``forget``, ``retain``, …"""
    cycles = config.stage1_steps // (2 * config.block_steps)
    return ["retain", "forget"] * cycles


def negated_rewards(forget: TrajectoryDataset) -> TrajectoryDataset:
    """D_f with every reward negated (r ← −r), TrajDeleter's way of "minimising Q on D_f"."""
    return with_rewards(forget, -forget.transitions().rewards)


def _td(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Σ_k MSE(Q_k, y): Diffusion-QL's critic loss for a given target (q: [2, B, 1], target: [B, 1])."""
    return (q - target.unsqueeze(0)).pow(2).mean(dim=(1, 2)).sum()


def convergence_critic_loss(
    agent: DiffusionQL, original: DiffusionQL, batch: TransitionBatch, *, original_weight: float,
    own_weight: float,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Stage-2 critic loss on a normalised batch: w°·TD(Q; y°) + w·TD(Q; y).

    Draws the agent's next actions (from ``agent.train_generator``) first, then the original's (from
    ``original.train_generator``).
    """
    own_loss, q, _ = agent.critic_loss(batch)
    with torch.no_grad():
        _, _, original_target = original.critic_loss(batch)
    original_loss = _td(q, original_target)
    loss = original_weight * original_loss + own_weight * own_loss
    return loss, {"td_own": own_loss.item(), "td_original": original_loss.item(),
                  "original_target_mean": original_target.mean().item()}


@register_method("trajdeleter", TrajDeleterConfig, uses_forget_data=True)
def trajdeleter(
    agent: DiffusionQL, split: ForgetRetainSplit, config: TrajDeleterConfig, *, seed: int,
    reporter: ProgressReporter,
) -> MethodOutput:
    """Stage 1 (alternating D_r / negated-reward D_f blocks), then stage 2 (convergence on D_r)."""
    reporter.phase("setup")
    original = frozen_copy(agent, seed=seed)
    retain = make_sampler(agent, split.retain, config.batch_size, seed=seed, label="trajdeleter/retain")
    forget = make_sampler(agent, negated_rewards(split.forget), config.batch_size, seed=seed,
                          label="trajdeleter/forget")
    lam = config.forget_actor_weight

    def forget_critic(batch: TransitionBatch) -> tuple[torch.Tensor, dict[str, float]]:
        loss, q, target = agent.critic_loss(batch)
        return loss, {"q_mean": q.mean().item(), "target_q_mean": target.mean().item()}

    def forget_actor(batch: TransitionBatch) -> tuple[torch.Tensor, dict[str, float]]:
        loss, bc, q_loss = agent.actor_loss(batch)
        return lam * loss, {"bc_loss": bc.item(), "q_loss": q_loss.item()}

    for source in stage1_schedule(config):
        if source == "retain":
            finetune_loop(agent, retain, config.block_steps, reporter, phase="stage1_retain")
            continue
        reporter.phase("stage1_forget")
        for _ in range(config.block_steps):
            metrics = custom_step(agent, forget.sample(), critic_loss=forget_critic, actor_loss=forget_actor)
            reporter.step(metrics, phase="stage1_forget")

    def stage2_critic(batch: TransitionBatch) -> tuple[torch.Tensor, dict[str, float]]:
        return convergence_critic_loss(agent, original, batch, original_weight=config.stage2_original_weight,
                                       own_weight=config.stage2_own_weight)

    def stage2_actor(batch: TransitionBatch) -> tuple[torch.Tensor, dict[str, float]]:
        loss, bc, q_loss = agent.actor_loss(batch)
        return loss, {"bc_loss": bc.item(), "q_loss": q_loss.item()}

    reporter.phase("stage2")
    for _ in range(config.stage2_steps):
        reporter.step(custom_step(agent, retain.sample(), critic_loss=stage2_critic, actor_loss=stage2_actor),
                      phase="stage2")
    return MethodOutput(agent=agent, extra={"stage1_blocks": stage1_schedule(config)})
