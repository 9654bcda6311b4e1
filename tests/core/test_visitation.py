"""ΔR_r / ΔR_f and the state-visitation plot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rff_core.evaluation import EpisodeRecord, EvaluationResult
from rff_core.visitation import plot_visitation, return_delta


def _result(per_task: dict[int, float], suite: str = "cheetah-dir", positions: bool = False) -> EvaluationResult:
    episodes = tuple(
        EpisodeRecord(task=t, seed=100, episode_return=r, length=3, normalized_score=None,
                      positions=[[float(t), 0.0], [float(t) + 1, 0.1], [float(t) + 2, 0.2]] if positions else None)
        for t, r in per_task.items()
    )
    returns = list(per_task.values())
    return EvaluationResult(suite=suite, episodes=episodes, mean_return=float(np.mean(returns)),
                            std_return=float(np.std(returns)), mean_normalized=None, std_normalized=None,
                            per_task=dict(per_task))


def test_return_delta_on_hand_values() -> None:
    before = _result({0: 100.0, 1: 80.0, 2: 60.0})
    after = _result({0: 90.0, 1: 70.0, 2: -40.0})
    delta = return_delta(before, after, forget_tasks=[2])
    assert delta.retain_before == 90.0 and delta.retain_after == 80.0
    assert delta.delta_retain == 10.0 and delta.delta_forget == 100.0
    assert delta.to_dict()["delta_forget"] == 100.0
    with pytest.raises(ValueError, match="at least one forgotten and one retained"):
        return_delta(before, after, forget_tasks=[0, 1, 2])
    with pytest.raises(ValueError, match=r"task\(s\) \[2\]"):
        return_delta(before, _result({0: 1.0, 1: 2.0}), forget_tasks=[2])


def test_plot_visitation_writes_a_png(tmp_path: Path) -> None:
    path = plot_visitation({"before": _result({0: 1.0, 1: 2.0}, positions=True),
                            "after": _result({0: 1.0, 1: 2.0}, positions=True)}, tmp_path / "fig" / "v.png",
                           title="Cheetah-Dir")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000
    with pytest.raises(ValueError, match="record_positions"):
        plot_visitation({"x": _result({0: 1.0})}, tmp_path / "w.png")
