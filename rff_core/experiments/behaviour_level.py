"""Behaviour-level unlearning runs (paper §4.2–4.4, Figs. 1, 4, 6 and Tables 2, 3), shared by ``behaviour``,
``table3`` and ``figures``.

For every replicate seed: the base agent is trained on the training split of a multi-task dataset; one task is
chosen to forget (seeded, or fixed by the caller: the paper samples one at random); D_f = every training
trajectory of that task; each variant unlearns D_f; every model, the base agent included, is evaluated on
every task of the suite. Returns are reported raw and normalised by the behaviour data's per-task return
ranges, and summarised as (:func:`rff_core.visitation.return_delta`)

    ΔR_r = R̄_retain(before) − R̄_retain(after)   (lower is better)
    ΔR_f = R̄_forget(before) − R̄_forget(after)   (higher is better)

where the means run over the retained tasks and over the forgotten task. No membership audit is run here:
the paper judges behaviour-level unlearning by returns and state visitation only. Every row carries the
behaviour verdict (:func:`rff_core.audit.verdict.behaviour_verdict`: ``suppressed`` / ``not_suppressed`` /
``collateral_damage``) from the per-episode normalised returns (raw where no range is known) of the forget task
and of the retained tasks, before and after, with their intervals.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from rff_core.audit.verdict import behaviour_verdict
from rff_core.evaluation import EvaluationResult
from rff_core.experiments.context import ExperimentContext, Variant
from rff_core.experiments.sampling import choose_forget_task
from rff_core.experiments.stages import StageRecord
from rff_core.visitation import return_delta

__all__ = ["BehaviourRuns", "behaviour_runs"]


def _episode_returns(result: EvaluationResult, tasks: Sequence[int]) -> list[float]:
    """Per-episode returns on ``tasks``: normalised where the suite has a range, raw otherwise."""
    chosen = [e for e in result.episodes if e.task in set(tasks)]
    if chosen and all(e.normalized_score is not None for e in chosen):
        return [float(e.normalized_score) for e in chosen]  # type: ignore[arg-type]
    return [float(e.episode_return) for e in chosen]


@dataclass(frozen=True)
class BehaviourRuns:
    """Rows (one per seed × model) and the evaluation stages they came from (for the visitation figures)."""

    rows: list[dict[str, Any]]
    evaluations: dict[tuple[int, str], StageRecord]
    """(seed, model label) → ``eval`` stage; the label ``original`` is the base agent."""
    forget_tasks: dict[int, int]
    """seed → the task forgotten under that seed."""
    unlearnings: dict[tuple[int, str], StageRecord] = field(default_factory=dict)
    """(seed, variant label) → ``unlearn`` stage (its ``result.json`` holds the Fisher summary)."""


def behaviour_runs(ctx: ExperimentContext, variants: Sequence[Variant], *, task: int | None = None) -> BehaviourRuns:
    """Run (or reuse) every stage of the behaviour-level experiment."""
    if not ctx.suite.multi_task:
        raise ValueError(f"behaviour-level experiments need a multi-task suite, not {ctx.suite.name!r}")
    dataset = ctx.dataset()
    split = ctx.holdout(dataset)
    return_range = ctx.return_range(dataset)
    tasks = sorted({t for t in split.train.tasks if t is not None})
    if task is not None and task not in tasks:
        raise ValueError(f"task {task} is not among the training data's tasks {tasks}")
    rows: list[dict[str, Any]] = []
    evaluations: dict[tuple[int, str], StageRecord] = {}
    forget_tasks: dict[int, int] = {}
    unlearnings: dict[tuple[int, str], StageRecord] = {}
    for seed in ctx.profile.seeds:
        base = ctx.base_agent(split.train, seed)
        forget_task = choose_forget_task(split.train, seed) if task is None else int(task)
        forget_tasks[seed] = forget_task
        forget_ids = split.train.select_ids({"task": forget_task})
        before_record = ctx.evaluation(base, return_range, base.path.name)
        before = ctx.evaluation_result(before_record)
        retain_tasks = sorted(set(before.per_task) - {forget_task})
        targets = [("original", base, before_record)]
        for v in variants:
            record = unlearnings[(seed, v.label)] = ctx.unlearning(base, split.train, forget_ids, v, seed)
            targets.append((v.label, record, ctx.evaluation(record, return_range, record.path.name)))
        for label, record, ev in targets:
            evaluations[(seed, label)] = ev
            after = ctx.evaluation_result(ev)
            delta = return_delta(before, after, [forget_task])
            verdict = behaviour_verdict(_episode_returns(before, [forget_task]), _episode_returns(after, [forget_task]),
                                        _episode_returns(before, retain_tasks), _episode_returns(after, retain_tasks),
                                        ctx.verdict_config())
            norm = ev.result["per_task_normalized"]
            norm_before = before_record.result["per_task_normalized"]
            retain_n, forget_n = ctx.task_means(norm, retain_tasks), ctx.task_means(norm, [forget_task])
            retain_nb, forget_nb = ctx.task_means(norm_before, retain_tasks), ctx.task_means(norm_before, [forget_task])
            unlearned = label != "original"
            rows.append({
                "seed": seed,
                "setting": "forget one task",
                "method": label,
                "forget_task": forget_task,
                "forget_trajectories": len(forget_ids),
                "gradient_steps": record.result["gradient_steps"] if unlearned else None,
                "wall_time_s": record.result["wall_time_s"] if unlearned else None,
                "phase_seconds": record.result["phase_seconds"] if unlearned else None,
                **delta.to_dict(),
                "retain_normalized": retain_n,
                "forget_normalized": forget_n,
                "delta_retain_normalized": None if retain_n is None or retain_nb is None else retain_nb - retain_n,
                "delta_forget_normalized": None if forget_n is None or forget_nb is None else forget_nb - forget_n,
                "per_task": ev.result["per_task"],
                "per_task_normalized": norm,
                "verdict": verdict.verdict,
                "verdict_detail": verdict.to_dict(),
                "stages": {"model": record.name, "eval": ev.name},
            })
    return BehaviourRuns(rows=rows, evaluations=evaluations, forget_tasks=forget_tasks, unlearnings=unlearnings)
