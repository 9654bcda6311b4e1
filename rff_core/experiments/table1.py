"""``table1`` — trajectory-level unlearning on one MuJoCo suite: the paper's Table 1 and Fig. 5.

Regenerates, for hopper / halfcheetah / walker2d medium-expert data, with D_f = 1 % and 5 % of the training
trajectories sampled at random (:mod:`~rff_core.experiments.trajectory` runs every stage):

* TrajAuditor positive predictions (%) on D_f and on the retain sample, for all six methods (Table 1), with
  the paper's number beside ours;
* the policy-only membership audit (positive % on D_f and AUC of D_f against the held-out tail; the audit's
  power, AUC of D_r members against the held-out tail, beside it) — not in the paper: TrajAuditor reads the
  critic, which the judged methods also edit;
* the D4RL-normalised return after unlearning (Fig. 5; a bar chart in the paper, so no numbers beside ours).

Differences from the paper: our own SAC-collected medium-expert data instead of D4RL's (not downloadable
here), the profile's budgets (printed in the table's header), and the ``Original`` column (the base agent
before unlearning, audited the same way).
"""

from __future__ import annotations

from collections.abc import Sequence

from rff_core.experiments.context import ExperimentContext, Variant
from rff_core.experiments.paper import METHOD_NAMES, fraction_key, paper_numbers
from rff_core.experiments.report import (
    Report,
    Section,
    aggregate,
    auc_cell,
    budget_header,
    cell,
    experiment_payload,
    verdict_cell,
    write_report,
)
from rff_core.experiments.trajectory import trajectory_runs

__all__ = ["ALL_METHODS", "TABLE1_SUITES", "run_table1"]

TABLE1_SUITES = ("hopper", "halfcheetah", "walker2d")
ALL_METHODS = ("retrain", "finetune", "random_reward", "trajdeleter", "erasediff", "rff")


def _pct(fraction: float) -> str:
    return f"{fraction * 100:g}%"


def run_table1(ctx: ExperimentContext, methods: Sequence[str] = ALL_METHODS) -> Report:
    """Run (or resume) Table 1 on ``ctx.suite`` and write ``table1-<suite>.md/.json`` under ``ctx.out``."""
    if ctx.suite.name not in TABLE1_SUITES:
        raise ValueError(f"table1 runs on {', '.join(TABLE1_SUITES)}, not {ctx.suite.name!r}")
    variants = [Variant(m, m) for m in methods]
    fractions = ctx.profile.trajectory_fractions
    runs = trajectory_runs(ctx, fractions, variants)
    paper = paper_numbers("table1", ctx.suite.name) or {}
    labels = ["original", *methods]
    columns = ["data", *(METHOD_NAMES.get(m, m) for m in labels)]

    def pick(setting: str, label: str) -> list[dict]:
        return [r for r in runs if r["setting"] == setting and r["method"] == label]

    audit_rows, policy_rows, return_rows, membership_rows = [], [], [], []
    membership_columns = [*columns, "2nd seed (control)"]
    for f in fractions:
        s = fraction_key(f)
        retain_row = {"data": f"D_r (with D_f {_pct(f)})"}
        forget_row = {"data": f"D_f,{_pct(f)}"}
        pol_rate, pol_auc, pol_power = ({"data": f"D_f,{_pct(f)} positive"}, {"data": f"D_f,{_pct(f)} AUC vs held-out"},
                                        {"data": f"D_r AUC vs held-out ({_pct(f)} split)"})
        ret = {"data": f"normalised return (D_f {_pct(f)})"}
        for label, col in zip(labels, columns[1:], strict=True):
            rows = pick(s, label)
            retain_row[col] = cell(aggregate(rows, "trajauditor_retain_rate"), scale=100, suffix="%",
                                   paper=paper.get("retain", {}).get(label))
            forget_row[col] = cell(aggregate(rows, "trajauditor_forget_rate"), scale=100, suffix="%",
                                   paper=paper.get(s, {}).get(label))
            pol_rate[col] = cell(aggregate(rows, "policy_forget_rate"), scale=100, suffix="%")
            pol_auc[col] = cell(aggregate(rows, "policy_forget_auc"), digits=3)
            pol_power[col] = cell(aggregate(rows, "policy_member_auc"), digits=3)
            ret[col] = cell(aggregate(rows, "normalized_return"))
        audit_rows += [retain_row, forget_row]
        policy_rows += [pol_rate, pol_auc, pol_power]
        return_rows.append(ret)
        m_auc = {"data": f"D_f,{_pct(f)} AUC vs held-out [95 % CI]"}
        m_power = {"data": f"D_r sample AUC vs held-out ({_pct(f)} split)"}
        m_verdict = {"data": f"verdict (D_f {_pct(f)})"}
        for label, col in zip([*labels, "control_positive"], membership_columns[1:], strict=True):
            rows = pick(s, label)
            m_auc[col] = auc_cell(rows, "membership_forget_auc", "membership_forget_auc_ci")
            m_power[col] = auc_cell(rows, "membership_member_auc", "membership_member_auc_ci")
            m_verdict[col] = verdict_cell(rows)
        membership_rows += [m_auc, m_power, m_verdict]
    controls = [r for r in runs if r.get("control")]
    control_lines = [f"{r['control']['name']} control ({METHOD_NAMES.get(r['method'], r['method'])}, seed "
                     f"{r['seed']}, D_f {_pct(r['fraction'])}): expected {r['control']['expected']}, observed "
                     f"{r['control']['observed']} → **{'passed' if r['control']['passed'] else 'FAILED'}**"
                     for r in controls]

    header, budgets = budget_header(ctx, variants)
    sizes = sorted({(r["fraction"], r["forget_trajectories"], r["retain_trajectories"]) for r in runs})
    header.append("- D_f sizes: " + "; ".join(f"{_pct(f)} → {k} trajectories (D_r {n})" for f, k, n in sizes))
    sections = [
        Section("TrajAuditor positive predictions (Table 1)", audit_rows, columns,
                "Higher is better on D_r, lower on D_f. `Original` is the base agent before unlearning."),
        Section("Calibrated membership audit and verdict", membership_rows, membership_columns,
                "LiRA-style scores against reference agents trained from scratch on random halves of the data "
                "(rff_core.audit.membership). AUC 0.5 = D_f scores like never-seen data. The verdict rule "
                "(rff_core.audit.verdict): forgotten when the TOST interval of D_f's AUC lies within 0.5 ± the "
                "margin, not forgotten above it, over-forgotten below it; inconclusive when the power control "
                "(the original's D_r AUC interval above 0.5) fails. Controls: " + ("; ".join(control_lines) or
                                                                                  "none")),
        Section("Policy-only membership audit", policy_rows, columns,
                "Positive: the actor's denoising loss on a trajectory is below the held-out set's 90 % quantile. "
                "AUC 0.5 = D_f looks never seen; the D_r row is the audit's power on this model."),
        Section("Normalised return after unlearning (Fig. 5)", return_rows, columns,
                "D4RL-normalised score (0 = random, 100 = expert); the paper shows these as bars only."),
    ]
    payload = experiment_payload(ctx, "table1", budgets, runs, paper, fractions=list(fractions), methods=list(methods))
    return write_report(ctx.out, f"table1-{ctx.suite.name}", f"Table 1 — trajectory-level unlearning, {ctx.suite.name}",
                        header, sections, payload)
