"""Unlearning speed: RFF (Fisher + unlearning) against Retrain, and how RFF scales with |D|.

Measured in one run on synthetic data with HalfCheetah's dimensions (|S| = 17, |A| = 6) and a reference-size
agent (256-wide networks, batch 256); the values of the weights do not matter for timing:

1. RFF with its default config (75 gradient steps) on |D| = 100k transitions, |D_f| = 5 trajectories.
2. Retrain (``method="retrain"``) on the same data for ``--retrain-steps`` steps; its time per step is
   extrapolated linearly to the paper's 100k-step budget (Retrain's per-step cost does not depend on the step
   index, so this is a measurement of the per-step cost times the budget, not a model fit).
3. RFF on |D| = 1M transitions with the same |D_f|, in a child process that loads the dataset from disk, as a
   job would, and reports its own peak resident memory (``ru_maxrss``).

Goals (issue 3): RFF ≥ 1000× faster than Retrain at 100k steps; RFF(1M)/RFF(100k) ≤ 1.2; peak RSS of the 1M
job < 3 GB. Prints a table, writes ``benchmarks/results/unlearn_speed.json``.

    python benchmarks/unlearn_speed.py [--retrain-steps 200] [--threads 2]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import platform
import resource
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.agents.training import build_agent
from rff_core.data import Episode, TrajectoryDataset
from rff_core.reporting import format_table, write_json
from rff_core.unlearning import unlearn

STATE_DIM, ACTION_DIM, EPISODE_LENGTH, FORGET_TRAJECTORIES = 17, 6, 1000, 5
PAPER_RETRAIN_STEPS = 100_000


def synthetic_dataset(n_transitions: int, seed: int = 0) -> TrajectoryDataset:
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n_transitions // EPISODE_LENGTH):
        obs = rng.normal(size=(EPISODE_LENGTH + 1, STATE_DIM)).astype(np.float32)
        timeouts = np.zeros(EPISODE_LENGTH, dtype=bool)
        timeouts[-1] = True
        episodes.append(Episode(
            observations=obs[:-1], actions=np.tanh(rng.normal(size=(EPISODE_LENGTH, ACTION_DIM))).astype(np.float32),
            rewards=rng.normal(size=EPISODE_LENGTH).astype(np.float32), next_observations=obs[1:],
            terminals=np.zeros(EPISODE_LENGTH, dtype=bool), timeouts=timeouts,
        ))
    return TrajectoryDataset.from_episodes(f"synthetic-{n_transitions}", "HalfCheetah-v5", episodes)


def _agent(dataset: TrajectoryDataset) -> DiffusionQL:
    return build_agent(dataset, seed=0, device="cpu")


def _rff(agent: DiffusionQL, dataset: TrajectoryDataset) -> dict[str, Any]:
    forget = list(dataset.ids[:FORGET_TRAJECTORIES])
    t0 = time.perf_counter()
    _, result = unlearn(agent, dataset, forget_ids=forget, method="rff", seed=0)
    return {"wall_s": time.perf_counter() - t0, "gradient_steps": result.gradient_steps,
            "phase_seconds": result.phase_seconds}


def _child_rff(path: str, threads: int, queue: mp.Queue) -> None:
    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    dataset = TrajectoryDataset.load(path)
    load_s = time.perf_counter() - t0
    out = _rff(_agent(dataset), dataset)
    out["load_s"] = load_s
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    queue.put(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--retrain-steps", type=int, default=200, help="measured Retrain steps (extrapolated)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "unlearn_speed.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    small = synthetic_dataset(100_000)
    agent = _agent(small)
    rff_small = _rff(agent, small)

    t0 = time.perf_counter()
    _, retrain = unlearn(agent, small, forget_ids=list(small.ids[:FORGET_TRAJECTORIES]), method="retrain",
                         config={"steps": args.retrain_steps}, seed=0)
    retrain_s = time.perf_counter() - t0
    retrain_per_step = retrain_s / retrain.gradient_steps
    retrain_100k = retrain_per_step * PAPER_RETRAIN_STEPS

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "d1m"
        synthetic_dataset(1_000_000).save(path)
        ctx = mp.get_context("spawn")  # a fresh process: its peak RSS is the job's alone
        queue: mp.Queue = ctx.Queue()
        child = ctx.Process(target=_child_rff, args=(str(path), args.threads, queue))
        child.start()
        rff_large = queue.get()
        child.join()

    rows = [
        {"run": "RFF, |D| = 100k", "gradient steps": rff_small["gradient_steps"], "wall s": rff_small["wall_s"],
         "fisher s": rff_small["phase_seconds"].get("fisher", 0.0), "peak RSS MB": None},
        {"run": "RFF, |D| = 1M (child process)", "gradient steps": rff_large["gradient_steps"],
         "wall s": rff_large["wall_s"], "fisher s": rff_large["phase_seconds"].get("fisher", 0.0),
         "peak RSS MB": rff_large["peak_rss_mb"]},
        {"run": f"Retrain, measured {retrain.gradient_steps} steps", "gradient steps": retrain.gradient_steps,
         "wall s": retrain_s, "fisher s": None, "peak RSS MB": None},
        {"run": "Retrain, 100k steps (extrapolated)", "gradient steps": PAPER_RETRAIN_STEPS,
         "wall s": retrain_100k, "fisher s": None, "peak RSS MB": None},
    ]
    ratios = {
        "retrain_100k_over_rff": retrain_100k / rff_small["wall_s"],
        "rff_1m_over_100k": rff_large["wall_s"] / rff_small["wall_s"],
        "rff_1m_peak_rss_gb": rff_large["peak_rss_mb"] / 1024.0,
    }
    print(format_table(rows, title=f"unlearning speed, |D_f| = {FORGET_TRAJECTORIES} trajectories, "
                                   f"{args.threads} threads"))
    print(format_table([ratios], title="ratios (goals: ≥ 1000, ≤ 1.2, < 3 GB)"))
    payload = {
        "benchmark": "unlearn_speed", "threads": args.threads,
        "machine": {"platform": platform.platform(), "torch": torch.__version__},
        "retrain_extrapolated": True, "retrain_measured_steps": retrain.gradient_steps,
        "rows": rows, "ratios": ratios, "rff_100k": rff_small, "rff_1m": rff_large,
    }
    print(f"written {write_json(args.out, payload)}")


if __name__ == "__main__":
    main()
