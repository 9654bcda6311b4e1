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
   membership audit (positive rate and AUC of D_f against the held-out set), the calibrated membership audit
   (:mod:`rff_core.audit.membership`, reference agents built once per seed on the whole dataset) with its
   verdict (:mod:`rff_core.audit.verdict`: the power control on the original, the equivalence rule on D_f) and
   an evaluation (D4RL normalised return, Fig. 5);
6. the controls: a second model trained on the same data with another seed (``profile.control_seed_offset``)
   must be judged to hold D_f (positive), Retrain must be judged as never having seen it (negative).

One flat JSON row per (seed, fraction, method) is returned, the controls as rows of method ``control_positive``
(their ``control`` field says whether the control passed); tables are pivots of these rows.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from rff_core.audit.verdict import membership_verdict, negative_control, positive_control, power_control
from rff_core.experiments.context import ExperimentContext, Variant
from rff_core.experiments.paper import fraction_key
from rff_core.experiments.sampling import sample_forget_ids

__all__ = ["trajectory_runs"]


class _StoredScores:
    """A ``membership`` stage's score arrays, shaped like the report the verdict's control functions read."""

    def __init__(self, result: Mapping[str, Any]) -> None:
        self.result = result

    def scores(self, group: str, kind: str) -> np.ndarray:
        if kind != self.result["score"]:
            raise ValueError(f"the stage kept {self.result['score']!r} scores, not {kind!r}")
        return np.asarray(self.result["scores"][group], dtype=np.float64)


def _membership_fields(ctx: ExperimentContext, audit: Any, power: Any) -> dict[str, Any]:
    forget = audit.result["forget"]
    verdict = membership_verdict(audit.result["scores"]["forget"], audit.result["scores"]["holdout"], power,
                                 ctx.verdict_config())
    return {"membership_forget_auc": forget["auc"], "membership_forget_auc_ci": forget["auc_ci"],
            "membership_forget_tpr": forget["tpr"], "membership_member_auc": audit.result["members"]["auc"],
            "membership_member_auc_ci": audit.result["members"]["auc_ci"], "verdict": verdict.verdict,
            "verdict_label": verdict.label, "verdict_detail": verdict.to_dict()}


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
        twin = ctx.base_agent(split.train, seed + ctx.profile.control_seed_offset)  # the positive control
        references = ctx.references(base, dataset)
        for fraction in fractions:
            setting = fraction_key(fraction)
            forget_ids = sample_forget_ids(split.train, fraction, seed)
            parts = split.train.forget_retain(ids=forget_ids)
            shadows = ctx.shadows(base, parts.retain, seed)
            targets = [("original", base)] + [
                (v.label, ctx.unlearning(base, split.train, forget_ids, v, seed)) for v in variants
            ]
            audits = {label: ctx.membership_audit(record, references, parts.forget, parts.retain, split.holdout,
                                                  f"{record.path.name}-f{setting}")
                      for label, record in [*targets, ("control_positive", twin)]}
            members = audits["original"].result["members"]  # the power control: the model before unlearning
            power = power_control(members["auc"], tuple(members["auc_ci"]), n=members["n"],
                                  n_holdout=members["n_holdout"], score=ctx.verdict_config().score)
            for label, record in targets:
                stem = f"{record.path.name}-f{setting}"
                traj = ctx.traj_audit(record, base, shadows, parts.forget, parts.retain, seed, stem)
                policy = ctx.policy_audit(record, parts.forget, parts.retain, split.holdout, stem)
                evaluation = ctx.evaluation(record, None, record.path.name)
                unlearned = label != "original"
                control = (negative_control(_StoredScores(audits[label].result), ctx.verdict_config()).to_dict()
                           if label == "retrain" else None)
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
                    **_membership_fields(ctx, audits[label], power),
                    "control": control,
                    "stages": {"model": record.name, "trajaudit": traj.name, "policyaudit": policy.name,
                               "eval": evaluation.name, "shadows": shadows.name,
                               "membership": audits[label].name, "references": references.name},
                })
            rows.append({
                "seed": seed, "setting": setting, "fraction": float(fraction), "method": "control_positive",
                "forget_trajectories": len(forget_ids), "retain_trajectories": parts.retain.num_trajectories,
                **_membership_fields(ctx, audits["control_positive"], power),
                "control": positive_control(_StoredScores(audits["control_positive"].result),
                                            ctx.verdict_config()).to_dict(),
                "stages": {"model": twin.name, "membership": audits["control_positive"].name,
                           "references": references.name},
            })
    return rows
