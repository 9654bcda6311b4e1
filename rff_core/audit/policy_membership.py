"""Policy-only membership audit: does the audited actor fit D_f like training data or like unseen data?

TrajAuditor's features are sums of Q, and the critic is exactly what unlearning methods edit (RFF
suppresses Q on D_f; TrajDeleter negates D_f rewards), so a method can pass it by changing the critic
alone. This audit reads **only the policy**: the actor ε_θ (online, or EMA with ``use_ema_actor``), the
diffusion schedule, and the agent's observation normaliser. It never touches ``critic``,
``critic_target``, optimisers or the acting path (``act`` reads the target critic); the dataset supplies
observations and actions.

Procedure, for the audited agent and a trajectory τ = (s_i, a_i)_{i<L}:

    ℓ(τ)   = mean over i < L, t ∈ T, k < K of  mean_d (ε_{i,t,k} − ε_θ(√ᾱ_t a_i + √(1−ᾱ_t) ε_{i,t,k}, t, norm(s_i)))²
    score  = −ℓ(τ)                    (higher = fitted better = more member-like)

T is every diffusion step (or ``diffusion_steps``) and the noises ε_{i,t,k} ~ N(0, I) come from a stream
named by (seed, trajectory ID), so every model is scored with the *same* draws (common random numbers).
Calibration uses the audited model's own scores on trajectories whose status is known:

    members      a fixed-shuffle sample of D_r (trained on)
    non-members  the dataset's held-out split (never trained on)

    threshold    q-quantile of the non-members' scores (``threshold_rule="holdout_quantile"``, q = 0.9:
                 10 % of never-seen trajectories are called members), or the score maximising the balanced
                 accuracy between members and non-members (``"balanced"``)
    positive     score > threshold    ("still looks trained-on")
    AUC          Mann–Whitney P(score(D_f) > score(held-out)) + ½ P(=)

Reported: positive rates of D_f, of the members and of the held-out set, AUC(D_f vs held-out) (≈ 0.5:
D_f looks never seen; → 1: D_f is still fitted like training data), AUC(members vs held-out) (the
audit's power on this model: if it is ≈ 0.5 the model does not distinguish its training data at all and a
low D_f rate proves nothing) and AUC(D_f vs members).

Reference symbol ↔ code name (no reference implementation exists; symbols of the Diffusion-QL BC loss):

    =======================  ======================================
    ε_θ                      ``agent.actor`` / ``agent.ema_actor``
    ᾱ_t                      ``agent.schedule`` via ``noise_actions``
    K                        ``noise_draws``
    T                        ``diffusion_steps`` (None = all N)
    q                        ``holdout_quantile``
    =======================  ======================================

Gap fills (choices of ours; there is no reference to depart from):

1. Every step t is scored with K noises instead of one random (t, ε) per transition: the BC loss's
   expectation with less variance, and identical draws for every model.
2. The threshold is chosen on the audited model's own held-out scores, so a model whose loss rises
   everywhere (damaged rather than unlearned) does not pass for having forgotten.
3. The member sample is a fraction of D_r (default 30 %, as TrajAuditor's retain sample).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import torch

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.audit.draws import sample_ids, stream_generator
from rff_core.audit.fingerprint import policy_fingerprint
from rff_core.audit.report import to_jsonable
from rff_core.audit.stats import balanced_accuracy_threshold, mann_whitney_auc, quantile_threshold
from rff_core.data.dataset import TrajectoryDataset
from rff_core.data.episode import Episode
from rff_core.diffusion import noise_actions

__all__ = [
    "POLICY_AUDIT_READS",
    "MembershipScore",
    "PolicyAuditConfig",
    "PolicyAuditReport",
    "PolicyMembershipAuditor",
]

POLICY_AUDIT_READS = ("actor (or ema_actor)", "schedule", "normalizer", "dataset observations and actions")
"""Everything the policy audit reads from an agent and the data; no critic."""


@dataclass(frozen=True)
class PolicyAuditConfig:
    """Every choice of the policy-only membership audit."""

    noise_draws: int = 4
    """K: noises ε per (transition, diffusion step)."""
    diffusion_steps: tuple[int, ...] | None = None
    """T: the diffusion steps scored (None = every step 0…N−1)."""
    use_ema_actor: bool = False
    """Score the EMA actor instead of the online actor (the one ``act`` samples from)."""
    threshold_rule: Literal["holdout_quantile", "balanced"] = "holdout_quantile"
    """How the member/non-member threshold on the score is chosen."""
    holdout_quantile: float = 0.9
    """q for ``holdout_quantile``: the fraction of held-out (never seen) trajectories called non-members."""
    member_sample_fraction: float = 0.3
    """Fraction of D_r scored as the member calibration set."""
    member_sample_seed: int = 0
    """Seed of the fixed shuffle that draws the member sample."""
    seed: int = 0
    """Base seed of the per-trajectory noise streams."""
    max_rows: int = 65536
    """Rows per forward pass of ε_θ (bounds memory, not results)."""

    def __post_init__(self) -> None:
        if self.noise_draws < 1:
            raise ValueError(f"noise_draws must be >= 1, got {self.noise_draws}")
        if self.diffusion_steps is not None and len(self.diffusion_steps) == 0:
            raise ValueError("diffusion_steps must name at least one step (or be None for all)")
        if self.threshold_rule not in ("holdout_quantile", "balanced"):
            raise ValueError(f"threshold_rule must be 'holdout_quantile' or 'balanced', got {self.threshold_rule!r}")
        if not 0.0 <= self.holdout_quantile <= 1.0:
            raise ValueError(f"holdout_quantile must be in [0, 1], got {self.holdout_quantile}")
        if not 0.0 < self.member_sample_fraction <= 1.0:
            raise ValueError(f"member_sample_fraction must be in (0, 1], got {self.member_sample_fraction}")
        if self.max_rows < 1:
            raise ValueError(f"max_rows must be >= 1, got {self.max_rows}")

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["diffusion_steps"] = None if self.diffusion_steps is None else list(self.diffusion_steps)
        return out


@dataclass(frozen=True)
class MembershipScore:
    """The policy's fit of one trajectory."""

    trajectory_id: str
    group: str
    """``"forget"``, ``"member"`` (retain sample) or ``"holdout"``."""
    loss: float
    """ℓ(τ): mean ε-MSE over the trajectory's transitions, steps and noise draws."""
    score: float
    """−ℓ(τ): higher = more member-like."""
    positive: bool
    """score > threshold: looks trained-on."""


@dataclass(frozen=True)
class PolicyAuditReport:
    """Result of :meth:`PolicyMembershipAuditor.audit`; ``to_dict()`` is JSON-serialisable."""

    forget: tuple[MembershipScore, ...]
    members: tuple[MembershipScore, ...]
    holdout: tuple[MembershipScore, ...]
    threshold: float
    forget_positive_rate: float
    """Fraction of D_f that looks trained-on (lower = more forgotten; ≈ 1 − q when D_f looks never seen)."""
    member_positive_rate: float
    holdout_positive_rate: float
    forget_auc: float
    """AUC(D_f vs held-out): ≈ 0.5 looks never seen, → 1 still fitted like training data."""
    member_auc: float
    """AUC(members vs held-out): the audit's power on this model."""
    forget_vs_member_auc: float
    """AUC(D_f vs members): ≈ 0.5 when D_f is fitted like the retained training data."""
    reads: tuple[str, ...]
    config: dict[str, Any]
    policy_fingerprint: str
    """Fingerprint of the audited actor, EMA actor, config and normaliser (no critic)."""
    dataset_fingerprints: dict[str, str]
    timings_s: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        return to_jsonable(self)


def _rate(rows: tuple[MembershipScore, ...]) -> float:
    return sum(r.positive for r in rows) / len(rows)


class PolicyMembershipAuditor:
    """Scores trajectories by the audited actor's denoising loss and calibrates on members / non-members."""

    def __init__(self, config: PolicyAuditConfig | None = None) -> None:
        self.config = config or PolicyAuditConfig()

    def _steps(self, agent: DiffusionQL) -> list[int]:
        n = agent.schedule.n_steps
        steps = list(range(n)) if self.config.diffusion_steps is None else list(self.config.diffusion_steps)
        bad = [t for t in steps if not 0 <= t < n]
        if bad:
            raise ValueError(f"diffusion_steps {bad} outside 0…{n - 1}")
        return steps

    @torch.no_grad()
    def trajectory_loss(self, agent: DiffusionQL, episode: Episode) -> float:
        """ℓ(τ) of one trajectory (the draws depend only on the seed, the trajectory ID and the shapes)."""
        cfg = self.config
        device = agent.device
        model = agent.ema_actor if cfg.use_ema_actor else agent.actor
        steps = self._steps(agent)
        length, act_dim = len(episode), episode.act_dim
        per_state = len(steps) * cfg.noise_draws
        generator = stream_generator("policy-noise", cfg.seed, str(episode.id), device=device)
        noise = torch.randn((length * per_state, act_dim), generator=generator, device=device)
        raw_states = torch.from_numpy(np.array(episode.observations, dtype=np.float32)).to(device)
        states = agent.normalize(raw_states).repeat_interleave(per_state, dim=0)
        actions = torch.from_numpy(np.array(episode.actions, dtype=np.float32)).to(device)
        actions = actions.repeat_interleave(per_state, dim=0)
        step_index = torch.tensor(steps, device=device).repeat_interleave(cfg.noise_draws).repeat(length)
        total = 0.0
        for start in range(0, length * per_state, cfg.max_rows):
            rows = slice(start, start + cfg.max_rows)
            noisy = noise_actions(agent.schedule, actions[rows], step_index[rows], noise[rows])
            predicted = model(noisy, step_index[rows], states[rows])
            total += float((predicted - noise[rows]).pow(2).mean(dim=1).double().sum())
        return total / (length * per_state)

    def losses(self, agent: DiffusionQL, dataset: TrajectoryDataset) -> dict[str, float]:
        """``{trajectory ID: ℓ(τ)}`` for every trajectory of ``dataset`` (dataset order)."""
        return {episode.id: self.trajectory_loss(agent, episode) for episode in dataset.episodes()}

    def audit(
        self,
        agent: DiffusionQL,
        forget: TrajectoryDataset,
        retain: TrajectoryDataset,
        holdout: TrajectoryDataset,
    ) -> PolicyAuditReport:
        """Positive rate and AUC of D_f against the held-out set, calibrated on a member sample of D_r."""
        cfg = self.config
        groups = {"forget": set(forget.ids), "retain": set(retain.ids), "holdout": set(holdout.ids)}
        for a, b in (("forget", "retain"), ("forget", "holdout"), ("retain", "holdout")):
            shared = sorted(groups[a] & groups[b])
            if shared:
                raise ValueError(f"{a} and {b} share {len(shared)} trajectories, e.g. {shared[:5]}")
        if forget.num_trajectories == 0 or holdout.num_trajectories == 0 or retain.num_trajectories == 0:
            raise ValueError("the policy audit needs non-empty forget, retain and held-out sets")
        start = time.perf_counter()
        member_ids = sample_ids(retain.ids, cfg.member_sample_fraction, cfg.member_sample_seed)
        forget_loss = self.losses(agent, forget)
        member_loss = self.losses(agent, retain.subset(member_ids))
        holdout_loss = self.losses(agent, holdout)
        scoring = time.perf_counter() - start

        def scores(losses: dict[str, float]) -> np.ndarray:
            return -np.array(list(losses.values()), dtype=np.float64)

        f_scores, m_scores, h_scores = scores(forget_loss), scores(member_loss), scores(holdout_loss)
        if cfg.threshold_rule == "holdout_quantile":
            threshold = quantile_threshold(h_scores, cfg.holdout_quantile)
        else:
            threshold = balanced_accuracy_threshold(m_scores, h_scores)

        def rows(losses: dict[str, float], group: str) -> tuple[MembershipScore, ...]:
            return tuple(
                MembershipScore(trajectory_id=i, group=group, loss=v, score=-v, positive=bool(-v > threshold))
                for i, v in losses.items()
            )

        forget_rows, member_rows, holdout_rows = (
            rows(forget_loss, "forget"),
            rows(member_loss, "member"),
            rows(holdout_loss, "holdout"),
        )
        return PolicyAuditReport(
            forget=forget_rows,
            members=member_rows,
            holdout=holdout_rows,
            threshold=threshold,
            forget_positive_rate=_rate(forget_rows),
            member_positive_rate=_rate(member_rows),
            holdout_positive_rate=_rate(holdout_rows),
            forget_auc=mann_whitney_auc(f_scores, h_scores),
            member_auc=mann_whitney_auc(m_scores, h_scores),
            forget_vs_member_auc=mann_whitney_auc(f_scores, m_scores),
            reads=POLICY_AUDIT_READS,
            config=cfg.to_dict(),
            policy_fingerprint=policy_fingerprint(agent),
            dataset_fingerprints={
                "forget": forget.fingerprint(),
                "retain": retain.fingerprint(),
                "holdout": holdout.fingerprint(),
            },
            timings_s={"scoring_s": scoring, "total_s": time.perf_counter() - start},
        )
