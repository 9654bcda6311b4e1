"""The verdict a certificate carries: one documented rule over a membership audit, its controls, and behaviour.

**Membership rule** (``decide``), on the calibrated scores of the model AFTER unlearning: X = D_f's scores,
Y = the held-out non-members' (never trained on; exchangeable with D_f when D_f was never seen), m = |X|, n = |Y|:

    Â        = AUC(X vs Y)                                   (Mann–Whitney, ``intervals.delong_auc``)
    SE        = max(SE_DeLong, SE₀),  SE₀ = sqrt((m + n + 1) / (12 mn))   (SE₀ alone when m or n < 2)
    [L, U]    = Â ∓ z_{1−α}·SE                                 (the TOST interval, level 1 − 2α)
    forgotten        ⇔  0.5 − δ < L  and  U < 0.5 + δ        (TOST: both one-sided tests reject at α — D_f is
                                                              indistinguishable from never-seen data within δ)
    not_forgotten    ⇔  not forgotten and L > 0.5             (D_f still scores as more familiar than never seen)
    over_forgotten   ⇔  not forgotten and U < 0.5             (D_f scores as LESS familiar than never-seen data:
                                                              the unlearning itself is detectable)
    inconclusive     otherwise

**Power control** (``power_control``), on the model BEFORE unlearning: members (a D_r sample) vs the held-out
set on the same score; it passes iff the bootstrap 95 % interval's lower bound of AUC(members vs H) exceeds 0.5
and so does Â − z_{0.975}·max(SE_DeLong, SE₀) (departure 5).
When it fails, the verdict is ``inconclusive`` with reason ``no audit power`` whatever the rule would say:
an audit that cannot tell training data from unseen data on the original model cannot show forgetting.

**Controls** (``positive_control``, ``negative_control``): the same rule on D_f for a second model trained on
the same data with another seed (expected ``not_forgotten``) and for Retrain (expected ``forgotten``).

**Documented power** of the rule when D_f is exchangeable with H (normal approximation with SE = SE₀):

    P(forgotten) ≈ max(0, 2·Φ(δ / SE₀ − z_{1−α}) − 1)          (``equivalence_power``)

and the rule says ``forgotten`` with probability ≤ α (asymptotically) when |AUC − 0.5| ≥ δ.

**Behaviour** (``behaviour_verdict``), per-episode returns before/after on the forget task (f) and the retain
tasks (r), Welch intervals at level 1 − 2α (one-sided tests at α):

    suppressed         ⇔ upper bound of  μ_f,after − (1 − ρ)·μ_f,before  < 0   (a drop of at least ρ, significant)
    collateral_damage  ⇔ upper bound of  μ_r,after − κ·μ_r,before        < 0   (retain return below κ of before)
    verdict            collateral_damage if damaged, else suppressed / not_suppressed

**Utility gate** (``utility_gate``): ``utility_loss`` ⇔ upper bound of μ_after − s·μ_before < 0 (s = 0.9 by
default); ``ok`` ⇔ lower bound ≥ 0; ``uncertain`` otherwise; ``insufficient_data`` with < 2 episodes a side or a
non-positive return before (a share of it means nothing). Only ``utility_loss`` raises the flag.
``utility_from_metrics`` applies it to two evaluation records (normalised returns when both have them); the
service's worker enforces it (``worker.gate``: against the run's base and the lineage's original version).

Symbol ↔ code name:

    =====================  =====================================
    δ (equivalence margin) ``VerdictConfig.margin``
    α                      ``VerdictConfig.alpha``
    ρ                      ``VerdictConfig.min_drop_share``
    κ                      ``VerdictConfig.retain_share``
    s                      ``VerdictConfig.utility_share``
    =====================  =====================================

Departures and gap fills (numbered):

1. TOST on the AUC with a normal approximation (Wellek's Mann–Whitney equivalence test has the same form);
   SE is floored at the exchangeable-case SE₀ so a small set whose DeLong estimate happens to be tiny (ties,
   few trajectories) cannot be declared equivalent; this makes the rule conservative near the margin.
2. The difference tests (``not_forgotten``, ``over_forgotten``) use the same interval, so each is a one-sided
   level-α test of AUC = 0.5.
3. The power control uses the bootstrap percentile interval of the membership report (resampling
   trajectories), the rule uses DeLong's: the rule needs a closed-form power and fast simulation checks.
4. Behaviour and utility rules take returns on a scale where 0 means no utility (normalised scores); with a
   non-positive mean before, a share of it is undefined and the result says ``insufficient_data``.
5. The power control also needs the floored normal bound above 0.5: a percentile bootstrap of a tiny set
   degenerates (2 members above 3 held-out trajectories — a 1-in-10 chance for a model that learnt nothing —
   resample to AUC = 1 every time, interval [1, 1]).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from statistics import NormalDist
from typing import Any, Literal

import numpy as np

from rff_core.audit.intervals import ContrastInterval, auc_null_se, delong_auc, welch_contrast
from rff_core.audit.report import to_jsonable

__all__ = [
    "BehaviourVerdict",
    "ControlResult",
    "EquivalenceTest",
    "MembershipVerdict",
    "PowerControl",
    "UtilityGate",
    "VerdictConfig",
    "behaviour_verdict",
    "decide",
    "equivalence_power",
    "membership_verdict",
    "negative_control",
    "positive_control",
    "power_control",
    "utility_from_metrics",
    "utility_gate",
    "verdict_from_reports",
]

_NORMAL = NormalDist()

Decision = Literal["forgotten", "over_forgotten", "not_forgotten", "inconclusive"]
ArrayLike = Sequence[float] | np.ndarray


@dataclass(frozen=True)
class VerdictConfig:
    """The rule's parameters (see the module docstring)."""

    margin: float = 0.1
    """δ: D_f counts as never seen when its AUC against held-out data is shown to lie within 0.5 ± δ."""
    alpha: float = 0.05
    """α of each one-sided test (the TOST interval has level 1 − 2α)."""
    score: str = "lira"
    """The membership report's score kind the rule reads (``membership.SCORE_KINDS``)."""
    power_set: str = "members"
    """The set of the report BEFORE unlearning whose AUC interval is the power control."""
    min_drop_share: float = 0.5
    """ρ: the forget task's return must fall by at least this share to count as suppressed."""
    retain_share: float = 0.9
    """κ: retain tasks below this share of their return before are collateral damage."""
    utility_share: float = 0.9
    """s: the utility gate's share of the return before."""

    def __post_init__(self) -> None:
        if not 0.0 < self.margin < 0.5:
            raise ValueError(f"margin must be in (0, 0.5), got {self.margin}")
        if not 0.0 < self.alpha < 0.5:
            raise ValueError(f"alpha must be in (0, 0.5), got {self.alpha}")
        for name in ("min_drop_share", "retain_share", "utility_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class _Serialisable:
    def to_dict(self) -> dict[str, Any]:
        return to_jsonable(self)


# ---------------------------------------------------------------------------------------------- membership
@dataclass(frozen=True)
class EquivalenceTest(_Serialisable):
    """The membership rule applied to one set against the held-out set, with every number behind it."""

    decision: Decision
    auc: float
    se: float
    """max(DeLong SE, SE₀)."""
    se_delong: float
    se_null: float
    low: float
    high: float
    """The TOST interval [L, U] (level 1 − 2α)."""
    margin: float
    alpha: float
    n: int
    n_holdout: int
    expected_power: float
    """P(forgotten) were D_f exchangeable with the held-out set, at these sizes (``equivalence_power``)."""


def equivalence_power(m: int, n: int, margin: float, alpha: float) -> float:
    """max(0, 2Φ(δ / SE₀ − z_{1−α}) − 1): the rule's chance to say ``forgotten`` when D_f is exchangeable with H."""
    se0 = auc_null_se(m, n)
    z = _NORMAL.inv_cdf(1.0 - alpha)
    return max(0.0, 2.0 * _NORMAL.cdf(margin / se0 - z) - 1.0)


def decide(forget_scores: ArrayLike, holdout_scores: ArrayLike, config: VerdictConfig | None = None) -> EquivalenceTest:
    """The membership rule (module docstring) on D_f's and the held-out set's scores."""
    config = config or VerdictConfig()
    auc, se_delong = delong_auc(forget_scores, holdout_scores)
    m, n = int(np.size(forget_scores)), int(np.size(holdout_scores))
    se_null = auc_null_se(m, n)
    se = se_null if math.isnan(se_delong) else max(se_delong, se_null)
    z = _NORMAL.inv_cdf(1.0 - config.alpha)
    low, high = auc - z * se, auc + z * se
    decision: Decision
    if 0.5 - config.margin < low and high < 0.5 + config.margin:
        decision = "forgotten"
    elif low > 0.5:
        decision = "not_forgotten"
    elif high < 0.5:
        decision = "over_forgotten"
    else:
        decision = "inconclusive"
    return EquivalenceTest(decision=decision, auc=auc, se=se, se_delong=se_delong, se_null=se_null, low=low,
                           high=high, margin=config.margin, alpha=config.alpha, n=m, n_holdout=n,
                           expected_power=equivalence_power(m, n, config.margin, config.alpha))


@dataclass(frozen=True)
class PowerControl(_Serialisable):
    """Members vs held-out on the model before unlearning: passed ⇔ the AUC interval's lower bound > 0.5."""

    passed: bool
    auc: float
    ci: tuple[float, float]
    """The bootstrap interval (95 %)."""
    normal_low: float
    """Â − z_{0.975}·max(SE_DeLong, SE₀)."""
    n: int
    n_holdout: int
    set_name: str
    score: str


def power_control(auc: float, ci: tuple[float, float], *, n: int, n_holdout: int, se: float | None = None,
                  set_name: str = "members", score: str = "lira") -> PowerControl:
    """The power control from a set's AUC, its bootstrap interval and DeLong SE (``report.metrics("members")``)."""
    se_null = auc_null_se(n, n_holdout)
    spread = se_null if se is None or math.isnan(se) else max(se, se_null)
    normal_low = float(auc) - _NORMAL.inv_cdf(0.975) * spread
    return PowerControl(passed=bool(ci[0] > 0.5 and normal_low > 0.5), auc=float(auc),
                        ci=(float(ci[0]), float(ci[1])), normal_low=normal_low, n=int(n), n_holdout=int(n_holdout),
                        set_name=set_name, score=score)


@dataclass(frozen=True)
class MembershipVerdict(_Serialisable):
    """The verdict: the rule's decision unless the power control failed (then inconclusive, no audit power)."""

    verdict: Decision
    label: str
    """Human-readable: e.g. ``"forgotten (indistinguishable from never seen)"``."""
    reason: str
    power: PowerControl
    test: EquivalenceTest
    config: dict[str, Any]


_LABELS = {
    "forgotten": "forgotten (indistinguishable from never seen)",
    "over_forgotten": "over-forgotten (D_f scores as less familiar than never-seen data: detectable unlearning)",
    "not_forgotten": "not forgotten (D_f still scores as more familiar than never-seen data)",
    "inconclusive": "inconclusive",
}


def membership_verdict(forget_scores: ArrayLike, holdout_scores: ArrayLike, power: PowerControl,
                       config: VerdictConfig | None = None) -> MembershipVerdict:
    """The certificate's membership verdict from the after-unlearning scores and the before-unlearning power."""
    config = config or VerdictConfig()
    test = decide(forget_scores, holdout_scores, config)
    if not power.passed:
        return MembershipVerdict(verdict="inconclusive", label="inconclusive (no audit power)",
                                 reason=(f"power control failed: AUC({power.set_name} vs held-out) on the model before "
                                         f"unlearning is {power.auc:.3f}, interval [{power.ci[0]:.3f}, "
                                         f"{power.ci[1]:.3f}] does not exclude 0.5"),
                                 power=power, test=test, config=config.to_dict())
    reasons = {
        "forgotten": f"TOST interval [{test.low:.3f}, {test.high:.3f}] lies within 0.5 ± {config.margin}",
        "not_forgotten": f"TOST interval [{test.low:.3f}, {test.high:.3f}] lies above 0.5",
        "over_forgotten": f"TOST interval [{test.low:.3f}, {test.high:.3f}] lies below 0.5",
        "inconclusive": (f"TOST interval [{test.low:.3f}, {test.high:.3f}] neither within 0.5 ± {config.margin} nor "
                         f"clear of 0.5 ({test.n} vs {test.n_holdout} trajectories; P(forgotten | never seen) ≈ "
                         f"{test.expected_power:.2f})"),
    }
    return MembershipVerdict(verdict=test.decision, label=_LABELS[test.decision], reason=reasons[test.decision],
                             power=power, test=test, config=config.to_dict())


def verdict_from_reports(before: Any, after: Any, config: VerdictConfig | None = None,
                         forget_set: str = "forget") -> MembershipVerdict:
    """The verdict from two :class:`~rff_core.audit.membership.MembershipReport` s (before / after unlearning).

    ``before`` must hold the power set (``config.power_set``), ``after`` the ``forget_set``; both the held-out set.
    """
    config = config or VerdictConfig()
    metrics = before.metrics(config.power_set, config.score)
    power = power_control(metrics.auc, metrics.auc_ci, n=metrics.n, n_holdout=metrics.n_holdout, se=metrics.auc_se,
                          set_name=config.power_set, score=config.score)
    return membership_verdict(after.scores(forget_set, config.score), after.scores("holdout", config.score), power,
                              config)


@dataclass(frozen=True)
class ControlResult(_Serialisable):
    """A control the audit must pass: the rule's decision on a model whose answer is known."""

    name: str
    expected: Decision
    observed: Decision
    passed: bool
    test: EquivalenceTest


def _control(name: str, expected: Decision, report: Any, config: VerdictConfig | None, set_name: str) -> ControlResult:
    config = config or VerdictConfig()
    test = decide(report.scores(set_name, config.score), report.scores("holdout", config.score), config)
    return ControlResult(name=name, expected=expected, observed=test.decision, passed=test.decision == expected,
                         test=test)


def positive_control(report: Any, config: VerdictConfig | None = None, *, set_name: str = "forget") -> ControlResult:
    """A second model trained on the same data (another seed) must be judged to hold D_f (``not_forgotten``)."""
    return _control("positive", "not_forgotten", report, config, set_name)


def negative_control(report: Any, config: VerdictConfig | None = None, *, set_name: str = "forget") -> ControlResult:
    """Retrain (never trained on D_f) must be judged as never having seen it (``forgotten``)."""
    return _control("negative", "forgotten", report, config, set_name)


# ---------------------------------------------------------------------------------------------- behaviour
@dataclass(frozen=True)
class UtilityGate(_Serialisable):
    """Return after vs ``share`` × return before, judged with the Welch interval."""

    status: Literal["ok", "uncertain", "utility_loss", "insufficient_data"]
    flag: bool
    """True only for ``utility_loss``: the model's aliases must not move without a person's decision."""
    share: float
    mean_before: float
    mean_after: float
    contrast: ContrastInterval
    """μ_after − share·μ_before with its interval at level 1 − 2α."""


def _share_test(after: ArrayLike, before: ArrayLike, share: float, alpha: float) -> tuple[str, ContrastInterval]:
    contrast = welch_contrast(after, before, weight=share, level=1.0 - 2.0 * alpha)
    if math.isnan(contrast.se) or float(np.mean(before)) <= 0.0:
        return "insufficient_data", contrast
    if contrast.high < 0.0:
        return "below", contrast
    if contrast.low >= 0.0:
        return "above", contrast
    return "uncertain", contrast


def utility_gate(before_returns: ArrayLike, after_returns: ArrayLike,
                 config: VerdictConfig | None = None) -> UtilityGate:
    """``utility_loss`` when the return after is significantly below ``utility_share`` of the return before."""
    config = config or VerdictConfig()
    outcome, contrast = _share_test(after_returns, before_returns, config.utility_share, config.alpha)
    status = {"below": "utility_loss", "above": "ok"}.get(outcome, outcome)
    return UtilityGate(status=status, flag=status == "utility_loss", share=config.utility_share,  # type: ignore[arg-type]
                       mean_before=float(np.mean(before_returns)), mean_after=float(np.mean(after_returns)),
                       contrast=contrast)


def utility_from_metrics(before: Mapping[str, Any] | None, after: Mapping[str, Any] | None,
                         config: VerdictConfig | None = None) -> dict[str, Any] | None:
    """:func:`utility_gate` on two evaluation records (``rff_core.commands.evaluate_agent``'s dicts): normalised
    per-episode returns when both have them, else raw returns; None when either lacks per-episode returns. The
    dict adds ``scale`` (``normalized`` | ``raw``) to the gate's fields."""
    if not before or not after:
        return None
    normalised = before.get("episode_normalized") is not None and after.get("episode_normalized") is not None
    key = "episode_normalized" if normalised else "episode_returns"
    before_returns, after_returns = before.get(key), after.get(key)
    if not before_returns or not after_returns:
        return None
    gate = utility_gate(before_returns, after_returns, config)
    return {"scale": "normalized" if normalised else "raw", **gate.to_dict()}


@dataclass(frozen=True)
class BehaviourVerdict(_Serialisable):
    """Behaviour-level request: was the forget task's return suppressed, and at what cost to the others?"""

    verdict: Literal["suppressed", "not_suppressed", "collateral_damage"]
    suppression: str
    """``below`` (dropped by at least ρ), ``uncertain``, ``above`` or ``insufficient_data``."""
    retain: str
    """``below`` (below κ of before: damage), ``uncertain``, ``above`` or ``insufficient_data``."""
    forget_drop: ContrastInterval
    """μ_f,before − μ_f,after with its interval (the raw drop)."""
    suppression_contrast: ContrastInterval
    retain_change: ContrastInterval
    """μ_r,after − μ_r,before (the raw change)."""
    retain_contrast: ContrastInterval
    config: dict[str, Any]


def behaviour_verdict(forget_before: ArrayLike, forget_after: ArrayLike, retain_before: ArrayLike,
                      retain_after: ArrayLike, config: VerdictConfig | None = None) -> BehaviourVerdict:
    """``suppressed`` / ``not_suppressed`` / ``collateral_damage`` from per-episode returns (module docstring)."""
    config = config or VerdictConfig()
    level = 1.0 - 2.0 * config.alpha
    suppression, suppression_contrast = _share_test(forget_after, forget_before, 1.0 - config.min_drop_share,
                                                    config.alpha)
    retain, retain_contrast = _share_test(retain_after, retain_before, config.retain_share, config.alpha)
    if retain == "below":
        verdict = "collateral_damage"
    elif suppression == "below":
        verdict = "suppressed"
    else:
        verdict = "not_suppressed"
    return BehaviourVerdict(verdict=verdict, suppression=suppression, retain=retain,  # type: ignore[arg-type]
                            forget_drop=welch_contrast(forget_before, forget_after, level=level),
                            suppression_contrast=suppression_contrast,
                            retain_change=welch_contrast(retain_after, retain_before, level=level),
                            retain_contrast=retain_contrast, config=config.to_dict())
