"""Forward noising, the denoising loss, and the reverse sampler with its two explicit paths.

Forward:   aᵗ = √ᾱ_t · a⁰ + √(1 − ᾱ_t) · ε,    ε ~ N(0, I),  t ~ U{0, …, N−1}
Loss:      ‖ε − ε_θ(aᵗ, t, s)‖²  (mean over batch and action dims, as ``F.mse_loss``)
Reverse (one step, DDPM posterior with the x₀-prediction clamped, clip_denoised=True):
           â⁰ = clamp(√(1/ᾱ_t)·aᵗ − √(1/ᾱ_t − 1)·ε_θ(aᵗ, t, s), ±max_action)
           aᵗ⁻¹ = c₁(t)·â⁰ + c₂(t)·aᵗ + 1[t > 0]·σ̃_t·z
Sampling starts from a^N ~ N(0, I) and clamps the final action to ±max_action.

Two paths, named as such (DESIGN: the reference comments its ``no_grad`` out, so its acting path builds a
graph it never uses):

* :func:`sample_differentiable` — gradients flow through every step into θ; used by the Q-term of the
  actor loss and by RFF's denoised estimate (:func:`denoise_from`, which reverses from a per-sample step i).
* :func:`sample_no_grad` — under ``torch.no_grad``; used for acting and for TD targets.

Every random draw takes an explicit ``torch.Generator`` so runs and resumed runs are reproducible.
"""

from __future__ import annotations

import torch

from rff_core.diffusion.denoiser import NoiseMLP
from rff_core.diffusion.schedule import DiffusionSchedule

__all__ = [
    "denoise_from",
    "denoise_from_noise",
    "denoising_loss",
    "noise_actions",
    "sample_differentiable",
    "sample_no_grad",
]


def _randn(shape: tuple[int, ...], like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    return torch.randn(shape, generator=generator, device=like.device, dtype=like.dtype)


def noise_actions(
    schedule: DiffusionSchedule, actions: torch.Tensor, steps: torch.Tensor, noise: torch.Tensor
) -> torch.Tensor:
    """aᵗ = √ᾱ_t · a⁰ + √(1 − ᾱ_t) · ε for per-sample integer steps ``[B]``."""
    return (
        schedule.sqrt_alphas_cumprod[steps, None] * actions
        + schedule.sqrt_one_minus_alphas_cumprod[steps, None] * noise
    )


def denoising_loss(
    model: NoiseMLP,
    schedule: DiffusionSchedule,
    actions: torch.Tensor,
    states: torch.Tensor,
    generator: torch.Generator | None,
    *,
    state_features: torch.Tensor | None = None,
    time_features: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean ε-MSE over a batch with t and ε drawn from ``generator`` (the BC term of Diffusion-QL)."""
    batch = actions.shape[0]
    steps = torch.randint(0, schedule.n_steps, (batch,), generator=generator, device=actions.device)
    noise = _randn(tuple(actions.shape), actions, generator)
    noisy = noise_actions(schedule, actions, steps, noise)
    sf = model.state_features(states) if state_features is None else state_features
    tf = model.time_features() if time_features is None else time_features
    predicted = model.forward_features(noisy, steps, sf, tf)
    return (predicted - noise).pow(2).mean()


def _reverse_step(
    model: NoiseMLP,
    schedule: DiffusionSchedule,
    x: torch.Tensor,
    t: int,
    state_features: torch.Tensor,
    time_features: torch.Tensor,
    max_action: float,
    generator: torch.Generator | None,
    noise: torch.Tensor | None = None,
) -> torch.Tensor:
    """One reverse step; z is drawn from ``generator`` unless pre-drawn ``noise`` (shape of ``x``) is given."""
    c = schedule.scalars(t)  # Python floats: no 0-dim tensor arithmetic on the hot path
    eps = model.forward_features(x, t, state_features, time_features)
    x0 = torch.sub(x * c.sqrt_recip_alphas_cumprod, eps, alpha=c.sqrt_recipm1_alphas_cumprod)
    x0 = x0.clamp(-max_action, max_action)
    mean = torch.add(x0 * c.posterior_mean_coef1, x, alpha=c.posterior_mean_coef2)
    if t == 0:
        return mean
    z = _randn(tuple(x.shape), x, generator) if noise is None else noise
    return mean.add_(z, alpha=c.posterior_std)


def _sample(
    model: NoiseMLP,
    schedule: DiffusionSchedule,
    states: torch.Tensor,
    max_action: float,
    generator: torch.Generator | None,
) -> torch.Tensor:
    sf = model.state_features(states)
    tf = model.time_features()
    x = _randn((states.shape[0], model.action_dim), states, generator)
    for t in range(schedule.n_steps - 1, -1, -1):
        x = _reverse_step(model, schedule, x, t, sf, tf, max_action, generator)
    return x.clamp(-max_action, max_action)


def sample_differentiable(
    model: NoiseMLP,
    schedule: DiffusionSchedule,
    states: torch.Tensor,
    max_action: float,
    generator: torch.Generator | None,
) -> torch.Tensor:
    """a⁰ from the full reverse chain, with gradients into θ through every step."""
    return _sample(model, schedule, states, max_action, generator)


@torch.no_grad()
def sample_no_grad(
    model: NoiseMLP,
    schedule: DiffusionSchedule,
    states: torch.Tensor,
    max_action: float,
    generator: torch.Generator | None,
) -> torch.Tensor:
    """a⁰ from the full reverse chain for acting and TD targets; builds no autograd graph."""
    return _sample(model, schedule, states, max_action, generator)


def denoise_from(
    model: NoiseMLP,
    schedule: DiffusionSchedule,
    noisy_actions: torch.Tensor,
    start_steps: torch.Tensor,
    states: torch.Tensor,
    max_action: float,
    generator: torch.Generator | None,
) -> torch.Tensor:
    """Differentiable â⁰ obtained by reversing the chain of each sample from its own step ``start_steps[b]``.

    Rows whose start step is below the current t are carried through unchanged, so one batched pass serves
    a batch with mixed i (RFF, Eq. 1: the denoised estimate of a noised dataset action).
    """
    sf = model.state_features(states)
    tf = model.time_features()
    x = noisy_actions
    top = int(start_steps.max().item())
    for t in range(top, -1, -1):
        stepped = _reverse_step(model, schedule, x, t, sf, tf, max_action, generator)
        active = (start_steps >= t)[:, None]
        x = torch.where(active, stepped, x)
    return x.clamp(-max_action, max_action)


def denoise_from_noise(
    model: NoiseMLP,
    schedule: DiffusionSchedule,
    noisy_actions: torch.Tensor,
    start_steps: torch.Tensor,
    states: torch.Tensor,
    max_action: float,
    chain_noise: torch.Tensor,
) -> torch.Tensor:
    """:func:`denoise_from` with pre-drawn reverse-step noise ``chain_noise[b, t]`` (``[B, N, A]``).

    Every row runs through all N steps (rows whose start step is below t are carried unchanged), so the
    work does not depend on the data: no ``.item()``, no in-place RNG, which makes this the path to use under
    ``torch.func.vmap`` / ``grad`` (per-sample gradients for the Fisher diagonal, :mod:`rff_core.fisher`).
    Row b's result depends only on its own noise, whatever the batch or chunk it is evaluated in.
    """
    sf = model.state_features(states)
    tf = model.time_features()
    x = noisy_actions
    for t in range(schedule.n_steps - 1, -1, -1):
        stepped = _reverse_step(model, schedule, x, t, sf, tf, max_action, None, noise=chain_noise[:, t])
        active = (start_steps >= t)[:, None]
        x = torch.where(active, stepped, x)
    return x.clamp(-max_action, max_action)
