"""``rff experiment {table1,table2,table3,table4,behaviour,figures}``: regenerate the paper's tables and figures.

    rff experiment table1 --profile small --suite halfcheetah --out runs/experiments/small
    rff experiment behaviour --profile small --suite cheetah-dir --out runs/experiments/small [--task 1]
    rff experiment table2 --source runs/experiments/small/behaviour-cheetah-dir.json --out runs/experiments/small

Every experiment is resumable: run the same command again after an interruption and finished stages are
reused (see :mod:`rff_core.experiments.stages`). Experiments that share ``--out`` share stages (data, base
agents, identical unlearning runs). ``--seed`` (repeatable) replaces the profile's seeds, ``--data`` its
data source (a collection profile name or a dataset directory), ``--methods`` the method list.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["EXPERIMENTS", "add_experiment_command", "run_experiment"]

EXPERIMENTS = {
    "table1": ("trajectory-level unlearning: TrajAuditor / policy audit / returns (Table 1, Fig. 5)", "halfcheetah"),
    "table2": ("runtime and gradient steps with speed-ups vs Retrain (Table 2)", "ant-dir"),
    "table3": ("RFF ablations: actor / critic / stabilisation (Table 3)", "ant-dir"),
    "table4": ("large unlearning ratios 25 %% / 50 %% (Table 4)", "hopper"),
    "behaviour": ("behaviour-level unlearning: forget one task (Fig. 6)", "ant-dir"),
    "figures": ("state-visitation densities before / after (Figs. 1, 4)", "ant-dir"),
}
"""name → (help, default suite)."""


def _log(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def run_experiment(args: argparse.Namespace) -> int:
    """Run the experiment named by ``args.experiment``; print its table and the paths written."""
    import torch

    from rff_core.experiments.behaviour import run_behaviour
    from rff_core.experiments.context import ExperimentContext
    from rff_core.experiments.figures import run_figures
    from rff_core.experiments.profiles import get_profile
    from rff_core.experiments.table1 import ALL_METHODS, run_table1
    from rff_core.experiments.table2 import run_table2
    from rff_core.experiments.table3 import run_table3
    from rff_core.experiments.table4 import TABLE4_METHODS, run_table4
    from rff_core.unlearning import available_methods

    if args.threads:
        torch.set_num_threads(args.threads)
    profile = get_profile(args.profile)
    if args.seed:
        profile = profile.replace(seeds=tuple(args.seed))
    if args.data:
        profile = profile.replace(data=args.data)
    methods = None
    if args.methods:
        methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
        unknown = sorted(set(methods) - set(available_methods()))
        if unknown:
            raise ValueError(f"unknown method(s) {', '.join(unknown)}; available: {', '.join(available_methods())}")
    suite = args.suite or EXPERIMENTS[args.experiment][1]
    ctx = ExperimentContext(Path(args.out), profile, suite, device=args.device, progress=not args.no_progress,
                            log=_log)
    name = args.experiment
    if name == "table1":
        report = run_table1(ctx, methods or ALL_METHODS)
    elif name == "table4":
        report = run_table4(ctx, methods or TABLE4_METHODS)
    elif name == "behaviour":
        report = run_behaviour(ctx, methods or ALL_METHODS, task=args.task)
    elif name == "figures":
        report = run_figures(ctx, methods or ALL_METHODS, task=args.task)
    elif name == "table3":
        report = run_table3(ctx, task=args.task)
    else:
        report = run_table2(ctx, source=args.source, task=args.task)
    print(report.markdown)
    print(f"wrote {report.markdown_path}")
    print(f"wrote {report.json_path}")
    for path in report.extra_paths:
        print(f"wrote {path}")
    print(f"stages: {len(ctx.runner.computed)} computed, {len(ctx.runner.reused)} reused under {ctx.runner.root}",
          file=sys.stderr)
    return 0


def add_experiment_command(subparsers: argparse._SubParsersAction) -> None:
    """Add ``rff experiment …`` to the ``rff`` parser."""
    parser = subparsers.add_parser("experiment", help="regenerate the paper's tables and figures (resumable)")
    sub = parser.add_subparsers(dest="experiment", required=True)
    for name, (text, default_suite) in EXPERIMENTS.items():
        p = sub.add_parser(name, help=text, description=text.replace("%%", "%"))
        p.add_argument("--profile", default="small", help="tiny | small | paper (default small)")
        p.add_argument("--suite", default=None, help=f"task suite (default {default_suite})")
        p.add_argument("--out", default="runs/experiments", help="experiment directory (stages and tables)")
        p.add_argument("--seed", type=int, action="append", default=[],
                       help="replicate seed (repeatable); replaces the profile's seeds")
        p.add_argument("--data", default=None,
                       help="collection profile name or dataset directory (replaces the profile's)")
        p.add_argument("--device", default="auto", help="auto | cpu | cuda[:k]")
        p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
        p.add_argument("--no-progress", action="store_true")
        if name in ("table1", "table4", "behaviour", "figures"):
            p.add_argument("--methods", default=None, help="comma-separated methods (default: the table's)")
        if name in ("table2", "table3", "behaviour", "figures"):
            p.add_argument("--task", type=int, default=None, help="task to forget (default: seeded random choice)")
        if name == "table2":
            p.add_argument("--source", default=None,
                           help="JSON written by table1/table4/behaviour/table3 (default: run behaviour first)")
        # options a sub-command lacks still exist on the namespace (as None) for run_experiment
        absent = {k: None for k in ("methods", "task", "source") if not any(a.dest == k for a in p._actions)}
        p.set_defaults(func=run_experiment, **absent)
