"""``behaviour`` — behaviour-level unlearning on Cheetah-Dir / Cheetah-Vel / Ant-Dir: the paper's Fig. 6.

Forget one task (seeded choice, or ``--task``) with all six methods (:mod:`~rff_core.experiments.behaviour_level`
runs every stage) and report, per method: the mean return over the retained tasks and over the forgotten
task after unlearning (normalised by the behaviour data's per-task return ranges, 0–100), ΔR_r and ΔR_f in
raw return (as Table 3 reports them) and normalised, and the per-task returns (in the Markdown for suites
with at most 8 tasks; always in the JSON). Fig. 6 is a bar chart, so there are no paper numbers to print
beside ours; the paper's Table 3 full-RFF row (Ant-Dir) is shown beside the RFF row where it applies.
"""

from __future__ import annotations

from collections.abc import Sequence

from rff_core.experiments.behaviour_level import behaviour_runs
from rff_core.experiments.context import ExperimentContext, Variant
from rff_core.experiments.paper import METHOD_NAMES, paper_numbers
from rff_core.experiments.report import (
    Report,
    Section,
    aggregate,
    budget_header,
    cell,
    experiment_payload,
    verdict_cell,
    write_report,
)
from rff_core.experiments.table1 import ALL_METHODS

__all__ = ["MAX_TASK_COLUMNS", "run_behaviour"]

MAX_TASK_COLUMNS = 8
"""Per-task returns appear as Markdown columns only up to this many tasks (Cheetah-Dir: 2; Ant-Dir: 50)."""


def run_behaviour(ctx: ExperimentContext, methods: Sequence[str] = ALL_METHODS, *, task: int | None = None) -> Report:
    """Run (or resume) the behaviour-level experiment; writes ``behaviour-<suite>.md/.json`` under ``ctx.out``."""
    variants = [Variant(m, m) for m in methods]
    runs = behaviour_runs(ctx, variants, task=task)
    paper = paper_numbers("table3", ctx.suite.name) or {}
    labels = ["original", *methods]
    columns = ["method", "retain (norm.)", "forget (norm.)", "ΔR_r ↓", "ΔR_f ↑", "ΔR_r (norm.)", "ΔR_f (norm.)",
               "verdict"]
    rows = []
    for label in labels:
        picked = [r for r in runs.rows if r["method"] == label]
        ref = paper.get(label, {}) if label == "rff" else {}
        rows.append({
            "method": METHOD_NAMES.get(label, label),
            "retain (norm.)": cell(aggregate(picked, "retain_normalized")),
            "forget (norm.)": cell(aggregate(picked, "forget_normalized")),
            "ΔR_r ↓": cell(aggregate(picked, "delta_retain"), paper=ref.get("delta_retain")),
            "ΔR_f ↑": cell(aggregate(picked, "delta_forget"), paper=ref.get("delta_forget")),
            "ΔR_r (norm.)": cell(aggregate(picked, "delta_retain_normalized")),
            "ΔR_f (norm.)": cell(aggregate(picked, "delta_forget_normalized")),
            "verdict": verdict_cell(picked),
        })
    sections = [Section("Returns on retained vs forgotten tasks (Fig. 6)", rows, columns,
                        "Normalised: 100·(R − min)/(max − min) per task over the behaviour data. ΔR = before − "
                        "after, raw return (Table 3's unit). Verdict (rff_core.audit.verdict.behaviour_verdict, "
                        "per-episode normalised returns, Welch intervals): suppressed when the forget task's "
                        "return dropped by at least the configured share, collateral damage when the retained "
                        "tasks' return fell below the configured share of before, else not suppressed.")]
    tasks = sorted({int(t) for r in runs.rows for t in r["per_task"]})
    if len(tasks) <= MAX_TASK_COLUMNS:
        task_cols = ["seed", "method", *(f"task {t}" for t in tasks)]
        task_rows = []
        for r in runs.rows:
            row = {"seed": r["seed"], "method": METHOD_NAMES.get(r["method"], r["method"])}
            for t in tasks:
                mark = " (forgotten)" if t == r["forget_task"] else ""
                row[f"task {t}"] = cell((r["per_task"][str(t)], None, 1)) + mark
            task_rows.append(row)
        sections.append(Section("Per-task raw returns", task_rows, task_cols))
    header, budgets = budget_header(ctx, variants)
    chosen = ", ".join(f"seed {s} → task {t}" for s, t in runs.forget_tasks.items())
    header.append(f"- forgotten task per seed: {chosen}" + ("" if task is None else " (fixed by --task)"))
    payload = experiment_payload(ctx, "behaviour", budgets, runs.rows, paper, methods=list(methods),
                                 forget_tasks={str(k): v for k, v in runs.forget_tasks.items()})
    return write_report(ctx.out, f"behaviour-{ctx.suite.name}",
                        f"Behaviour-level unlearning, {ctx.suite.name}", header, sections, payload)
