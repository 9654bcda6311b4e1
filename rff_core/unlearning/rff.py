"""``rff`` — Relative Fisher Forgetting (paper §3): Fisher-weighted actor ascent plus critic value suppression.

Actor (Eq. 1–3). With ℓ_θ(s, a, i, ε) = ‖ε − ε_θ(aⁱ, s, i)‖² − α·Q(s, â⁰) (:mod:`rff_core.fisher`):

    g_f    = E_{D_f, i, ε}[∇_θ ℓ_θ]                              (Monte-Carlo mean over a D_f batch)
    F^d_j  = E_{D_d, i, ε}[(∂ℓ_θ/∂θ_j)²],  d ∈ {f, r}            (diagonal Fisher, once at the start)
    w_j    = F^f_j / (F^r_j + ε′)                                  (then rescaled to unit mean, clipped)
    u      = w ⊙ g_f − β·∇_θ R,   R = E_{D_r}‖ε_θ(aⁱ,s,i) − ε_θ₀(aⁱ,s,i)‖²   (retain anchor, descended)
    θ      ← θ + η · u · min(1, C / ‖u‖)                           (ascent on the forget loss)

Critic (Eq. 4), on a D_r batch B_r and a D_f batch B_f:

    y      = r + γ(1 − d)·min_k Q̂_k(s′, a′),  a′ ~ π_EMA(s′)       (Diffusion-QL's target, on D_r only)
    τ      = quantile_q(y over D_r batches at the start)            (stop-grad)
    L_CU   = λ_c · Σ_k mean_{B_r}(Q_k(s,a) − y)²  +  ω · Σ_k mean_{B_f} max(0, Q_k(s,a) − (τ − δ_Q))
    λ_c    = λ · min(1, (c + 1) / W_λ)                              (linear warm-up over W_λ critic updates)
    ∇ of the ω-term is L2-clipped on its own before the two are added; Adam step; Polyak target update.

Stabilisers (§3.3; ``stabilise=False`` turns all of them off: the paper's "RFF-"): alternating actor and
critic updates; the clip C of the aggregated unlearning gradient u; the retain anchor β·R; convergence
monitoring of D_π (R on a fixed D_r probe, relative to the probe's pre-unlearning denoising error) and D_Q
(mean Q on a fixed D_f probe minus τ) over a window of updates: D_π above tolerance and not falling ⇒
η ← η·``eta_decay``; D_Q not settling ⇒ ω ← ω·``suppression_decay``. Every adjustment is recorded in
``MethodOutput.adjustments`` as {step, what, old, new, why, signal, tolerance}.

Gradient steps (the budget ``steps``, default 75 as in the paper's Table 2): one gradient step is one
iteration — an actor update followed by a critic update (alternation on), both from the same state (off), or
the one enabled component alone — the convention of :meth:`DiffusionQL.update`, of every baseline and of the
paper's Table 2 ("Retrain 100k"), so budgets are matched across methods. 75 steps are therefore 75 actor +
75 critic updates. The reporter records each update (both appear in ``losses``) but counts the iteration
once, so ``UnlearningResult.gradient_steps == total_gradient_steps() == steps``. Fisher estimation
(per-sample gradients, no parameter change) is not a gradient step; its time is the ``fisher`` phase
(phases: setup, fisher, actor, critic, finalise).

Paper / reference symbol ↔ code name:

    ===============================  ===========================================================
    η (forgetting rate, Eq. 3)       ``RFFConfig.eta`` (the live value is reported as ``eta``)
    ε′ (Eq. 3)                       ``fisher_eps`` (× mean F^r when ``fisher_eps_mode="relative"``)
    F^f, F^r                         :func:`rff_core.fisher.fisher_diagonal` on D_f / D_r
    g_f (Eq. 1)                      :func:`rff_core.fisher.forget_gradient`
    α = η_QL / E|Q| (ℓ's Q weight)   ``q_weight`` (None: the agent's Diffusion-QL ``eta``)
    gradient norm control (C)        ``update_clip``
    λ (Eq. 4)                        ``td_weight``, warmed up over ``td_warmup_steps``
    τ, q (Eq. 4's floor)             ``tau_quantile``, ``tau_mode``, ``tau_batches``
    δ_Q (margin, from the reviews)   ``suppression_margin``
    suppression coefficient ω        ``suppression_weight``
    β (retain regularisation)        ``retain_reg``
    θ₀                               a frozen copy of the actor before unlearning
    D_π, D_Q (Algorithm 5)           metrics ``retain_divergence(_rel)`` and ``q_forget_gap``
    ===============================  ===========================================================

Departures from / gap-fills of the paper:

1. ε′ is relative by default (``fisher_eps`` × mean F^r), so the ratio does not depend on the loss scale.
2. The raw ratio F^f/(F^r + ε′) spans orders of magnitude; w is rescaled to unit mean over all parameters
   (so η keeps the meaning of a step size) and clipped at ``weight_clip`` (``weight_normalisation``).
3. The actor update is the plain Eq. 3 step (no optimiser state), so it can be checked exactly. The retain
   anchor's gradient enters the same direction u, unweighted by w, and the clip C acts on u before η (the
   paper clips "aggregated unlearning gradients"); so while the clip binds, η is the L2 length of every actor
   step, and a reduction of η by the monitor always shortens the step.
4. Fisher is estimated once, at the start (the paper does not say how often); ``fisher_refresh_every``
   re-estimates it every k actor updates. Its minibatches are one shuffled pass over each set, capped at
   ``fisher_batches`` batches, so a small D_f is covered completely. ``fisher_weighting="none"`` skips it.
   Every estimate records how far to trust it (``fisher_summary["reliability"]``,
   :func:`rff_core.fisher.split_half_reliability`): split-half Spearman ρ of F^r and of w, samples and draws.
5. τ is computed once at the start, from ``tau_batches`` D_r batches of Diffusion-QL TD targets with the
   pre-unlearning target critic and EMA actor (``tau_mode="batch"``: per critic batch instead).
6. "We warm up λ" is read literally: λ (the TD weight) ramps up linearly, so the first critic updates are
   dominated by suppression and TD regression takes over as the warm-up ends.
7. The hinge is applied to both twin heads (summed over heads, as Diffusion-QL's TD loss is); the reported
   ``q_forget`` is their mean on a fixed D_f probe batch.
8. TD targets come from the EMA actor, which tracks the unlearned actor during the run (``ema_decay``, default
   0: a copy after every actor update), so the critic bootstraps from the policy being unlearned.
9. "Alternation" off means simultaneous updates: the actor's Δθ and the critic's step are both computed from
   the same (θ, φ) before either is applied.
10. The monitor's rules are made concrete: D_π triggers when its window mean exceeds the tolerance and its
    last value is not below its first (the anchor is not already pulling θ back); "D_Q fails to settle" is
    the residual standard deviation of D_Q around its least-squares line over the window, in units of the
    spread of the retain TD targets, above tolerance. The response to D_Q is to reduce ω (the paper: "reduce
    … the suppression coefficient"). After an adjustment that signal's window starts afresh. Probes are
    fixed batches with fixed noise, so the signals carry no sampling noise.
11. At the end the EMA actor is set to the unlearned actor and the target critic to the unlearned critic
    (``sync_targets``), so acting (which scores candidates with the target critic) and later audits see the
    unlearned networks. A component that was not updated (``actor=False`` / ``critic=False``) is left as is.
12. A non-finite unlearning direction or critic gradient raises :class:`FloatingPointError` (naming the step)
    instead of returning NaN weights; gradient ascent without the stabilisers can diverge.
13. Randomness: samplers ``rff/forget``, ``rff/retain``, ``rff/probe/{retain,forget}`` and generators
    :func:`rff_generator` (``fisher``, ``actor``, ``monitor``) derive from the request's seed; TD targets use
    the cloned agent's own training generator.
"""

from __future__ import annotations

import copy
import math
from collections import deque
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import torch

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.critic import polyak_update
from rff_core.data.dataset import ForgetRetainSplit, TrajectoryDataset
from rff_core.data.sampler import TransitionBatch, TransitionSampler
from rff_core.fisher import (
    ForgetLossConfig,
    LossInputs,
    actor_parameters,
    draw_loss_inputs,
    fisher_estimate,
    fisher_summary,
    forget_gradient,
    split_half_reliability,
    weight_histogram,
)
from rff_core.unlearning.base import ProgressReporter
from rff_core.unlearning.primitives import derive_seed, make_sampler, resolve_batch_size
from rff_core.unlearning.registry import MethodOutput, register_method

__all__ = ["RFFConfig", "fisher_weights", "rff", "rff_generator"]

Params = dict[str, torch.Tensor]
FisherWeighting = Literal["relative", "retain_only", "forget_only", "none"]


@dataclass(frozen=True)
class RFFConfig:
    """Hyperparameters of RFF; each field names the equation or stabiliser it belongs to."""

    # ---------------------------------------------------------------- budget and switches
    steps: int = 75
    """Gradient steps = actor+critic iterations (the paper's Table 2 reports 75 for Ant-Dir)."""
    batch_size: int | None = None
    """Transitions per D_f / D_r batch of every update; None uses the agent's Diffusion-QL batch size."""
    actor: bool = True
    """Actor unlearning (Eq. 1–3) on/off: the ablation RFF(A✗/C✓) sets it False."""
    critic: bool = True
    """Critic unlearning (Eq. 4) on/off: the ablation RFF(A✓/C✗) sets it False."""
    stabilise: bool = True
    """Stabilisers on/off (§3.3); False is the paper's "RFF-": no alternation, clip, retain anchor or monitor."""
    fisher_weighting: FisherWeighting = "relative"
    """w of Eq. 3: ``relative`` F^f/(F^r+ε′), ``retain_only`` 1/(F^r+ε′) (Eq. 2), ``forget_only`` F^f, ``none`` 1."""

    # ---------------------------------------------------------------- actor: Eq. 1–3
    eta: float = 0.1
    """η, the forgetting rate of Eq. 3: Δθ = η·clip(w⊙g_f − β∇R); while the clip binds (the usual case), η is
    the L2 length of every actor step in parameter space. Monitoring may lower it."""
    gradient_batches: int = 1
    """D_f batches averaged into g_f at every actor update (Eq. 1's Monte-Carlo estimate over D_f)."""
    gradient_diffusion_samples: int = 1
    """Draws of (i, ε) per D_f pair in the Monte-Carlo g_f of Eq. 1."""
    q_weight: float | None = None
    """η_QL in ℓ's α = η_QL / E|Q(s, â⁰)|; None uses the agent's Diffusion-QL ``eta``."""
    q_head: Literal["min", "mean"] = "min"
    """Critic value in ℓ: min or mean of the twin heads."""
    denoise_reduction: Literal["mean", "sum"] = "mean"
    """‖ε − ε_θ‖² in ℓ and in R: mean over action dims (Diffusion-QL's L_bc) or sum (the paper's norm)."""

    # ---------------------------------------------------------------- Fisher (Eq. 2–3)
    fisher_batches: int = 2
    """Minibatches per Fisher estimate (one shuffled pass over the set, capped at this many). At 2 × 256 the
    split-half ρ of F^r is ≈ 0.93 on a hidden-256 agent; that of w ≈ 0.95 for a D_f unlike D_r and ≈ 0.1 for
    one drawn like D_r, which 2–4× the budget does not raise (``fisher_summary["reliability"]``)."""
    fisher_batch_size: int = 256
    """Transitions per Fisher minibatch."""
    fisher_diffusion_samples: int = 1
    """Draws of (i, ε) per pair in the Fisher expectation (the paper's subsampled diffusion steps)."""
    fisher_chunk_size: int = 256
    """Per-sample gradients computed at once (memory: chunk × |θ| floats)."""
    fisher_ema_decay: float = 0.9
    """Decay of the bias-corrected EMA over Fisher minibatches."""
    fisher_eps: float = 1e-3
    """ε′ of Eq. 3; a fraction of mean F^r when ``fisher_eps_mode="relative"``, else absolute."""
    fisher_eps_mode: Literal["relative", "absolute"] = "relative"
    """How ``fisher_eps`` is read (departure 1)."""
    fisher_refresh_every: int = 0
    """Re-estimate F^f and F^r every k actor updates; 0 estimates once at the start (departure 4)."""
    weight_normalisation: Literal["mean", "none"] = "mean"
    """Rescale w to unit mean over all parameters (``mean``) or use the raw ratio (``none``) (departure 2)."""
    weight_clip: float | None = 100.0
    """Upper bound on w after normalisation; None disables."""

    # ---------------------------------------------------------------- critic: Eq. 4
    critic_lr: float | None = None
    """Adam learning rate of the critic during unlearning; None uses the agent's ``critic_lr``."""
    td_weight: float = 1.0
    """λ of Eq. 4 (weight of TD regression on D_r) after warm-up."""
    td_warmup_steps: int = 10
    """W_λ: λ ramps linearly from λ/W_λ to λ over this many critic updates (1 = no warm-up)."""
    tau_quantile: float = 0.1
    """q: τ is the q-quantile of the TD targets on D_r (Eq. 4)."""
    tau_mode: Literal["start", "batch"] = "start"
    """τ fixed from ``tau_batches`` D_r batches at the start, or recomputed per critic batch (departure 5)."""
    tau_batches: int = 4
    """D_r batches whose TD targets set τ (and the value scale of the D_Q monitor) at the start."""
    suppression_weight: float = 1.0
    """ω: weight of the hinge suppression term of Eq. 4 (monitoring may lower it)."""
    suppression_margin: float = 0.0
    """δ_Q: the hinge is max(0, Q − (τ − δ_Q)), pushing Q on D_f δ_Q below τ."""
    suppression_grad_clip: float | None = None
    """Max L2 norm of the suppression term's gradient before it is added to λ·∇TD; None uses the agent's
    Diffusion-QL ``grad_norm`` (the bound training put on the whole critic gradient); ``inf`` disables."""
    critic_grad_clip: float | None = None
    """Max L2 norm of the critic's total gradient; None uses the agent's Diffusion-QL ``grad_norm``."""
    target_tau: float | None = None
    """Polyak rate of the target critic after every critic update; None uses the agent's ``tau``."""
    ema_decay: float = 0.0
    """EMA actor ← decay·EMA + (1 − decay)·θ after every actor update; 0 copies θ (departure 7)."""
    sync_targets: bool = True
    """At the end copy the unlearned actor into the EMA actor and the critic into its target (departure 10)."""

    # ---------------------------------------------------------------- stabilisers (§3.3)
    alternate: bool = True
    """Alternate actor and critic updates (each sees the other's latest weights); False: simultaneous."""
    update_clip: float | None = 1.0
    """C: max L2 norm of the aggregated unlearning gradient w⊙g_f − β∇R (before η); None disables."""
    retain_reg: float = 10.0
    """β: weight of the retain anchor R = E_{D_r}‖ε_θ − ε_θ₀‖² (its gradient is descended); 0 disables."""
    monitor: bool = True
    """Convergence monitoring of D_π and D_Q with adaptive η / ω."""
    monitor_window: int = 5
    """Updates per monitoring window (≥ 3)."""
    monitor_batch_size: int = 256
    """Transitions of the fixed D_r and D_f probe batches the monitor (and the reported metrics) use."""
    divergence_tolerance: float = 0.25
    """D_π tolerance: window mean of R on the probe / the probe's pre-unlearning denoising error."""
    eta_decay: float = 0.5
    """η ← η·eta_decay when D_π exceeds its tolerance."""
    dq_tolerance: float = 0.25
    """D_Q tolerance: jitter of D_Q around its linear trend over the window / spread of the TD targets."""
    suppression_decay: float = 0.5
    """ω ← ω·suppression_decay when D_Q fails to settle."""

    def __post_init__(self) -> None:
        def need(ok: bool, message: str) -> None:
            if not ok:
                raise ValueError(message)

        need(self.steps >= 0, f"steps must be ≥ 0, got {self.steps}")
        need(self.actor or self.critic, "at least one of actor / critic unlearning must be on")
        need(self.batch_size is None or self.batch_size >= 1, f"batch_size must be ≥ 1 or None, got {self.batch_size}")
        need(self.fisher_weighting in ("relative", "retain_only", "forget_only", "none"),
             f"fisher_weighting must be relative / retain_only / forget_only / none, got {self.fisher_weighting!r}")
        need(self.eta >= 0, f"eta must be ≥ 0, got {self.eta}")
        need(self.gradient_batches >= 1 and self.gradient_diffusion_samples >= 1,
             "gradient_batches and gradient_diffusion_samples must be ≥ 1")
        need(self.fisher_batches >= 1 and self.fisher_batch_size >= 1, "fisher_batches and fisher_batch_size ≥ 1")
        need(self.fisher_eps > 0, f"fisher_eps (ε′) must be > 0, got {self.fisher_eps}")
        need(self.fisher_eps_mode in ("relative", "absolute"), f"bad fisher_eps_mode {self.fisher_eps_mode!r}")
        need(self.fisher_refresh_every >= 0, "fisher_refresh_every must be ≥ 0")
        need(self.weight_normalisation in ("mean", "none"), f"bad weight_normalisation {self.weight_normalisation!r}")
        need(self.weight_clip is None or self.weight_clip > 0, "weight_clip must be > 0 or None")
        need(self.td_weight >= 0 and self.td_warmup_steps >= 1, "td_weight ≥ 0 and td_warmup_steps ≥ 1")
        need(0.0 <= self.tau_quantile <= 1.0, f"tau_quantile must lie in [0, 1], got {self.tau_quantile}")
        need(self.tau_mode in ("start", "batch"), f"tau_mode must be 'start' or 'batch', got {self.tau_mode!r}")
        need(self.tau_batches >= 1, "tau_batches must be ≥ 1")
        need(self.suppression_weight >= 0, "suppression_weight must be ≥ 0")
        for name in ("suppression_grad_clip", "critic_grad_clip", "update_clip"):  # inf: no clip
            value = getattr(self, name)
            need(value is None or value > 0, f"{name} must be > 0 or None, got {value}")
        need(self.target_tau is None or 0.0 <= self.target_tau <= 1.0, "target_tau must lie in [0, 1]")
        need(0.0 <= self.ema_decay < 1.0, f"ema_decay must lie in [0, 1), got {self.ema_decay}")
        need(self.retain_reg >= 0, "retain_reg must be ≥ 0")
        need(self.monitor_window >= 3, f"monitor_window must be ≥ 3, got {self.monitor_window}")
        need(self.monitor_batch_size >= 1, "monitor_batch_size must be ≥ 1")
        need(self.divergence_tolerance >= 0 and self.dq_tolerance >= 0, "monitor tolerances must be ≥ 0")
        need(0.0 < self.eta_decay <= 1.0 and 0.0 < self.suppression_decay <= 1.0, "decay factors lie in (0, 1]")

    def total_gradient_steps(self) -> int:
        return self.steps

    # Effective stabilisers: ``stabilise=False`` overrides each of them.
    @property
    def alternating(self) -> bool:
        return self.stabilise and self.alternate

    @property
    def effective_update_clip(self) -> float | None:
        return self.update_clip if self.stabilise else None

    @property
    def effective_retain_reg(self) -> float:
        return self.retain_reg if self.stabilise else 0.0

    @property
    def monitoring(self) -> bool:
        return self.stabilise and self.monitor

    def loss_config(self, diffusion_samples: int) -> ForgetLossConfig:
        return ForgetLossConfig(
            n_diffusion_samples=diffusion_samples,
            chunk_size=self.fisher_chunk_size,
            ema_decay=self.fisher_ema_decay,
            q_head=self.q_head,
            q_weight=self.q_weight,
            denoise_reduction=self.denoise_reduction,
        )


def rff_generator(agent: DiffusionQL, seed: int, stream: str) -> torch.Generator:
    """The generator of one of RFF's random streams (``fisher``: Fisher batches and draws; ``actor``: the draws
    of g_f and of the retain anchor; ``monitor``: the probe's draws), on the agent's device. Update batches come
    from :func:`make_sampler` with labels ``rff/forget`` and ``rff/retain``."""
    return torch.Generator(device=agent.device).manual_seed(derive_seed(seed, f"rff/{stream}"))


def fisher_weights(
    forget: Mapping[str, torch.Tensor] | None,
    retain: Mapping[str, torch.Tensor] | None,
    config: RFFConfig,
) -> tuple[Params | None, float]:
    """(w of Eq. 3 per parameter, ε′ as an absolute value); w is None for ``fisher_weighting="none"`` (w = 1).

    relative: F^f/(F^r + ε′);  retain_only: 1/(F^r + ε′);  forget_only: F^f;  then, with
    ``weight_normalisation="mean"``, w ← w / mean_j w_j over all parameters, and w ← min(w, ``weight_clip``).
    """
    mode = config.fisher_weighting
    if mode == "none":
        return None, 0.0
    eps = config.fisher_eps
    if retain is not None and config.fisher_eps_mode == "relative":
        eps = config.fisher_eps * float(torch.cat([v.flatten() for v in retain.values()]).double().mean())
        eps = max(eps, torch.finfo(torch.float32).tiny)
    needs = {"relative": (forget, retain), "retain_only": (retain,), "forget_only": (forget,)}[mode]
    if any(f is None for f in needs):
        raise ValueError(f"fisher_weighting={mode!r} needs {'F^f and F^r' if mode == 'relative' else 'its Fisher'}")
    if mode == "relative":
        raw = {k: forget[k] / (retain[k] + eps) for k in forget}  # type: ignore[index]
    elif mode == "retain_only":
        raw = {k: 1.0 / (v + eps) for k, v in retain.items()}  # type: ignore[union-attr]
    else:
        raw = {k: v.clone() for k, v in forget.items()}  # type: ignore[union-attr]
    if config.weight_normalisation == "mean":
        mean = float(torch.cat([v.flatten() for v in raw.values()]).double().mean())
        if mean > 0:
            raw = {k: v / mean for k, v in raw.items()}
    if config.weight_clip is not None:
        raw = {k: v.clamp(max=config.weight_clip) for k, v in raw.items()}
    return raw, eps


def _norm(tensors: Mapping[str, torch.Tensor] | list[torch.Tensor]) -> float:
    values = tensors.values() if isinstance(tensors, Mapping) else tensors
    return math.sqrt(sum(float(t.double().pow(2).sum()) for t in values))


def _jitter(values: list[float]) -> float:
    """Residual standard deviation of ``values`` around their least-squares line (0 for a straight line)."""
    n = len(values)
    xs = [k - (n - 1) / 2 for k in range(n)]
    mean = sum(values) / n
    slope = sum(x * (v - mean) for x, v in zip(xs, values, strict=True)) / sum(x * x for x in xs)
    residuals = [v - mean - slope * x for x, v in zip(xs, values, strict=True)]
    return math.sqrt(sum(r * r for r in residuals) / (n - 2))


def _reduce(err: torch.Tensor, reduction: str) -> torch.Tensor:
    return err.mean(dim=-1) if reduction == "mean" else err.sum(dim=-1)


def _fisher_batches(dataset: TrajectoryDataset, agent: DiffusionQL, config: RFFConfig, generator: torch.Generator,
                    ) -> Iterator[TransitionBatch]:
    sampler = TransitionSampler(dataset, config.fisher_batch_size, generator, device=agent.device)
    for k, batch in enumerate(sampler.iter_batches(shuffle=True)):
        if k >= config.fisher_batches:
            return
        yield batch


class _Run:
    """The state of one RFF run: samplers, generators, θ₀, the live η and ω, the monitor windows."""

    def __init__(self, agent: DiffusionQL, split: ForgetRetainSplit, config: RFFConfig, seed: int,
                 reporter: ProgressReporter) -> None:
        self.agent, self.split, self.cfg, self.reporter = agent, split, config, reporter
        self.seed = seed
        batch = resolve_batch_size(agent, config.batch_size)
        self.forget = make_sampler(agent, split.forget, batch, seed=seed, label="rff/forget")
        self.retain = make_sampler(agent, split.retain, batch, seed=seed, label="rff/retain")
        self.gen = {name: rff_generator(agent, seed, name) for name in ("fisher", "actor", "monitor")}
        self.gradient_loss = config.loss_config(config.gradient_diffusion_samples)
        self.fisher_loss = config.loss_config(config.fisher_diffusion_samples)
        self.eta = config.eta
        self.omega = config.suppression_weight
        self.adjustments: list[dict[str, Any]] = []
        self.weights: Params | None = None
        self.eps_abs = 0.0
        self.summaries: list[dict[str, Any]] = []
        self.actor_updates = 0
        self.critic_updates = 0
        self.d_pi: deque[float] = deque(maxlen=config.monitor_window)
        self.d_q: deque[float] = deque(maxlen=config.monitor_window)
        lr = agent.config.critic_lr if config.critic_lr is None else config.critic_lr
        self.critic_optimizer = torch.optim.Adam(agent.critic.parameters(), lr=lr)
        grad_norm = agent.config.grad_norm if config.critic_grad_clip is None else config.critic_grad_clip
        self.critic_clip = grad_norm if grad_norm > 0 else math.inf
        self.target_tau = agent.config.tau if config.target_tau is None else config.target_tau
        sup = agent.config.grad_norm if config.suppression_grad_clip is None else config.suppression_grad_clip
        self.suppression_clip = sup if sup > 0 else math.inf

    # ------------------------------------------------------------------------------------ setup
    def setup(self) -> None:
        agent, cfg = self.agent, self.cfg
        self.theta0 = copy.deepcopy(agent.actor).requires_grad_(False)
        # Probes and τ have samplers of their own, so the update batches do not depend on the monitor's size.
        size = cfg.monitor_batch_size
        probe_retain = make_sampler(agent, self.split.retain, size, seed=self.seed, label="rff/probe/retain")
        probe_forget = make_sampler(agent, self.split.forget, size, seed=self.seed, label="rff/probe/forget")
        self.retain_probe = draw_loss_inputs(agent, probe_retain.sample(), self.gen["monitor"], 1)
        self.forget_probe = agent._normalized(probe_forget.sample())
        with torch.no_grad():
            self.probe_theta0 = self._predict(self.theta0, self.retain_probe)
            err = _reduce((self.probe_theta0 - self.retain_probe.noise).pow(2), cfg.denoise_reduction)
            self.probe_error = max(float(err.mean()), 1e-12)
            targets = torch.cat([
                agent.critic_loss(agent._normalized(probe_retain.sample(self.retain.batch_size)))[2].flatten()
                for _ in range(cfg.tau_batches)
            ])
        self.tau = float(torch.quantile(targets.double(), cfg.tau_quantile))
        self.tau_start = self.tau
        self.value_scale = max(float(targets.double().std()) if targets.numel() > 1 else 0.0, 1e-6)

    @staticmethod
    def _predict(model: torch.nn.Module, inputs: LossInputs) -> torch.Tensor:
        return model(inputs.noisy_actions, inputs.steps, inputs.states)

    # ------------------------------------------------------------------------------------ Fisher
    def estimate_fisher(self) -> None:
        cfg = self.cfg
        if cfg.fisher_weighting == "none":
            self.weights, self.eps_abs = None, 0.0
            return
        self.reporter.phase("fisher")
        gen = self.gen["fisher"]
        est_f = fisher_estimate(self.agent, _fisher_batches(self.split.forget, self.agent, cfg, gen), gen,
                                self.fisher_loss)
        est_r = fisher_estimate(self.agent, _fisher_batches(self.split.retain, self.agent, cfg, gen), gen,
                                self.fisher_loss)
        f_f, f_r = est_f.diagonal, est_r.diagonal
        self.weights, self.eps_abs = fisher_weights(f_f, f_r, cfg)
        summary = fisher_summary(f_f, f_r, self.eps_abs)
        summary["reliability"] = split_half_reliability(est_f, est_r, self.eps_abs)
        summary["at_actor_update"] = self.actor_updates
        summary["weighting"] = cfg.fisher_weighting
        if self.weights is not None:
            summary["weights_histogram"] = weight_histogram(self.weights)  # the evidence plot "fisher"
        self.summaries.append(summary)

    # ------------------------------------------------------------------------------------ actor
    def actor_delta(self) -> tuple[Params, dict[str, float]]:
        """Δθ of one actor update (not applied) and its metrics."""
        agent, cfg = self.agent, self.cfg
        gen = self.gen["actor"]
        batches = [self.forget.sample() for _ in range(cfg.gradient_batches)]
        g = forget_gradient(agent, batches, gen, self.gradient_loss)
        w = self.weights
        direction = {k: v * w[k] for k, v in g.grads.items()} if w is not None else dict(g.grads)
        beta = cfg.effective_retain_reg
        reg_value = reg_grad_norm = 0.0
        if beta > 0:
            inputs = draw_loss_inputs(agent, self.retain.sample(), gen, 1)
            params = actor_parameters(agent)
            with torch.no_grad():
                anchor = self._predict(self.theta0, inputs)
            reg = _reduce((self._predict(agent.actor, inputs) - anchor).pow(2), cfg.denoise_reduction).mean()
            reg_grads = torch.autograd.grad(reg, list(params.values()))
            direction = {k: direction[k] - beta * rg for k, rg in zip(params, reg_grads, strict=True)}
            reg_value = beta * float(reg.detach())
            reg_grad_norm = beta * _norm(list(reg_grads))
        norm = _norm(direction)
        if not math.isfinite(norm):
            raise FloatingPointError(self._diverged("the actor's unlearning direction"))
        clip = cfg.effective_update_clip
        scale = self.eta * (clip / norm if clip is not None and norm > clip else 1.0)
        delta = {k: scale * v for k, v in direction.items()}
        metrics = {
            "forget_loss": g.loss,
            "forget_denoise": g.denoise,
            "forget_q": g.q,
            "retain_reg": reg_value,
            "retain_reg_grad_norm": reg_grad_norm,
            "direction_norm": norm,
            "update_norm": scale * norm,
            "eta": self.eta,
        }
        return delta, metrics

    def apply_actor(self, delta: Params, metrics: dict[str, float], counts: int = 1) -> None:
        agent, cfg = self.agent, self.cfg
        with torch.no_grad():
            for name, p in agent.actor.named_parameters():
                p.add_(delta[name])
            if cfg.ema_decay == 0.0:
                agent.ema_actor.load_state_dict(agent.actor.state_dict())
            else:
                polyak_update(agent.ema_actor, agent.actor, 1.0 - cfg.ema_decay)
            pred = self._predict(agent.actor, self.retain_probe)
            d_pi = float(_reduce((pred - self.probe_theta0).pow(2), cfg.denoise_reduction).mean())
        self.actor_updates += 1
        metrics["retain_divergence"] = d_pi
        metrics["retain_divergence_rel"] = d_pi / self.probe_error
        self.reporter.step(metrics, phase="actor", gradient_steps=counts)
        if cfg.monitoring:
            self._watch_divergence(d_pi / self.probe_error)

    def _watch_divergence(self, relative: float) -> None:
        self.d_pi.append(relative)
        if len(self.d_pi) < self.cfg.monitor_window:
            return
        mean = sum(self.d_pi) / len(self.d_pi)
        # Above tolerance and not coming down (the retain anchor may already be pulling θ back).
        if mean > self.cfg.divergence_tolerance and self.d_pi[-1] >= self.d_pi[0]:
            old, self.eta = self.eta, self.eta * self.cfg.eta_decay
            self._record("eta", old, self.eta, "retain divergence D_π above tolerance", mean,
                         self.cfg.divergence_tolerance)
            self.d_pi.clear()

    # ------------------------------------------------------------------------------------ critic
    def critic_step(self) -> dict[str, float]:
        """One critic update on a D_r batch (TD) and a D_f batch (hinge); returns its metrics (not reported)."""
        agent, cfg = self.agent, self.cfg
        retain = agent._normalized(self.retain.sample())
        forget = agent._normalized(self.forget.sample())
        td, _, target = agent.critic_loss(retain)
        if cfg.tau_mode == "batch":
            self.tau = float(torch.quantile(target.detach().double().flatten(), cfg.tau_quantile))
        floor = self.tau - cfg.suppression_margin
        q_f = agent.critic(forget.observations, forget.actions)
        hinge = torch.relu(q_f - floor).mean(dim=(1, 2)).sum()
        lam = cfg.td_weight * min(1.0, (self.critic_updates + 1) / cfg.td_warmup_steps)
        params = list(agent.critic.parameters())
        g_td = torch.autograd.grad(lam * td, params)
        g_sup = torch.autograd.grad(self.omega * hinge, params)
        sup_norm = _norm(list(g_sup))
        if sup_norm > self.suppression_clip:
            g_sup = tuple(g * (self.suppression_clip / sup_norm) for g in g_sup)
        for p, a, b in zip(params, g_td, g_sup, strict=True):
            p.grad = a + b
        total_norm = float(torch.nn.utils.clip_grad_norm_(params, self.critic_clip, foreach=True))
        if not math.isfinite(total_norm):
            raise FloatingPointError(self._diverged("the critic's gradient"))
        self.critic_optimizer.step()
        self.critic_optimizer.zero_grad(set_to_none=True)
        polyak_update(agent.critic_target, agent.critic, self.target_tau)
        with torch.no_grad():
            q_probe = float(agent.critic(self.forget_probe.observations, self.forget_probe.actions).mean())
        self.critic_updates += 1
        return {
            "td_loss": float(td.detach()),
            "hinge": float(hinge.detach()),
            "q_forget": q_probe,
            "q_forget_gap": q_probe - self.tau,
            "tau": self.tau,
            "lambda": lam,
            "suppression_weight": self.omega,
            "suppression_grad_norm": sup_norm,
            "critic_grad_norm": total_norm,
        }

    def report_critic(self, metrics: dict[str, float], counts: int = 1) -> None:
        self.reporter.step(metrics, phase="critic", gradient_steps=counts)
        if self.cfg.monitoring:
            self._watch_suppression(metrics["q_forget_gap"])

    def _watch_suppression(self, gap: float) -> None:
        self.d_q.append(gap)
        if len(self.d_q) < self.cfg.monitor_window:
            return
        jitter = _jitter(list(self.d_q)) / self.value_scale
        if jitter > self.cfg.dq_tolerance:
            old, self.omega = self.omega, self.omega * self.cfg.suppression_decay
            self._record("suppression_weight", old, self.omega, "suppression gap D_Q does not settle", jitter,
                         self.cfg.dq_tolerance)
            self.d_q.clear()

    def _diverged(self, what: str) -> str:
        return (f"RFF diverged at gradient step {self.reporter.steps + 1} of {self.cfg.steps}: {what} is not "
                f"finite (eta={self.eta:g}, stabilise={self.cfg.stabilise}); lower eta or keep the stabilisers on")

    def _record(self, what: str, old: float, new: float, why: str, signal: float, tolerance: float) -> None:
        # the gradient step of the update whose signal triggered the adjustment
        step = int(self.reporter.history[-1]["step"]) if self.reporter.history else 0
        self.adjustments.append({
            "step": step, "what": what, "old": old, "new": new,
            "why": f"{why}: {signal:.4g} > {tolerance:.4g} over the last {self.cfg.monitor_window} updates",
            "signal": signal, "tolerance": tolerance,
        })

    # ------------------------------------------------------------------------------------ schedule
    def plan(self) -> list[str]:
        """One entry per gradient step: "AC" (actor then critic), "A+C" (both from the same state, alternation
        off), or "A" / "C" when the other component is disabled."""
        cfg = self.cfg
        if not cfg.critic:
            return ["A"] * cfg.steps
        if not cfg.actor:
            return ["C"] * cfg.steps
        return ["AC" if cfg.alternating else "A+C"] * cfg.steps

    def run(self) -> None:
        cfg = self.cfg
        for op in self.plan():
            if "A" in op and cfg.fisher_refresh_every > 0 and self.actor_updates > 0 \
                    and self.actor_updates % cfg.fisher_refresh_every == 0:
                self.estimate_fisher()
            if op == "A":
                self.reporter.phase("actor")
                self.apply_actor(*self.actor_delta())
            elif op == "C":
                self.reporter.phase("critic")
                self.report_critic(self.critic_step())
            elif op == "AC":  # alternating: the critic step sees the updated actor
                self.reporter.phase("actor")
                self.apply_actor(*self.actor_delta(), counts=0)
                self.reporter.phase("critic")
                self.report_critic(self.critic_step())
            else:  # simultaneous: both from the same (θ, φ), the actor's step applied after the critic's
                self.reporter.phase("actor")
                delta, actor_metrics = self.actor_delta()
                self.reporter.phase("critic")
                critic_metrics = self.critic_step()
                self.reporter.phase("actor")
                self.apply_actor(delta, actor_metrics, counts=0)
                self.reporter.phase("critic")
                self.report_critic(critic_metrics)

    def finish(self) -> MethodOutput:
        agent, cfg = self.agent, self.cfg
        if cfg.sync_targets:
            with torch.no_grad():
                if self.actor_updates:
                    agent.ema_actor.load_state_dict(agent.actor.state_dict())
                if self.critic_updates:
                    agent.critic_target.load_state_dict(agent.critic.state_dict())
        summary: dict[str, Any] | None = None
        if self.summaries:
            summary = dict(self.summaries[0])
            if len(self.summaries) > 1:
                summary["refreshes"] = self.summaries[1:]
        extra = {
            "actor_updates": self.actor_updates,
            "critic_updates": self.critic_updates,
            "final_eta": self.eta,
            "final_suppression_weight": self.omega,
            "tau": self.tau_start,
            "tau_final": self.tau,
            "value_scale": self.value_scale,
            "epsilon_prime": self.eps_abs,
            "retain_probe_error": self.probe_error,
            "stabilisers": {
                "alternating": cfg.alternating,
                "update_clip": cfg.effective_update_clip,
                "retain_reg": cfg.effective_retain_reg,
                "monitoring": cfg.monitoring,
            },
        }
        return MethodOutput(agent=agent, fisher_summary=summary, adjustments=list(self.adjustments), extra=extra)


@register_method("rff", RFFConfig, uses_forget_data=True)
def rff(
    agent: DiffusionQL, split: ForgetRetainSplit, config: RFFConfig, *, seed: int, reporter: ProgressReporter
) -> MethodOutput:
    """``agent`` (a private clone) after ``config.steps`` RFF gradient steps forgetting ``split.forget``."""
    if split.retain.num_transitions == 0:
        raise ValueError(
            f"RFF needs retained data (F^r, the TD regression and τ are computed on D_r), but the request "
            f"covers all {split.forget.num_trajectories} trajectories of the dataset: nothing would remain"
        )
    run = _Run(agent, split, config, seed, reporter)
    reporter.phase("setup")
    run.setup()
    if config.actor:
        run.estimate_fisher()
    run.run()
    reporter.phase("finalise")
    return run.finish()
