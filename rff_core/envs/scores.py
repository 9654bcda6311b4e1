"""Normalised returns: D4RL reference scores for the single-task suites, per-task ranges for the others.

Single-task suites (D4RL convention, scaled to 0–100 as papers report it)::

    normalized_score(R) = 100 · (R − REF_MIN) / (REF_MAX − REF_MIN)

with D4RL's ``REF_MIN_SCORE`` (random policy) and ``REF_MAX_SCORE`` (expert policy) of the v0 datasets,
which D4RL reuses for v1 and v2:

===========  ============  ========
env          REF_MIN       REF_MAX
===========  ============  ========
hopper       −20.272305    3234.3
halfcheetah  −280.178953   12135.0
walker2d     1.629008      4592.3
ant          −325.6        3879.7
===========  ============  ========

These were measured on the v2 envs with 1000-step episodes; applying them to gymnasium v5 returns is
the usual practice but the v5 dynamics are not bit-identical, so treat them as a convention.

Multi-task suites have no D4RL reference (Prompt-DT and MACAW report raw returns). Following Meta-DT's
per-task ``return_scale = [min, max]``, :class:`TaskReturnRange` holds, per task, the minimum and
maximum episode return found in the behaviour data and maps a return to::

    normalize(k, R) = 100 · (R − min_k) / (max_k − min_k)

Choices:
- Scores are not clipped: below-random or above-expert returns give < 0 or > 100, as in D4RL.
- Scalars give a ``float``; arrays give an ``np.ndarray`` of the same shape (float64).
- A degenerate range (``max_k == min_k``, e.g. one episode) is allowed in the table, so the data
  package can record it, but :meth:`TaskReturnRange.normalize` refuses it with a ``ValueError`` naming
  the task instead of dividing by zero.
- ``to_dict`` is JSON-ready (task keys become strings); ``from_dict`` accepts string or int keys.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from rff_core.envs.registry import get_suite

__all__ = ["D4RL_REF_SCORES", "TaskReturnRange", "normalized_score"]

D4RL_REF_SCORES: MappingProxyType[str, tuple[float, float]] = MappingProxyType(
    {
        "hopper": (-20.272305, 3234.3),
        "halfcheetah": (-280.178953, 12135.0),
        "walker2d": (1.629008, 4592.3),
        "ant": (-325.6, 3879.7),
    }
)
"""``d4rl_key → (REF_MIN_SCORE, REF_MAX_SCORE)``."""


def _scale(raw_return: float | np.ndarray, low: float, high: float) -> float | np.ndarray:
    score = 100.0 * (np.asarray(raw_return, dtype=np.float64) - low) / (high - low)
    return float(score) if score.ndim == 0 else score


def normalized_score(suite_name: str, raw_return: float | np.ndarray) -> float | np.ndarray:
    """D4RL normalised score on the 0–100 scale of an undiscounted episode return (or array of them).

    ``suite_name`` is a suite short name or gym id (see :func:`rff_core.envs.get_suite`); suites
    without a D4RL reference raise ``ValueError`` (use :class:`TaskReturnRange` for those).
    """
    suite = get_suite(suite_name)
    if suite.d4rl_key is None:
        raise ValueError(
            f"suite {suite.name!r} has no D4RL reference score (suites with one: "
            f"{', '.join(sorted(D4RL_REF_SCORES))}); normalise multi-task returns with TaskReturnRange"
        )
    low, high = D4RL_REF_SCORES[suite.d4rl_key]
    return _scale(raw_return, low, high)


@dataclass(frozen=True)
class TaskReturnRange:
    """Per-task [min, max] of the behaviour data's episode returns, for 0–100 normalisation."""

    tasks: tuple[int, ...]
    """Task indices covered, ascending."""
    min_returns: tuple[float, ...]
    """``min_returns[i]`` is the lowest episode return of task ``tasks[i]``."""
    max_returns: tuple[float, ...]
    """``max_returns[i]`` is the highest episode return of task ``tasks[i]``."""

    def __post_init__(self) -> None:
        if not len(self.tasks) == len(self.min_returns) == len(self.max_returns):
            raise ValueError("tasks, min_returns and max_returns must have the same length")
        if not self.tasks:
            raise ValueError("TaskReturnRange needs at least one task")
        if any(b <= a for a, b in zip(self.tasks, self.tasks[1:], strict=False)):
            raise ValueError(f"task indices must be unique and ascending, got {self.tasks}")
        for task, low, high in zip(self.tasks, self.min_returns, self.max_returns, strict=True):
            if not (math.isfinite(low) and math.isfinite(high)):
                raise ValueError(f"task {task}: return range [{low}, {high}] is not finite")
            if high < low:
                raise ValueError(f"task {task}: max return {high} is below min return {low}")

    @classmethod
    def from_returns(cls, returns: Mapping[int, Iterable[float]]) -> TaskReturnRange:
        """Build from ``task → episode returns`` (each task needs at least one return)."""
        tasks, lows, highs = [], [], []
        for task in sorted(returns):
            values = np.asarray(list(returns[task]), dtype=np.float64)
            if values.size == 0:
                raise ValueError(f"task {task} has no episode returns")
            tasks.append(int(task))
            lows.append(float(values.min()))
            highs.append(float(values.max()))
        return cls(tuple(tasks), tuple(lows), tuple(highs))

    def range_of(self, task: int) -> tuple[float, float]:
        """``(min, max)`` episode return of ``task``; ``ValueError`` listing known tasks if absent."""
        try:
            i = self.tasks.index(int(task))
        except ValueError:
            raise ValueError(f"task {task} has no return range; known tasks: {list(self.tasks)}") from None
        return self.min_returns[i], self.max_returns[i]

    def normalize(self, task: int, raw_return: float | np.ndarray) -> float | np.ndarray:
        """``100 · (R − min) / (max − min)`` for ``task``; ``ValueError`` if its range is degenerate."""
        low, high = self.range_of(task)
        if high == low:
            raise ValueError(f"task {task}: degenerate return range (min == max == {low}); cannot normalise")
        return _scale(raw_return, low, high)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form: ``{"ranges": {"<task>": [min, max], ...}}``."""
        return {
            "ranges": {
                str(t): [lo, hi]
                for t, lo, hi in zip(self.tasks, self.min_returns, self.max_returns, strict=True)
            }
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TaskReturnRange:
        """Inverse of :meth:`to_dict`."""
        ranges = {int(t): (float(lo), float(hi)) for t, (lo, hi) in data["ranges"].items()}
        tasks = tuple(sorted(ranges))
        return cls(tasks, tuple(ranges[t][0] for t in tasks), tuple(ranges[t][1] for t in tasks))
