"""Trajectory-level unlearning runs (paper §4.2, Tables 1 and 4, Fig. 5), shared by ``table1`` and ``table4``.

For every replicate seed and every forget fraction f:

1. the base agent is trained on the training split (the dataset minus its held-out tail);
2. D_f = a seeded uniform sample of round(f · n) training trajectories (:mod:`~rff_core.experiments.sampling`),
   D_r = the rest of the training split;
3. TrajAuditor shadows are prepared for (base agent, D_r);
4. every method unlearns D_f from the base agent; the base agent itself is audited too (row ``original``:
   what the auditors say before unlearning, which the paper does not report but which tells whether an audit
   can see D_f at all on this data);
5. every model gets a TrajAuditor audit (positive rate on D_f and on the retain sample), the policy-only
   membership audit (positive rate and AUC of D_f against the held-out tail) and an evaluation (D4RL
   normalised return, Fig. 5).

One flat JSON row per (seed, fraction, method) is returned; tables are pivots of these rows.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from rff_core.experiments.context import ExperimentContext, Variant
from rff_core.experiments.paper import fraction_key
from rff_core.experiments.sampling import sample_forget_ids

__all__ = ["trajectory_runs"]


def trajectory_runs(
    ctx: ExperimentContext, fractions: Sequence[float], variants: Sequence[Variant]
) -> list[dict[str, Any]]:
    """Run (or reuse) every stage of the trajectory-level experiment; one row per (seed, fraction, model)."""
    if ctx.suite.multi_task:
        raise ValueError(f"trajectory-level experiments run on single-task suites, not {ctx.suite.name!r}")
    dataset = ctx.dataset()
    split = ctx.holdout(dataset)
    rows: list[dict[str, Any]] = []
    for seed in ctx.profile.seeds:
        base = ctx.base_agent(split.train, seed)
        for fraction in fractions:
            setting = fraction_key(fraction)
            forget_ids = sample_forget_ids(split.train, fraction, seed)
            parts = split.train.forget_retain(ids=forget_ids)
            shadows = ctx.shadows(base, parts.retain, seed)
            targets = [("original", base)] + [
                (v.label, ctx.unlearning(base, split.train, forget_ids, v, seed)) for v in variants
            ]
            for label, record in targets:
                stem = f"{record.path.name}-f{setting}"
                traj = ctx.traj_audit(record, base, shadows, parts.forget, parts.retain, seed, stem)
                policy = ctx.policy_audit(record, parts.forget, parts.retain, split.holdout, stem)
                evaluation = ctx.evaluation(record, None, record.path.name)
                unlearned = label != "original"
                rows.append({
                    "seed": seed,
                    "setting": setting,
                    "fraction": float(fraction),
                    "method": label,
                    "forget_trajectories": len(forget_ids),
                    "retain_trajectories": parts.retain.num_trajectories,
                    "gradient_steps": record.result["gradient_steps"] if unlearned else None,
                    "wall_time_s": record.result["wall_time_s"] if unlearned else None,
                    "phase_seconds": record.result["phase_seconds"] if unlearned else None,
                    "trajauditor_forget_rate": traj.result["forget_positive_rate"],
                    "trajauditor_retain_rate": traj.result["retain_positive_rate"],
                    "policy_forget_rate": policy.result["forget_positive_rate"],
                    "policy_forget_auc": policy.result["forget_auc"],
                    "policy_member_auc": policy.result["member_auc"],
                    "normalized_return": evaluation.result["mean_normalized"],
                    "mean_return": evaluation.result["mean_return"],
                    "stages": {"model": record.name, "trajaudit": traj.name, "policyaudit": policy.name,
                               "eval": evaluation.name, "shadows": shadows.name},
                })
    return rows
