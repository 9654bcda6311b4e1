"""Evidence as pictures: the figures a person looks at to judge an unlearning run, drawn from its numbers.

One module draws them for both places that show them — the service's worker, which renders them when an
unlearning job finishes and stores them as PNG artifacts (``GET /v1/jobs/{id}/plots/{name}.png``), and
``rff experiment figures`` — so the two can never disagree about what a figure means. The names are fixed
(:data:`PLOT_NAMES`); each is drawn only when its numbers exist:

``membership``
    ECDFs of the per-trajectory membership scores (higher = more like training data) of D_f before and after
    unlearning and of the held-out non-members (never trained on) under each model; beside them AUC(D_f vs
    held-out) before and after with the rule's TOST interval (level 1 − 2α), the shaded equivalence region
    0.5 ± δ of the verdict (``rff_core.audit.verdict``) and, before, the members' AUC (the audit's power). The
    calibrated audit's Λ when the job ran it (``rff_core.audit.membership``), else the policy audit's −loss
    (no verdict, so no margin is drawn).
``returns``
    Mean return before and after per task (a single bar pair for single-task suites) with Student-t 95 %
    intervals of the mean over episodes; forgotten tasks are hatched and named.
``fisher``
    The distribution of the per-parameter weights w of RFF's update (Eq. 3, normalised and clipped as applied)
    on a log10 axis, from the histogram the method records (``rff_core.fisher.weight_histogram``).
``visitation``
    State-visitation densities before and after (``rff_core.visitation.visitation_figure``), for behaviour-level
    requests (a whole task forgotten on a multi-task suite).

Every figure has a title, axis labels and a legend on each panel, and a colour bar where colour encodes a value.
Figures are plain ``matplotlib.figure.Figure`` objects (no pyplot, rendered by the Agg canvas): nothing global,
so rendering in a worker process or thread is safe. :func:`render_pngs` never raises: a figure that cannot be
drawn is logged and left out, so a picture can never fail the job it illustrates.
"""

from __future__ import annotations

import io
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from rff_core.audit.intervals import mean_interval
from rff_core.audit.verdict import VerdictConfig, decide
from rff_core.evaluation import EvaluationResult

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "PLOT_NAMES",
    "FisherEvidence",
    "MembershipEvidence",
    "ReturnsEvidence",
    "ScoreGroups",
    "TaskReturns",
    "fisher_evidence",
    "fisher_figure",
    "job_figures",
    "membership_evidence",
    "membership_figure",
    "png_bytes",
    "render_pngs",
    "returns_evidence",
    "returns_evidence_from_results",
    "returns_figure",
]

log = logging.getLogger(__name__)

PLOT_NAMES = ("membership", "returns", "fisher", "visitation")
"""Every evidence plot's name, in the order a page shows them."""

_DPI = 100
_BEFORE, _AFTER, _HELDOUT = "tab:blue", "tab:orange", "0.35"


# ---------------------------------------------------------------------------------------------- numbers
@dataclass(frozen=True)
class ScoreGroups:
    """One model's membership scores: D_f, the held-out non-members, and (before unlearning) a D_r sample."""

    forget: tuple[float, ...]
    holdout: tuple[float, ...]
    members: tuple[float, ...] = ()


@dataclass(frozen=True)
class MembershipEvidence:
    auditor: str
    """``membership`` (calibrated, the verdict's) or ``policy_membership`` (population baseline, no verdict)."""
    score: str
    """What the scores are, for the axis label."""
    before: ScoreGroups
    after: ScoreGroups
    margin: float | None
    """δ of the verdict; None when no verdict was computed (then no equivalence region is drawn)."""
    alpha: float
    verdict: str | None
    """The verdict's label (e.g. ``forgotten (indistinguishable from never seen)``), if any."""


@dataclass(frozen=True)
class TaskReturns:
    label: str
    forgotten: bool
    before: tuple[float, ...]
    after: tuple[float, ...]


@dataclass(frozen=True)
class ReturnsEvidence:
    tasks: tuple[TaskReturns, ...]
    measure: str
    """``return`` or ``normalised score``."""
    after_label: str = "after"


@dataclass(frozen=True)
class FisherEvidence:
    log10_edges: tuple[float, ...]
    counts: tuple[int, ...]
    zeros: int
    parameters: int
    weighting: str
    median: float | None


def _floats(values: Any) -> tuple[float, ...]:
    return tuple(float(v) for v in values or () if v is not None and math.isfinite(float(v)))


def membership_evidence(audits: Sequence[Mapping[str, Any]],
                        verdict: Mapping[str, Any] | None) -> MembershipEvidence | None:
    """The scores of a job's audits (``UnlearnJobOutput.audits``): the calibrated membership audit's when it ran
    (the score kind the verdict read), else the policy audit's; None when neither scored D_f before and after."""
    by = {(a.get("auditor"), a.get("subject")): a.get("report") or {} for a in audits}
    membership = verdict.get("membership") if verdict else None
    if ("membership", "before") in by and ("membership", "after") in by:
        config = (membership or {}).get("config") or {}
        kind = str(config.get("score", VerdictConfig.score))

        def groups(report: Mapping[str, Any]) -> ScoreGroups:
            rows = report.get("rows") or []
            pick = {g: _floats(r.get(kind) for r in rows if r.get("group") == g)
                    for g in ("forget", "holdout", "members")}
            return ScoreGroups(pick["forget"], pick["holdout"], pick["members"])

        test = (membership or {}).get("test") or {}
        margin = test.get("margin", config.get("margin"))
        label = "calibrated membership score Λ" if kind == "lira" else f"membership score ({kind})"
        evidence = MembershipEvidence(
            auditor="membership", score=label, before=groups(by[("membership", "before")]),
            after=groups(by[("membership", "after")]), margin=None if margin is None else float(margin),
            alpha=float(test.get("alpha", config.get("alpha", VerdictConfig.alpha))),
            verdict=(membership or {}).get("label"))
    elif ("policy_membership", "before") in by and ("policy_membership", "after") in by:

        def groups(report: Mapping[str, Any]) -> ScoreGroups:
            return ScoreGroups(*(_floats(r.get("score") for r in report.get(g) or [])
                                 for g in ("forget", "holdout", "members")))

        evidence = MembershipEvidence(
            auditor="policy_membership", score="policy score −ℓ(τ) (negative denoising loss)",
            before=groups(by[("policy_membership", "before")]), after=groups(by[("policy_membership", "after")]),
            margin=None, alpha=VerdictConfig.alpha, verdict=None)
    else:
        return None
    if not all((evidence.before.forget, evidence.before.holdout, evidence.after.forget, evidence.after.holdout)):
        return None
    return evidence


def _task_label(task: int | None, multi_task: bool) -> str:
    return f"task {task}" if multi_task and task is not None else "all episodes"


def returns_evidence(evaluations: Sequence[Mapping[str, Any]], forget_tasks: Sequence[int] = ()
                     ) -> ReturnsEvidence | None:
    """Per-task episode returns of a job's ``before`` and ``after`` evaluations (``UnlearnJobOutput.evaluations``;
    records without ``episode_tasks`` are drawn as one group). None without both sides."""
    by = {e.get("subject"): e.get("metrics") or {} for e in evaluations}
    before, after = by.get("before"), by.get("after")
    if not before or not after or not before.get("episode_returns") or not after.get("episode_returns"):
        return None

    def by_task(metrics: Mapping[str, Any]) -> dict[int | None, list[float]]:
        returns = list(metrics["episode_returns"])
        tasks = metrics.get("episode_tasks") or [None] * len(returns)
        out: dict[int | None, list[float]] = {}
        for task, value in zip(tasks, returns, strict=True):
            out.setdefault(None if task is None else int(task), []).append(value)
        return out

    b, a = by_task(before), by_task(after)
    if set(b) != set(a):  # an older record without tasks on one side: compare the pooled episodes
        b, a = {None: [v for vs in b.values() for v in vs]}, {None: [v for vs in a.values() for v in vs]}
    multi = len(b) > 1 or bool(forget_tasks)
    forgotten = {int(t) for t in forget_tasks}
    tasks = tuple(TaskReturns(_task_label(t, multi), t in forgotten, _floats(b[t]), _floats(a[t]))
                  for t in sorted(b, key=lambda t: -1 if t is None else t))
    return ReturnsEvidence(tasks=tasks, measure="return")


def returns_evidence_from_results(before: EvaluationResult, after: EvaluationResult,
                                  forget_tasks: Sequence[int] = (), *, after_label: str = "after") -> ReturnsEvidence:
    """The same numbers from two :class:`~rff_core.evaluation.EvaluationResult` s (``rff experiment``)."""
    multi = len({e.task for e in before.episodes}) > 1 or bool(forget_tasks)
    tasks = sorted({e.task for e in before.episodes} | {e.task for e in after.episodes})
    rows = tuple(TaskReturns(_task_label(t, multi), t in set(forget_tasks),
                             _floats(e.episode_return for e in before.episodes if e.task == t),
                             _floats(e.episode_return for e in after.episodes if e.task == t)) for t in tasks)
    return ReturnsEvidence(tasks=rows, measure="return", after_label=after_label)


def fisher_evidence(fisher_summary: Mapping[str, Any] | None) -> FisherEvidence | None:
    """The weight histogram of an RFF result's ``fisher_summary`` (None for methods without Fisher weights)."""
    hist = (fisher_summary or {}).get("weights_histogram")
    if not hist or not hist.get("counts"):
        return None
    return FisherEvidence(log10_edges=tuple(float(e) for e in hist["log10_edges"]),
                          counts=tuple(int(c) for c in hist["counts"]), zeros=int(hist.get("zeros", 0)),
                          parameters=int(hist.get("parameters", 0)),
                          weighting=str((fisher_summary or {}).get("weighting", "relative")),
                          median=hist.get("median"))


# ---------------------------------------------------------------------------------------------- figures
def _figure(width: float, height: float) -> Figure:
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=_DPI, layout="constrained")


def _ecdf(ax: Any, values: Sequence[float], **style: Any) -> None:
    x = np.sort(np.asarray(values, dtype=np.float64))
    ax.step(np.concatenate([[x[0]], x]), np.concatenate([[0.0], np.arange(1, x.size + 1) / x.size]), where="post",
            **style)


def membership_figure(evidence: MembershipEvidence, *, title: str = "") -> Figure:
    """ECDFs of the scores (left) and AUC(D_f vs held-out) with the rule's intervals and the margin (right)."""
    fig = _figure(10.0, 4.2)
    left, right = fig.subplots(1, 2, width_ratios=(1.5, 1.0))
    b, a = evidence.before, evidence.after
    _ecdf(left, b.forget, color=_BEFORE, lw=2, label=f"D_f before (n={len(b.forget)})")
    _ecdf(left, a.forget, color=_AFTER, lw=2, label=f"D_f after (n={len(a.forget)})")
    _ecdf(left, b.holdout, color=_HELDOUT, lw=1.2, ls="--", label=f"held-out, model before (n={len(b.holdout)})")
    _ecdf(left, a.holdout, color=_HELDOUT, lw=1.2, ls=":", label=f"held-out, model after (n={len(a.holdout)})")
    left.set_title("Scores: D_f against never-seen trajectories", fontsize=10)
    left.set_xlabel(f"{evidence.score} (higher = more like training data)")
    left.set_ylabel("fraction of trajectories ≤ score (ECDF)")
    left.legend(loc="lower right", fontsize=7)

    config = VerdictConfig(margin=evidence.margin or VerdictConfig.margin, alpha=evidence.alpha)
    rows = [("D_f, before", decide(b.forget, b.holdout, config), _BEFORE),
            ("D_f, after", decide(a.forget, a.holdout, config), _AFTER)]
    if b.members:
        rows.insert(0, ("D_r sample, before (power)", decide(b.members, b.holdout, config), _HELDOUT))
    level = 1.0 - 2.0 * evidence.alpha
    if evidence.margin is not None:
        right.axvspan(0.5 - evidence.margin, 0.5 + evidence.margin, color="tab:green", alpha=0.15,
                      label=f"equivalence margin 0.5 ± {evidence.margin:g}")
    right.axvline(0.5, color="0.2", lw=1, ls="--", label="AUC 0.5: indistinguishable from never seen")
    for y, (name, test, colour) in enumerate(rows):
        right.errorbar([test.auc], [y], xerr=[[test.auc - test.low], [test.high - test.auc]], fmt="o", color=colour,
                       capsize=4, label=f"{name}: AUC {test.auc:.2f} [{test.low:.2f}, {test.high:.2f}]")
    right.set_yticks(range(len(rows)), [r[0] for r in rows], fontsize=8)
    right.set_ylim(-0.7, len(rows) - 0.3 + 0.9)
    right.set_xlim(0.0, 1.0)  # an AUC's range; a normal-approximation bound beyond it is cut at the edge (the
    # legend keeps its number)
    right.set_xlabel(f"AUC vs held-out, {level:.0%} TOST interval")
    right.set_ylabel("set scored")
    right.set_title(f"Verdict: {evidence.verdict}" if evidence.verdict else "AUC against held-out (no verdict)",
                    fontsize=9, wrap=True)
    right.legend(loc="upper left", fontsize=6.5)
    auditor = "calibrated membership audit" if evidence.auditor == "membership" else "policy-only membership audit"
    fig.suptitle(title or f"Membership evidence ({auditor})", fontsize=11)
    return fig


def returns_figure(evidence: ReturnsEvidence, *, title: str = "") -> Figure:
    """Grouped bars: mean before / after per task with Student-t 95 % intervals; forgotten tasks hatched."""
    n = len(evidence.tasks)
    fig = _figure(max(5.0, 1.0 + 0.7 * n), 4.0)
    ax = fig.subplots()
    x = np.arange(n, dtype=np.float64)
    width = 0.38
    for offset, side, colour, label in ((-width / 2, "before", _BEFORE, "before"),
                                        (width / 2, "after", _AFTER, evidence.after_label)):
        means, errors = [], [[], []]
        for row in evidence.tasks:
            values = getattr(row, side)
            mean = float(np.mean(values)) if values else math.nan
            interval = mean_interval(values)
            means.append(mean)
            errors[0].append(0.0 if interval is None else mean - interval[0])
            errors[1].append(0.0 if interval is None else interval[1] - mean)
        bars = ax.bar(x + offset, means, width, yerr=errors, capsize=3, color=colour, edgecolor="black", lw=0.5,
                      label=f"{label} (mean, 95 % interval)")
        for bar, row in zip(bars, evidence.tasks, strict=True):
            if row.forgotten:
                bar.set_hatch("//")
    ax.axhline(0.0, color="0.3", lw=0.6)
    if any(r.forgotten for r in evidence.tasks):
        from matplotlib.patches import Patch

        handles, labels = ax.get_legend_handles_labels()
        handles.append(Patch(facecolor="white", edgecolor="black", hatch="//"))
        labels.append("forgotten task")
        ax.legend(handles, labels, fontsize=8)
    else:
        ax.legend(fontsize=8)
    ax.set_xticks(x, [f"{r.label}\n(forgotten)" if r.forgotten else r.label for r in evidence.tasks],
                  fontsize=8, rotation=0 if n <= 8 else 60)
    ax.set_xlabel("task" if n > 1 else "evaluation episodes")
    ax.set_ylabel(f"episode {evidence.measure}")
    episodes = max(len(r.before) for r in evidence.tasks)
    ax.set_title(f"{episodes} episode(s) per task and side, seeded rollouts", fontsize=9)
    fig.suptitle(title or "Return before and after unlearning", fontsize=11)
    return fig


def fisher_figure(evidence: FisherEvidence, *, title: str = "") -> Figure:
    """The histogram of w on a log axis, with w = 1 and the median marked."""
    fig = _figure(6.4, 4.0)
    ax = fig.subplots()
    edges = np.power(10.0, np.asarray(evidence.log10_edges))
    counts = np.asarray(evidence.counts, dtype=np.float64)
    ax.stairs(counts, edges, fill=True, color="tab:purple", alpha=0.6,
              label=f"parameters with w > 0 ({int(counts.sum())} of {evidence.parameters})")
    ax.set_xscale("log")
    if counts.max() > 100 * max(1.0, counts[counts > 0].min()):
        ax.set_yscale("log")
    if edges[0] <= 1.0 <= edges[-1]:
        ax.axvline(1.0, color="0.2", ls="--", lw=1, label="w = 1")
    if evidence.median is not None and evidence.median > 0:
        ax.axvline(evidence.median, color="tab:red", lw=1, label=f"median w = {evidence.median:.3g}")
    if evidence.zeros:
        ax.plot([], [], " ", label=f"{evidence.zeros} parameter(s) with w = 0 (not drawn)")
    ax.set_xlabel("relative Fisher weight w = F^f / (F^r + ε′), normalised (log scale)"
                  if evidence.weighting == "relative" else f"Fisher weight w ({evidence.weighting}; log scale)")
    ax.set_ylabel("number of parameters")
    ax.set_title("Where the update concentrates: large w = specific to D_f", fontsize=9)
    ax.legend(fontsize=8)
    fig.suptitle(title or "Distribution of RFF's per-parameter weights", fontsize=11)
    return fig


def png_bytes(fig: Figure) -> bytes:
    """The figure as PNG bytes (Agg)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=_DPI)
    return buffer.getvalue()


def render_pngs(figures: Mapping[str, Callable[[], Figure]]) -> dict[str, bytes]:
    """Each named figure as PNG bytes; a figure whose numbers cannot be drawn is logged and left out."""
    out: dict[str, bytes] = {}
    for name, build in figures.items():
        try:
            out[name] = png_bytes(build())
        except Exception:
            log.exception("evidence plot %r could not be drawn; it is left out", name)
    return out


def job_figures(output: Any) -> dict[str, Callable[[], Figure]]:
    """The figures an ``rff_core.jobs.UnlearnJobOutput`` has numbers for (name → a builder). Picking the numbers
    never raises; drawing happens in :func:`render_pngs`."""
    from rff_core.visitation import visitation_figure

    result = dict(getattr(output, "result", None) or {})
    forget_tasks = tuple(getattr(output, "forget_tasks", ()) or ())
    numbers: dict[str, Callable[[], Any]] = {
        "membership": lambda: membership_evidence(output.audits or [], result.get("verdict")),
        "returns": lambda: returns_evidence(output.evaluations or [], forget_tasks),
        "fisher": lambda: fisher_evidence(result.get("fisher_summary")),
    }
    draw: dict[str, Callable[[Any], Figure]] = {"membership": membership_figure, "returns": returns_figure,
                                                "fisher": fisher_figure}
    builders: dict[str, Callable[[], Figure]] = {}
    for name, pick in numbers.items():
        try:
            evidence = pick()
        except Exception:
            log.exception("the numbers of evidence plot %r could not be read; it is left out", name)
            continue
        if evidence is not None:
            builders[name] = lambda draw_one=draw[name], evidence=evidence: draw_one(evidence)
    visitation = getattr(output, "visitation", None)
    if visitation:
        tasks = ", ".join(str(t) for t in forget_tasks)
        builders["visitation"] = lambda: visitation_figure(
            visitation, title=f"State visitation before / after forgetting task {tasks}")
    return {name: builders[name] for name in PLOT_NAMES if name in builders}
