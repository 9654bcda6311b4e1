"""Command line of dataset collection: ``rff data collect``, ``export-policies``, ``regenerate``.

``add_collect_command`` plugs ``collect`` into the ``rff data`` sub-commands of the project CLI;
``main`` is the same command standalone (``python -m rff_core.collect``). ``run_collect`` runs the
pipeline, prints a short table (transitions, episodes, mean return per source and per task, the medium
step, wall times) and writes it as JSON to ``<out>/summary.json`` beside the dataset.

``rff data export-policies --collect-dir runs/collect/hopper-bench --out reproduction/policies/hopper-bench``
writes a finished collection's behaviour policies into the committed ``reproduction/`` folder and its
manifest; ``rff data regenerate --suite hopper --profile bench --out DIR`` makes ``DIR/dataset`` from them
without training SAC, and fails unless it matches the manifest (:mod:`rff_core.collect.reproduction`).
``collect`` itself regenerates from those committed policies instead of training SAC when they were exported
from a collection with exactly its arguments (``--train`` trains anyway).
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

__all__ = [
    "add_collect_arguments",
    "add_collect_command",
    "add_export_command",
    "add_regenerate_command",
    "main",
    "run_collect",
    "run_export",
    "run_regenerate",
    "summarize",
]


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
    parser.add_argument("--train", action="store_true",
                        help="train SAC even when reproduction/ holds the policies of this exact collection "
                             "(by default the dataset is then regenerated from them)")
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


def add_export_command(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``export-policies`` on ``subparsers`` (the sub-commands of ``rff data``)."""
    parser = subparsers.add_parser(
        "export-policies", help="export a collection's behaviour policies into reproduction/ (+ MANIFEST)",
        description="Write the medium and expert SAC actors of a finished collection as safetensors + JSON, "
                    "record their SHA-256 in the manifest, regenerate the dataset from them and record its hashes.",
    )
    parser.add_argument("--collect-dir", required=True, type=Path, help="a collection's --out directory")
    parser.add_argument("--out", required=True, type=Path, help="reproduction/policies/<suite>-<profile>")
    parser.add_argument("--root", type=Path, default=None,
                        help="folder of MANIFEST.json (default: the grandparent of --out)")
    parser.add_argument("--dataset-out", type=Path, default=None,
                        help="keep the regenerated dataset in DIR/dataset (default: a temporary directory)")
    parser.set_defaults(func=run_export)
    return parser


def add_regenerate_command(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``regenerate`` on ``subparsers`` (the sub-commands of ``rff data``)."""
    parser = subparsers.add_parser(
        "regenerate", help="roll a dataset out from the committed behaviour policies (no SAC training)",
        description="Check the committed policy files against reproduction/MANIFEST.json, roll the dataset out "
                    "with the float64 actor into OUT/dataset, and fail unless its content hash matches.",
    )
    parser.add_argument("--suite", required=True, choices=suite_names())
    parser.add_argument("--profile", required=True, choices=sorted(PROFILES))
    parser.add_argument("--out", required=True, type=Path, help="output directory (the dataset goes in OUT/dataset)")
    parser.add_argument("--reproduction", type=Path, default=None,
                        help="the reproduction folder (default: the source tree's reproduction/)")
    parser.set_defaults(func=run_regenerate)
    return parser


def run_export(args: argparse.Namespace) -> int:
    """``rff data export-policies``: print the recorded dataset entry; exit code 0."""
    from rff_core.collect.reproduction import export_policies

    entry = export_policies(args.collect_dir, args.out, root=args.root, dataset_out=args.dataset_out)
    print(f"exported {entry['suite']}-{entry['profile']} to {args.out}: {entry['num_trajectories']} trajectories, "
          f"{entry['num_transitions']} transitions")
    print(f"  fingerprint {entry['fingerprint']}\n  content_sha256 {entry['content_sha256']}")
    print(f"  collection's own dataset: {entry['collected']}")
    return 0


def run_regenerate(args: argparse.Namespace) -> int:
    """``rff data regenerate``: regenerate, verify, print the summary table; exit code 0 (an error otherwise)."""
    import time

    from rff_core.collect.reproduction import dataset_content_hash, regenerate_dataset

    t = time.perf_counter()
    dataset = regenerate_dataset(args.suite, args.profile, args.out, root=args.reproduction)
    summary = summarize(dataset, Path(args.out) / "dataset")
    summary.update(dataset_content_hash(dataset), verified=True, regenerate_wall_s=time.perf_counter() - t)
    _print_table(summary)
    print(f"  verified against the manifest: content_sha256 {summary['content_sha256']}")
    _write_summary(Path(args.out) / "summary.json", summary)
    return 0


def _write_summary(path: Path, summary: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)
    print(f"  summary: {path}")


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
                              progress=not args.no_progress, threads=args.threads, use_reproduction=not args.train)
    summary = summarize(dataset, Path(args.out) / "dataset")
    _print_table(summary)
    _write_summary(Path(args.out) / "summary.json", summary)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Standalone entry point: ``python -m rff_core.collect --suite ... --profile ... --out ...``."""
    parser = add_collect_arguments(argparse.ArgumentParser(
        prog="python -m rff_core.collect", description="Collect a D4RL-style offline dataset (resumable)."))
    return run_collect(parser.parse_args(argv))
