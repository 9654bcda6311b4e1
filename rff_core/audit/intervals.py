"""Interval estimates for membership audits and verdicts: AUC (DeLong and bootstrap), TPR at a fixed FPR, Welch.

A membership score s (higher = more member-like) is compared between a set X = (x₁…x_m) (e.g. D_f) and the
held-out non-members Y = (y₁…y_n):

    ψ(x, y)   = 1[x > y] + ½·1[x = y]
    AUC       = (1 / mn) Σᵢ Σⱼ ψ(xᵢ, yⱼ)                       (Mann–Whitney; = stats.mann_whitney_auc)
    DeLong    V₁₀(xᵢ) = (1/n) Σⱼ ψ(xᵢ, yⱼ),  V₀₁(yⱼ) = (1/m) Σᵢ ψ(xᵢ, yⱼ)
              Var̂(AUC) = s²(V₁₀)/m + s²(V₀₁)/n                 (s²: sample variance, ddof 1; needs m, n ≥ 2)
    null SE   SE₀ = sqrt((m + n + 1) / (12 mn))                  (exact SD of the AUC when X, Y are exchangeable
                                                                  and continuous: the Mann–Whitney U variance)
    TPR@FPR f thresholdₖ = the (k+1)-th largest y, k = ⌊f·n⌋;  TPR = (1/m) Σᵢ 1[xᵢ > threshold]
              (so at most k non-members lie above it: the achieved FPR is ≤ f; the smallest non-zero FPR an
              n-trajectory held-out set can resolve is 1/n)
    bootstrap B replicates resample X and Y independently with replacement (over trajectories, never over
              transitions: the trajectory is the unit a request names); the interval is the percentile
              interval [q_{(1−level)/2}, q_{(1+level)/2}] of the replicated statistic
    Welch     for a linear contrast c = μ_a − w·μ_b of two means: ĉ = ā − w·b̄, SE² = s_a²/n_a + w²s_b²/n_b,
              ν = SE⁴ / ((s_a²/n_a)²/(n_a−1) + (w²s_b²/n_b)²/(n_b−1)) (Welch–Satterthwaite), t-quantiles at ν

Symbols ↔ code names: X ``positives``, Y ``negatives``, B ``n_boot``, f ``fpr``, level ``level``, w ``weight``.

Departures / gap fills:

1. The bootstrap replicates of the AUC are computed from multinomial counts over the sorted negatives
   (O(B·(m + n)) per replicate set, not O(B·m·n)); the result equals resampling and recomputing.
2. A statistic that is undefined (DeLong with m < 2 or n < 2; Welch with fewer than 2 episodes per side) is NaN,
   never a guess; callers turn NaN into "inconclusive".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats as sps

__all__ = [
    "ContrastInterval",
    "auc_null_se",
    "bootstrap_auc_tpr",
    "delong_auc",
    "mean_interval",
    "tpr_at_fpr",
    "welch_contrast",
]

ArrayLike = Sequence[float] | np.ndarray


def _vector(values: ArrayLike, what: str) -> np.ndarray:
    out = np.asarray(values, dtype=np.float64).reshape(-1)
    if out.size == 0:
        raise ValueError(f"{what} must not be empty")
    if not np.isfinite(out).all():
        raise ValueError(f"{what} must be finite")
    return out


def _placements(pos: np.ndarray, neg_sorted: np.ndarray) -> np.ndarray:
    """V₁₀·n for every positive: #negatives below it + ½ #equal."""
    left = np.searchsorted(neg_sorted, pos, side="left")
    right = np.searchsorted(neg_sorted, pos, side="right")
    return left + 0.5 * (right - left)


def delong_auc(positives: ArrayLike, negatives: ArrayLike) -> tuple[float, float]:
    """(AUC, DeLong standard error); the SE is NaN when either side has fewer than 2 scores."""
    pos = _vector(positives, "positives")
    neg = _vector(negatives, "negatives")
    m, n = pos.size, neg.size
    v10 = _placements(pos, np.sort(neg)) / n
    auc = float(v10.mean())
    if m < 2 or n < 2:
        return auc, math.nan
    # V₀₁(y) = #positives above y + ½ #equal, over m
    pos_sorted = np.sort(pos)
    below_or_equal = np.searchsorted(pos_sorted, neg, side="right")
    below = np.searchsorted(pos_sorted, neg, side="left")
    v01 = ((m - below_or_equal) + 0.5 * (below_or_equal - below)) / m
    var = float(v10.var(ddof=1) / m + v01.var(ddof=1) / n)
    return auc, math.sqrt(max(var, 0.0))


def auc_null_se(m: int, n: int) -> float:
    """SD of the AUC of m vs n exchangeable continuous scores: sqrt((m + n + 1) / (12 mn))."""
    if m < 1 or n < 1:
        raise ValueError(f"set sizes must be >= 1, got {m}, {n}")
    return math.sqrt((m + n + 1) / (12.0 * m * n))


def _threshold_index(n: int, fpr: float) -> int:
    if not 0.0 <= fpr < 1.0:
        raise ValueError(f"fpr must be in [0, 1), got {fpr!r}")
    return min(math.floor(fpr * n + 1e-9), n - 1)


def tpr_at_fpr(positives: ArrayLike, negatives: ArrayLike, fpr: float) -> float:
    """Fraction of positives above the (⌊fpr·n⌋+1)-th largest negative (achieved FPR ≤ ``fpr``)."""
    pos = _vector(positives, "positives")
    neg = _vector(negatives, "negatives")
    k = _threshold_index(neg.size, fpr)
    threshold = np.sort(neg)[::-1][k]
    return float((pos > threshold).mean())


def _counts(rng: np.random.Generator, size: int, n_boot: int) -> np.ndarray:
    draws = rng.integers(0, size, size=(n_boot, size))
    flat = (np.arange(n_boot)[:, None] * size + draws).reshape(-1)
    return np.bincount(flat, minlength=n_boot * size).reshape(n_boot, size).astype(np.float64)


def bootstrap_auc_tpr(
    positives: ArrayLike,
    negatives: ArrayLike,
    fprs: Sequence[float],
    *,
    n_boot: int,
    seed: int,
    level: float = 0.95,
) -> dict[str, tuple[float, float]]:
    """Percentile intervals of the AUC and of TPR@each FPR under resampling of both sets (trajectories).

    Returns ``{"auc": (lo, hi), "tpr@0.01": (lo, hi), ...}``; the draws come from ``default_rng(seed)`` only.
    """
    pos = _vector(positives, "positives")
    neg = _vector(negatives, "negatives")
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    m, n = pos.size, neg.size
    rng = np.random.default_rng(seed)
    count_pos = _counts(rng, m, n_boot)
    neg_order = np.argsort(neg, kind="stable")
    neg_sorted = neg[neg_order]
    count_neg = _counts(rng, n, n_boot)[:, neg_order]
    cumulative = np.concatenate([np.zeros((n_boot, 1)), np.cumsum(count_neg, axis=1)], axis=1)
    left = np.searchsorted(neg_sorted, pos, side="left")
    right = np.searchsorted(neg_sorted, pos, side="right")
    below = cumulative[:, left] + 0.5 * (cumulative[:, right] - cumulative[:, left])  # [B, m]
    aucs = (count_pos * below).sum(axis=1) / (m * n)
    lo_q, hi_q = (1.0 - level) / 2.0, (1.0 + level) / 2.0
    out = {"auc": (float(np.quantile(aucs, lo_q)), float(np.quantile(aucs, hi_q)))}
    # thresholds: the (k+1)-th largest resampled negative = the first sorted value whose count from the top
    # exceeds k
    from_top = np.cumsum(count_neg[:, ::-1], axis=1)  # [B, n], descending order of value
    desc = neg_sorted[::-1]
    pos_order = np.argsort(pos, kind="stable")
    pos_sorted = pos[pos_order]
    count_pos_sorted = count_pos[:, pos_order]
    cum_pos = np.concatenate([np.zeros((n_boot, 1)), np.cumsum(count_pos_sorted, axis=1)], axis=1)
    for fpr in fprs:
        k = _threshold_index(n, float(fpr))
        thresholds = desc[np.argmax(from_top > k, axis=1)]
        above_from = np.searchsorted(pos_sorted, thresholds, side="right")  # positives > threshold
        tprs = (m - cum_pos[np.arange(n_boot), above_from]) / m
        out[f"tpr@{float(fpr):g}"] = (float(np.quantile(tprs, lo_q)), float(np.quantile(tprs, hi_q)))
    return out


@dataclass(frozen=True)
class ContrastInterval:
    """ĉ = ā − w·b̄ with its Welch standard error, degrees of freedom and two-sided interval."""

    estimate: float
    se: float
    df: float
    level: float
    low: float
    high: float
    n_a: int
    n_b: int


def welch_contrast(a: ArrayLike, b: ArrayLike, *, weight: float = 1.0, level: float = 0.95) -> ContrastInterval:
    """Welch interval for μ_a − w·μ_b (NaN SE / bounds with fewer than 2 values on a side)."""
    xa = _vector(a, "a")
    xb = _vector(b, "b")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    estimate = float(xa.mean() - weight * xb.mean())
    if xa.size < 2 or xb.size < 2:
        return ContrastInterval(estimate, math.nan, math.nan, level, math.nan, math.nan, xa.size, xb.size)
    va = float(xa.var(ddof=1)) / xa.size
    vb = weight * weight * float(xb.var(ddof=1)) / xb.size
    se = math.sqrt(va + vb)
    if se == 0.0:
        return ContrastInterval(estimate, 0.0, math.inf, level, estimate, estimate, xa.size, xb.size)
    df = (va + vb) ** 2 / (va * va / (xa.size - 1) + vb * vb / (xb.size - 1))
    t = float(sps.t.ppf((1.0 + level) / 2.0, df))
    return ContrastInterval(estimate, se, df, level, estimate - t * se, estimate + t * se, xa.size, xb.size)


def mean_interval(values: ArrayLike, level: float = 0.95) -> tuple[float, float] | None:
    """Student-t interval of the mean of ``values`` at ``level`` (None for fewer than 2 values); the evaluations'
    ``ci95_mean_return`` and the evidence plots' error bars."""
    x = np.asarray([float(v) for v in np.ravel(np.asarray(values, dtype=object)) if v is not None], dtype=np.float64)
    if x.size < 2:
        return None
    mean = float(x.mean())
    half = float(sps.t.ppf((1.0 + level) / 2.0, x.size - 1)) * float(x.std(ddof=1)) / math.sqrt(x.size)
    return (mean - half, mean + half)
