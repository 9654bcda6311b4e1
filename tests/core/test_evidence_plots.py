"""The evidence plots from synthetic numbers: every panel has a title, axis labels and a legend, colour that
encodes a value has a colour bar (inspected on the matplotlib Figure, before any pixel is drawn); the numbers are
picked out of a job's output as the worker has them; the PNGs decode; a figure that cannot be drawn is left out."""

from __future__ import annotations

import io
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch
from PIL import Image

from rff_core.evaluation import EpisodeRecord, EvaluationResult
from rff_core.evidence_plots import (
    PLOT_NAMES,
    FisherEvidence,
    fisher_evidence,
    fisher_figure,
    job_figures,
    membership_evidence,
    membership_figure,
    png_bytes,
    render_pngs,
    returns_evidence,
    returns_evidence_from_results,
    returns_figure,
)
from rff_core.fisher import weight_histogram
from rff_core.visitation import visitation_figure

RNG = np.random.default_rng(0)


def _panels(fig: Any) -> list[Any]:
    """The figure's plotting axes (colour bars excluded)."""
    return [ax for ax in fig.axes if getattr(ax, "_colorbar", None) is None]


def _assert_labelled(fig: Any) -> None:
    assert fig.get_suptitle()
    for ax in _panels(fig):
        assert ax.get_title(), ax
        assert ax.get_xlabel() and ax.get_ylabel(), ax
        legend = ax.get_legend()
        assert legend is not None and [t.get_text() for t in legend.get_texts()], ax


def _membership_report(shift: float, groups: tuple[str, ...] = ("forget", "holdout", "members")) -> dict[str, Any]:
    rows = [{"trajectory_id": f"{g}-{i}", "group": g, "lira": float(RNG.normal(shift if g != "holdout" else 0.0)),
             "actor": 0.0} for g in groups for i in range(20)]
    return {"rows": rows}


def _policy_report() -> dict[str, Any]:
    return {g: [{"score": float(v)} for v in RNG.normal(size=8)] for g in ("forget", "members", "holdout")}


def _audits() -> list[dict[str, Any]]:
    return [{"auditor": "membership", "subject": "before", "report": _membership_report(1.5)},
            {"auditor": "membership", "subject": "after", "report": _membership_report(0.0)},
            {"auditor": "policy_membership", "subject": "before", "report": _policy_report()},
            {"auditor": "policy_membership", "subject": "after", "report": _policy_report()}]


VERDICT = {"membership": {"label": "forgotten (indistinguishable from never seen)",
                          "test": {"margin": 0.15, "alpha": 0.05}, "config": {"score": "lira", "margin": 0.15}}}


def _evaluation(subject: str, tasks: list[int], offset: float) -> dict[str, Any]:
    returns = [float(10 * t + offset + RNG.normal()) for t in tasks]
    return {"subject": subject, "metrics": {"episode_returns": returns, "episode_tasks": tasks}}


def _rollouts(shift: float) -> EvaluationResult:
    episodes = tuple(EpisodeRecord(task=t, seed=100 + k, episode_return=1.0, length=50, normalized_score=None,
                                   positions=np.cumsum(RNG.normal(shift, 1.0, (50, 2)), axis=0).tolist())
                     for t in (0, 1) for k in range(2))
    return EvaluationResult(suite="ant-dir", episodes=episodes, mean_return=1.0, std_return=0.0, mean_normalized=None,
                            std_normalized=None, per_task={0: 1.0, 1: 1.0})


def test_membership_figure_draws_the_scores_the_intervals_and_the_verdicts_margin() -> None:
    evidence = membership_evidence(_audits(), VERDICT)
    assert evidence is not None and evidence.auditor == "membership" and evidence.margin == 0.15
    assert len(evidence.before.forget) == 20 and len(evidence.after.holdout) == 20 and evidence.before.members
    fig = membership_figure(evidence)
    _assert_labelled(fig)
    scores, aucs = _panels(fig)
    assert len(scores.get_lines()) == 4  # D_f before / after, held-out under each model
    labels = [t.get_text() for t in aucs.get_legend().get_texts()]
    assert any("equivalence margin 0.5 ± 0.15" in t for t in labels)
    assert sum(t.startswith("D_f, ") for t in labels) == 2 and "forgotten" in aucs.get_title()
    # without the calibrated audit: the policy audit's scores, and no margin (there is no verdict to draw)
    policy = membership_evidence(_audits()[2:], None)
    assert policy is not None and policy.auditor == "policy_membership" and policy.margin is None
    labels = [t.get_text() for t in _panels(membership_figure(policy))[1].get_legend().get_texts()]
    assert not any("margin" in t for t in labels)
    assert membership_evidence([], None) is None


def test_returns_figure_per_task_with_intervals_and_the_forgotten_task_marked() -> None:
    tasks = [0, 0, 0, 1, 1, 1, 2, 2, 2]
    evidence = returns_evidence([_evaluation("before", tasks, 5.0), _evaluation("after", tasks, 0.0)], [2])
    assert evidence is not None and [t.label for t in evidence.tasks] == ["task 0", "task 1", "task 2"]
    assert [t.forgotten for t in evidence.tasks] == [False, False, True] and len(evidence.tasks[0].before) == 3
    fig = returns_figure(evidence)
    _assert_labelled(fig)
    ax = _panels(fig)[0]
    assert len(ax.patches) == 6 and len(ax.containers) >= 2  # bars and their error bars
    assert "forgotten task" in [t.get_text() for t in ax.get_legend().get_texts()]
    assert "task 2\n(forgotten)" in [t.get_text() for t in ax.get_xticklabels()]
    # a single-task job (no task per episode recorded): one pair of bars over every episode
    single = returns_evidence([{"subject": "before", "metrics": {"episode_returns": [1.0, 2.0]}},
                               {"subject": "after", "metrics": {"episode_returns": [1.5, 2.5]}}])
    assert single is not None and [t.label for t in single.tasks] == ["all episodes"]
    _assert_labelled(returns_figure(single))
    assert returns_evidence([_evaluation("after", tasks, 0.0)]) is None
    # the experiment's EvaluationResults give the same kind of figure
    _assert_labelled(returns_figure(returns_evidence_from_results(_rollouts(0.0), _rollouts(1.0), [1])))


def test_fisher_figure_from_the_weight_histogram_rff_records() -> None:
    weights = {"a": torch.tensor([0.0, 1e-3, 1e-2, 1.0, 1.0, 3.0]), "b": torch.tensor([[0.5, 20.0]])}
    hist = weight_histogram(weights, bins=8)
    assert hist["parameters"] == 8 and hist["zeros"] == 1 and sum(hist["counts"]) == 7
    assert len(hist["log10_edges"]) == 9 and hist["log10_edges"][0] == pytest.approx(-3.0)
    evidence = fisher_evidence({"weighting": "relative", "weights_histogram": hist})
    assert isinstance(evidence, FisherEvidence)
    fig = fisher_figure(evidence)
    _assert_labelled(fig)
    ax = _panels(fig)[0]
    assert ax.get_xscale() == "log"
    assert any("w = 0" in t.get_text() for t in ax.get_legend().get_texts())
    assert fisher_evidence({"weighting": "none"}) is None and fisher_evidence(None) is None


def test_visitation_figure_has_a_colour_bar_and_a_legend_per_panel() -> None:
    fig = visitation_figure({"before": _rollouts(0.0), "after": _rollouts(1.0)}, title="visitation")
    _assert_labelled(fig)
    bars = [ax for ax in fig.axes if getattr(ax, "_colorbar", None) is not None]
    assert len(_panels(fig)) == 2 and len(bars) == 1 and "visits" in bars[0].get_ylabel()
    first, second = (ax.get_images()[0] for ax in _panels(fig))
    assert first.norm is second.norm  # one colour scale for both panels


def test_job_figures_pick_what_the_output_has_and_render_valid_pngs() -> None:
    tasks = [0, 0, 1, 1]
    output = SimpleNamespace(
        audits=_audits(), result={"verdict": VERDICT, "fisher_summary": {
            "weighting": "relative", "weights_histogram": weight_histogram({"w": torch.rand(50) + 0.01})}},
        evaluations=[_evaluation("before", tasks, 3.0), _evaluation("after", tasks, 0.0)], forget_tasks=(1,),
        visitation={"before": _rollouts(0.0), "after": _rollouts(1.0)})
    figures = job_figures(output)
    assert tuple(figures) == PLOT_NAMES
    pngs = render_pngs(figures)
    assert tuple(pngs) == PLOT_NAMES
    for name, data in pngs.items():
        image = Image.open(io.BytesIO(data))
        image.verify()
        assert image.format == "PNG" and 300 <= image.size[0] <= 2000 and 200 <= image.size[1] <= 1200, name
    # a job without audits, evaluations or Fisher weights has no plot at all
    assert job_figures(SimpleNamespace(audits=[], result={}, evaluations=[], forget_tasks=(), visitation=None)) == {}


def test_a_figure_that_cannot_be_drawn_is_left_out_not_raised(caplog: pytest.LogCaptureFixture) -> None:
    def broken() -> Any:
        raise ValueError("no positions recorded")

    fig = returns_figure(returns_evidence([_evaluation("before", [0, 0], 1.0), _evaluation("after", [0, 0], 0.0)]))
    out = render_pngs({"visitation": broken, "returns": lambda: fig})
    assert list(out) == ["returns"] and out["returns"] == png_bytes(fig)
    assert "visitation" in caplog.text and "left out" in caplog.text
    # numbers that cannot be read leave that plot out and keep the others
    output = SimpleNamespace(audits=[{"auditor": "membership", "subject": "before", "report": {"rows": 3}},
                                     {"auditor": "membership", "subject": "after", "report": {"rows": 3}}],
                             result={}, evaluations=[_evaluation("before", [0, 0], 1.0),
                                                     _evaluation("after", [0, 0], 0.0)])
    assert list(job_figures(output)) == ["returns"]


def test_the_service_knows_the_same_plot_names() -> None:
    from service.evidence import PLOT_NAMES as SERVICE_NAMES

    assert SERVICE_NAMES == PLOT_NAMES
