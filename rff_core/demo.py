"""The end-to-end demo behind ``make demo``: behaviour data → Diffusion-QL → evaluation → a results table.

1. collect the ``small`` HalfCheetah medium-expert dataset with a SAC behaviour policy (cached);
2. train a Diffusion-QL agent on its non-held-out 90 % for ``train_steps`` gradient steps (resumable);
3. evaluate it on seeded episodes and print its normalised score beside the behaviour data's.

Everything lands under ``out`` (``data/``, ``run/``, ``demo_results.json``); a second call reuses what exists.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch

from rff_core.collect import collect_dataset
from rff_core.commands import (
    TrainRequest,
    behaviour_summary,
    evaluate_run,
    evaluation_rows,
    print_table,
    train_run,
)
from rff_core.reporting import write_json

__all__ = ["run_demo"]


def run_demo(out: Path, *, train_steps: int = 3000, episodes: int = 5, suite: str = "halfcheetah") -> int:
    threads = max(1, min(2, torch.get_num_threads()))
    torch.set_num_threads(threads)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    print(f"[1/3] behaviour data: SAC on {suite}, 'small' profile (cached in {out / 'data'})")
    dataset = collect_dataset(suite, "small", out_dir=out / "data", seed=0, kind="medium-expert",
                              threads=threads)
    timings["collect_s"] = time.perf_counter() - t
    print(f"      {dataset.num_trajectories} trajectories, {dataset.num_transitions} transitions")

    t = time.perf_counter()
    print(f"[2/3] Diffusion-QL: {train_steps} gradient steps (run dir {out / 'run'})")
    _, result, train_summary = train_run(
        TrainRequest(data=out / "data" / "dataset", out=out / "run", steps=train_steps,
                     checkpoint_every=1000, log_every=250)
    )
    timings["train_s"] = time.perf_counter() - t

    t = time.perf_counter()
    print(f"[3/3] evaluation: {episodes} seeded episodes")
    evaluation, eval_summary = evaluate_run(out / "run", episodes=episodes)
    timings["eval_s"] = time.perf_counter() - t

    rows = behaviour_summary(dataset) + evaluation_rows(evaluation, f"diffusion-ql@{result.steps}")
    print()
    print_table(rows, f"{suite} medium-expert ('small' profile): behaviour data vs. the trained policy")
    print(f"\ntraining: {result.steps_per_second:.1f} steps/s; timings: "
          + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()))
    path = write_json(out / "demo_results.json",
                      {"rows": rows, "timings": timings, "train": train_summary, "eval": eval_summary})
    print(f"results written to {path}")
    return 0
