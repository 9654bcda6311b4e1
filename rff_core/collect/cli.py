"""Command line of dataset collection: ``rff data collect`` and ``python -m rff_core.collect``.

``add_collect_command`` plugs ``collect`` into the ``rff data`` sub-commands of the project CLI;
``main`` is the same command standalone. ``run_collect`` runs the pipeline, prints a short table
(transitions, episodes, mean return per source and per task, the medium step, wall times) and
writes it as JSON to ``<out>/summary.json`` beside the dataset.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rff_core.collect.kinds import KINDS
from rff_core.collect.profiles import PROFILES
from rff_core.data import TrajectoryDataset
from rff_core.envs import suite_names

__all__ = ["add_collect_arguments", "add_collect_command", "main", "run_collect", "summarize"]


def add_collect_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the collection options to ``parser``."""
    parser.add_argument("--suite", required=True, choices=suite_names(), help="task suite to collect")
    parser.add_argument("--profile", default="small", choices=sorted(PROFILES),
                        help="compute budget (tiny: tests, small: demo, bench: benchmark data)")
    parser.add_argument("--kind", default=None, choices=list(KINDS),
                        help="D4RL-style mixture (default: medium-expert; expert for multi-task suites)")
    parser.add_argument("--out", required=True, type=Path, help="work and output directory (resumable)")
    parser.add_argument("--seed", type=int, default=0, help="seed of SAC, envs and rollouts")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads of the SAC training (default 1: leaves a core to a second process)")
    return parser


def add_collect_command(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``collect`` on ``subparsers`` (the sub-commands of ``rff data``)."""
    parser = subparsers.add_parser(
        "collect", help="train SAC behaviour policies and collect a D4RL-style offline dataset",
        description="Train a SAC behaviour policy, pick its medium checkpoint and roll out "
                    "medium / expert episodes into a native TrajectoryDataset (resumable).",
    )
    add_collect_arguments(parser)
    parser.set_defaults(func=run_collect)
    return parser


def summarize(dataset: TrajectoryDataset, dataset_path: Path) -> dict[str, Any]:
    """JSON-ready summary of a collected dataset."""
    meta = dataset.metadata
    returns = dataset.returns()
    per_source: dict[str, list[float]] = {}
    per_task: dict[str, dict[str, list[float]]] = {}
    for info in dataset.infos:
        per_source.setdefault(info.source, []).append(returns[info.id])
        if info.task is not None:
            per_task.setdefault(info.source, {}).setdefault(str(info.task), []).append(returns[info.id])
    return {
        "dataset": dataset.name,
        "path": str(dataset_path),
        "env_id": dataset.env_id,
        "transitions": dataset.num_transitions,
        "episodes": dataset.num_trajectories,
        "sources": {s: {"episodes": len(r), "mean_return": float(np.mean(r)), "std_return": float(np.std(r))}
                    for s, r in per_source.items()},
        "task_mean_returns": {s: {k: float(np.mean(v)) for k, v in tasks.items()}
                              for s, tasks in per_task.items()},
        "medium_checkpoint": meta.get("medium_checkpoint"),
        "expert_checkpoint": meta.get("expert_checkpoint"),
        "sac_steps": meta.get("budgets", {}).get("sac_steps"),
        "wall_s": meta.get("wall_s"),
    }


def _print_table(summary: dict[str, Any]) -> None:
    print(f"dataset {summary['dataset']} ({summary['env_id']}) -> {summary['path']}")
    print(f"  transitions {summary['transitions']}, episodes {summary['episodes']}, "
          f"SAC steps {summary['sac_steps']}")
    print(f"  {'source':<12} {'episodes':>8} {'mean return':>12} {'std':>9}")
    for source, row in summary["sources"].items():
        print(f"  {source:<12} {row['episodes']:>8d} {row['mean_return']:>12.1f} {row['std_return']:>9.1f}")
    for source, tasks in summary["task_mean_returns"].items():
        # Up to 50 tasks: the extremes and the mean fit one line; every task is in summary.json.
        lo, hi = min(tasks, key=tasks.__getitem__), max(tasks, key=tasks.__getitem__)
        print(f"  {source} per task ({len(tasks)} tasks): mean {np.mean(list(tasks.values())):.1f}, "
              f"min {tasks[lo]:.1f} (task {lo}), max {tasks[hi]:.1f} (task {hi})")
    med, exp = summary["medium_checkpoint"], summary["expert_checkpoint"]
    if med:
        print(f"  medium checkpoint: step {med['step']} (eval return {med['return']:.1f}; target "
              f"{med['target_return']:.1f}, {med['fraction']:.3f} of the way from {med['first_return']:.1f} "
              f"to the final {med['final_return']:.1f})")
    if exp:
        print(f"  expert checkpoint: step {exp['step']} (eval return {exp['return']:.1f})")
    if summary["wall_s"]:
        print("  wall time: " + ", ".join(f"{k} {v:.1f}s" for k, v in summary["wall_s"].items()))


def run_collect(args: argparse.Namespace) -> int:
    """Run the collection described by parsed ``args``; print and save the summary; exit code 0."""
    from rff_core.collect.pipeline import collect_dataset  # torch and stable-baselines3: only when collecting

    dataset = collect_dataset(args.suite, args.profile, out_dir=args.out, seed=args.seed, kind=args.kind,
                              progress=not args.no_progress, threads=args.threads)
    summary = summarize(dataset, Path(args.out) / "dataset")
    _print_table(summary)
    path = Path(args.out) / "summary.json"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)
    print(f"  summary: {path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Standalone entry point: ``python -m rff_core.collect --suite ... --profile ... --out ...``."""
    parser = add_collect_arguments(argparse.ArgumentParser(
        prog="python -m rff_core.collect", description="Collect a D4RL-style offline dataset (resumable)."))
    return run_collect(parser.parse_args(argv))
