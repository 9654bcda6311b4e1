"""The verdict rule and its intervals, checked by seeded Monte Carlo where the truth is known.

Scores are simulated: held-out non-members ~ N(0, 1); D_f ~ N(μ, 1), whose true AUC against them is Φ(μ/√2).
"""

from __future__ import annotations

import json
import math
from statistics import NormalDist

import numpy as np
import pytest

from rff_core.audit.intervals import auc_null_se, bootstrap_auc_tpr, delong_auc, tpr_at_fpr, welch_contrast
from rff_core.audit.stats import mann_whitney_auc
from rff_core.audit.verdict import (
    VerdictConfig,
    behaviour_verdict,
    decide,
    equivalence_power,
    membership_verdict,
    power_control,
    utility_gate,
)

SIMS = 1000


def _shift(auc: float) -> float:
    """μ with Φ(μ/√2) = auc."""
    return math.sqrt(2.0) * NormalDist().inv_cdf(auc)


def _rates(mu: float, m: int, n: int, config: VerdictConfig, seed: int) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    decisions = [decide(rng.normal(mu, 1.0, m), rng.normal(0.0, 1.0, n), config).decision for _ in range(SIMS)]
    return {d: decisions.count(d) / SIMS for d in ("forgotten", "not_forgotten", "over_forgotten", "inconclusive")}


def _mc_bound(p: float) -> float:
    """p plus three Monte Carlo standard errors."""
    return p + 3.0 * math.sqrt(p * (1.0 - p) / SIMS)


@pytest.mark.parametrize("side", [+1, -1])
def test_forgotten_at_most_alpha_when_df_differs_by_the_margin(side: int) -> None:
    config = VerdictConfig(margin=0.15, alpha=0.05)
    at_margin = _rates(_shift(0.5 + side * config.margin), 60, 60, config, seed=1 + side)
    beyond = _rates(_shift(0.5 + side * (config.margin + 0.05)), 60, 60, config, seed=5 + side)
    assert at_margin["forgotten"] <= _mc_bound(config.alpha)
    assert beyond["forgotten"] <= _mc_bound(config.alpha) and beyond["forgotten"] < at_margin["forgotten"] + 0.01
    # beyond the margin the rule mostly says which way D_f differs
    expected = "not_forgotten" if side > 0 else "over_forgotten"
    assert beyond[expected] > 0.5


def test_forgotten_as_often_as_documented_when_exchangeable() -> None:
    for m, n, margin in ((60, 60, 0.15), (30, 40, 0.25)):
        config = VerdictConfig(margin=margin, alpha=0.05)
        rates = _rates(0.0, m, n, config, seed=m + n)
        documented = equivalence_power(m, n, margin, config.alpha)
        assert 0.6 < documented < 0.98
        assert abs(rates["forgotten"] - documented) < 4.0 * math.sqrt(documented * (1 - documented) / SIMS) + 0.02
        # and exchangeable data is called different at most at α per side
        assert rates["not_forgotten"] <= _mc_bound(config.alpha)
        assert rates["over_forgotten"] <= _mc_bound(config.alpha)


def test_tiny_forget_sets_are_never_called_forgotten() -> None:
    rng = np.random.default_rng(0)
    config = VerdictConfig()
    for m in (1, 2, 4):
        assert equivalence_power(m, 100, config.margin, config.alpha) == 0.0
        test = decide(rng.normal(size=m), rng.normal(size=100), config)
        assert test.decision != "forgotten"
    # a single trajectory far above every held-out one is still "not forgotten" (a level-α test of AUC = 0.5)
    single = decide([10.0], rng.normal(size=200), config)
    assert single.decision == "not_forgotten" and math.isnan(single.se_delong) and single.se == single.se_null


def test_bootstrap_interval_covers_the_true_auc_near_95_percent() -> None:
    rng = np.random.default_rng(7)
    mu, m, n, sims = 0.6, 40, 50, 300
    true_auc = NormalDist().cdf(mu / math.sqrt(2.0))
    hits = 0
    for s in range(sims):
        lo, hi = bootstrap_auc_tpr(rng.normal(mu, 1.0, m), rng.normal(0.0, 1.0, n), (), n_boot=400, seed=s)["auc"]
        hits += lo <= true_auc <= hi
    coverage = hits / sims
    assert 0.90 <= coverage <= 0.985, coverage


def test_interval_primitives_against_brute_force() -> None:
    rng = np.random.default_rng(3)
    pos, neg = np.round(rng.normal(0.5, 1, 13), 1), np.round(rng.normal(0, 1, 9), 1)  # rounded: ties
    auc, se = delong_auc(pos, neg)
    psi = (pos[:, None] > neg[None, :]) + 0.5 * (pos[:, None] == neg[None, :])
    assert auc == pytest.approx(mann_whitney_auc(pos, neg))
    brute_var = psi.mean(1).var(ddof=1) / 13 + psi.mean(0).var(ddof=1) / 9
    assert se == pytest.approx(math.sqrt(brute_var))
    # TPR@FPR: at most ⌊f·n⌋ negatives above the threshold
    assert tpr_at_fpr(pos, neg, 0.2) == pytest.approx(float((pos > np.sort(neg)[::-1][1]).mean()))
    assert tpr_at_fpr([5.0, -5.0], [0.0, 1.0], 0.0) == 0.5
    # the vectorised bootstrap equals resampling and recomputing with the same draws
    boot = bootstrap_auc_tpr(pos, neg, (0.2,), n_boot=200, seed=11)
    draws = np.random.default_rng(11)
    ip, ineg = draws.integers(0, 13, (200, 13)), draws.integers(0, 9, (200, 9))
    aucs = [mann_whitney_auc(pos[ip[b]], neg[ineg[b]]) for b in range(200)]
    tprs = [tpr_at_fpr(pos[ip[b]], neg[ineg[b]], 0.2) for b in range(200)]
    assert boot["auc"] == pytest.approx(tuple(np.quantile(aucs, [0.025, 0.975])))
    assert boot["tpr@0.2"] == pytest.approx(tuple(np.quantile(tprs, [0.025, 0.975])))
    assert auc_null_se(10, 10) == pytest.approx(math.sqrt(21 / 1200))
    contrast = welch_contrast([1.0, 2.0, 3.0], [2.0, 4.0], weight=0.5)
    assert contrast.estimate == pytest.approx(2.0 - 1.5) and contrast.low < contrast.estimate < contrast.high


def test_no_power_means_inconclusive_whatever_the_scores() -> None:
    rng = np.random.default_rng(0)
    holdout = rng.normal(size=200)
    never_seen = rng.normal(size=200)  # would be "forgotten"
    assert decide(never_seen, holdout).decision == "forgotten"
    weak = power_control(0.53, (0.47, 0.60), n=50, n_holdout=200)
    verdict = membership_verdict(never_seen, holdout, weak)
    assert not weak.passed and verdict.verdict == "inconclusive" and "no audit power" in verdict.label
    # two members above three held-out trajectories: the bootstrap says [1, 1], which is no evidence of power
    assert not power_control(1.0, (1.0, 1.0), n=2, n_holdout=3, se=0.0).passed
    strong = power_control(0.8, (0.71, 0.88), n=50, n_holdout=200)
    assert membership_verdict(never_seen, holdout, strong).verdict == "forgotten"
    assert membership_verdict(rng.normal(2.0, 1.0, 200), holdout, strong).verdict == "not_forgotten"
    over = membership_verdict(rng.normal(-2.0, 1.0, 200), holdout, strong)
    assert over.verdict == "over_forgotten" and "less familiar" in over.label
    decoded = json.loads(json.dumps(over.to_dict(), allow_nan=False))
    assert decoded["test"]["decision"] == "over_forgotten" and decoded["power"]["passed"] is True


def test_behaviour_and_utility_rules() -> None:
    rng = np.random.default_rng(0)
    retain_before = rng.normal(80.0, 2.0, 10)
    forget_before = rng.normal(80.0, 2.0, 10)
    suppressed = behaviour_verdict(forget_before, rng.normal(10.0, 2.0, 10), retain_before, rng.normal(79.0, 2.0, 10))
    assert suppressed.verdict == "suppressed" and suppressed.forget_drop.low > 60
    unchanged = behaviour_verdict(forget_before, rng.normal(78.0, 2.0, 10), retain_before, rng.normal(80.0, 2.0, 10))
    assert unchanged.verdict == "not_suppressed"
    damaged = behaviour_verdict(forget_before, rng.normal(10.0, 2.0, 10), retain_before, rng.normal(40.0, 2.0, 10))
    assert damaged.verdict == "collateral_damage" and damaged.retain == "below"
    json.dumps(damaged.to_dict(), allow_nan=False)

    # the user's report: normalised return 25.2 → 8.6 in one request
    loss = utility_gate([25.0, 25.6, 24.9], [8.1, 9.0, 8.7])
    assert loss.status == "utility_loss" and loss.flag
    kept = utility_gate([25.0, 25.6, 24.9], [25.3, 24.8, 25.9])
    assert kept.status == "ok" and not kept.flag
    noisy = utility_gate([25.0, 5.0, 45.0], [20.0, 2.0, 40.0])
    assert noisy.status == "uncertain" and not noisy.flag
    assert utility_gate([25.0], [1.0]).status == "insufficient_data"
    assert utility_gate([-3.0, -2.0], [-9.0, -8.0]).status == "insufficient_data"
    json.dumps(loss.to_dict(), allow_nan=False)


def test_config_is_validated() -> None:
    with pytest.raises(ValueError):
        VerdictConfig(margin=0.0)
    with pytest.raises(ValueError):
        VerdictConfig(alpha=0.6)
    with pytest.raises(ValueError):
        VerdictConfig(utility_share=1.5)
