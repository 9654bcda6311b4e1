"""How far RFF's Fisher estimates can be trusted, as a function of their budget (issue 15, deliverable 6).

Runs RFF on a trained agent with ``fisher_batches`` ∈ ``--batches`` (× ``fisher_batch_size`` transitions per set)
and reports, from each run's ``fisher_summary["reliability"]`` (:func:`rff_core.fisher.split_half_reliability`):
the split-half Spearman ρ of F^r, of F^f and of the weights w = F^f / (F^r + ε′), their Spearman–Brown full-budget
values, the samples actually drawn (a set smaller than the budget caps it: one shuffled pass), and RFF's wall
time. Prints a table and writes JSON; no thresholds (the README of docs/results says what the numbers mean).

    python benchmarks/fisher_reliability.py --agent CHECKPOINT_DIR --data DATASET_DIR --fraction 0.05
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import torch

from rff_core.agents.checkpoint import load_agent
from rff_core.data import TrajectoryDataset
from rff_core.experiments.sampling import sample_forget_ids
from rff_core.unlearning import unlearn

RESULTS = Path(__file__).resolve().parent / "results"


def _row(batches: int, result: Any, wall: float) -> dict[str, Any]:
    reliability = (result.fisher_summary or {}).get("reliability", {})
    keys = ("spearman_retain", "spearman_retain_full", "spearman_forget", "spearman_forget_full",
            "spearman_weights", "spearman_weights_full", "retain_samples", "forget_samples")
    return {"fisher_batches": batches, **{k: reliability.get(k) for k in keys}, "rff_wall_s": wall}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent", required=True, help="checkpoint directory of the trained agent")
    parser.add_argument("--data", required=True, help="native dataset directory it was trained on")
    parser.add_argument("--holdout-fraction", type=float, default=0.1)
    parser.add_argument("--fraction", type=float, default=0.05, help="forget fraction of the training split")
    parser.add_argument("--batches", type=int, nargs="+", default=[2, 8, 32])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=str(RESULTS / "fisher_reliability.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    agent, _, _ = load_agent(args.agent, device="cpu")
    dataset = TrajectoryDataset.load(args.data)
    train = dataset.split_holdout(args.holdout_fraction, 0, strategy="stratified").train
    forget_ids = sample_forget_ids(train, args.fraction, 0)
    rows = []
    for batches in args.batches:
        start = time.perf_counter()
        _, result = unlearn(agent, train, forget_ids=forget_ids, method="rff",
                            config={"fisher_batches": batches}, seed=0)
        rows.append(_row(batches, result, time.perf_counter() - start))
        print(json.dumps(rows[-1]), flush=True)

    header = ["batches", "samples r / f", "ρ F^r (SB)", "ρ F^f (SB)", "ρ w (SB)", "RFF s"]
    print("| " + " | ".join(header) + " |\n|" + "---|" * len(header))
    def cell(r: dict[str, Any], name: str) -> str:
        v, full = r[name], r[f"{name}_full"]
        return "—" if v is None else f"{v:.3f} ({full:.3f})"

    for r in rows:
        print(f"| {r['fisher_batches']} | {r['retain_samples']} / {r['forget_samples']} | {cell(r, 'spearman_retain')} "
              f"| {cell(r, 'spearman_forget')} | {cell(r, 'spearman_weights')} | {r['rff_wall_s']:.1f} |")
    out = {"benchmark": "fisher_reliability", "agent": args.agent, "data": args.data, "fraction": args.fraction,
           "forget_trajectories": len(forget_ids), "threads": args.threads, "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
