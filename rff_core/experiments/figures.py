"""``figures`` — state-visitation densities before and after unlearning (the paper's Figs. 1 and 4).

Runs (or resumes) the behaviour-level experiment on a multi-task suite — Ant-Dir for Fig. 1 (x–y plane),
Cheetah-Dir for Fig. 4 (x over time) — and draws, with :func:`rff_core.visitation.plot_visitation`, for every
seed:

* ``figures/<suite>-s<seed>-all.png`` — one panel per model: the base agent ("before") and each method after
  unlearning, on shared axes (the paper's figure layout);
* ``figures/<suite>-s<seed>-<method>.png`` — two panels, before and after that method.

The positions are those recorded by the evaluation stages (every task, the profile's episodes per task), so
drawing figures costs no extra rollouts when the behaviour experiment has run. A Markdown index lists the
images with the forgotten task of each seed.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from rff_core.experiments.behaviour_level import behaviour_runs
from rff_core.experiments.context import ExperimentContext, Variant
from rff_core.experiments.paper import METHOD_NAMES
from rff_core.experiments.report import Report, Section, budget_header, experiment_payload, write_report
from rff_core.experiments.table1 import ALL_METHODS
from rff_core.visitation import plot_visitation

__all__ = ["run_figures"]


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
    header, budgets = budget_header(ctx, variants)
    payload = experiment_payload(ctx, "figures", budgets, runs.rows, None, figures=[str(p) for p in paths],
                                 forget_tasks={str(k): v for k, v in runs.forget_tasks.items()})
    title = f"State-visitation densities (Figs. 1, 4), {ctx.suite.name}"
    section = Section("Figures", rows, ["seed", "forgotten task", "panels", "file"])
    return write_report(ctx.out, f"figures-{ctx.suite.name}", title, header, [section], payload,
                        extra_paths=paths)
