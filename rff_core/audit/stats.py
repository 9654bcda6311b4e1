"""Decision statistics shared by the auditors: the reference's Grubbs-like outlier test, W1, and AUC.

* Outlier test (TrajAuditor, anchors §2.5), for a target distance d and n null distances d₁…dₙ:

      G      = |d − mean(dᵢ)| / std(dᵢ)                       (np.std, ddof = 0)
      G_crit = t.isf(α / (2n), n − 2) · sqrt((n − 1) / (n·(n − 2)))
      outlier ⇔ G > G_crit

  With n = 20 and α = 1e-4 the critical value is ≈ 1.471 (t ≈ 6.40). This is the reference's formula, not
  the textbook Grubbs value ((n − 1)/√n)·sqrt(t²/(n − 2 + t²)) ≈ 3.54: a much looser threshold.
  Gap fill: when every null distance is the same (std = 0) the reference divides by zero; here G = 0 when
  d equals that value and +inf otherwise.
  The reference's test is two-sided (``abs``): a target list much *closer* to the shadows' mean list than
  the shadows themselves is also an outlier (= "forgotten"). ``tail="greater"`` is the one-sided variant in
  the direction that means forgotten (farther from the reference than the shadows):

      G      = (d − mean(dᵢ)) / std(dᵢ)                        (signed; ±inf / 0 when std = 0)
      G_crit = t.isf(α / n, n − 2) · sqrt((n − 1) / (n·(n − 2)))   (the same formula with α/n for α/(2n))
* ``wasserstein_1``: ``scipy.stats.wasserstein_distance`` between two 1-D samples (the reference's call).
* ``mann_whitney_auc``: P(X > Y) + ½·P(X = Y) for X from ``positives`` and Y from ``negatives``, i.e. the
  Mann–Whitney U of the positives divided by n₊·n₋, computed from mid-ranks (ties get the average rank):

      AUC = (Σ rank(positives) − n₊(n₊ + 1)/2) / (n₊·n₋)
* Thresholds for a membership score (higher = more member-like): the q-quantile of the non-members'
  scores, or the score that maximises balanced accuracy between members and non-members.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np
from scipy import stats as sps

__all__ = [
    "OutlierTail",
    "balanced_accuracy_threshold",
    "grubbs_critical_value",
    "grubbs_statistic",
    "mann_whitney_auc",
    "quantile_threshold",
    "wasserstein_1",
]


OutlierTail = Literal["two-sided", "greater"]
"""``two-sided``: the reference's |d − mean| test; ``greater``: only d above the null mean can be an outlier."""


def _check_tail(tail: str) -> None:
    if tail not in ("two-sided", "greater"):
        raise ValueError(f"tail must be 'two-sided' or 'greater', got {tail!r}")


def grubbs_critical_value(n: int, alpha: float, tail: OutlierTail = "two-sided") -> float:
    """The reference's critical value t.isf(α/(2n), n−2)·sqrt((n−1)/(n(n−2))) for n null distances.

    ``tail="greater"`` uses α/n in place of α/(2n) (the one-sided test of :func:`grubbs_statistic`).
    """
    _check_tail(tail)
    if n < 3:
        raise ValueError(f"the outlier test needs n >= 3 null distances, got {n}")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
    t_value = float(sps.t.isf(alpha / ((2 if tail == "two-sided" else 1) * n), n - 2))
    return t_value * math.sqrt((n - 1) / (n * (n - 2)))


def grubbs_statistic(
    distance: float, null_distances: Sequence[float] | np.ndarray, tail: OutlierTail = "two-sided"
) -> tuple[float, float, float]:
    """(G, mean(dᵢ), std(dᵢ)) with np.std's ddof = 0.

    two-sided: G = |d − mean| / std, 0 / +inf when the null spread is zero; greater: G = (d − mean) / std,
    0 / ±inf (by the sign of d − mean) when it is zero.
    """
    _check_tail(tail)
    null = np.asarray(null_distances, dtype=np.float64)
    if null.ndim != 1 or null.size == 0:
        raise ValueError(f"null_distances must be a non-empty 1-D sequence, got shape {null.shape}")
    mean = float(null.mean())
    std = float(null.std())
    gap = float(distance) - mean
    if tail == "two-sided":
        gap = abs(gap)
    if std > 0.0:
        return gap / std, mean, std
    return (0.0 if gap == 0.0 else math.copysign(math.inf, gap)), mean, std


def wasserstein_1(u: Sequence[float] | np.ndarray, v: Sequence[float] | np.ndarray) -> float:
    """1-D Wasserstein distance between the empirical distributions of ``u`` and ``v``."""
    return float(sps.wasserstein_distance(np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)))


def mann_whitney_auc(positives: Sequence[float] | np.ndarray, negatives: Sequence[float] | np.ndarray) -> float:
    """P(X > Y) + ½·P(X = Y), X ~ ``positives``, Y ~ ``negatives`` (both non-empty), via mid-ranks."""
    pos = np.asarray(positives, dtype=np.float64).reshape(-1)
    neg = np.asarray(negatives, dtype=np.float64).reshape(-1)
    if pos.size == 0 or neg.size == 0:
        raise ValueError("the AUC needs at least one positive and one negative score")
    if not (np.isfinite(pos).all() and np.isfinite(neg).all()):
        raise ValueError("AUC scores must be finite")
    ranks = sps.rankdata(np.concatenate([pos, neg]), method="average")
    u_statistic = float(ranks[: pos.size].sum()) - pos.size * (pos.size + 1) / 2.0
    return u_statistic / (pos.size * neg.size)


def quantile_threshold(non_member_scores: Sequence[float] | np.ndarray, q: float) -> float:
    """The q-quantile (linear interpolation) of the non-members' scores; "member" means score > it."""
    scores = np.asarray(non_member_scores, dtype=np.float64)
    if scores.size == 0:
        raise ValueError("a quantile threshold needs at least one non-member score")
    if not 0.0 <= q <= 1.0:
        raise ValueError(f"q must be in [0, 1], got {q!r}")
    return float(np.quantile(scores, q))


def balanced_accuracy_threshold(
    member_scores: Sequence[float] | np.ndarray, non_member_scores: Sequence[float] | np.ndarray
) -> float:
    """The threshold t ("member" ⇔ score > t) maximising ½(TPR + TNR); ties go to the smallest t.

    Candidates are every observed score and −inf (everything a member).
    """
    members = np.asarray(member_scores, dtype=np.float64)
    non_members = np.asarray(non_member_scores, dtype=np.float64)
    if members.size == 0 or non_members.size == 0:
        raise ValueError("a balanced threshold needs members and non-members")
    candidates = np.concatenate([[-np.inf], np.unique(np.concatenate([members, non_members]))])
    tpr = (members[None, :] > candidates[:, None]).mean(axis=1)
    tnr = (non_members[None, :] <= candidates[:, None]).mean(axis=1)
    return float(candidates[int(np.argmax(tpr + tnr))])
