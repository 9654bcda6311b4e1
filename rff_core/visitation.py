"""Behaviour-level evaluation: return changes on retained vs forgotten tasks, and state-visitation plots.

    ΔR_r = R̄_r(before) − R̄_r(after)     mean return over the retained tasks; lower is better (Table 3)
    ΔR_f = R̄_f(before) − R̄_f(after)     mean return over the forgotten tasks; higher is better

The densities are 2-D histograms of the torso's planar position over evaluation episodes (recorded by
:func:`rff_core.evaluation.evaluate_policy` with ``record_positions=True``), one panel per policy, as in the
paper's Figs. 1 (Ant-Dir, x–y) and 4 (Cheetah-Dir, x over time, since the cheetah moves on a line), on one shared
colour scale with its colour bar, each panel marking the episodes' start. The figures are plain matplotlib
``Figure`` objects (no pyplot state) rendered by the Agg canvas, so they work on a headless machine and in a
worker's threads; the worker's evidence plot ``visitation`` (:mod:`rff_core.evidence_plots`) is this figure.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from rff_core.evaluation import EvaluationResult

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["ReturnDelta", "plot_visitation", "return_delta", "visitation_figure"]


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


def _start_points(result: EvaluationResult, planar: bool) -> np.ndarray:
    """The first recorded position of every episode, in the panel's coordinates."""
    rows = [[e.positions[0][0], e.positions[0][1] if planar else 0.0] for e in result.episodes if e.positions]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 2)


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


def visitation_figure(results: Mapping[str, EvaluationResult], *, title: str = "", bins: int = 60) -> Figure:
    """One density panel per labelled evaluation, on shared axes and one shared colour scale (log(1 + visits per
    bin), with its colour bar); each panel marks where the episodes start (legend). A matplotlib ``Figure`` not
    attached to pyplot (safe in a worker thread); :func:`rff_core.evidence_plots.png_bytes` renders it."""
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    if not results:
        raise ValueError("plot_visitation needs at least one evaluation")
    planar = next(iter(results.values())).suite.startswith("ant")
    points = {label: _panel_points(r, planar) for label, r in results.items()}
    starts = {label: _start_points(r, planar) for label, r in results.items()}
    stacked = np.concatenate(list(points.values()))
    lo, hi = stacked.min(axis=0), stacked.max(axis=0)
    span = np.where(hi > lo, hi - lo, 1.0)
    extent = [[lo[0] - 0.05 * span[0], hi[0] + 0.05 * span[0]], [lo[1] - 0.05 * span[1], hi[1] + 0.05 * span[1]]]
    densities = {label: np.histogram2d(pts[:, 0], pts[:, 1], bins=bins, range=extent) for label, pts in points.items()}
    norm = Normalize(vmin=0.0, vmax=max(float(np.log1p(h).max()) for h, _, _ in densities.values()) or 1.0)
    fig = Figure(figsize=(3.2 * len(points) + 1.0, 3.6), layout="constrained")
    axes = fig.subplots(1, len(points), squeeze=False)[0]
    image = None
    for ax, (label, (hist, xe, ye)) in zip(axes, densities.items(), strict=True):
        image = ax.imshow(np.log1p(hist.T), origin="lower", extent=(xe[0], xe[-1], ye[0], ye[-1]), aspect="auto",
                          cmap="Blues", norm=norm)
        ax.scatter(starts[label][:, 0], starts[label][:, 1], marker="x", s=30, color="tab:red", label="episode start")
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("torso x position")
        ax.set_ylabel("torso y position" if planar else "time step")
        ax.legend(loc="upper right", fontsize=7)
    assert image is not None
    fig.colorbar(image, ax=list(axes), label="log(1 + visits per bin)", shrink=0.9)
    fig.suptitle(title or "State visitation", fontsize=10)
    return fig


def plot_visitation(
    results: Mapping[str, EvaluationResult], path: str | Path, *, title: str = "", bins: int = 60
) -> Path:
    """:func:`visitation_figure` written as a PNG to ``path``."""
    fig = visitation_figure(results, title=title, bins=bins)
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(target, dpi=110)
    return target
