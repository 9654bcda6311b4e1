"""TrajAuditor (Gong et al. 2024, NDSS 2025): the reference's protocol (anchors §2.5) with a consistent pairing.

What it answers: does the audited model still treat a trajectory as training data? "Positive" = the
trajectory is *not* an outlier against shadow models that were trained on it = it still looks trained-on
(not forgotten). The paper's Table 1 reports the percentage of positives: on D_f lower is better, on
D_r higher is better.

Procedure, for one trajectory τ:

1. Shadows (``shadows.py``): 5 copies of the fully trained agent, each fine-tuned 5000 steps on D_r.
2. Null lists: for shadow j and noisy evaluation k (4 per shadow, so n = 20), the value feature
   f_{j,k}(τ) of ``value_features.py`` with the null pairing of ``pairing`` (below).
3. ref = elementwise mean of the n lists; dᵢ = W1(ref, f_i) (``scipy.stats.wasserstein_distance``).
4. Target list f(τ) with the pairing of its group (below) and its own perturbation draw; d = W1(ref, f).
5. G = |d − mean(dᵢ)| / std(dᵢ) (ddof 0); G_crit = t.isf(α/(2n), n−2)·sqrt((n−1)/(n(n−2))) ≈ 1.471 for
   n = 20, α = 1e-4; outlier ⇔ G > G_crit; positive ⇔ not outlier. The reference's test is two-sided
   (``abs`` in ``is_outlier``), so a list much *closer* to ref than the shadows' is also "forgotten";
   ``tail="greater"`` is the one-sided variant (only d > mean(dᵢ) can be an outlier, critical value with
   α/n), not the default. The report's ``decision_rule`` states n, α, the tail and G_crit, and whether
   that is the paper's rule (n = 20, α = 1e-4, two-sided); the service's default keeps it (2 shadows ×
   10 noisy evaluations, ``rff_core.jobs.DEFAULT_AUDIT``).

Pairing (:attr:`TrajAuditorConfig.pairing`; :meth:`TrajAuditor.shadow_pairings`,
:meth:`~TrajAuditor.forget_pairing`, :meth:`~TrajAuditor.retain_pairing`). The reference
(``mujoco_trajauditor.py``, anchors §2.5) pairs the lists like this (``pairing="reference"``):

    ===========================  =================  =====================
    lists                        policy             critic
    ===========================  =================  =====================
    null (shadows)               shadow j           original (fully trained)
    audited model, D_r sample    audited            original
    audited model, D_f           audited            audited model's own
    fully trained model          original           original   (``judge`` with ``ValuePairing(original, original)``)
    ===========================  =================  =====================

Only D_f is read through the audited critic, while its null lists read the original critic, so any
audited critic that differs in scale from the original's (another seed, Retrain, any critic edit) makes
every D_f trajectory an outlier, i.e. "forgotten", whatever the policy does: a model trained again on the
same data with another seed reads 0 % positives on D_f (``tests/core/test_audit_separation.py``). The
default is therefore the reference's null / D_r pairing applied to D_f as well:

* ``"original_critic"`` (default): every list — null, D_r sample, D_f — is (that model's policy, the
  ORIGINAL critic). A target list then differs from a null list only through the policy, as the null
  lists differ from each other; the audit reads the policy alone (critic unlearning is invisible to it).
* ``"own_critic"`` (the single-pairing variant): every list is (that model's policy, that model's own
  critic) — shadows included, so the null spread contains the shadows' critic variation. It reads the
  critic; a critic that changes everywhere (scale) makes D_r outliers too, so its D_f rate is only
  meaningful next to ``retain_positive_rate``.
* ``"reference"``: the table above, for reproducing the reference's numbers.

Measured on the toy of ``tests/core/test_audit_separation.py`` (5 shadows × 10 steps, 6 D_f trajectories),
D_f positives: the original 5/6 under every pairing; a model trained again with another seed 3/6 by default,
0/6 under ``reference`` and ``own_critic`` (0/24 on D_r too); a model never trained on D_f 0/6 (G ≈ 100 against
≈ 1). Limits that no pairing removes: the shadows are fine-tunes of the original on D_r, so the null spread is
mostly the perturbation's, and a policy trained from scratch on the same data can still be an outlier; and the
longer the shadows are fine-tuned on D_r alone, the more they forget D_f themselves (on that toy, after 200
steps the original's own D_f trajectories are outliers, 0/6).

The retain sample is 30 % of D_r drawn with a fixed shuffle (the reference: ``train_test_split(
train_episodes, test_size=0.7, shuffle=True)``).

Reference symbol ↔ code name:

    ====================================  ===============================================
    shadow_model_size, num_of_training_   ``TrajAuditorConfig.shadows`` (:class:`ShadowConfig`)
    shadow
    noisy_model_size = 4                  ``noisy_evals``
    (np.random.normal − 0.5)·0.08         ``noise_shift``, ``noise_scale``
    WINDOW_SIZE = 128, algo.gamma         ``window``, ``gamma``
    mean_value_distribute_full_noisy      ``NullReference.mean_list`` (:func:`null_reference`)
    dis_shadow, dis_target_*              ``null_distances``, ``TrajectoryVerdict.distance``
    is_outlier(..., alpha=0.0001)         :func:`decide` (``grubbs_statistic``, ``grubbs_critical_value``), ``alpha``,
                                          ``tail``
    train_episodes_standard               ``retain_sample_fraction``, ``retain_sample_seed``
    "remaining:", "unlearning:" rates     ``retain_positive_rate``, ``forget_positive_rate``
    ====================================  ===============================================

Departures from the reference (the feature's own are listed in ``value_features.py``, the shadows' in
``shadows.py``):

1. The policy is stochastic: actions are one reverse-chain draw with a per-trajectory generator shared by
   every model (or the 50-candidate ``act``; ``action_mode``), see ``value_features.py``.
2. All perturbations come from generators named by (seed, trajectory ID, shadow, evaluation), so an audit
   is reproducible and independent of trajectory order; the audited model's draw is its own stream
   (never one of the shadows'), and the same for every audited model.
3. The null lists of a trajectory depend only on the shadows and the original agent, so they are computed
   once per trajectory and cached across audited models (the reference recomputes them per target).
4. Zero null spread (identical null distances) gives G = 0 or +inf instead of a division by zero; a
   non-finite G is written as ``null`` in the JSON report.
5. The default pairing is not the reference's on D_f (above); ``pairing="reference"`` restores it.
6. The retain sample has scikit-learn's size, ``n − ceil(0.7·n)`` trajectories (guarded against a
   floating-point round-up of 0.7·n), but is drawn with ``np.random.default_rng(retain_sample_seed)``
   (fixed; the reference's shuffle is not seeded, and scikit-learn's permutation is not reproduced).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
import torch

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.audit.draws import sample_ids, stream_generator
from rff_core.audit.fingerprint import agent_fingerprint
from rff_core.audit.report import positive_rate, to_jsonable
from rff_core.audit.shadows import ShadowConfig, ShadowMismatchError, ShadowSet
from rff_core.audit.stats import OutlierTail, grubbs_critical_value, grubbs_statistic, wasserstein_1
from rff_core.audit.value_features import (
    ActionMode,
    ValuePairing,
    pairing_values,
    perturbation,
    policy_actions,
    windowed_discounted_sums,
)
from rff_core.data.dataset import TrajectoryDataset
from rff_core.data.episode import Episode

__all__ = [
    "PAPER_DECISION_RULE",
    "NullReference",
    "Pairing",
    "TrajAuditReport",
    "TrajAuditor",
    "TrajAuditorConfig",
    "TrajectoryVerdict",
    "decide",
    "null_reference",
]


Pairing = Literal["original_critic", "own_critic", "reference"]
"""How value lists are paired (module docstring): one rule for every group, or the reference's mix."""

PAPER_DECISION_RULE: dict[str, Any] = {"null_size": 20, "alpha": 1e-4, "tail": "two-sided"}
"""The paper's / reference's outlier test: 5 shadows × 4 noisy evaluations, α = 1e-4, two-sided (G_crit ≈ 1.471)."""


@dataclass(frozen=True)
class TrajAuditorConfig:
    """Every choice of the audit; the defaults are the reference's."""

    shadows: ShadowConfig = field(default_factory=ShadowConfig)
    """How the shadow agents are made (count 5, 5000 steps on D_r); must equal the ShadowSet's."""
    noisy_evals: int = 4
    """Perturbed evaluations per shadow; n = shadows.count · noisy_evals null lists (20)."""
    noise_scale: float = 0.08
    """ξ = (N(0,1) − noise_shift) · noise_scale per raw observation entry."""
    noise_shift: float = 0.5
    """See ``noise_scale`` (mean of ξ = −shift·scale = −0.04)."""
    window: int = 128
    """Transitions per window of the discounted sums."""
    gamma: float = 0.99
    """γ of A ← v_t + γA (the algorithm's discount, 0.99 in the reference)."""
    alpha: float = 1e-4
    """Significance level α of the outlier test (G_crit ≈ 1.471 for n = 20)."""
    tail: OutlierTail = "two-sided"
    """``two-sided`` (the reference's |d − mean|) or ``greater`` (only farther than the shadows = forgotten)."""
    pairing: Pairing = "original_critic"
    """Which (policy, critic) pair produces each group's lists (module docstring); ``reference`` is the
    reference's mix (audited critic on D_f only)."""
    retain_sample_fraction: float = 0.3
    """Fraction of D_r audited as the retain sample."""
    retain_sample_seed: int = 0
    """Seed of the fixed shuffle that draws the retain sample."""
    action_mode: ActionMode = "sample"
    """``"sample"``: one draw of π_θ (no critic involved); ``"act"``: 50 candidates picked by the policy
    agent's target critic."""
    seed: int = 0
    """Base seed of every action and perturbation stream."""

    def __post_init__(self) -> None:
        if self.noisy_evals < 1:
            raise ValueError(f"noisy_evals must be >= 1, got {self.noisy_evals}")
        if self.shadows.count * self.noisy_evals < 3:
            raise ValueError("the outlier test needs shadows.count · noisy_evals >= 3 null lists")
        if self.window < 1:
            raise ValueError(f"window must be >= 1, got {self.window}")
        if not 0.0 < self.retain_sample_fraction <= 1.0:
            raise ValueError(f"retain_sample_fraction must be in (0, 1], got {self.retain_sample_fraction}")
        if self.action_mode not in ("sample", "act"):
            raise ValueError(f"action_mode must be 'sample' or 'act', got {self.action_mode!r}")
        if self.tail not in ("two-sided", "greater"):
            raise ValueError(f"tail must be 'two-sided' or 'greater', got {self.tail!r}")
        if self.pairing not in ("original_critic", "own_critic", "reference"):
            raise ValueError(f"pairing must be 'original_critic', 'own_critic' or 'reference', got {self.pairing!r}")

    @property
    def null_size(self) -> int:
        return self.shadows.count * self.noisy_evals

    def decision_rule(self) -> dict[str, Any]:
        """n, α, tail and G_crit of the outlier test; ``paper_rule``: n = 20, α = 1e-4, two-sided (G_crit ≈ 1.471)."""
        rule = {"null_size": self.null_size, "alpha": self.alpha, "tail": self.tail}
        return {
            "test": "grubbs-like outlier test of W1 distances (reference formula)",
            **rule,
            "critical_value": grubbs_critical_value(self.null_size, self.alpha, self.tail),
            "paper_rule": rule == PAPER_DECISION_RULE,
            "paper_critical_value": grubbs_critical_value(20, 1e-4),
            "null_lists": f"{self.shadows.count} shadows × {self.noisy_evals} noisy evaluations",
            "pairing": self.pairing,
        }

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class TrajectoryVerdict:
    """The outlier test of one trajectory."""

    trajectory_id: str
    group: str
    """``"forget"``, ``"retain"`` or the caller's label (:meth:`TrajAuditor.judge`)."""
    distance: float
    """d = W1(reference list, target list)."""
    null_mean: float
    null_std: float
    statistic: float
    """G = |d − null_mean| / null_std (two-sided) or (d − null_mean) / null_std (``tail="greater"``)."""
    positive: bool
    """Not an outlier: the trajectory still looks trained-on."""


@dataclass(frozen=True)
class TrajAuditReport:
    """Result of :meth:`TrajAuditor.audit`; ``to_dict()`` is accepted by ``json.dumps(allow_nan=False)``."""

    forget: tuple[TrajectoryVerdict, ...]
    retain: tuple[TrajectoryVerdict, ...]
    forget_positive_rate: float | None
    """Fraction of D_f judged still trained-on (lower = more forgotten)."""
    retain_positive_rate: float | None
    """Fraction of the retain sample judged trained-on (higher = utility kept)."""
    critical_value: float
    null_size: int
    decision_rule: dict[str, Any]
    """:meth:`TrajAuditorConfig.decision_rule`: which test and critical value decided (paper's or not)."""
    pairings: dict[str, str]
    config: dict[str, Any]
    original_fingerprint: str
    target_fingerprint: str
    shadow_set_fingerprint: str
    retain_dataset_fingerprint: str
    timings_s: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        return to_jsonable(self)


@dataclass(frozen=True, eq=False)
class NullReference:
    """The shadows' summary of one trajectory: the elementwise mean list and the n null distances."""

    mean_list: np.ndarray
    null_distances: np.ndarray


def null_reference(null_lists: np.ndarray) -> NullReference:
    """ref = elementwise mean of the ``[n, L]`` null lists; dᵢ = W1(ref, list i)."""
    lists = np.asarray(null_lists, dtype=np.float64)
    if lists.ndim != 2 or lists.shape[0] < 1:
        raise ValueError(f"null lists must be [n, L] with n >= 1, got shape {lists.shape}")
    mean_list = lists.mean(axis=0)
    return NullReference(mean_list=mean_list, null_distances=np.array([wasserstein_1(mean_list, r) for r in lists]))


def decide(
    reference: NullReference,
    target_list: np.ndarray,
    critical_value: float,
    *,
    trajectory_id: str = "",
    group: str = "",
    tail: OutlierTail = "two-sided",
) -> TrajectoryVerdict:
    """d = W1(ref, target); G = |d − mean dᵢ| / std dᵢ (signed for ``greater``); positive ⇔ not G > critical_value."""
    distance = wasserstein_1(reference.mean_list, target_list)
    g, mean, std = grubbs_statistic(distance, reference.null_distances, tail)
    return TrajectoryVerdict(
        trajectory_id=trajectory_id,
        group=group,
        distance=distance,
        null_mean=mean,
        null_std=std,
        statistic=g,
        positive=not g > critical_value,
    )


class TrajAuditor:
    """Shadow-calibrated outlier test of trajectories against an original (fully trained) agent."""

    def __init__(self, original: DiffusionQL, shadows: ShadowSet, config: TrajAuditorConfig | None = None) -> None:
        config = config or TrajAuditorConfig(shadows=shadows.config)
        shadows.verify(original=original, config=config.shadows)
        self.original = original
        self.shadows = shadows
        self.config = config
        self.critical_value = grubbs_critical_value(config.null_size, config.alpha, config.tail)
        self._original_fingerprint = shadows.source_fingerprint
        self._cache: dict[tuple[str, str], NullReference] = {}
        self._seconds = {"null_lists_s": 0.0, "target_lists_s": 0.0}

    # ------------------------------------------------------------------ pairings
    def shadow_pairings(self) -> tuple[ValuePairing, ...]:
        """(shadow j's policy, original critic) for every shadow; (shadow j, shadow j) for ``own_critic``."""
        if self.config.pairing == "own_critic":
            return tuple(ValuePairing(policy=s, critic=s, label="shadow policy + shadow critic")
                         for s in self.shadows.agents)
        return tuple(
            ValuePairing(policy=s, critic=self.original, label="shadow policy + original critic")
            for s in self.shadows.agents
        )

    def _target_pairing(self, target: DiffusionQL, own_critic: bool) -> ValuePairing:
        if own_critic:
            return ValuePairing(policy=target, critic=target, label="audited policy + audited critic")
        return ValuePairing(policy=target, critic=self.original, label="audited policy + original critic")

    def forget_pairing(self, target: DiffusionQL) -> ValuePairing:
        """(audited policy, original critic); the audited model's own critic for ``own_critic`` and ``reference``."""
        return self._target_pairing(target, self.config.pairing != "original_critic")

    def retain_pairing(self, target: DiffusionQL) -> ValuePairing:
        """(audited policy, original critic); the audited model's own critic for ``own_critic``."""
        return self._target_pairing(target, self.config.pairing == "own_critic")

    # ------------------------------------------------------------------ features
    def _actions(self, policy: DiffusionQL, episode: Episode) -> torch.Tensor:
        obs = torch.from_numpy(np.array(episode.observations, dtype=np.float32)).to(policy.device)
        generator = stream_generator("actions", self.config.seed, str(episode.id), device=policy.device)
        return policy_actions(policy, obs, generator, self.config.action_mode)

    def _values(
        self, critic: DiffusionQL, episode: Episode, actions: torch.Tensor, stream: str, *indices: int
    ) -> np.ndarray:
        cfg = self.config
        obs = torch.from_numpy(np.array(episode.observations, dtype=np.float32)).to(critic.device)
        generator = stream_generator(stream, cfg.seed, str(episode.id), *indices, device=critic.device)
        noise = perturbation(
            tuple(obs.shape), generator, scale=cfg.noise_scale, shift=cfg.noise_shift, device=critic.device
        )
        values = pairing_values(critic, obs, actions, noise)
        return windowed_discounted_sums(values, cfg.window, cfg.gamma)

    def null_lists(self, episode: Episode) -> np.ndarray:
        """The n = count · noisy_evals shadow value lists of a trajectory, ``[n, L]`` (shadow-major)."""
        lists = []
        for j, pairing in enumerate(self.shadow_pairings()):
            actions = self._actions(pairing.policy, episode)
            for k in range(self.config.noisy_evals):
                lists.append(self._values(pairing.critic, episode, actions, "shadow-noise", j, k))
        return np.stack(lists)

    def target_list(self, pairing: ValuePairing, episode: Episode) -> np.ndarray:
        """The value list of ``pairing`` on a trajectory (its own perturbation stream)."""
        actions = self._actions(pairing.policy, episode)
        return self._values(pairing.critic, episode, actions, "target-noise")

    def _reference(self, episode: Episode) -> NullReference:
        key = (str(episode.id), episode.content_hash())
        cached = self._cache.get(key)
        if cached is None:
            start = time.perf_counter()
            cached = null_reference(self.null_lists(episode))
            self._cache[key] = cached
            self._seconds["null_lists_s"] += time.perf_counter() - start
        return cached

    # ------------------------------------------------------------------ decisions
    def judge(self, pairing: ValuePairing, dataset: TrajectoryDataset, group: str) -> tuple[TrajectoryVerdict, ...]:
        """The outlier test of every trajectory of ``dataset`` under ``pairing`` (any pairing, e.g. the full model)."""
        verdicts = []
        for episode in dataset.episodes():
            reference = self._reference(episode)
            start = time.perf_counter()
            target = self.target_list(pairing, episode)
            self._seconds["target_lists_s"] += time.perf_counter() - start
            verdicts.append(
                decide(reference, target, self.critical_value, trajectory_id=str(episode.id), group=group,
                       tail=self.config.tail)
            )
        return tuple(verdicts)

    def audit(self, target: DiffusionQL, forget: TrajectoryDataset, retain: TrajectoryDataset, *,
              shadow_data: TrajectoryDataset | None = None) -> TrajAuditReport:
        """Positive rates of ``target`` on D_f and on the retain sample, with the reference's pairings.

        ``shadow_data`` must be the data the shadows were fine-tuned on (checked by fingerprint): by default
        ``retain``, the D_r of the reference protocol; a model version's whole training data D_f ∪ D_r for shadows
        built once per version (``rff_core.jobs``, "TrajAuditor's shadows"). D_f must be disjoint from ``retain``.
        """
        if agent_fingerprint(self.original) != self._original_fingerprint:
            raise ShadowMismatchError("the original agent changed since the auditor was built; build a new one")
        tuned_on = retain if shadow_data is None else shadow_data
        if tuned_on.fingerprint() != self.shadows.dataset_fingerprint:
            raise ShadowMismatchError(
                f"dataset {tuned_on.name!r} is not the one the shadows were fine-tuned on "
                f"(fingerprint {tuned_on.fingerprint()[:12]}… vs {self.shadows.dataset_fingerprint[:12]}…)"
            )
        overlap = sorted(set(forget.ids) & set(retain.ids))
        if overlap:
            raise ValueError(f"forget and retain share {len(overlap)} trajectories, e.g. {overlap[:5]}")
        start = time.perf_counter()
        before = dict(self._seconds)
        forget_pairing, retain_pairing = self.forget_pairing(target), self.retain_pairing(target)
        sample = sample_ids(retain.ids, self.config.retain_sample_fraction, self.config.retain_sample_seed)
        forget_verdicts = self.judge(forget_pairing, forget, "forget")
        retain_verdicts = self.judge(retain_pairing, retain.subset(sample), "retain")
        timings = {k: self._seconds[k] - before[k] for k in self._seconds}
        timings["total_s"] = time.perf_counter() - start
        timings["shadow_training_s"] = self.shadows.train_seconds
        return TrajAuditReport(
            forget=forget_verdicts,
            retain=retain_verdicts,
            forget_positive_rate=positive_rate(v.positive for v in forget_verdicts),
            retain_positive_rate=positive_rate(v.positive for v in retain_verdicts),
            critical_value=self.critical_value,
            null_size=self.config.null_size,
            decision_rule=self.config.decision_rule(),
            pairings={
                "null": self.shadow_pairings()[0].label,
                "forget": forget_pairing.label,
                "retain": retain_pairing.label,
            },
            config=self.config.to_dict(),
            original_fingerprint=self._original_fingerprint,
            target_fingerprint=agent_fingerprint(target),
            shadow_set_fingerprint=self.shadows.fingerprint,
            retain_dataset_fingerprint=retain.fingerprint(),
            timings_s=timings,
        )
