"""Diffusion-QL (Wang, Hunt & Zhou 2022): a diffusion policy trained by behaviour cloning plus Q guidance.

Equations (one gradient step on a batch (s, a, r, s′, d) of size B; code follows ``ql_diffusion.train``):

    critic   y   = r + (1 − d)·γ·min_k Q̂_k(s′, a′),   a′ ~ π_EMA(·|s′)  (no grad)
             L_Q = MSE(Q₁(s, a), y) + MSE(Q₂(s, a), y)
    actor    L_bc = E_{t, ε} ‖ε − ε_θ(√ᾱ_t a + √(1−ᾱ_t) ε, t, s)‖²
             â    = π_θ(s)  (full reverse chain, differentiable)
             L_q  = −mean Q_j(s, â) / mean |Q_k(s, â)|.detach(),  (j, k) = (1, 2) or (2, 1) with prob. ½
             L_π  = L_bc + η·L_q              (the paper's α = η / E|Q|)
    targets  φ̂ ← (1−τ)φ̂ + τφ every step;  θ_EMA ← 0.995·θ_EMA + 0.005·θ every 5 steps from step 1000
    acting   50 candidates a⁽ᵐ⁾ ~ π_θ(·|s); pick m ~ softmax(min_k Q̂_k(s, a⁽ᵐ⁾))

Paper / reference symbol ↔ code name:

    ============================  ================================================
    ε_θ                           ``DiffusionQL.actor`` (:class:`NoiseMLP`)
    π_EMA                         ``DiffusionQL.ema_actor``
    Q_φ = (Q₁, Q₂), Q̂             ``DiffusionQL.critic``, ``DiffusionQL.critic_target``
    N, β schedule                 ``n_diffusion_steps``, ``beta_schedule``
    η (α = η / E|Q|)              ``DiffusionQLConfig.eta``
    γ, τ                          ``gamma``, ``tau``
    gn                            ``grad_norm``
    max_q_backup                  ``max_q_backup`` / ``max_q_backup_samples``
    ============================  ================================================

Departures from / gap-fills of the reference, all deliberate:

1. The twin heads are one batched network and Mish is a fused kernel (:mod:`rff_core.nn`); the first
   layers are split into blocks so state features are computed once per chain. Same function, fewer
   kernels (see ``benchmarks/train_throughput.py``).
2. Every random draw (t, ε, z, the head choice, candidate selection) comes from explicit generators that
   are checkpointed, so a resumed run is bit-identical to an uninterrupted one. The reference uses the
   global numpy / torch RNGs.
3. Observations may be standardised with an :class:`ObservationNormalizer` fitted on the training data
   (``normalize_observations``, default on): our SAC-collected data are not D4RL's, and velocity entries
   reach |x| ≈ 20. The normaliser is saved with the policy and applied inside :meth:`act`.
4. The EMA quirk is kept by default (before ``ema_start_step`` the EMA actor is never synced, so TD
   targets come from the initial weights); ``ema_sync_before_start=True`` copies θ instead.
5. ``lr_decay`` is a true cosine decay over ``lr_decay_steps`` when enabled (the reference's scheduler
   steps only every 50 epochs and so barely decays; off by default there and here).
6. Critic weight gradients are not computed during the actor step (``backward(inputs=actor params)``):
   the reference computes and then discards them.
7. :meth:`DiffusionQL.update` computes the step's gradients with a hand-written backward pass over
   preallocated buffers (:mod:`rff_core.agents.fused_step`; the plain autograd formulation of
   :meth:`critic_loss` / :meth:`actor_loss` remains, ``fused_update=False``). Same mathematics and the same
   random draws in the same order; the two differ by float32 rounding only (tested).
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import torch

from rff_core.agents.fused_step import FusedStep
from rff_core.critic import TwinQ, polyak_update
from rff_core.data.normalizer import ObservationNormalizer
from rff_core.data.sampler import TransitionBatch
from rff_core.device import resolve_device
from rff_core.diffusion import DiffusionSchedule, NoiseMLP, denoising_loss, sample_differentiable, sample_no_grad

__all__ = ["DiffusionQL", "DiffusionQLConfig", "UpdateMetrics", "grad_norm_for"]

# Diffusion-QL's per-task gradient-norm clip (anchors §1.7); multi-task suites follow Meta-DT (gn = 5).
_GRAD_NORM_PRESETS: dict[tuple[str, str], float] = {
    ("halfcheetah", "medium"): 9.0,
    ("hopper", "medium"): 9.0,
    ("walker2d", "medium"): 1.0,
    ("halfcheetah", "medium-replay"): 2.0,
    ("hopper", "medium-replay"): 4.0,
    ("walker2d", "medium-replay"): 4.0,
    ("halfcheetah", "medium-expert"): 7.0,
    ("hopper", "medium-expert"): 5.0,
    ("walker2d", "medium-expert"): 5.0,
}
_DEFAULT_GRAD_NORM = 5.0


def grad_norm_for(suite: str, kind: str) -> float:
    """The reference's gradient-norm clip for a (suite, dataset kind); 5.0 elsewhere (Meta-DT's value)."""
    return _GRAD_NORM_PRESETS.get((suite, kind), _DEFAULT_GRAD_NORM)


@dataclass(frozen=True)
class DiffusionQLConfig:
    """Resolved Diffusion-QL hyperparameters; saved as JSON beside every checkpoint."""

    state_dim: int
    """|S|: observation dimension as logged in the dataset."""
    action_dim: int
    """|A|: action dimension."""
    max_action: float = 1.0
    """Actions are clamped to ±max_action after every reverse step's x₀-prediction and at the end."""
    n_diffusion_steps: int = 5
    """N, the length of the denoising chain (Diffusion-QL reports N = 5)."""
    beta_schedule: str = "vp"
    """β schedule: ``vp`` (reference default), ``linear`` or ``cosine``."""
    hidden_dim: int = 256
    """Width of the noise MLP and of each Q head."""
    actor_lr: float = 3e-4
    """Adam learning rate of ε_θ (the reference's task lr)."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critic (hard-coded 3e-4 in the reference)."""
    eta: float = 1.0
    """η in L_π = L_bc + η·L_q; the paper's α = η / E|Q|."""
    gamma: float = 0.99
    """Discount γ of the TD target."""
    tau: float = 0.005
    """Polyak rate of the target critic."""
    grad_norm: float = 7.0
    """gn: max L2 norm for actor and critic gradients (≤ 0 disables); see :func:`grad_norm_for`."""
    max_q_backup: bool = False
    """Use max over ``max_q_backup_samples`` EMA actions per s′ in the TD target (AntMaze setting)."""
    max_q_backup_samples: int = 10
    """Number of s′ action samples for ``max_q_backup``."""
    ema_decay: float = 0.995
    """EMA actor decay: θ_EMA ← decay·θ_EMA + (1 − decay)·θ."""
    ema_start_step: int = 1000
    """First step at which the EMA is updated."""
    ema_every: int = 5
    """EMA update period in steps."""
    ema_sync_before_start: bool = False
    """If true, copy θ into the EMA before ``ema_start_step`` (the reference does not: departure 4)."""
    lr_decay: bool = False
    """Cosine-anneal both learning rates to 0 over ``lr_decay_steps``."""
    lr_decay_steps: int = 1_000_000
    """Horizon of the cosine decay."""
    batch_size: int = 256
    """Transitions per gradient step."""
    eval_candidates: int = 50
    """Number of candidate actions sampled per state at acting time."""
    normalize_observations: bool = True
    """Standardise observations with statistics of the training data (departure 3)."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> DiffusionQLConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown DiffusionQLConfig fields: {', '.join(unknown)}")
        return cls(**values)


@dataclass(frozen=True)
class UpdateMetrics:
    """Loss breakdown of one gradient step (all Python floats, so it can be logged as JSON)."""

    step: int
    critic_loss: float
    actor_loss: float
    bc_loss: float
    q_loss: float
    q_mean: float
    target_q_mean: float
    critic_grad_norm: float
    actor_grad_norm: float

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


class DiffusionQL:
    """Actor, EMA actor, twin critic and target, their optimisers and the RNG streams of one agent."""

    def __init__(
        self,
        config: DiffusionQLConfig,
        *,
        seed: int = 0,
        device: str | torch.device | None = "auto",
        normalizer: ObservationNormalizer | None = None,
        fused_update: bool = True,
    ) -> None:
        self.config = config
        self.fused_update = fused_update
        """:meth:`update` through :class:`FusedStep` (default) or through autograd on the plain losses."""
        self._fused: FusedStep | None = None
        self.device = resolve_device(device)
        self.seed = seed
        self.normalizer = normalizer
        self.schedule = DiffusionSchedule.create(
            config.beta_schedule, config.n_diffusion_steps, device=self.device  # type: ignore[arg-type]
        )
        # Weights are drawn from a private stream so construction neither depends on nor disturbs global state.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.actor = NoiseMLP(
                config.state_dim, config.action_dim, config.n_diffusion_steps, config.hidden_dim
            ).to(self.device)
            self.critic = TwinQ(config.state_dim, config.action_dim, config.hidden_dim).to(self.device)
        self.ema_actor = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = self.critic.copy()
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr, fused=True)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr, fused=True)
        self.actor_scheduler: torch.optim.lr_scheduler.LRScheduler | None = None
        self.critic_scheduler: torch.optim.lr_scheduler.LRScheduler | None = None
        if config.lr_decay:
            self.actor_scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(
                self.actor_optimizer, T_max=config.lr_decay_steps, eta_min=0.0
            )
            self.critic_scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(
                self.critic_optimizer, T_max=config.lr_decay_steps, eta_min=0.0
            )
        self.train_generator = torch.Generator(device=self.device).manual_seed(seed + 1)
        self.act_generator = torch.Generator(device=self.device).manual_seed(seed + 2)
        self.step = 0

    # ------------------------------------------------------------------ observations
    def normalize(self, observations: torch.Tensor) -> torch.Tensor:
        if self.normalizer is None:
            return observations
        return self.normalizer.normalize(observations)

    # ------------------------------------------------------------------ training
    def critic_loss(self, batch: TransitionBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(L_Q, Q(s, a) as ``[2, B, 1]``, TD target ``[B, 1]``) on an already-normalised batch."""
        q = self.critic(batch.observations, batch.actions)
        target = self.td_target(batch)
        loss = (q - target.unsqueeze(0)).pow(2).mean(dim=(1, 2)).sum()
        return loss, q, target

    @torch.no_grad()
    def td_target(self, batch: TransitionBatch) -> torch.Tensor:
        """y = r + (1 − d)·γ·min_k Q̂_k(s′, a′) with a′ from the EMA actor (its noise drawn from the training
        generator): ``[B, 1]``."""
        cfg = self.config
        next_obs = batch.next_observations
        if cfg.max_q_backup:
            repeats = cfg.max_q_backup_samples
            next_rep = next_obs.repeat_interleave(repeats, dim=0)
            next_act = sample_no_grad(self.ema_actor, self.schedule, next_rep, cfg.max_action, self.train_generator)
            target_q = self.critic_target(next_rep, next_act).view(2, -1, repeats).max(dim=2).values
            target_q = target_q.min(dim=0).values.unsqueeze(-1)
        else:
            next_act = sample_no_grad(self.ema_actor, self.schedule, next_obs, cfg.max_action, self.train_generator)
            target_q = self.critic_target(next_obs, next_act).min(dim=0).values
        return batch.rewards + batch.not_dones * cfg.gamma * target_q

    def actor_loss(self, batch: TransitionBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(L_π, L_bc, L_q) with the random head choice drawn from the training generator."""
        cfg = self.config
        states = batch.observations
        bc = denoising_loss(self.actor, self.schedule, batch.actions, states, self.train_generator)
        new_actions = sample_differentiable(self.actor, self.schedule, states, cfg.max_action, self.train_generator)
        q_new = self.critic(states, new_actions)
        swap = torch.rand((), generator=self.train_generator, device=self.device) > 0.5
        lead, other = (q_new[0], q_new[1]) if bool(swap) else (q_new[1], q_new[0])
        q_loss = -lead.mean() / other.abs().mean().detach()
        return bc + cfg.eta * q_loss, bc, q_loss

    def _clip(self, params: list[torch.nn.Parameter]) -> float:
        limit = self.config.grad_norm if self.config.grad_norm > 0 else math.inf
        return float(torch.nn.utils.clip_grad_norm_(params, limit, foreach=True))

    def _clip_and_step(self, optimizer: torch.optim.Optimizer, params: list[torch.nn.Parameter]) -> float:
        """Clip the gradients already in ``params``' ``.grad`` and take the optimiser's step; the pre-clip norm."""
        norm = self._clip(params)
        optimizer.step()
        return norm

    def optimize_critic(self, loss: torch.Tensor) -> float:
        """Backpropagate ``loss`` into the critic, clip to ``grad_norm``, take an Adam step; the pre-clip norm."""
        self.critic_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        norm = self._clip(list(self.critic.parameters()))
        self.critic_optimizer.step()
        return norm

    def optimize_actor(self, loss: torch.Tensor) -> float:
        """As :meth:`optimize_critic` for ε_θ; critic weight gradients are never computed (departure 6)."""
        params = list(self.actor.parameters())
        self.actor_optimizer.zero_grad(set_to_none=True)
        loss.backward(inputs=params)
        norm = self._clip(params)
        self.actor_optimizer.step()
        return norm

    def advance_targets(self, *, polyak_critic: bool = True, ema: bool = True) -> None:
        """End of a step: EMA actor (with the reference's schedule), Polyak target critic, LR schedules, step.

        ``polyak_critic=False`` / ``ema=False`` leave the target critic / EMA actor as they are (for callers
        that did not train that network in this step).
        """
        cfg = self.config
        if ema and self.step % cfg.ema_every == 0:
            if self.step >= cfg.ema_start_step:
                polyak_update(self.ema_actor, self.actor, 1.0 - cfg.ema_decay)
            elif cfg.ema_sync_before_start:
                self.ema_actor.load_state_dict(self.actor.state_dict())
        if polyak_critic:
            polyak_update(self.critic_target, self.critic, cfg.tau)
        if self.actor_scheduler is not None and self.critic_scheduler is not None:
            self.actor_scheduler.step()
            self.critic_scheduler.step()
        self.step += 1

    def update(self, batch: TransitionBatch) -> UpdateMetrics:
        """One critic step, one actor step, EMA and target updates — in the reference's order."""
        batch = self._normalized(batch)
        if self.fused_update:
            if self._fused is None or self._fused.agent is not self:  # a shallow copy brought another's
                self._fused = FusedStep(self)
            with torch.no_grad():
                critic_loss, q, target = self._fused.critic_part(batch)
            critic_norm = self._clip_and_step(self.critic_optimizer, list(self.critic.parameters()))
            with torch.no_grad():
                actor_loss, bc, q_loss = self._fused.actor_part(batch)
            actor_norm = self._clip_and_step(self.actor_optimizer, list(self.actor.parameters()))
        else:
            critic_loss, q, target = self.critic_loss(batch)
            critic_norm = self.optimize_critic(critic_loss)
            actor_loss, bc, q_loss = self.actor_loss(batch)
            actor_norm = self.optimize_actor(actor_loss)
        step = self.step
        self.advance_targets()

        return UpdateMetrics(
            step=step,
            critic_loss=critic_loss.item(),
            actor_loss=actor_loss.item(),
            bc_loss=bc.item(),
            q_loss=q_loss.item(),
            q_mean=q.mean().item(),
            target_q_mean=target.mean().item(),
            critic_grad_norm=critic_norm,
            actor_grad_norm=actor_norm,
        )

    def _normalized(self, batch: TransitionBatch) -> TransitionBatch:
        if self.normalizer is None:
            return batch
        return TransitionBatch(
            observations=self.normalize(batch.observations),
            actions=batch.actions,
            rewards=batch.rewards,
            next_observations=self.normalize(batch.next_observations),
            not_dones=batch.not_dones,
        )

    # ------------------------------------------------------------------ acting
    @torch.no_grad()
    def act(self, observations: np.ndarray | torch.Tensor, generator: torch.Generator | None = None) -> np.ndarray:
        """Action(s) for raw observation(s) ``[obs_dim]`` or ``[B, obs_dim]`` by 50-candidate Q-softmax."""
        cfg = self.config
        obs = torch.as_tensor(np.array(observations, dtype=np.float32, copy=True), device=self.device)
        single = obs.dim() == 1
        states = self.normalize(obs.reshape(-1, cfg.state_dim))
        batch = states.shape[0]
        gen = self.act_generator if generator is None else generator
        m = cfg.eval_candidates
        repeated = states.repeat_interleave(m, dim=0)
        candidates = sample_no_grad(self.actor, self.schedule, repeated, cfg.max_action, gen)
        sf = self.critic_target.state_features(states)
        q = self.critic_target.forward_from_state_features(sf, candidates, repeats=m).min(dim=0).values
        probs = torch.softmax(q.view(batch, m), dim=1)
        idx = torch.multinomial(probs, 1, generator=gen).squeeze(1)
        chosen = candidates.view(batch, m, -1)[torch.arange(batch, device=self.device), idx]
        out = chosen.cpu().numpy()
        return out[0] if single else out

    @torch.no_grad()
    def sample_actions(self, observations: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """One raw draw from π_θ per (raw) observation, without candidate selection."""
        gen = self.act_generator if generator is None else generator
        return sample_no_grad(
            self.actor, self.schedule, self.normalize(observations), self.config.max_action, gen
        )

    # ------------------------------------------------------------------ state
    def modules(self) -> dict[str, torch.nn.Module]:
        return {
            "actor": self.actor,
            "ema_actor": self.ema_actor,
            "critic": self.critic,
            "critic_target": self.critic_target,
        }

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor_optimizer": self.actor_optimizer, "critic_optimizer": self.critic_optimizer}

    def schedulers(self) -> dict[str, torch.optim.lr_scheduler.LRScheduler]:
        out: dict[str, torch.optim.lr_scheduler.LRScheduler] = {}
        if self.actor_scheduler is not None and self.critic_scheduler is not None:
            out["actor_scheduler"] = self.actor_scheduler
            out["critic_scheduler"] = self.critic_scheduler
        return out

    def generators(self) -> dict[str, torch.Generator]:
        return {"train_generator": self.train_generator, "act_generator": self.act_generator}
