"""The resumable training loop of a Diffusion-QL agent on a :class:`TrajectoryDataset`.

A run directory holds::

    checkpoint/      the latest agent checkpoint (see :mod:`rff_core.agents.checkpoint`), with the sampler's
                     RNG state, so resuming continues exactly as an uninterrupted run would
    metrics.jsonl    window means of :class:`UpdateMetrics`, one JSON object per ``log_every`` steps
    run.json         what was trained on: dataset name / fingerprint, suite, seed, device, budget

Calling :func:`train` again on the same directory resumes from ``checkpoint/`` (metrics lines written after
that checkpoint are dropped first, so the log matches the resumed run).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from rff_core.agents.checkpoint import load_agent, save_agent
from rff_core.agents.diffusion_ql import DiffusionQL, DiffusionQLConfig, UpdateMetrics, grad_norm_for
from rff_core.data.dataset import TrajectoryDataset
from rff_core.data.normalizer import ObservationNormalizer
from rff_core.data.sampler import TransitionSampler
from rff_core.envs import get_suite

__all__ = ["TrainingResult", "build_agent", "reference_config", "train", "truncate_jsonl"]

CHECKPOINT_DIR = "checkpoint"
METRICS_FILE = "metrics.jsonl"
RUN_FILE = "run.json"


@dataclass(frozen=True)
class TrainingResult:
    """Outcome of a (possibly resumed) training call."""

    run_dir: Path
    steps: int
    resumed_from: int
    wall_time_s: float
    steps_per_second: float
    final_metrics: dict[str, float]


def reference_config(dataset: TrajectoryDataset, **overrides: Any) -> DiffusionQLConfig:
    """The config the reference would use for ``dataset``: sized for it, with the per-task gradient clip.

    The clip comes from :func:`grad_norm_for` (suite, dataset ``kind`` in the metadata, default
    ``medium-expert``); every other locomotion value of the reference's table (lr 3e-4, η 1, no
    max-Q backup, no reward tuning) is already the class default. A dataset of an env that is not one of
    our suites (toy data in tests) keeps the class default clip. ``overrides`` win.
    """
    values: dict[str, Any] = {}
    try:
        suite = get_suite(dataset.env_id)
    except ValueError:
        suite = None
    if suite is not None:
        values["grad_norm"] = grad_norm_for(suite.name, str(dataset.metadata.get("kind", "medium-expert")))
    values.update(overrides)
    return DiffusionQLConfig(state_dim=dataset.obs_dim, action_dim=dataset.act_dim, **values)


def build_agent(
    dataset: TrajectoryDataset,
    config: DiffusionQLConfig | None = None,
    *,
    seed: int = 0,
    device: str | torch.device | None = "auto",
    **overrides: Any,
) -> DiffusionQL:
    """A fresh agent sized for ``dataset``, with its observation normaliser fitted on it if configured.

    Without ``config`` it gets :func:`reference_config` (the task's gradient clip), as ``rff train`` does.
    """
    if config is None:
        config = reference_config(dataset, **overrides)
    elif overrides:
        config = replace(config, **overrides)
    if (config.state_dim, config.action_dim) != (dataset.obs_dim, dataset.act_dim):
        raise ValueError(
            f"config expects state/action dims {(config.state_dim, config.action_dim)}, "
            f"dataset {dataset.name!r} has {(dataset.obs_dim, dataset.act_dim)}"
        )
    normalizer = ObservationNormalizer.fit(dataset) if config.normalize_observations else None
    return DiffusionQL(config, seed=seed, device=device, normalizer=normalizer)


def _mean_metrics(window: list[UpdateMetrics]) -> dict[str, float]:
    keys = [k for k in window[0].to_dict() if k != "step"]
    out = {k: sum(getattr(m, k) for m in window) / len(window) for k in keys}
    out["step"] = window[-1].step + 1
    return out


def truncate_jsonl(path: Path, upto_step: int) -> None:
    """Drop the lines of a JSONL step log written after ``upto_step`` (used when a run resumes)."""
    if not path.exists():
        return
    kept = [line for line in path.read_text().splitlines() if line and json.loads(line)["step"] <= upto_step]
    path.write_text("".join(line + "\n" for line in kept))


def train(
    dataset: TrajectoryDataset,
    run_dir: str | Path,
    total_steps: int,
    *,
    agent: DiffusionQL | None = None,
    seed: int = 0,
    device: str | torch.device | None = "auto",
    checkpoint_every: int = 5000,
    log_every: int = 1000,
    progress: bool = True,
    on_log: Callable[[dict[str, float]], None] | None = None,
    periodic: tuple[tuple[int, Callable[[DiffusionQL], None]], ...] = (),
    stop_after: int | None = None,
) -> tuple[DiffusionQL, TrainingResult]:
    """Train (or resume) to ``total_steps`` gradient steps; ``stop_after`` ends early (for tests/interrupts).

    ``periodic`` holds ``(every, fn)`` pairs: ``fn(agent)`` runs whenever the step count is a multiple of
    ``every`` (e.g. an evaluation). Such hooks must not draw from the agent's own generators, or a resumed
    run would no longer match an uninterrupted one.
    """
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    ckpt = run / CHECKPOINT_DIR
    metrics_path = run / METRICS_FILE
    if ckpt.exists():
        agent, _, extra_tensors = load_agent(ckpt, device=device)
        sampler_state = extra_tensors["sampler_rng"]
        truncate_jsonl(metrics_path, agent.step)
    else:
        if agent is None:
            agent = build_agent(dataset, seed=seed, device=device)
        sampler_state = None
        metrics_path.unlink(missing_ok=True)
    generator = torch.Generator(device=agent.device).manual_seed(agent.seed + 3)
    if sampler_state is not None:
        generator.set_state(sampler_state)
    sampler = TransitionSampler(dataset, agent.config.batch_size, generator, device=agent.device)
    run_info = {
        "dataset": dataset.name,
        "dataset_fingerprint": dataset.fingerprint(),
        "env_id": dataset.env_id,
        "seed": agent.seed,
        "device": str(agent.device),
        "total_steps": total_steps,
        "config": agent.config.to_dict(),
    }
    (run / RUN_FILE).write_text(json.dumps(run_info, indent=2, sort_keys=True))

    start_step = agent.step
    end_step = total_steps if stop_after is None else min(total_steps, start_step + stop_after)
    window: list[UpdateMetrics] = []
    last: dict[str, float] = {}
    bar = tqdm(total=total_steps, initial=start_step, disable=not progress, desc="train", unit="step")
    t0 = time.perf_counter()
    with metrics_path.open("a") as log:
        while agent.step < end_step:
            window.append(agent.update(sampler.sample()))
            bar.update(1)
            if agent.step % log_every == 0 or agent.step == end_step:
                last = _mean_metrics(window)
                window = []
                log.write(json.dumps(last) + "\n")
                log.flush()
                bar.set_postfix(critic=f"{last['critic_loss']:.3g}", bc=f"{last['bc_loss']:.3g}")
                if on_log is not None:
                    on_log(last)
            for every, hook in periodic:
                if agent.step % every == 0:
                    hook(agent)
            if agent.step % checkpoint_every == 0 or agent.step == end_step:
                log.flush()
                save_agent(agent, ckpt, extra={"run": run_info},
                           extra_tensors={"sampler_rng": generator.get_state()})
    bar.close()
    wall = time.perf_counter() - t0
    done = agent.step - start_step
    return agent, TrainingResult(
        run_dir=run,
        steps=agent.step,
        resumed_from=start_step,
        wall_time_s=wall,
        steps_per_second=done / wall if wall > 0 else 0.0,
        final_metrics=last,
    )
