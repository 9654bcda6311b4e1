"""Behaviour-level evaluation: return changes on retained vs forgotten tasks, and state-visitation plots.

    ΔR_r = R̄_r(before) − R̄_r(after)     mean return over the retained tasks; lower is better (Table 3)
    ΔR_f = R̄_f(before) − R̄_f(after)     mean return over the forgotten tasks; higher is better

The densities are 2-D histograms of the torso's planar position over evaluation episodes (recorded by
:func:`rff_core.evaluation.evaluate_policy` with ``record_positions=True``), one panel per policy, as in the
paper's Figs. 1 (Ant-Dir, x–y) and 4 (Cheetah-Dir, x over time, since the cheetah moves on a line).
Rendering uses matplotlib's non-interactive Agg backend, so it works on a headless machine.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from rff_core.evaluation import EvaluationResult

__all__ = ["ReturnDelta", "plot_visitation", "return_delta"]


@dataclass(frozen=True)
class ReturnDelta:
    """Mean returns before/after unlearning on retained and forgotten tasks, and their drops."""

    retain_before: float
    retain_after: float
    forget_before: float
    forget_after: float

    @property
    def delta_retain(self) -> float:
        return self.retain_before - self.retain_after

    @property
    def delta_forget(self) -> float:
        return self.forget_before - self.forget_after

    def to_dict(self) -> dict[str, float]:
        return {**asdict(self), "delta_retain": self.delta_retain, "delta_forget": self.delta_forget}


def _mean_over(result: EvaluationResult, tasks: Sequence[int]) -> float:
    missing = [t for t in tasks if t not in result.per_task]
    if missing:
        raise ValueError(f"evaluation of {result.suite} has no episodes for task(s) {missing}")
    return float(np.mean([result.per_task[t] for t in tasks]))


def return_delta(before: EvaluationResult, after: EvaluationResult, forget_tasks: Sequence[int]) -> ReturnDelta:
    """ΔR_r and ΔR_f between two evaluations over the same tasks; ``forget_tasks`` are the unlearned ones."""
    forget = sorted(set(forget_tasks))
    retain = sorted(set(before.per_task) - set(forget))
    if not forget or not retain:
        raise ValueError(f"need at least one forgotten and one retained task, got forget={forget}, retain={retain}")
    return ReturnDelta(
        retain_before=_mean_over(before, retain),
        retain_after=_mean_over(after, retain),
        forget_before=_mean_over(before, forget),
        forget_after=_mean_over(after, forget),
    )


def _panel_points(result: EvaluationResult, planar: bool) -> np.ndarray:
    rows = []
    for episode in result.episodes:
        if not episode.positions:
            continue
        pos = np.asarray(episode.positions, dtype=np.float64)
        # the cheetah moves along x only: plot x against time instead of x against height
        rows.append(pos if planar else np.column_stack([pos[:, 0], np.arange(len(pos), dtype=np.float64)]))
    if not rows:
        raise ValueError(f"evaluation of {result.suite} recorded no positions (use record_positions=True)")
    return np.concatenate(rows)


def plot_visitation(
    results: Mapping[str, EvaluationResult], path: str | Path, *, title: str = "", bins: int = 60
) -> Path:
    """One density panel per labelled evaluation, on shared axes; written as a PNG to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not results:
        raise ValueError("plot_visitation needs at least one evaluation")
    planar = next(iter(results.values())).suite.startswith("ant")
    points = {label: _panel_points(r, planar) for label, r in results.items()}
    stacked = np.concatenate(list(points.values()))
    lo, hi = stacked.min(axis=0), stacked.max(axis=0)
    span = np.where(hi > lo, hi - lo, 1.0)
    extent = [[lo[0] - 0.05 * span[0], hi[0] + 0.05 * span[0]], [lo[1] - 0.05 * span[1], hi[1] + 0.05 * span[1]]]
    fig, axes = plt.subplots(1, len(points), figsize=(3.2 * len(points), 3.2), squeeze=False)
    for ax, (label, pts) in zip(axes[0], points.items(), strict=True):
        hist, xe, ye = np.histogram2d(pts[:, 0], pts[:, 1], bins=bins, range=extent)
        ax.imshow(np.log1p(hist.T), origin="lower", extent=[xe[0], xe[-1], ye[0], ye[-1]], aspect="auto",
                  cmap="Blues")
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("x")
        ax.set_ylabel("y" if planar else "time step")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(target, dpi=110)
    plt.close(fig)
    return target
