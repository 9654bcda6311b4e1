"""Calibrated per-trajectory membership audit: a likelihood ratio against reference agents trained from scratch.

LiRA (Carlini et al. 2022, "Membership inference attacks from first principles") and its unlearning form U-LiRA
(Hayes et al. 2025, "Inexact unlearning needs more careful evaluations") score one example by how much more
likely the audited model's output is under models that trained on it (IN) than under models that did not (OUT).
A population-level comparison (D_f against held-out data, no references) mistakes "this trajectory is easy /
typical" for "this trajectory was trained on"; the per-trajectory calibration removes that.

**References** (:class:`ReferenceSet`, built once per model version; nothing in it depends on a deletion
request). The population P = every trajectory of the dataset version (training part D_train and held-out part
H). Each trajectory τ is assigned IN for exactly ⌊K/2⌋ of the K references, chosen by a permutation seeded from
(seed, τ's ID) — order-independent and the same on every dataset version holding τ. Reference k is a fresh
agent (the audited model's architecture and hyperparameters, its own normaliser fitted on its data, seed
``seed + k``) trained **from scratch** for ``steps`` Diffusion-QL updates on {τ : IN_k(τ)}. Its raw scores of
every trajectory in P are computed at build time and stored, so an audit runs only the audited model.

**Raw scores** of a model θ on τ = (s_i, a_i, ...)_{i<L} (the same function, the same draws, for the audited
model and every reference — one pairing for every group: each model's own actor and its own critic):

    actor    x_act(θ, τ)  = −(1 / (L·|T|·D)) Σ_{i<L, t∈T, d<D} mean_dim (ε − ε_θ(√ᾱ_t a_i + √(1−ᾱ_t) ε, t, s_i))²,
                            ε = ε_{τ,i,t,d} ~ N(0, I)
                            T = low-noise steps (default {0, 1}); ε fixed per trajectory: drawn from a stream
                            seeded by (seed, τ's ID) (``PolicyMembershipAuditor.trajectory_loss``)
    critic   x_val(θ, τ)  = mean of the windowed discounted sums (``value_features``) of
                            v_i = ½(Q₁ + Q₂)_θ(s_i, â_i),  â_i ~ π_θ(·|s_i) from a stream seeded by (seed, τ's ID)

**Standardisation** (``MembershipAuditConfig.standardize``, default on): over the held-out set H (fixed per model
version, so a trajectory's score does not depend on which other sets an audit scores), each model's scores are
put on one footing — the audited model's z(τ) = (x(τ) − mean_H x) / sd_H x and each reference's
z_k(τ) = (x_k(τ) − mean_H x_k) / sd_H x_k — and the fits and Λ below use z and z_k in place of x and x_k.

**Likelihood ratio** of the audited model's score x on τ, per score kind c ∈ {act, val}, from the K reference
scores x_k(τ) split by IN_k(τ):

    μ_in(τ), μ_out(τ)        means of the IN / OUT reference scores
    σ_in(τ), σ_out(τ)        their SDs when a side has ≥ ``variance_min_count`` scores, else the global σ:
                             pooled within-trajectory SD over every trajectory in P and both sides,
                             σ² = Σ_τ Σ_side Σ_k (x_k − μ_side(τ))² / Σ_τ Σ_side (n_side − 1)
    Λ_c(τ)                   = log N(x; μ_in, σ_in²) − log N(x; μ_out, σ_out²)
    Λ(τ)                     = Λ_act(τ) + Λ_val(τ)                  ("lira", the calibrated score)

**Audit** (:class:`MembershipAuditor`): per named set S (e.g. D_f, a D_r sample) against the held-out set H
(non-members), for the calibrated scores (Λ, Λ_act, Λ_val) and the population baseline (x_act, no
references): AUC(S vs H), TPR at 1 % and 5 % FPR, bootstrap 95 % intervals over trajectories (seeded), and
DeLong's SE of the AUC (which the verdict's equivalence test uses, ``verdict.py``).

Literature symbol ↔ code name:

    =============================  =======================================================
    N shadow models (K)            ``ReferenceConfig.count``
    shadow training budget         ``ReferenceConfig.steps``
    IN / OUT models of (x, y)      ``ReferenceSet.membership[τ][k]``
    φ(f(x)) confidence / loss      ``raw_scores`` (``actor``, ``critic``)
    μ_in, μ_out, σ_in, σ_out       ``ReferenceSet.gaussians``
    "global variance" variant      ``ReferenceConfig.variance_min_count`` (fallback), ``global_sd``
    per-model standardisation      ``MembershipAuditConfig.standardize``, ``Standardizer``, ``actor_std``
    Λ (likelihood ratio test)      ``TrajectoryScore.lira`` (``lira_actor``, ``lira_critic``)
    TPR @ low FPR                  ``SetMetrics.tpr`` / ``tpr_ci``
    =============================  =======================================================

Departures and gap fills (numbered):

1. References are trained from scratch at a reduced budget (``steps``), not at the audited model's full budget:
   affordable once per model version. Their IN/OUT gap is smaller than the audited model's, so Λ is a
   monotone recalibration rather than an exact likelihood ratio. The verdict's false-"forgotten" rate does not
   depend on this (D_f and H go through the same transform, and never-seen D_f is exchangeable with H); only
   the audit's power does, and the power is measured on every model before unlearning.
2. The population includes the held-out set H: the references must also be IN for held-out trajectories, or
   the non-members' Λ could not be computed. The references are calibrators, not the audited model, so seeing
   H does not break the audit's premise (the audited model never saw H).
3. Balanced design: every trajectory is IN for exactly ⌊K/2⌋ references (Carlini et al. draw IN with
   probability ½ independently), so no trajectory lacks an IN or an OUT side.
4. The global σ pools both sides (one σ for IN and OUT) so that with few references Λ is linear in x:
   a score beyond every reference's (the audited model trained longer) cannot flip Λ's sign through a
   narrower IN fit.
5. Two score kinds are combined by summing their log ratios (independence assumed; both are reported).
6. The actor reuses the policy audit's loss (``trajectory_loss``, restricted to low-noise steps); the critic
   score reduces TrajAuditor's value feature to its mean and reads each model's own critic with its own policy,
   without observation perturbation (the reference's perturbation draws would only add variance).
7. A :class:`ReferenceSet` refuses to score a trajectory it does not hold, or one whose content hash differs.
   It is a copy of the data's influence: when any of its trajectories is erased it must be purged with the
   model versions trained on it and rebuilt (``covers`` and ``population_ids`` tell which).
8. Standardisation per model (not in LiRA, whose shadows train as long as the target): a reference trained
   ``steps`` updates scores every trajectory worse than the audited model (HalfCheetah ``small``: x_act ≈ −0.41
   for the audited model against −0.45…−0.48 for every reference), so x lies outside every fit and Λ reduces to
   the per-trajectory constant (μ_out² − μ_in²)/2σ², the same ranking for every audited model (all seven models
   of the first ``small`` re-run got the same AUC). Dividing each model's own location and scale out keeps what
   is per trajectory and removes what is per model. It is one affine map per model, applied to D_f and H alike,
   so it cannot make never-seen D_f look different from H (the verdict's false-"forgotten" rate is unchanged).

Limitation (what the design can and cannot see): the IN/OUT split is per trajectory, so Λ measures what a model
learns from one trajectory beyond what the rest of the data teaches. When D_f is a coherent group (a whole task
of a behaviour-level request), every reference still sees half of the group and the group's behaviour; the
membership verdict then speaks about individual trajectories only, and the behaviour verdict
(``verdict.behaviour_verdict``) is the criterion for the group.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rff_core.agents.checkpoint import load_agent_set, save_agent_set
from rff_core.agents.diffusion_ql import DiffusionQL, DiffusionQLConfig
from rff_core.agents.training import build_agent
from rff_core.audit.draws import sample_ids, stream_generator, stream_seed
from rff_core.audit.fingerprint import agent_fingerprint
from rff_core.audit.intervals import bootstrap_auc_tpr, delong_auc, tpr_at_fpr
from rff_core.audit.policy_membership import PolicyAuditConfig, PolicyMembershipAuditor
from rff_core.audit.report import to_jsonable
from rff_core.audit.value_features import pairing_values, policy_actions, windowed_discounted_sums
from rff_core.data.dataset import TrajectoryDataset
from rff_core.data.episode import Episode
from rff_core.data.sampler import TransitionSampler

__all__ = [
    "REFERENCE_SET_FORMAT",
    "SCORE_KINDS",
    "MembershipAuditConfig",
    "MembershipAuditor",
    "MembershipReport",
    "ReferenceConfig",
    "ReferenceMismatchError",
    "ReferenceSet",
    "ScoreConfig",
    "SetMetrics",
    "Standardizer",
    "TrajectoryScore",
    "raw_scores",
    "reference_config",
]

REFERENCE_SET_FORMAT = "rff-reference-set/1"
_MANIFEST = "referenceset.json"

SCORE_KINDS = ("lira", "lira_actor", "lira_critic", "population_actor")
"""Score kinds reported per set: the calibrated Λ, its two parts, and the reference-free baseline (x_act)."""

ReferenceProgress = Callable[[int, int], None]
"""Called as ``progress(reference_index, steps_done)`` after every update."""


class ReferenceMismatchError(ValueError):
    """A reference set is asked about trajectories it does not hold, or was built with other settings."""


@dataclass(frozen=True)
class ScoreConfig:
    """The raw per-trajectory scores x_act and x_val (identical for the audited model and the references)."""

    actor_steps: tuple[int, ...] = (0, 1)
    """T: the low-noise diffusion steps whose denoising error is scored (0 = least noise)."""
    noise_draws: int = 4
    """D: noises ε per (transition, step), fixed per trajectory."""
    use_ema_actor: bool = False
    """Score the EMA actor instead of the online actor."""
    critic_window: int = 128
    """Window of the discounted sums of Q (TrajAuditor's 128)."""
    critic_gamma: float = 0.99
    """γ of the discounted sums."""
    seed: int = 0
    """Base seed of the per-trajectory noise and action streams."""
    max_rows: int = 65536
    """Rows per forward pass of ε_θ (bounds memory, not results)."""

    def __post_init__(self) -> None:
        if not self.actor_steps:
            raise ValueError("actor_steps must name at least one diffusion step")
        if self.noise_draws < 1:
            raise ValueError(f"noise_draws must be >= 1, got {self.noise_draws}")
        if self.critic_window < 1:
            raise ValueError(f"critic_window must be >= 1, got {self.critic_window}")

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["actor_steps"] = list(self.actor_steps)
        return out

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> ScoreConfig:
        return cls(**{**values, "actor_steps": tuple(values["actor_steps"])})


@dataclass(frozen=True)
class ReferenceConfig:
    """How the K reference agents are made and how their scores are fitted."""

    count: int = 8
    """K: reference agents; each trajectory is IN for ⌊K/2⌋ of them."""
    steps: int = 1000
    """Diffusion-QL updates per reference, from scratch (the reduced budget, departure 1)."""
    batch_size: int | None = None
    """Transitions per update; None = the audited agent's ``batch_size``."""
    seed: int = 0
    """Reference k uses seed ``seed + k``; the IN/OUT design is seeded by (seed, trajectory ID)."""
    variance_min_count: int = 8
    """Per-trajectory σ for a side with at least this many scores, else the pooled global σ."""
    score: ScoreConfig = field(default_factory=ScoreConfig)
    """The raw scores (shared with every audit that uses the set)."""

    def __post_init__(self) -> None:
        if self.count < 4:
            raise ValueError(f"reference count must be >= 4 (two IN and two OUT per trajectory), got {self.count}")
        if self.steps < 1:
            raise ValueError(f"reference steps must be >= 1, got {self.steps}")
        if self.batch_size is not None and self.batch_size < 1:
            raise ValueError(f"reference batch_size must be >= 1 or None, got {self.batch_size}")
        if self.variance_min_count < 2:
            raise ValueError(f"variance_min_count must be >= 2, got {self.variance_min_count}")

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["score"] = self.score.to_dict()
        return out

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> ReferenceConfig:
        return cls(**{**values, "score": ScoreConfig.from_dict(values["score"])})


# ---------------------------------------------------------------------------------------------- raw scores
def _actor_auditor(config: ScoreConfig) -> PolicyMembershipAuditor:
    return PolicyMembershipAuditor(PolicyAuditConfig(noise_draws=config.noise_draws, diffusion_steps=config.actor_steps,
                                                     use_ema_actor=config.use_ema_actor, seed=config.seed,
                                                     max_rows=config.max_rows))


@torch.no_grad()
def _critic_score(agent: DiffusionQL, episode: Episode, config: ScoreConfig) -> float:
    obs = torch.from_numpy(np.array(episode.observations, dtype=np.float32)).to(agent.device)
    generator = stream_generator("membership-actions", config.seed, str(episode.id), device=agent.device)
    actions = policy_actions(agent, obs, generator, "sample")
    values = pairing_values(agent, obs, actions, torch.zeros_like(obs))
    return float(windowed_discounted_sums(values, config.critic_window, config.critic_gamma).mean())


def raw_scores(agent: DiffusionQL, dataset: TrajectoryDataset, config: ScoreConfig) -> dict[str, tuple[float, float]]:
    """``{trajectory ID: (x_act, x_val)}`` of ``agent`` on every trajectory of ``dataset`` (own actor, own critic)."""
    actor = _actor_auditor(config)
    return {episode.id: (-actor.trajectory_loss(agent, episode), _critic_score(agent, episode, config))
            for episode in dataset.episodes()}


def _in_references(trajectory_id: str, count: int, seed: int) -> tuple[bool, ...]:
    """The balanced design: IN for exactly ⌊K/2⌋ references, chosen by a permutation seeded by the ID."""
    rng = np.random.default_rng(stream_seed("membership-design", seed, trajectory_id))
    chosen = set(rng.permutation(count)[: count // 2].tolist())
    return tuple(k in chosen for k in range(count))


@dataclass(frozen=True)
class _Gaussians:
    mu_in: float
    sd_in: float
    mu_out: float
    sd_out: float


@dataclass(frozen=True)
class Standardizer:
    """Per score kind (row 0 actor, row 1 critic) and model, the location and scale an audit divides out."""

    loc: np.ndarray
    scale: np.ndarray


def _log_normal(x: float, mu: float, sd: float) -> float:
    return -0.5 * ((x - mu) / sd) ** 2 - math.log(sd) - 0.5 * math.log(2.0 * math.pi)


# ---------------------------------------------------------------------------------------------- references
@dataclass(frozen=True, eq=False)
class ReferenceSet:
    """K reference agents, their IN/OUT design over a population, and their raw scores of every trajectory."""

    config: ReferenceConfig
    agent_config: dict[str, Any]
    """The audited model's ``DiffusionQLConfig`` the references share."""
    population: dict[str, str]
    """Trajectory ID → content hash of every trajectory the set covers."""
    membership: dict[str, tuple[bool, ...]]
    """Trajectory ID → IN flag per reference."""
    scores: dict[str, tuple[tuple[float, ...], tuple[float, ...]]]
    """Trajectory ID → (x_act per reference, x_val per reference)."""
    reference_fingerprints: tuple[str, ...]
    train_seconds: float
    score_seconds: float
    agents: tuple[DiffusionQL, ...] = ()
    """The reference agents (empty when loaded with ``agents=False``: audits need only ``scores``)."""

    # ------------------------------------------------------------------ making
    @classmethod
    def build(
        cls,
        template: DiffusionQL | DiffusionQLConfig,
        population: TrajectoryDataset,
        config: ReferenceConfig | None = None,
        *,
        device: str | torch.device | None = "auto",
        progress: ReferenceProgress | None = None,
    ) -> ReferenceSet:
        """Train ``config.count`` agents from scratch on their halves of ``population`` and score all of it."""
        config = config or ReferenceConfig()
        agent_config = template.config if isinstance(template, DiffusionQL) else template
        if isinstance(template, DiffusionQL):
            device = template.device
        ids = population.ids
        if len(ids) < 2:
            raise ValueError("a reference set needs a population of at least 2 trajectories")
        membership = {i: _in_references(i, config.count, config.seed) for i in ids}
        batch_size = config.batch_size or agent_config.batch_size
        agents: list[DiffusionQL] = []
        train_seconds = score_seconds = 0.0
        per_reference: list[dict[str, tuple[float, float]]] = []
        for k in range(config.count):
            members = [i for i in ids if membership[i][k]]
            if not members:
                raise ValueError(f"reference {k} has no trajectories; the population ({len(ids)}) is too small")
            data = population.subset(members, name=f"{population.name}-reference-{k}")
            start = time.perf_counter()
            agent = build_agent(data, agent_config, seed=config.seed + k, device=device)
            generator = torch.Generator(device=agent.device).manual_seed(config.seed + k)
            sampler = TransitionSampler(data, batch_size, generator, device=agent.device)
            for step in range(config.steps):
                agent.update(sampler.sample())
                if progress is not None:
                    progress(k, step + 1)
            train_seconds += time.perf_counter() - start
            start = time.perf_counter()
            per_reference.append(raw_scores(agent, population, config.score))
            score_seconds += time.perf_counter() - start
            agents.append(agent)
        scores = {i: (tuple(r[i][0] for r in per_reference), tuple(r[i][1] for r in per_reference)) for i in ids}
        return cls(config=config, agent_config=agent_config.to_dict(), population=population.content_hashes(),
                   membership=membership, scores=scores,
                   reference_fingerprints=tuple(agent_fingerprint(a) for a in agents),
                   train_seconds=train_seconds, score_seconds=score_seconds, agents=tuple(agents))

    @classmethod
    def load_or_build(
        cls,
        path: str | os.PathLike[str],
        template: DiffusionQL,
        population: TrajectoryDataset,
        config: ReferenceConfig | None = None,
        *,
        progress: ReferenceProgress | None = None,
    ) -> ReferenceSet:
        """The set saved at ``path`` if it covers ``population`` with these settings, else build and save one.

        A set that exists but does not fit raises :class:`ReferenceMismatchError`; it is never silently replaced.
        """
        config = config or ReferenceConfig()
        if (Path(path) / _MANIFEST).is_file():
            references = cls.load(path, agents=False)
            references.verify(template.config, config)
            references.require(population)
            return references
        references = cls.build(template, population, config, progress=progress)
        references.save(path)
        return references

    # ------------------------------------------------------------------ checking
    @property
    def population_ids(self) -> tuple[str, ...]:
        return tuple(self.population)

    @property
    def fingerprint(self) -> str:
        """SHA-256 of the set's identity: settings, population and reference fingerprints."""
        doc = {"config": self.config.to_dict(), "agent_config": self.agent_config,
               "population": self.population, "references": list(self.reference_fingerprints)}
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode("utf-8")).hexdigest()

    def covers(self, dataset: TrajectoryDataset) -> bool:
        """Whether every trajectory of ``dataset`` is in the population with the same content."""
        return all(self.population.get(i) == h for i, h in dataset.content_hashes().items())

    def require(self, dataset: TrajectoryDataset) -> None:
        """Raise :class:`ReferenceMismatchError` naming trajectories the set does not hold (or holds changed)."""
        hashes = dataset.content_hashes()
        missing = sorted(i for i in hashes if i not in self.population)
        changed = sorted(i for i, h in hashes.items() if i in self.population and self.population[i] != h)
        if missing or changed:
            raise ReferenceMismatchError(
                f"reference set does not cover {dataset.name!r}: {len(missing)} trajectories not in its population "
                f"(e.g. {missing[:5]}), {len(changed)} with other content (e.g. {changed[:5]})")

    def verify(self, agent_config: DiffusionQLConfig, config: ReferenceConfig | None = None) -> None:
        """Raise :class:`ReferenceMismatchError` unless the set was built for this architecture and settings."""
        problems = []
        if agent_config.to_dict() != self.agent_config:
            problems.append("the audited model's config differs from the one the references were built with")
        if config is not None and config != self.config:
            problems.append(f"reference config {config.to_dict()} differs from the set's {self.config.to_dict()}")
        if problems:
            raise ReferenceMismatchError("reference set mismatch: " + "; ".join(problems))

    # ------------------------------------------------------------------ fits
    def standardizers(self, ids: Sequence[str]) -> Standardizer:
        """Per score kind and reference, the mean and SD of the reference's stored scores over ``ids`` (an audit's
        held-out set): the affine map that puts every reference on the audited model's footing."""
        loc = np.zeros((2, self.config.count))
        scale = np.ones((2, self.config.count))
        for kind in (0, 1):
            table = np.array([self.scores[i][kind] for i in ids], dtype=np.float64)  # (|ids|, K)
            loc[kind] = table.mean(axis=0)
            scale[kind] = np.maximum(table.std(axis=0), 1e-12)
        return Standardizer(loc=loc, scale=scale)

    def _values(self, trajectory_id: str, kind: int, transform: Standardizer | None) -> np.ndarray:
        values = np.asarray(self.scores[trajectory_id][kind], dtype=np.float64)
        return values if transform is None else (values - transform.loc[kind]) / transform.scale[kind]

    def global_sd(self, transform: Standardizer | None = None) -> tuple[float, float]:
        """Pooled within-trajectory SD over the population and both sides, for (x_act, x_val) (of the
        standardised scores when ``transform`` is given)."""
        out = []
        for kind in (0, 1):
            squares = 0.0
            dof = 0
            for i, flags in self.membership.items():
                values = self._values(i, kind, transform)
                mask = np.asarray(flags, dtype=bool)
                for side in (values[mask], values[~mask]):
                    if side.size >= 2:
                        squares += float(((side - side.mean()) ** 2).sum())
                        dof += side.size - 1
            sd = math.sqrt(squares / dof) if dof > 0 else 0.0
            scale = float(np.abs(np.concatenate([self._values(i, kind, transform) for i in self.scores])).mean())
            out.append(max(sd, 1e-9 * max(scale, 1.0), 1e-12))
        return out[0], out[1]

    def gaussians(self, trajectory_id: str, global_sd: tuple[float, float] | None = None,
                  transform: Standardizer | None = None) -> tuple[_Gaussians, ...]:
        """The IN / OUT Gaussian fits of (x_act, x_val) for one trajectory of the population (of the
        standardised scores when ``transform`` is given; ``global_sd`` must then be the transformed one)."""
        if trajectory_id not in self.membership:
            raise ReferenceMismatchError(f"trajectory {trajectory_id!r} is not in the reference set's population")
        global_sd = global_sd or self.global_sd(transform)
        mask = np.asarray(self.membership[trajectory_id], dtype=bool)
        fits = []
        for kind in (0, 1):
            values = self._values(trajectory_id, kind, transform)
            sides = []
            for side in (values[mask], values[~mask]):
                sd = float(side.std(ddof=1)) if side.size >= self.config.variance_min_count else global_sd[kind]
                sides.append((float(side.mean()), max(sd, 1e-12)))
            fits.append(_Gaussians(mu_in=sides[0][0], sd_in=sides[0][1], mu_out=sides[1][0], sd_out=sides[1][1]))
        return tuple(fits)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
        """Write the set to directory ``path`` (JSON manifest + one safetensors checkpoint per reference)."""
        names = [f"reference_{k:02d}" for k in range(len(self.agents))]
        manifest = {
            "format": REFERENCE_SET_FORMAT,
            "config": self.config.to_dict(),
            "agent_config": self.agent_config,
            "population": self.population,
            "membership": {i: [int(f) for f in flags] for i, flags in self.membership.items()},
            "scores": {i: {"actor": list(a), "critic": list(c)} for i, (a, c) in self.scores.items()},
            "references": names,
            "reference_fingerprints": list(self.reference_fingerprints),
            "train_seconds": self.train_seconds,
            "score_seconds": self.score_seconds,
        }
        return save_agent_set(path, self.agents, names, _MANIFEST,
                              json.dumps(manifest, sort_keys=True, allow_nan=False), overwrite=overwrite)

    @classmethod
    def load(cls, path: str | os.PathLike[str], *, agents: bool = True,
             device: str | torch.device | None = "auto") -> ReferenceSet:
        """Read a set written by :meth:`save` (``agents=False`` reads only the manifest: enough for audits)."""
        manifest, loaded = load_agent_set(
            path, _MANIFEST, REFERENCE_SET_FORMAT, names_key="references", fingerprints_key="reference_fingerprints",
            fingerprint=agent_fingerprint, error=ReferenceMismatchError, what="reference set", agents=agents,
            device=device)
        return cls(
            config=ReferenceConfig.from_dict(manifest["config"]),
            agent_config=manifest["agent_config"],
            population=dict(manifest["population"]),
            membership={i: tuple(bool(f) for f in flags) for i, flags in manifest["membership"].items()},
            scores={i: (tuple(v["actor"]), tuple(v["critic"])) for i, v in manifest["scores"].items()},
            reference_fingerprints=tuple(manifest["reference_fingerprints"]),
            train_seconds=float(manifest["train_seconds"]),
            score_seconds=float(manifest["score_seconds"]),
            agents=tuple(loaded),
        )


# ---------------------------------------------------------------------------------------------- audit
@dataclass(frozen=True)
class MembershipAuditConfig:
    """Every choice of an audit that uses a :class:`ReferenceSet`."""

    member_sample_fraction: float = 0.3
    """Fraction of D_r scored as the member set (the power control's members)."""
    member_sample_seed: int = 0
    """Seed of the fixed shuffle that draws the member sample."""
    fprs: tuple[float, ...] = (0.01, 0.05)
    """False-positive rates at which the TPR is reported."""
    n_boot: int = 1000
    """Bootstrap replicates (over trajectories) of every interval."""
    bootstrap_seed: int = 0
    """Seed of the bootstrap draws."""
    level: float = 0.95
    """Level of the bootstrap intervals."""
    standardize: bool = True
    """Standardise every model's raw scores (the audited model's and each reference's) over the held-out set
    before the likelihood ratio (departure 8): the audited model trains longer than the references,
    so its raw scores lie outside theirs and Λ would rank trajectories by the references' constants alone. With
    fewer than 2 held-out trajectories there is no scale to divide out and the raw scores are used."""

    def __post_init__(self) -> None:
        if not 0.0 < self.member_sample_fraction <= 1.0:
            raise ValueError(f"member_sample_fraction must be in (0, 1], got {self.member_sample_fraction}")
        if self.n_boot < 1:
            raise ValueError(f"n_boot must be >= 1, got {self.n_boot}")
        if not 0.0 < self.level < 1.0:
            raise ValueError(f"level must be in (0, 1), got {self.level}")
        if any(not 0.0 <= f < 1.0 for f in self.fprs):
            raise ValueError(f"fprs must lie in [0, 1), got {self.fprs}")

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["fprs"] = list(self.fprs)
        return out


@dataclass(frozen=True)
class TrajectoryScore:
    """The audited model's raw scores of one trajectory and their calibrated log likelihood ratios."""

    trajectory_id: str
    group: str
    actor: float
    """x_act: −(low-noise denoising error)."""
    critic: float
    """x_val: mean windowed discounted value under the model's own policy and critic."""
    actor_std: float
    """x_act standardised over the audit's trajectories (``MembershipAuditConfig.standardize``; else x_act)."""
    critic_std: float
    lira_actor: float
    lira_critic: float
    lira: float
    """Λ = lira_actor + lira_critic (higher = more like a model that trained on it)."""

    def value(self, kind: str) -> float:
        return self.actor if kind == "population_actor" else float(getattr(self, kind))


@dataclass(frozen=True)
class SetMetrics:
    """One set against the held-out non-members, for one score kind."""

    kind: str
    n: int
    n_holdout: int
    auc: float
    auc_ci: tuple[float, float]
    """Bootstrap percentile interval at ``level``."""
    auc_se: float
    """DeLong standard error (NaN → null with fewer than 2 trajectories on a side)."""
    tpr: dict[str, float]
    """``{"0.01": TPR, "0.05": TPR}``: fraction of the set above the held-out threshold at that FPR."""
    tpr_ci: dict[str, tuple[float, float]]
    min_resolvable_fpr: float
    """1 / n_holdout: a nominal FPR below it is measured at 0."""


@dataclass(frozen=True)
class MembershipReport:
    """Result of :meth:`MembershipAuditor.audit`; ``to_dict()`` is JSON-serialisable."""

    rows: tuple[TrajectoryScore, ...]
    sets: dict[str, dict[str, SetMetrics]]
    """Set name → score kind → metrics against the held-out set."""
    config: dict[str, Any]
    reference_config: dict[str, Any]
    reference_set_fingerprint: str
    audited_fingerprint: str
    timings_s: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        return to_jsonable(self)

    def scores(self, group: str, kind: str = "lira") -> np.ndarray:
        """The ``kind`` scores of every row of ``group`` (e.g. ``"forget"``, ``"holdout"``)."""
        return np.array([r.value(kind) for r in self.rows if r.group == group], dtype=np.float64)

    def metrics(self, group: str, kind: str = "lira") -> SetMetrics:
        return self.sets[group][kind]


class MembershipAuditor:
    """Scores an audited agent with a :class:`ReferenceSet` and measures sets against held-out non-members."""

    def __init__(self, references: ReferenceSet, config: MembershipAuditConfig | None = None) -> None:
        self.references = references
        self.config = config or MembershipAuditConfig()
        self._global_sd = references.global_sd()

    def score(self, agent: DiffusionQL, datasets: Mapping[str, TrajectoryDataset],
              anchor: str = "holdout") -> tuple[TrajectoryScore, ...]:
        """Raw scores and Λ of ``agent`` on every trajectory of every set (group name → trajectories; the
        reference set must cover them), standardised over the ``anchor`` set when the config says so."""
        raw: list[tuple[str, str, float, float]] = []
        for group, dataset in datasets.items():
            self.references.require(dataset)
            if agent.config.to_dict() != self.references.agent_config:
                raise ReferenceMismatchError("the audited model's config differs from the references' config")
            raw.extend((tid, group, x_act, x_val) for tid, (x_act, x_val) in
                       raw_scores(agent, dataset, self.references.config.score).items())
        audited = np.array([[r[2] for r in raw], [r[3] for r in raw]], dtype=np.float64)  # (2, n)
        on_anchor = np.array([r[1] == anchor for r in raw])
        if self.config.standardize and on_anchor.sum() >= 2:  # a scale needs two trajectories; else raw scores
            transform = self.references.standardizers([r[0] for r in raw if r[1] == anchor])
            global_sd = self.references.global_sd(transform)
            loc = audited[:, on_anchor].mean(axis=1, keepdims=True)
            audited = (audited - loc) / np.maximum(audited[:, on_anchor].std(axis=1, keepdims=True), 1e-12)
        else:
            transform, global_sd = None, self._global_sd
        rows = []
        for j, (trajectory_id, group, x_act, x_val) in enumerate(raw):
            z_act, z_val = float(audited[0, j]), float(audited[1, j])
            fit_act, fit_val = self.references.gaussians(trajectory_id, global_sd, transform)
            lira_act = _log_normal(z_act, fit_act.mu_in, fit_act.sd_in) - _log_normal(z_act, fit_act.mu_out,
                                                                                      fit_act.sd_out)
            lira_val = _log_normal(z_val, fit_val.mu_in, fit_val.sd_in) - _log_normal(z_val, fit_val.mu_out,
                                                                                      fit_val.sd_out)
            rows.append(TrajectoryScore(trajectory_id=trajectory_id, group=group, actor=x_act, critic=x_val,
                                        actor_std=z_act, critic_std=z_val, lira_actor=lira_act,
                                        lira_critic=lira_val, lira=lira_act + lira_val))
        return tuple(rows)

    def set_metrics(self, positives: np.ndarray, negatives: np.ndarray, kind: str, salt: int) -> SetMetrics:
        cfg = self.config
        auc, se = delong_auc(positives, negatives)
        boot = bootstrap_auc_tpr(positives, negatives, cfg.fprs, n_boot=cfg.n_boot, seed=cfg.bootstrap_seed + salt,
                                 level=cfg.level)
        return SetMetrics(
            kind=kind, n=int(positives.size), n_holdout=int(negatives.size), auc=auc, auc_ci=boot["auc"], auc_se=se,
            tpr={f"{f:g}": tpr_at_fpr(positives, negatives, f) for f in cfg.fprs},
            tpr_ci={f"{f:g}": boot[f"tpr@{f:g}"] for f in cfg.fprs},
            min_resolvable_fpr=1.0 / negatives.size,
        )

    def audit(self, agent: DiffusionQL, sets: Mapping[str, TrajectoryDataset],
              holdout: TrajectoryDataset) -> MembershipReport:
        """Every set of ``sets`` (name → trajectories, e.g. ``{"forget": D_f, "members": a D_r sample}``) vs H."""
        if holdout.num_trajectories == 0:
            raise ValueError("the membership audit needs a non-empty held-out set")
        if "holdout" in sets:
            raise ValueError("'holdout' is the name of the non-member set; name the audited sets otherwise")
        held = set(holdout.ids)
        for name, data in sets.items():
            if data.num_trajectories == 0:
                raise ValueError(f"set {name!r} is empty")
            shared = sorted(held & set(data.ids))
            if shared:
                raise ValueError(f"set {name!r} shares {len(shared)} trajectories with the held-out set, "
                                 f"e.g. {shared[:5]}")
        start = time.perf_counter()
        rows = list(self.score(agent, {"holdout": holdout, **sets}))
        scoring = time.perf_counter() - start
        by_group: dict[str, list[TrajectoryScore]] = {}
        for row in rows:
            by_group.setdefault(row.group, []).append(row)
        metrics: dict[str, dict[str, SetMetrics]] = {}
        for salt, name in enumerate(sets):
            metrics[name] = {}
            for kind in SCORE_KINDS:
                positives = np.array([r.value(kind) for r in by_group[name]])
                negatives = np.array([r.value(kind) for r in by_group["holdout"]])
                metrics[name][kind] = self.set_metrics(positives, negatives, kind, salt)
        return MembershipReport(
            rows=tuple(rows), sets=metrics, config=self.config.to_dict(),
            reference_config=self.references.config.to_dict(),
            reference_set_fingerprint=self.references.fingerprint, audited_fingerprint=agent_fingerprint(agent),
            timings_s={"scoring_s": scoring, "total_s": time.perf_counter() - start},
        )

    def member_sample(self, retain: TrajectoryDataset) -> TrajectoryDataset:
        """The fixed-shuffle sample of D_r used as the member set."""
        ids = sample_ids(retain.ids, self.config.member_sample_fraction, self.config.member_sample_seed)
        return retain.subset(ids)


def reference_config(**overrides: Any) -> ReferenceConfig:
    """A :class:`ReferenceConfig` with ``overrides`` (``score`` may be a mapping of :class:`ScoreConfig` fields)."""
    score = overrides.pop("score", None)
    config = ReferenceConfig(**overrides)
    if isinstance(score, Mapping):
        config = replace(config, score=replace(config.score, **dict(score)))
    elif isinstance(score, ScoreConfig):
        config = replace(config, score=score)
    return config
