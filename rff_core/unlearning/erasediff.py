"""``erasediff`` — EraseDiff (Wu et al. 2024) on the diffusion actor: push D_f's noise prediction toward
uniform noise while keeping the DDPM loss on D_r.

EraseDiff's first code version (anchors §3), whose parameter gradient is that of a joint loss:

    L_r(θ) = E ‖ε − ε_θ(√ᾱ_t a + √(1−ᾱ_t) ε, t, s)‖²,        ε ~ N(0, I),   (s, a) ~ D_r
    L_f(θ) = E ‖ε_u − ε_θ(√ᾱ_t a + √(1−ᾱ_t) ε_u, t, s)‖²,    ε_u ~ U[0, 1), (s, a) ~ D_f
    λ      = 0.1 (fixed)   or   λ = max(η_B − cos(∇L_r, ∇L_q), 0)   (cosine-normalised BOME rule)
    θ ← Adam(lr 1e-4)(θ, clip_{‖·‖≤1}(∇L_r + λ·∇L_f)),            t ~ U{0, …, N−1}

where L_q = L_f − f(θ^K) and f(θ^K) is a detached constant, so ∇L_q = ∇L_f.

Paper / reference symbol ↔ code name:

    =====================================  ===========================================================
    loss_dr, loss_du                       ``retain_loss`` / :func:`uniform_noise_loss`
    λ (``lambda_bome``), η (``eta_bome``)  ``ErasediffConfig.forget_weight``, ``lambda_rule``, ``bome_eta``
    Adam lr, grad_clip                     ``lr``, ``grad_clip``
    ε_θ                                    ``agent.actor`` (:class:`NoiseMLP`)
    =====================================  ===========================================================

Departures / gap-fills:

1. Actor only: the critic and its target are left exactly as they are (EraseDiff is a diffusion-model method
   and has no value function; the paper notes it "cannot fully remove the influence of the Q-values").
   The EMA actor follows the actor with the agent's own EMA rule (``update_ema``), as after any actor step,
   in place of EraseDiff's own EMA (rate 0.99) — in Diffusion-QL the acting policy is the online actor.
2. The inner K-step SGD loop on f (and the restore of θ) is omitted: it only sets the detached constant f(θ^K),
   which changes the logged loss_q but not the gradient (anchors §3). We log L_f itself.
3. One retain and one forget batch of the same size per step, drawn with replacement (the reference pairs
   loader batches); budget 75 steps (the paper's Table 2) instead of epochs over the forget loader.
4. ``retain_objective="diffusion_ql"`` optionally keeps the Q term on D_r (L_r ← L_bc + η·L_q with the frozen
   critic); the default ``"ddpm"`` is EraseDiff's plain ε-MSE.
5. Adam on the actor is re-created with ``lr`` (β = (0.9, 0.999), eps 1e-8, EraseDiff's CIFAR-10 settings);
   the clip is EraseDiff's 1.0, not the agent's ``grad_norm``.
6. The BOME cosine uses the flattened gradients over all actor parameters, with 1e-12 added to the norms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.data.dataset import ForgetRetainSplit
from rff_core.diffusion import DiffusionSchedule, NoiseMLP, denoising_loss, noise_actions
from rff_core.unlearning.base import ProgressReporter
from rff_core.unlearning.primitives import make_sampler
from rff_core.unlearning.registry import MethodOutput, register_method

__all__ = ["ErasediffConfig", "bome_weight", "erasediff", "uniform_noise_loss"]

LambdaRule = Literal["fixed", "cosine_bome"]
RetainObjective = Literal["ddpm", "diffusion_ql"]


@dataclass(frozen=True)
class ErasediffConfig:
    """EraseDiff's joint objective L_r + λ·L_f on the actor, at the paper's 75-step budget."""

    steps: int = 75
    """Gradient steps (actor steps on one D_r and one D_f batch); the paper's Table 2 reports 75."""
    forget_weight: float = 0.1
    """λ of the fixed rule (EraseDiff's ``lambda_bome`` default 0.1)."""
    lambda_rule: LambdaRule = "fixed"
    """``fixed``: λ = ``forget_weight``; ``cosine_bome``: λ = max(η_B − cos(∇L_r, ∇L_f), 0) every step."""
    bome_eta: float = 0.1
    """η_B of the cosine-BOME rule (EraseDiff's ``eta_bome`` default 0.1)."""
    lr: float = 1e-4
    """Adam learning rate of ε_θ during erasure (EraseDiff's config 1e-4)."""
    grad_clip: float = 1.0
    """Max L2 norm of the combined actor gradient (EraseDiff's 1.0; ≤ 0 disables)."""
    retain_objective: RetainObjective = "ddpm"
    """``ddpm``: L_r = ε-MSE on D_r (EraseDiff); ``diffusion_ql``: L_r = L_bc + η·L_q with the unchanged critic."""
    update_ema: bool = True
    """Move the EMA actor after each step with the agent's EMA rule (departure 1)."""
    batch_size: int | None = None
    """Transitions per batch (D_r and D_f alike); ``None`` uses the agent's Diffusion-QL batch size."""

    def __post_init__(self) -> None:
        if self.steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.steps}")
        if self.lambda_rule not in ("fixed", "cosine_bome"):
            raise ValueError(f"lambda_rule must be 'fixed' or 'cosine_bome', got {self.lambda_rule!r}")
        if self.retain_objective not in ("ddpm", "diffusion_ql"):
            raise ValueError(f"retain_objective must be 'ddpm' or 'diffusion_ql', got {self.retain_objective!r}")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.batch_size is not None and self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1 or None, got {self.batch_size}")

    def total_gradient_steps(self) -> int:
        return self.steps


def uniform_noise_loss(
    model: NoiseMLP, schedule: DiffusionSchedule, actions: torch.Tensor, states: torch.Tensor,
    generator: torch.Generator | None,
) -> torch.Tensor:
    """L_f: mean ‖ε_u − ε_θ(√ᾱ_t a + √(1−ᾱ_t) ε_u, t, s)‖², drawing t ~ U{0..N−1} then ε_u ~ U[0, 1)."""
    steps = torch.randint(0, schedule.n_steps, (actions.shape[0],), generator=generator, device=actions.device)
    noise = torch.rand(actions.shape, generator=generator, device=actions.device, dtype=actions.dtype)
    predicted = model(noise_actions(schedule, actions, steps, noise), steps, states)
    return (predicted - noise).pow(2).mean()


def bome_weight(retain_grad: torch.Tensor, forget_grad: torch.Tensor, eta: float) -> float:
    """λ = max(η − cos(g_r, g_f), 0) for flattened gradients (EraseDiff's cosine-normalised BOME rule)."""
    cos = torch.dot(retain_grad, forget_grad) / (retain_grad.norm() * forget_grad.norm() + 1e-12)
    return max(eta - float(cos), 0.0)


def _flat_grad(loss: torch.Tensor, params: list[torch.nn.Parameter], *, retain_graph: bool) -> torch.Tensor:
    grads = torch.autograd.grad(loss, params, retain_graph=retain_graph, allow_unused=True)
    return torch.cat([(torch.zeros_like(p) if g is None else g).reshape(-1) for g, p in zip(grads, params,
                                                                                             strict=True)])


def _set_grads(params: list[torch.nn.Parameter], flat: torch.Tensor) -> None:
    offset = 0
    for p in params:
        p.grad = flat[offset:offset + p.numel()].view_as(p).clone()
        offset += p.numel()


@register_method("erasediff", ErasediffConfig, uses_forget_data=True)
def erasediff(
    agent: DiffusionQL, split: ForgetRetainSplit, config: ErasediffConfig, *, seed: int,
    reporter: ProgressReporter,
) -> MethodOutput:
    """``config.steps`` actor steps on L_r(D_r) + λ·L_f(D_f); critic and target critic untouched."""
    retain = make_sampler(agent, split.retain, config.batch_size, seed=seed, label="erasediff/retain")
    forget = make_sampler(agent, split.forget, config.batch_size, seed=seed, label="erasediff/forget")
    params = list(agent.actor.parameters())
    agent.actor_optimizer = torch.optim.Adam(params, lr=config.lr, betas=(0.9, 0.999), eps=1e-8)
    limit = config.grad_clip if config.grad_clip > 0 else math.inf
    gen = agent.train_generator
    reporter.phase("erase")
    for _ in range(config.steps):
        rb = agent._normalized(retain.sample())
        fb = agent._normalized(forget.sample())
        if config.retain_objective == "ddpm":
            retain_loss = denoising_loss(agent.actor, agent.schedule, rb.actions, rb.observations, gen)
        else:
            retain_loss = agent.actor_loss(rb)[0]
        forget_loss = uniform_noise_loss(agent.actor, agent.schedule, fb.actions, fb.observations, gen)
        agent.actor_optimizer.zero_grad(set_to_none=True)
        if config.lambda_rule == "fixed":
            lam = config.forget_weight
            (retain_loss + lam * forget_loss).backward(inputs=params)
        else:
            g_r = _flat_grad(retain_loss, params, retain_graph=True)
            g_f = _flat_grad(forget_loss, params, retain_graph=False)
            lam = bome_weight(g_r, g_f, config.bome_eta)
            _set_grads(params, g_r + lam * g_f)
        norm = float(torch.nn.utils.clip_grad_norm_(params, limit, foreach=True))
        agent.actor_optimizer.step()
        agent.advance_targets(polyak_critic=False, ema=config.update_ema)
        reporter.step({"retain_loss": retain_loss.item(), "forget_loss": forget_loss.item(), "lambda": lam,
                       "actor_loss": retain_loss.item() + lam * forget_loss.item(), "actor_grad_norm": norm},
                      phase="erase")
    return MethodOutput(agent=agent)
