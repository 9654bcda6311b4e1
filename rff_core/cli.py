"""The ``rff`` command line.

    rff data collect --suite halfcheetah --profile small --out DIR     behaviour data (rff_core.collect)
    rff data export-policies --collect-dir DIR --out reproduction/policies/S-P   commit-size behaviour policies
    rff data regenerate --suite hopper --profile bench --out DIR       the dataset from the committed policies
    rff data info DIR                                                  summary of a native dataset
    rff train --data DIR --out RUN --steps N                            train / resume Diffusion-QL
    rff eval --run RUN --episodes 10                                    seeded evaluation
    rff experiment table1 --profile small --suite halfcheetah --out DIR  the paper's tables (rff_core.experiments)
    rff demo                                                            the end-to-end demo (make demo)

Other packages add commands through the ``rff.cli`` entry-point group: each entry point is a callable
``register(subparsers) -> None`` that adds its sub-parsers with ``set_defaults(func=fn)``, ``fn(args)
-> int``. That keeps ``rff_core`` free of service imports while one ``rff`` binary serves everything.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points
from pathlib import Path

__all__ = ["build_parser", "main"]


def _cmd_data_info(args: argparse.Namespace) -> int:
    from rff_core.commands import behaviour_summary, print_table
    from rff_core.data.dataset import TrajectoryDataset

    dataset = TrajectoryDataset.load(args.path)
    print(f"{dataset.name}: {dataset.num_trajectories} trajectories, {dataset.num_transitions} transitions, "
          f"env {dataset.env_id}, obs {dataset.obs_dim}, act {dataset.act_dim}")
    print_table(behaviour_summary(dataset), "behaviour data")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    import torch

    from rff_core.commands import TrainRequest, parse_overrides, train_run
    from rff_core.reporting import format_table

    if args.threads:
        torch.set_num_threads(args.threads)
    _, result, _ = train_run(
        TrainRequest(
            data=Path(args.data),
            out=Path(args.out),
            steps=args.steps,
            seed=args.seed,
            device=args.device,
            holdout=args.holdout,
            holdout_strategy=args.holdout_strategy,
            holdout_seed=args.holdout_seed,
            checkpoint_every=args.checkpoint_every,
            log_every=args.log_every,
            overrides=parse_overrides(args.set),
            progress=not args.no_progress,
            eval_every=args.eval_every,
            eval_episodes=args.eval_episodes,
        )
    )
    row = {"run": str(args.out), "steps": result.steps, "resumed_from": result.resumed_from,
           "wall_s": result.wall_time_s, "steps/s": result.steps_per_second,
           **{k: v for k, v in result.final_metrics.items() if k in ("critic_loss", "bc_loss", "q_loss", "q_mean")}}
    print(format_table([row], title="training"))
    print(f"summary written to {Path(args.out) / 'train_summary.json'}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    import torch

    from rff_core.commands import evaluate_run, evaluation_rows, print_table
    from rff_core.reporting import write_json

    if args.threads:
        torch.set_num_threads(args.threads)
    result, summary = evaluate_run(Path(args.run), episodes=args.episodes, seed=args.seed, device=args.device)
    print_table(evaluation_rows(result, f"diffusion-ql@{summary['steps']}"), "evaluation")
    if args.json:
        write_json(args.json, summary)
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from rff_core.demo import run_demo

    return run_demo(Path(args.out), train_steps=args.steps, episodes=args.episodes)


def _add_core_commands(sub: argparse._SubParsersAction) -> None:
    from rff_core.data.dataset import HOLDOUT_STRATEGIES

    data = sub.add_parser("data", help="behaviour datasets")
    data_sub = data.add_subparsers(dest="data_command", required=True)
    from rff_core.collect.cli import add_collect_command, add_export_command, add_regenerate_command

    add_collect_command(data_sub)
    add_export_command(data_sub)
    add_regenerate_command(data_sub)
    info = data_sub.add_parser("info", help="summarise a native dataset directory")
    info.add_argument("path")
    info.set_defaults(func=_cmd_data_info)

    tr = sub.add_parser("train", help="train (or resume) a Diffusion-QL agent on a dataset")
    tr.add_argument("--data", required=True, help="native dataset directory")
    tr.add_argument("--out", required=True, help="run directory (resumed if it holds a checkpoint)")
    tr.add_argument("--steps", type=int, required=True, help="total gradient steps")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--device", default="auto", help="auto | cpu | cuda[:k]")
    tr.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    tr.add_argument("--holdout", type=float, default=0.1, help="fraction of trajectories never trained on")
    tr.add_argument("--holdout-strategy", choices=HOLDOUT_STRATEGIES, default="stratified",
                    help="stratified: seeded, by source, task and return decile (default); tail: the last ones")
    tr.add_argument("--holdout-seed", type=int, default=0, help="seed of the stratified held-out draw")
    tr.add_argument("--checkpoint-every", type=int, default=5000)
    tr.add_argument("--log-every", type=int, default=1000)
    tr.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a DiffusionQLConfig field, e.g. --set eta=0.5")
    tr.add_argument("--eval-every", type=int, default=0, help="evaluate every N steps (0: never) → evals.jsonl")
    tr.add_argument("--eval-episodes", type=int, default=5)
    tr.add_argument("--no-progress", action="store_true")
    tr.set_defaults(func=_cmd_train)

    ev = sub.add_parser("eval", help="evaluate a run's latest checkpoint")
    ev.add_argument("--run", required=True)
    ev.add_argument("--episodes", type=int, default=10, help="episodes per task")
    ev.add_argument("--seed", type=int, default=100)
    ev.add_argument("--device", default="auto")
    ev.add_argument("--threads", type=int, default=0)
    ev.add_argument("--json", help="also write the summary here")
    ev.set_defaults(func=_cmd_eval)

    from rff_core.experiments.cli import add_experiment_command

    add_experiment_command(sub)

    demo = sub.add_parser("demo", help="collect a small dataset, train, evaluate, print a table")
    demo.add_argument("--out", default="runs/demo")
    demo.add_argument("--steps", type=int, default=3000)
    demo.add_argument("--episodes", type=int, default=5)
    demo.set_defaults(func=_cmd_demo)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rff", description="Relative Fisher Forgetting for diffusion policies")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_core_commands(sub)
    for ep in entry_points(group="rff.cli"):
        ep.load()(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (ValueError, FileNotFoundError, KeyError) as exc:
        print(f"rff: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
