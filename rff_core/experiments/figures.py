"""``figures`` — state-visitation densities before and after unlearning (the paper's Figs. 1 and 4), and the
evidence figures the service draws for a job.

Runs (or resumes) the behaviour-level experiment on a multi-task suite — Ant-Dir for Fig. 1 (x–y plane),
Cheetah-Dir for Fig. 4 (x over time) — and draws, with :func:`rff_core.visitation.plot_visitation` (one colour
scale with its colour bar; each panel's legend marks the episodes' start), for every seed:

* ``figures/<suite>-s<seed>-all.png`` — one panel per model: the base agent ("before") and each method after
  unlearning, on shared axes (the paper's figure layout);
* ``figures/<suite>-s<seed>-<method>.png`` — two panels, before and after that method;

and, beside them, the evidence figures of :mod:`rff_core.evidence_plots` (the very figures the service's
worker stores for an unlearning job) where the run has their numbers:

* ``figures/<suite>-s<seed>-<method>-returns.png`` — return per task before / after with 95 % intervals, the
  forgotten task hatched;
* ``figures/<suite>-s<seed>-<method>-fisher.png`` — the distribution of RFF's per-parameter weights w (methods
  with Fisher weights, from the unlearning stage's ``result.json``; a stage computed before the weights'
  histogram was recorded has none, and no figure).

The behaviour experiment runs no membership audit (the paper judges behaviour-level unlearning by returns and
visitation), so there is no ``membership`` figure here. The positions are those recorded by the evaluation
stages (every task, the profile's episodes per task), so drawing figures costs no extra rollouts when the
behaviour experiment has run. A Markdown index lists the images with the forgotten task of each seed.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from rff_core.evaluation import EvaluationResult
from rff_core.evidence_plots import (
    fisher_evidence,
    fisher_figure,
    render_pngs,
    returns_evidence_from_results,
    returns_figure,
)
from rff_core.experiments.behaviour_level import behaviour_runs
from rff_core.experiments.context import ExperimentContext, Variant
from rff_core.experiments.paper import METHOD_NAMES
from rff_core.experiments.report import Report, Section, budget_header, experiment_payload, write_report
from rff_core.experiments.stages import StageRecord
from rff_core.experiments.table1 import ALL_METHODS
from rff_core.visitation import plot_visitation

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["run_figures"]


def _evidence_figures(before: EvaluationResult, after: EvaluationResult, forget_task: int,
                      unlearning: StageRecord | None, method: str, where: str) -> dict[str, Callable[[], Figure]]:
    """The evidence figures one method's run has numbers for: returns always, Fisher when it recorded weights."""
    figures: dict[str, Callable[[], Figure]] = {}
    returns = returns_evidence_from_results(before, after, [forget_task], after_label=f"after {method}")
    figures["returns"] = lambda: returns_figure(returns, title=f"Return before / after {method} ({where})")
    result_file = unlearning.path / "result.json" if unlearning is not None else None
    if result_file is not None and result_file.is_file():
        fisher = fisher_evidence(json.loads(result_file.read_text()).get("fisher_summary"))
        if fisher is not None:
            figures["fisher"] = lambda: fisher_figure(fisher, title=f"Weights of {method}'s update ({where})")
    return figures


def run_figures(ctx: ExperimentContext, methods: Sequence[str] = ALL_METHODS, *, task: int | None = None) -> Report:
    """Draw the visitation PNGs under ``ctx.out/figures`` and write ``figures-<suite>.md/.json``."""
    variants = [Variant(m, m) for m in methods]
    runs = behaviour_runs(ctx, variants, task=task)
    figure_dir = ctx.out / "figures"
    paths: list[Path] = []
    rows = []
    for seed, forget_task in runs.forget_tasks.items():
        before = ctx.evaluation_result(runs.evaluations[(seed, "original")])
        after = {m: ctx.evaluation_result(runs.evaluations[(seed, m)]) for m in methods}
        title = f"{ctx.suite.name}: state visitation, task {forget_task} forgotten (seed {seed})"
        overview = plot_visitation({"before": before, **{METHOD_NAMES.get(m, m): r for m, r in after.items()}},
                                   figure_dir / f"{ctx.suite.name}-s{seed}-all.png", title=title)
        paths.append(overview)
        rows.append({"seed": seed, "forgotten task": forget_task, "panels": "before + every method",
                     "file": str(overview.relative_to(ctx.out))})
        for m, result in after.items():
            path = plot_visitation({"before": before, f"after: {METHOD_NAMES.get(m, m)}": result},
                                   figure_dir / f"{ctx.suite.name}-s{seed}-{m}.png", title=title)
            paths.append(path)
            rows.append({"seed": seed, "forgotten task": forget_task, "panels": f"before / {m}",
                         "file": str(path.relative_to(ctx.out))})
            name = METHOD_NAMES.get(m, m)
            evidence = _evidence_figures(before, result, forget_task, runs.unlearnings.get((seed, m)), name,
                                         f"{ctx.suite.name}, seed {seed}")
            for kind, png in render_pngs(evidence).items():
                target = figure_dir / f"{ctx.suite.name}-s{seed}-{m}-{kind}.png"
                target.write_bytes(png)
                paths.append(target)
                rows.append({"seed": seed, "forgotten task": forget_task, "panels": f"{kind}: {m}",
                             "file": str(target.relative_to(ctx.out))})
    header, budgets = budget_header(ctx, variants)
    payload = experiment_payload(ctx, "figures", budgets, runs.rows, None, figures=[str(p) for p in paths],
                                 forget_tasks={str(k): v for k, v in runs.forget_tasks.items()})
    title = f"State-visitation densities (Figs. 1, 4), {ctx.suite.name}"
    section = Section("Figures", rows, ["seed", "forgotten task", "panels", "file"])
    return write_report(ctx.out, f"figures-{ctx.suite.name}", title, header, [section], payload,
                        extra_paths=paths)
