"""``table3`` — ablations of RFF on a multi-task suite (the paper's Table 3, Ant-Dir).

Four variants of the ``rff`` method forget one task (the behaviour-level stages of
:mod:`~rff_core.experiments.behaviour_level`):

    RFF(A✓/C×)  critic unlearning off     ``{"critic": False}``
    RFF(A×/C✓)  actor unlearning off      ``{"actor": False}``
    RFF-        stabilisation off         ``{"stabilise": False}``
    RFF(A✓/C✓)  full RFF                  ``{}``

and the table reports ΔR_r (retain drop, lower is better) and ΔR_f (forget drop, higher is better) in raw
return beside the paper's, plus the normalised versions. The full-RFF variant has the same stage key as the
``rff`` run of ``behaviour`` with the same profile, seed and ``--out``, so it is computed once for both.
"""

from __future__ import annotations

from rff_core.experiments.behaviour_level import behaviour_runs
from rff_core.experiments.context import ExperimentContext, Variant
from rff_core.experiments.paper import paper_numbers
from rff_core.experiments.report import (
    Report,
    Section,
    aggregate,
    budget_header,
    cell,
    experiment_payload,
    write_report,
)

__all__ = ["ABLATIONS", "ABLATION_NAMES", "run_table3"]

ABLATIONS = (
    Variant("rff_actor_only", "rff", {"critic": False}),
    Variant("rff_critic_only", "rff", {"actor": False}),
    Variant("rff_unstabilised", "rff", {"stabilise": False}),
    Variant("rff", "rff", {}),
)
ABLATION_NAMES = {"rff_actor_only": "RFF(A✓/C×)", "rff_critic_only": "RFF(A×/C✓)", "rff_unstabilised": "RFF-",
                  "rff": "RFF(A✓/C✓)"}


def run_table3(ctx: ExperimentContext, *, task: int | None = None) -> Report:
    """Run (or resume) the ablations; writes ``table3-<suite>.md/.json`` under ``ctx.out``."""
    runs = behaviour_runs(ctx, ABLATIONS, task=task)
    paper = paper_numbers("table3", ctx.suite.name) or {}
    columns = ["variant", "ΔR_r ↓", "ΔR_f ↑", "ΔR_r (norm.)", "ΔR_f (norm.)", "retain after (norm.)",
               "forget after (norm.)"]
    rows = []
    for v in ABLATIONS:
        picked = [r for r in runs.rows if r["method"] == v.label]
        ref = paper.get(v.label, {})
        rows.append({
            "variant": ABLATION_NAMES[v.label],
            "ΔR_r ↓": cell(aggregate(picked, "delta_retain"), paper=ref.get("delta_retain")),
            "ΔR_f ↑": cell(aggregate(picked, "delta_forget"), paper=ref.get("delta_forget")),
            "ΔR_r (norm.)": cell(aggregate(picked, "delta_retain_normalized")),
            "ΔR_f (norm.)": cell(aggregate(picked, "delta_forget_normalized")),
            "retain after (norm.)": cell(aggregate(picked, "retain_normalized")),
            "forget after (norm.)": cell(aggregate(picked, "forget_normalized")),
        })
    header, budgets = budget_header(ctx, ABLATIONS)
    chosen = ", ".join(f"seed {s} → task {t}" for s, t in runs.forget_tasks.items())
    header.append(f"- forgotten task per seed: {chosen}")
    payload = experiment_payload(ctx, "table3", budgets, runs.rows, paper,
                                 variants={v.label: {"method": v.method, "config": v.config} for v in ABLATIONS},
                                 forget_tasks={str(k): v for k, v in runs.forget_tasks.items()})
    return write_report(ctx.out, f"table3-{ctx.suite.name}", f"Table 3 — RFF ablations, {ctx.suite.name}", header,
                        [Section("Ablation on actor, critic and stabilisation (Table 3)", rows, columns)], payload)
