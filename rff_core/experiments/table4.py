"""``table4`` — large unlearning ratios: the paper's Table 4 (Hopper, D_f = 25 % and 50 %).

Same stages as Table 1 (:mod:`~rff_core.experiments.trajectory`) at the profile's ``large_fractions``, for
Retrain, TrajDeleter, EraseDiff and RFF (the paper's columns; ``--methods`` may add others). Reported per
fraction: the normalised return R̂ (as the paper prints it: the D4RL score / 100) and TrajAuditor positives on
D_f, with the paper's numbers beside ours; the retain-sample rate and the policy-only audit's AUC are added
below them. Any single-task suite runs; the paper's numbers exist for Hopper only.
"""

from __future__ import annotations

from collections.abc import Sequence

from rff_core.experiments.context import ExperimentContext, Variant
from rff_core.experiments.paper import METHOD_NAMES, fraction_key, paper_numbers
from rff_core.experiments.report import (
    Report,
    Section,
    aggregate,
    budget_header,
    cell,
    experiment_payload,
    write_report,
)
from rff_core.experiments.trajectory import trajectory_runs

__all__ = ["TABLE4_METHODS", "run_table4"]

TABLE4_METHODS = ("retrain", "trajdeleter", "erasediff", "rff")


def run_table4(ctx: ExperimentContext, methods: Sequence[str] = TABLE4_METHODS) -> Report:
    """Run (or resume) Table 4 on ``ctx.suite`` and write ``table4-<suite>.md/.json`` under ``ctx.out``."""
    variants = [Variant(m, m) for m in methods]
    fractions = ctx.profile.large_fractions
    runs = trajectory_runs(ctx, fractions, variants)
    paper = paper_numbers("table4", ctx.suite.name) or {}
    labels = ["original", *methods]
    columns = ["ratio", "metric", *(METHOD_NAMES.get(m, m) for m in labels)]
    rows = []
    for f in fractions:
        s = fraction_key(f)
        ratio = f"{f * 100:g}%"
        metrics = (
            ("R̂", "normalized_return", 0.01, 2, "", "normalized_return"),
            (f"D_f,{ratio} TrajAuditor positive", "trajauditor_forget_rate", 100, 1, "%", "forget_positive"),
            ("D_r TrajAuditor positive", "trajauditor_retain_rate", 100, 1, "%", None),
            ("D_f policy-audit AUC", "policy_forget_auc", 1, 3, "", None),
        )
        for name, field, scale, digits, suffix, paper_field in metrics:
            row = {"ratio": ratio, "metric": name}
            for label, col in zip(labels, columns[2:], strict=True):
                picked = [r for r in runs if r["setting"] == s and r["method"] == label]
                ref = paper.get(s, {}).get(label, {}).get(paper_field) if paper_field else None
                row[col] = cell(aggregate(picked, field), scale=scale, digits=digits, suffix=suffix, paper=ref)
            rows.append(row)
    header, budgets = budget_header(ctx, variants)
    sections = [Section("Utility vs unlearning efficacy at large ratios (Table 4)", rows, columns,
                        "R̂ ↑ better (D4RL score / 100); D_f positives ↓ better. `Original`: before unlearning.")]
    payload = experiment_payload(ctx, "table4", budgets, runs, paper, fractions=list(fractions), methods=list(methods))
    return write_report(ctx.out, f"table4-{ctx.suite.name}", f"Table 4 — large unlearning ratios, {ctx.suite.name}",
                        header, sections, payload)
