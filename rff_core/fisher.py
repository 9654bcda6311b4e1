"""Diagonal Fisher information of RFF's per-sample actor loss, as pure functions (paper §3.1).

Per-sample loss (Eq. 1's integrand), for a dataset pair (s, a), a diffusion step i and noises ε, z:

    aⁱ  = √ᾱ_i · a + √(1 − ᾱ_i) · ε                         (forward noising of the dataset action)
    â⁰  = reverse chain from aⁱ at step i down to 0          (differentiable; pre-drawn z per step)
    ℓ_θ = ‖ε − ε_θ(aⁱ, s, i)‖² − α · Q(s, â⁰),               α = η / mean_batch |Q(s, â⁰)|  (detached)

Diagonal Fisher over θ (the actor ε_θ's parameters only; the critic is a constant here):

    F_j = E_{(s,a), i, ε, z} [ (∂ℓ_θ / ∂θ_j)² ]

estimated from per-sample gradients (``torch.func.vmap`` over ``torch.func.grad``, in chunks to bound memory),
with ``n_diffusion_samples`` draws of (i, ε, z) per (s, a), averaged within a minibatch and across minibatches
with a bias-corrected exponential moving average (:func:`ema_update`). The forget gradient g_f of Eq. 1 is the
Monte-Carlo mean gradient of ℓ over D_f batches, one ordinary backward of the batch-mean loss
(:func:`forget_gradient`).

How far to trust an estimate (:func:`fisher_estimate`, :func:`split_half_reliability`): the transitions of every
minibatch are dealt alternately into two halves A and B (with all their diffusion draws), and the same estimator
(batch means, the same EMA) runs on each half besides the whole, so F_A and F_B are two independent estimates
from half the data each. The split-half reliability of a quantity is the Spearman rank correlation over all
actor parameters j of its two half estimates — of F^r_j and of the weights w_j = F^f_j / (F^r_j + ε′) (ε′ of
the full estimate in both halves; ranks are what the weighting's ordering of parameters depends on). With it the
numbers of transitions and of draws. The Spearman–Brown value 2ρ/(1 + ρ) predicts the full-budget reliability
(the halves have half the budget each); the split-half ρ itself is the conservative figure. α is computed per
minibatch from all its rows and shared by both halves (a scalar: it rescales, it does not reorder).

Randomness: every draw (i, ε, the chain's z) is made up front from an explicit ``torch.Generator`` by
:func:`draw_loss_inputs`, never inside a transform, so per-sample gradients, the chunking, and a brute-force
loop all see exactly the same noise, and a run is a function of the generator's state.

Choices this module makes (each a :class:`ForgetLossConfig` field):

1. Q is ``min`` of the twin heads by default (as in TD targets and acting), ``mean`` optionally. Diffusion-QL's
   actor uses one random head normalised by the other; a random head would add noise to a per-sample Fisher.
2. α = η / mean|Q(s, â⁰)| over the rows of the minibatch (all its diffusion draws), detached, with η the agent's
   own Diffusion-QL ``eta`` unless overridden — the weight the actor was trained with.
3. ‖·‖² is averaged over action dimensions by default (``mean``, Diffusion-QL's L_bc per sample, the loss the
   agent was trained on); ``sum`` is the paper's literal squared norm.
4. States are normalised with ``agent.normalize`` (the batches handed in are raw).

Under ``vmap`` two things of the fast training path cannot be traced, so ℓ avoids them: ε_θ(aⁱ, s, i) is
evaluated through ``NoiseMLP``'s feature methods with a one-hot built by comparison (``F.one_hot`` checks its
input with ``.item()``), and the fused Mish kernel falls back to ``F.mish`` on functorch-wrapped tensors
(:func:`rff_core.nn.mish`). The reverse chain is :func:`rff_core.diffusion.denoise_from_noise`, which runs all
N steps for every row (masked) so its work does not depend on the data. Cost on one CPU core at the reference
sizes (hidden 256, N = 5): about 5 ms per per-sample gradient, against ~0.15 ms per row for the batched g_f.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from torch import nn
from torch.func import functional_call, grad, vmap

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.data.sampler import TransitionBatch
from rff_core.diffusion import denoise_from_noise, noise_actions

__all__ = [
    "RELIABILITY_THRESHOLD",
    "FisherEstimate",
    "ForgetGradient",
    "ForgetLossConfig",
    "LossInputs",
    "actor_parameters",
    "draw_loss_inputs",
    "ema_update",
    "fisher_diagonal",
    "fisher_estimate",
    "fisher_from_inputs",
    "fisher_summary",
    "forget_gradient",
    "loss_alpha",
    "per_row_loss",
    "per_sample_grads",
    "spearman",
    "split_half_reliability",
    "weight_histogram",
]

Params = dict[str, torch.Tensor]


@dataclass(frozen=True)
class ForgetLossConfig:
    """How ℓ_θ is evaluated and how its Fisher diagonal is estimated."""

    n_diffusion_samples: int = 1
    """Draws of (i, ε, z) per (s, a) (Eq. 1 / the Fisher's expectation over i and ε; the paper's "subsampled
    diffusion steps")."""
    chunk_size: int = 256
    """Samples per vmap chunk of per-sample gradients: memory is chunk_size × |θ| floats."""
    ema_decay: float = 0.9
    """Decay of the bias-corrected EMA of minibatch Fisher estimates, in [0, 1); 0 keeps the last batch."""
    q_head: Literal["min", "mean"] = "min"
    """Which critic value enters ℓ: min or mean of the twin heads (choice 1 in the module docstring)."""
    q_weight: float | None = None
    """η in α = η / mean|Q|; None uses the agent's Diffusion-QL ``eta`` (choice 2)."""
    denoise_reduction: Literal["mean", "sum"] = "mean"
    """‖ε − ε_θ‖² over action dims: ``mean`` (Diffusion-QL's L_bc) or ``sum`` (the paper's norm) (choice 3)."""

    def __post_init__(self) -> None:
        if self.n_diffusion_samples < 1:
            raise ValueError(f"n_diffusion_samples must be ≥ 1, got {self.n_diffusion_samples}")
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be ≥ 1, got {self.chunk_size}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must lie in [0, 1), got {self.ema_decay}")
        if self.q_head not in ("min", "mean"):
            raise ValueError(f"q_head must be 'min' or 'mean', got {self.q_head!r}")
        if self.denoise_reduction not in ("mean", "sum"):
            raise ValueError(f"denoise_reduction must be 'mean' or 'sum', got {self.denoise_reduction!r}")


@dataclass(frozen=True, eq=False)
class LossInputs:
    """The rows ℓ is evaluated on, with all their randomness pre-drawn (R = batch × n_diffusion_samples)."""

    states: torch.Tensor  # [R, S], normalised
    noisy_actions: torch.Tensor  # [R, A], aⁱ
    steps: torch.Tensor  # [R] int64, i in code indexing 0..N−1
    noise: torch.Tensor  # [R, A], ε
    chain_noise: torch.Tensor  # [R, N, A], z of every reverse step

    def __len__(self) -> int:
        return int(self.steps.shape[0])

    def rows(self, start: int, stop: int) -> LossInputs:
        return LossInputs(*(t[start:stop] for t in self._fields()))

    def _fields(self) -> tuple[torch.Tensor, ...]:
        return (self.states, self.noisy_actions, self.steps, self.noise, self.chain_noise)


def actor_parameters(agent: DiffusionQL) -> Params:
    """θ: the actor's named parameters (the tensors themselves, not copies)."""
    return dict(agent.actor.named_parameters())


def draw_loss_inputs(
    agent: DiffusionQL, batch: TransitionBatch, generator: torch.Generator, n_diffusion_samples: int = 1
) -> LossInputs:
    """Normalise ``batch`` (raw) and draw i, ε, z for each of its rows ``n_diffusion_samples`` times.

    Draw order (part of the contract, so a run is reproducible): i ``[R]``, then ε ``[R, A]``, then z ``[R, N, A]``.
    Rows are grouped by transition: row r belongs to transition r // n_diffusion_samples.
    """
    schedule = agent.schedule
    states = agent.normalize(batch.observations)
    actions = batch.actions
    if n_diffusion_samples > 1:
        states = states.repeat_interleave(n_diffusion_samples, dim=0)
        actions = actions.repeat_interleave(n_diffusion_samples, dim=0)
    rows, act_dim = actions.shape
    device = actions.device
    steps = torch.randint(0, schedule.n_steps, (rows,), generator=generator, device=device)
    noise = torch.randn((rows, act_dim), generator=generator, device=device, dtype=actions.dtype)
    chain = torch.randn((rows, schedule.n_steps, act_dim), generator=generator, device=device, dtype=actions.dtype)
    noisy = noise_actions(schedule, actions, steps, noise)
    return LossInputs(states, noisy, steps, noise, chain)


class _Loss(nn.Module):
    """ℓ_θ per row, as a module over the agent's actor and critic so ``functional_call`` can swap θ in."""

    def __init__(self, agent: DiffusionQL, config: ForgetLossConfig) -> None:
        super().__init__()
        self.actor = agent.actor
        self.critic = agent.critic
        self.schedule = agent.schedule
        self.max_action = agent.config.max_action
        self.q_head = config.q_head
        self.reduction = config.denoise_reduction
        n_steps, hidden = agent.schedule.n_steps, agent.actor.in_bias.shape[0]
        device = agent.actor.in_bias.device
        self.register_buffer("step_ids", torch.arange(n_steps, device=device), persistent=False)
        self.register_buffer("no_time", torch.zeros(1, hidden, device=device), persistent=False)

    def q_of(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        q = self.critic(states, actions)  # [2, R, 1]
        q = q.min(dim=0).values if self.q_head == "min" else q.mean(dim=0)
        return q.squeeze(-1)

    def denoised(self, states: torch.Tensor, noisy: torch.Tensor, steps: torch.Tensor, chain: torch.Tensor
                 ) -> torch.Tensor:
        """â⁰: the reverse chain from each row's aⁱ at its step i, with its pre-drawn z."""
        return denoise_from_noise(self.actor, self.schedule, noisy, steps, states, self.max_action, chain)

    def forward(
        self,
        states: torch.Tensor,
        noisy: torch.Tensor,
        steps: torch.Tensor,
        noise: torch.Tensor,
        chain: torch.Tensor,
        alpha: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        # ε_θ(aⁱ, s, i) as NoiseMLP.forward computes it, with the step's one-hot built by comparison:
        # F.one_hot validates its input with .item(), which vmap cannot trace.
        onehot = (steps[:, None] == self.step_ids).to(noise.dtype)
        base = torch.addmm(self.actor.state_features(states), onehot, self.actor.time_features())
        predicted = self.actor.forward_features(noisy, 0, base, self.no_time)
        err = (predicted - noise).pow(2)
        denoise = err.mean(dim=-1) if self.reduction == "mean" else err.sum(dim=-1)
        q = self.q_of(states, self.denoised(states, noisy, steps, chain))
        return denoise - alpha * q, denoise, q


def _critic_constants(agent: DiffusionQL) -> Params:
    return {f"critic.{k}": v.detach() for k, v in agent.critic.named_parameters()}


def _swap(actor_params: Mapping[str, torch.Tensor], critic_constants: Params) -> Params:
    return {**{f"actor.{k}": v for k, v in actor_params.items()}, **critic_constants}


def loss_alpha(agent: DiffusionQL, inputs: LossInputs, config: ForgetLossConfig) -> torch.Tensor:
    """α = η / mean|Q(s, â⁰)| over all rows of ``inputs`` (no gradient; a 0-dim tensor)."""
    eta = agent.config.eta if config.q_weight is None else config.q_weight
    module = _Loss(agent, config)
    with torch.no_grad():
        x = inputs
        q = module.q_of(x.states, module.denoised(x.states, x.noisy_actions, x.steps, x.chain_noise))
        return eta / q.abs().mean().clamp_min(1e-12)


def per_row_loss(
    agent: DiffusionQL,
    inputs: LossInputs,
    alpha: torch.Tensor,
    config: ForgetLossConfig,
    actor_params: Mapping[str, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(ℓ, denoising term, Q term) per row, ``[R]`` each, differentiable in θ (``actor_params`` or the actor's own)."""
    module = _Loss(agent, config)
    params = actor_parameters(agent) if actor_params is None else actor_params
    return functional_call(module, _swap(params, _critic_constants(agent)), (*inputs._fields(), alpha))


def per_sample_grads(
    agent: DiffusionQL, inputs: LossInputs, alpha: torch.Tensor, config: ForgetLossConfig
) -> Params:
    """∂ℓ_r/∂θ for every row r: name → ``[R, *param_shape]`` (vmap over grad, ``config.chunk_size`` rows at a time)."""
    module = _Loss(agent, config)
    theta = {k: v.detach() for k, v in actor_parameters(agent).items()}
    critic = _critic_constants(agent)

    def sample_loss(params: Params, s: torch.Tensor, x: torch.Tensor, i: torch.Tensor, e: torch.Tensor,
                    z: torch.Tensor) -> torch.Tensor:
        args = (s[None], x[None], i[None], e[None], z[None], alpha)
        loss, _, _ = functional_call(module, _swap(params, critic), args)
        return loss[0]

    per_sample = vmap(grad(sample_loss), in_dims=(None, 0, 0, 0, 0, 0))
    chunks: list[Params] = []
    for start in range(0, len(inputs), config.chunk_size):
        part = inputs.rows(start, start + config.chunk_size)
        chunks.append(per_sample(theta, *part._fields()))
    return {k: torch.cat([c[k] for c in chunks]) if len(chunks) > 1 else chunks[0][k] for k in theta}


def _half_of_rows(start: int, stop: int, n_diffusion_samples: int, device: torch.device) -> torch.Tensor:
    """Half (0 = A, 1 = B) of rows ``start..stop-1``: transition r // n_diffusion_samples, alternately A, B, A, …"""
    return (torch.arange(start, stop, device=device) // n_diffusion_samples) % 2


def _squared_sums(
    agent: DiffusionQL, inputs: LossInputs, config: ForgetLossConfig, alpha: torch.Tensor, halves: bool
) -> tuple[Params, list[Params], list[int]]:
    """Σ_rows (∂ℓ/∂θ)², and the same sum over the rows of half A and of half B (``halves``), chunk by chunk."""
    total: Params = {}
    half_sums: list[Params] = [{}, {}]
    for start in range(0, len(inputs), config.chunk_size):
        stop = min(start + config.chunk_size, len(inputs))
        grads = per_sample_grads(agent, inputs.rows(start, stop), alpha, config)
        masks = None
        if halves:
            half = _half_of_rows(start, stop, config.n_diffusion_samples, inputs.steps.device)
            masks = torch.stack([half == 0, half == 1]).to(inputs.states.dtype)  # [2, rows]
        for k, g in grads.items():  # one parameter's squares alive at a time
            squares = g.pow(2)
            total[k] = total[k] + squares.sum(dim=0) if k in total else squares.sum(dim=0)
            if masks is not None:
                parts = (masks @ squares.reshape(squares.shape[0], -1)).reshape(2, *squares.shape[1:])
                for h in (0, 1):
                    half_sums[h][k] = half_sums[h][k] + parts[h] if k in half_sums[h] else parts[h]
        del grads
    if not total:
        raise ValueError("cannot estimate a Fisher diagonal from zero rows")
    rows = _half_of_rows(0, len(inputs), config.n_diffusion_samples, inputs.steps.device)
    counts = [int((rows == h).sum()) for h in (0, 1)] if halves else []
    return total, (half_sums if halves else []), counts


def fisher_from_inputs(
    agent: DiffusionQL, inputs: LossInputs, config: ForgetLossConfig, alpha: torch.Tensor | None = None
) -> Params:
    """Mean of squared per-sample gradients over the rows of ``inputs`` (one minibatch's Fisher diagonal).

    Squares are accumulated chunk by chunk, so only one chunk of per-sample gradients is alive at a time.
    """
    alpha = loss_alpha(agent, inputs, config) if alpha is None else alpha
    total, _, _ = _squared_sums(agent, inputs, config, alpha, halves=False)
    return {k: v / len(inputs) for k, v in total.items()}


def ema_update(average: Params | None, value: Params, decay: float, count: int) -> Params:
    """Fold minibatch estimate number ``count + 1`` into the bias-corrected EMA of the first ``count``.

    With S_n = d·S_{n−1} + (1 − d)·F_n, S_0 = 0, the returned average is S_n / (1 − dⁿ): a weighted mean of
    F_1..F_n with weights ∝ d^{n−k} (so the first estimate is not shrunk toward zero).
    """
    if average is None or count == 0:
        return {k: v.clone() for k, v in value.items()}
    n = count + 1
    keep = decay * (1.0 - decay**count) / (1.0 - decay**n)
    new = (1.0 - decay) / (1.0 - decay**n)
    return {k: keep * average[k] + new * value[k] for k in average}


@dataclass(frozen=True, eq=False)
class FisherEstimate:
    """F (the estimate over all batches) and the same estimator on each half of the transitions."""

    diagonal: Params
    halves: tuple[Params, Params] | None
    """(F_A, F_B); None when a half got no transition (fewer than two in all)."""
    samples: int
    """Transitions (s, a) the estimate averages over."""
    draws: int
    """Draws of (i, ε, z): ``samples`` × n_diffusion_samples."""
    batches: int


def fisher_estimate(
    agent: DiffusionQL,
    batches: Iterable[TransitionBatch],
    generator: torch.Generator,
    config: ForgetLossConfig | None = None,
) -> FisherEstimate:
    """:func:`fisher_diagonal` plus its two split halves and the sample / draw counts (module docstring)."""
    cfg = ForgetLossConfig() if config is None else config
    average: Params | None = None
    half_avg: list[Params | None] = [None, None]
    half_count = [0, 0]
    samples = draws = n_batches = 0
    for batch in batches:
        inputs = draw_loss_inputs(agent, batch, generator, cfg.n_diffusion_samples)
        alpha = loss_alpha(agent, inputs, cfg)
        total, half_sums, half_rows = _squared_sums(agent, inputs, cfg, alpha, halves=True)
        average = ema_update(average, {k: v / len(inputs) for k, v in total.items()}, cfg.ema_decay, n_batches)
        n_batches += 1
        for h in (0, 1):
            if half_rows[h]:
                mean = {k: v / half_rows[h] for k, v in half_sums[h].items()}
                half_avg[h] = ema_update(half_avg[h], mean, cfg.ema_decay, half_count[h])
                half_count[h] += 1
        samples += len(inputs) // cfg.n_diffusion_samples
        draws += len(inputs)
    if average is None:
        raise ValueError("fisher_diagonal needs at least one batch")
    a, b = half_avg
    return FisherEstimate(diagonal=average, halves=(a, b) if a is not None and b is not None else None,
                          samples=samples, draws=draws, batches=n_batches)


def fisher_diagonal(
    agent: DiffusionQL,
    batches: Iterable[TransitionBatch],
    generator: torch.Generator,
    config: ForgetLossConfig | None = None,
) -> Params:
    """F_j = E[(∂ℓ/∂θ_j)²] over ``batches`` (raw): per-batch means of squared per-sample gradients, EMA-averaged.

    α is computed per minibatch, as in Diffusion-QL's actor step.
    """
    return fisher_estimate(agent, batches, generator, config).diagonal


def _flat(params: Mapping[str, torch.Tensor], names: Sequence[str]) -> torch.Tensor:
    return torch.cat([params[n].detach().double().flatten() for n in names])


def _ranks(values: torch.Tensor) -> torch.Tensor:
    """Mid-ranks (ties share their average rank), 0-based, as float64."""
    ordered, order = values.sort()
    n = values.numel()
    _, inverse, counts = torch.unique_consecutive(ordered, return_inverse=True, return_counts=True)
    ends = counts.cumsum(0).double()
    mid = ends - (counts.double() + 1.0) / 2.0  # the 0-based mean position of each run of ties
    ranks = torch.empty(n, dtype=torch.float64, device=values.device)
    ranks[order] = mid[inverse]
    return ranks


def spearman(x: torch.Tensor, y: torch.Tensor) -> float | None:
    """Spearman's ρ of two equally long vectors (Pearson of mid-ranks); None when either is constant."""
    if x.numel() != y.numel() or x.numel() < 2:
        raise ValueError(f"spearman needs two vectors of the same length ≥ 2, got {x.numel()} and {y.numel()}")
    rx, ry = _ranks(x.flatten()), _ranks(y.flatten())
    rx, ry = rx - rx.mean(), ry - ry.mean()
    denom = float(rx.norm() * ry.norm())
    return float((rx * ry).sum()) / denom if denom > 0 else None


def _spearman_brown(rho: float | None) -> float | None:
    return None if rho is None or rho <= -1.0 else 2.0 * rho / (1.0 + rho)


RELIABILITY_THRESHOLD = 0.9
"""Split-half ρ an estimate should reach on F^r and on w (``split_half_reliability``'s ``reliable``)."""


def split_half_reliability(
    forget: FisherEstimate, retain: FisherEstimate, eps: float, threshold: float = RELIABILITY_THRESHOLD
) -> dict[str, Any]:
    """Split-half Spearman ρ of F^r, F^f and w = F^f/(F^r + ε′) over all parameters, with the budgets behind them.

    Keys: ``spearman_retain``, ``spearman_forget``, ``spearman_weights`` (None where a half is missing or
    constant), their Spearman–Brown predictions ``*_full``, ``retain_samples`` / ``retain_draws`` /
    ``forget_samples`` / ``forget_draws``, ``min_spearman`` = min(ρ_retain, ρ_weights), and ``reliable``:
    ``min_spearman ≥ threshold`` (None when it is undefined). A low ρ_weights with a high ρ_retain means the
    ordering of w is mostly sampling noise, typically because D_f's gradients look like D_r's.
    """
    names = sorted(forget.diagonal)
    out: dict[str, Any] = {"method": "split-half: alternate transitions of every minibatch, Spearman over parameters"}
    rho: dict[str, float | None] = {"retain": None, "forget": None, "weights": None}
    if forget.halves is not None and retain.halves is not None:
        fa, fb = (_flat(h, names) for h in forget.halves)
        ra, rb = (_flat(h, names) for h in retain.halves)
        rho = {"retain": spearman(ra, rb), "forget": spearman(fa, fb),
               "weights": spearman(fa / (ra + eps), fb / (rb + eps))}
    for key, value in rho.items():
        out[f"spearman_{key}"] = value
        out[f"spearman_{key}_full"] = _spearman_brown(value)
    kept = [v for v in (rho["retain"], rho["weights"]) if v is not None]
    out["min_spearman"] = min(kept) if len(kept) == 2 else None
    out["threshold"] = threshold
    out["reliable"] = None if out["min_spearman"] is None else bool(out["min_spearman"] >= threshold)
    for name, est in (("retain", retain), ("forget", forget)):
        out[f"{name}_samples"], out[f"{name}_draws"], out[f"{name}_batches"] = est.samples, est.draws, est.batches
    return out


@dataclass(frozen=True)
class ForgetGradient:
    """g_f (name → tensor shaped like θ) and the loss it is the gradient of, averaged over the batches."""

    grads: Params
    loss: float
    denoise: float
    q: float
    batches: int


def forget_gradient(
    agent: DiffusionQL,
    batches: Iterable[TransitionBatch],
    generator: torch.Generator,
    config: ForgetLossConfig | None = None,
) -> ForgetGradient:
    """g_f = mean over ``batches`` of ∇_θ mean_rows ℓ_θ (Eq. 1 then the D_f average), one backward per batch."""
    cfg = ForgetLossConfig() if config is None else config
    params = actor_parameters(agent)
    names = list(params)
    total: list[torch.Tensor] | None = None
    loss_sum = denoise_sum = q_sum = 0.0
    count = 0
    for batch in batches:
        inputs = draw_loss_inputs(agent, batch, generator, cfg.n_diffusion_samples)
        alpha = loss_alpha(agent, inputs, cfg)
        loss, denoise, q = per_row_loss(agent, inputs, alpha, cfg, params)
        grads = torch.autograd.grad(loss.mean(), [params[k] for k in names])
        total = list(grads) if total is None else [a + b for a, b in zip(total, grads, strict=True)]
        loss_sum += float(loss.detach().mean())
        denoise_sum += float(denoise.detach().mean())
        q_sum += float(q.detach().mean())
        count += 1
    if total is None:
        raise ValueError("forget_gradient needs at least one batch")
    return ForgetGradient(
        grads={k: g / count for k, g in zip(names, total, strict=True)},
        loss=loss_sum / count,
        denoise=denoise_sum / count,
        q=q_sum / count,
        batches=count,
    )


# ------------------------------------------------------------------------------------------------ summaries
_QUANTILES = (0.5, 0.9, 0.99)


def _quantiles(values: torch.Tensor, qs: Sequence[float]) -> list[float]:
    """Linear-interpolation quantiles (numpy's default), by sorting: no size limit unlike ``torch.quantile``."""
    ordered = values.detach().double().flatten().sort().values
    n = ordered.numel()
    out = []
    for q in qs:
        pos = q * (n - 1)
        lo, hi = math.floor(pos), math.ceil(pos)
        out.append(float(ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo)))
    return out


def _stats(values: torch.Tensor) -> dict[str, float]:
    qs = _quantiles(values, _QUANTILES)
    return {"mean": float(values.double().mean()), **{f"q{q:g}": v for q, v in zip(_QUANTILES, qs, strict=True)}}


def _layer_summary(forget: torch.Tensor, retain: torch.Tensor, eps: float, top_k: int) -> dict[str, Any]:
    f, r = forget.detach().double().flatten(), retain.detach().double().flatten()
    ratio = f / (r + eps)
    k = min(top_k, ratio.numel())
    return {
        "parameters": int(f.numel()),
        "forget": _stats(f),
        "retain": _stats(r),
        "ratio": _stats(ratio),
        "share_forget_gt_retain": float((f > r).double().mean()),
        "top_ratios": [float(v) for v in ratio.topk(k).values],
    }


def fisher_summary(
    forget: Mapping[str, torch.Tensor], retain: Mapping[str, torch.Tensor], eps: float, top_k: int = 10
) -> dict[str, Any]:
    """JSON-serialisable per-layer statistics of F^f, F^r and the ratio F^f / (F^r + ε′), for the audit log.

    Per layer and over all parameters ("total"): mean and 0.5 / 0.9 / 0.99 quantiles of each, the share of
    parameters where F^f > F^r, the ``top_k`` largest ratios, and the parameter count.
    """
    if set(forget) != set(retain):
        raise ValueError(f"F^f and F^r cover different parameters: {sorted(set(forget) ^ set(retain))}")
    layers = {name: _layer_summary(forget[name], retain[name], eps, top_k) for name in forget}
    flat_f = torch.cat([forget[n].detach().flatten() for n in forget])
    flat_r = torch.cat([retain[n].detach().flatten() for n in forget])
    total = _layer_summary(flat_f, flat_r, eps, top_k)
    return {"eps": float(eps), "total_parameters": total["parameters"], "total": total, "layers": layers}


def weight_histogram(weights: Mapping[str, torch.Tensor], bins: int = 40) -> dict[str, Any]:
    """The distribution of the update's per-parameter weights w (Eq. 3, as applied: normalised and clipped) over
    every parameter, on a log scale: ``counts`` of log10 w in ``bins`` equal bins between ``log10_edges[0]`` and
    ``log10_edges[-1]``, and the parameters whose weight is exactly 0 (``zeros``, no logarithm). About 2·bins
    numbers, so it can ride along with the Fisher summary; the evidence plot ``fisher`` draws it."""
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    flat = torch.cat([w.detach().double().flatten() for w in weights.values()])
    positive = flat[flat > 0]
    out: dict[str, Any] = {"parameters": int(flat.numel()), "zeros": int((flat == 0).sum()), "bins": bins}
    if positive.numel() == 0:
        return {**out, "log10_edges": [], "counts": []}
    logs = positive.log10()
    lo, hi = float(logs.min()), float(logs.max())
    if hi - lo < 1e-9:  # every weight equal (e.g. a constant weighting): one bin around it
        lo, hi = lo - 0.5, hi + 0.5
    counts = torch.histc(logs, bins=bins, min=lo, max=hi)
    edges = torch.linspace(lo, hi, bins + 1, dtype=torch.float64)
    return {**out, "log10_edges": [float(e) for e in edges], "counts": [int(c) for c in counts],
            "median": float(positive.median()), "mean": float(flat.mean())}
