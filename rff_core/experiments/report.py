"""The one table writer of every experiment: seed aggregation, "ours (paper)" cells, budgets, Markdown + JSON.

Every experiment ends in :func:`write_report`, which writes ``<out>/<stem>.md`` and ``<out>/<stem>.json``
atomically. The Markdown opens with the profile and the budgets that produced the numbers (and where they
differ from the paper's), then the tables; a cell reads ``ours (paper)`` where the paper prints a number. The
JSON holds the same header as data, every per-seed row, the paper's numbers and the stages the call computed
or reused. Tables are re-rendered from stored stage results on every call (milliseconds), so they always
match the stages on disk.

Aggregation over seeds: the mean, with ``± std`` (population std, over seeds) when there are several; rows
whose value is undefined (None, e.g. a positive rate of an empty group) are left out, and a cell with no
defined value shows ``-``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rff_core.audit.report import to_jsonable
from rff_core.experiments.context import ExperimentContext, Variant
from rff_core.experiments.stages import atomic_write_text
from rff_core.reporting import format_table

__all__ = ["Report", "Section", "aggregate", "auc_cell", "budget_header", "cell", "experiment_payload",
           "verdict_cell", "write_report"]


@dataclass(frozen=True)
class Section:
    """One Markdown table: a heading, its rows (dicts of already formatted cells) and column order."""

    heading: str
    rows: list[dict[str, Any]]
    columns: list[str]
    note: str = ""


@dataclass(frozen=True)
class Report:
    """What an experiment wrote."""

    markdown: str
    payload: dict[str, Any]
    markdown_path: Path
    json_path: Path
    extra_paths: tuple[Path, ...] = ()


Stats = tuple[float | None, float | None, int]
"""(mean, std over seeds or None, number of defined values)."""


def aggregate(rows: Iterable[Mapping[str, Any]], value: str | Callable[[Mapping[str, Any]], Any]) -> Stats:
    """(mean, std over seeds or None for one value, count) of a field over ``rows``, skipping undefined values."""
    getter = (lambda r: r.get(value)) if isinstance(value, str) else value
    values = [float(v) for v in (getter(r) for r in rows) if v is not None and math.isfinite(float(v))]
    if not values:
        return None, None, 0
    return float(np.mean(values)), (float(np.std(values)) if len(values) > 1 else None), len(values)


def cell(stats: Stats, *, scale: float = 1.0, digits: int = 1, suffix: str = "",
         paper: float | None = None) -> str:
    """``mean[± std][suffix]`` of ``scale``·value, with `` (paper X)`` appended when the paper gives X."""
    mean, std, _ = stats
    text = "-" if mean is None else f"{mean * scale:.{digits}f}"
    if mean is not None and std is not None:
        text += f" ± {std * scale:.{digits}f}"
    if mean is not None:
        text += suffix
    if paper is not None:
        text += f" (paper {paper:.{digits}f}{suffix})"
    return text


def auc_cell(rows: Sequence[Mapping[str, Any]], auc: str, ci: str) -> str:
    """``AUC [low, high]`` for one seed (the bootstrap interval over trajectories); the seed mean ± std else."""
    if len(rows) == 1 and rows[0].get(auc) is not None:
        low, high = rows[0][ci]
        return f"{rows[0][auc]:.3f} [{low:.3f}, {high:.3f}]"
    return cell(aggregate(rows, auc), digits=3)


def verdict_cell(rows: Sequence[Mapping[str, Any]], key: str = "verdict") -> str:
    """The verdict of each seed (``forgotten``, ``not forgotten``, …), counted when seeds disagree."""
    verdicts = [str(r[key]).replace("_", " ") for r in rows if r.get(key) is not None]
    if not verdicts:
        return "-"
    counts = {v: verdicts.count(v) for v in dict.fromkeys(verdicts)}
    return verdicts[0] if len(counts) == 1 and len(verdicts) == 1 else ", ".join(f"{v} ×{n}" for v, n in
                                                                                counts.items())


def budget_header(ctx: ExperimentContext, variants: Sequence[Variant]) -> tuple[list[str], dict[str, Any]]:
    """Markdown bullet lines and a JSON dict naming the profile, the data and every budget, against the paper's."""
    p = ctx.profile
    steps = {v.label: int(ctx.method_config(v).total_gradient_steps()) for v in variants}
    shadows = f"{p.shadow_count} × {p.shadow_steps} steps"
    data = ctx.data_source
    episodes = (f"{p.eval_episodes_per_task} per task" if ctx.suite.multi_task else f"{p.eval_episodes}")
    if p.eval_max_episode_steps is not None:
        episodes += f" (capped at {p.eval_max_episode_steps} steps)"
    lines = [
        f"- profile **{p.name}**; suite **{ctx.suite.name}**; seeds {', '.join(map(str, p.seeds))}",
        f"- data: {data.get('name')} ({data.get('trajectories')} trajectories, {data.get('transitions')} transitions; "
        + (f"collection profile `{data['collect_profile']}`" + (f" with {data['collect_overrides']}"
           if data.get("collect_overrides") else "") if "collect_profile" in data else f"read from {data.get('path')}")
        + "; paper: D4RL medium-expert / SAC multi-task data); held-out "
        + f"{p.holdout_fraction:.0%} of trajectories",
        f"- base agent: {p.train_steps} Diffusion-QL gradient steps"
        + (f" {dict(p.agent_overrides)}" if p.agent_overrides else "") + " (paper: 100k)",
        "- gradient steps per method: " + ", ".join(f"{k} {v}" for k, v in steps.items())
        + " (paper: Retrain 100k, Fine-tuning / Random-reward 200, TrajDeleter / EraseDiff / RFF 75)",
    ]
    if "retrain" in steps:
        lines.append(f"- Retrain retrains {p.effective_retrain_steps} steps"
                     + (" = the base agent's budget (the paper retrains at its full training budget, 100k)"
                        if p.effective_retrain_steps == p.train_steps else "") + "")
    lines.append(f"- TrajAuditor shadows: {shadows} (reference: 5 × 5000); evaluation episodes: {episodes} "
                 "(paper: 10)")
    budgets = {"profile": p.name, "suite": ctx.suite.name, "seeds": list(p.seeds), "data": data,
               "train_steps": p.train_steps, "retrain_steps": p.effective_retrain_steps,
               "gradient_steps": steps, "shadows": {"count": p.shadow_count, "steps": p.shadow_steps},
               "eval_episodes": p.eval_episodes_per_task if ctx.suite.multi_task else p.eval_episodes,
               "eval_max_episode_steps": p.eval_max_episode_steps}
    return lines, budgets


def experiment_payload(
    ctx: ExperimentContext, experiment: str, budgets: Mapping[str, Any], runs: Sequence[Mapping[str, Any]],
    paper: Any, **extra: Any,
) -> dict[str, Any]:
    """The JSON document of an experiment: what ran, under which budgets, every row, the paper's numbers."""
    return {"experiment": experiment, "suite": ctx.suite.name, "profile": ctx.profile.to_dict(),
            "budgets": dict(budgets),
            "runs": [dict(r) for r in runs], "paper": paper, **extra,
            "stages": {"root": str(ctx.runner.root), "computed": list(ctx.runner.computed),
                       "reused": list(ctx.runner.reused)}}


def write_report(
    out: str | Path,
    stem: str,
    title: str,
    header: Sequence[str],
    sections: Sequence[Section],
    payload: Mapping[str, Any],
    *,
    notes: Sequence[str] = (),
    extra_paths: Sequence[Path] = (),
) -> Report:
    """Render and atomically write ``<out>/<stem>.md`` and ``<out>/<stem>.json``."""
    out = Path(out)
    parts = [f"# {title}", "", *header, ""]
    for section in sections:
        parts += [f"## {section.heading}", "", format_table(section.rows, section.columns), ""]
        if section.note:
            parts += [section.note, ""]
    if notes:
        parts += ["## Notes", "", *(f"- {n}" for n in notes), ""]
    markdown = "\n".join(parts)
    md_path = atomic_write_text(out / f"{stem}.md", markdown)
    doc = to_jsonable(dict(payload))
    doc["markdown"] = md_path.name
    json_path = atomic_write_text(out / f"{stem}.json", json.dumps(doc, indent=2, sort_keys=True) + "\n")
    return Report(markdown=markdown, payload=doc, markdown_path=md_path, json_path=json_path,
                  extra_paths=tuple(extra_paths))
