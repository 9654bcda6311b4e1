"""What the ``rff train``, ``rff eval`` and ``rff demo`` commands do, as plain functions.

Training always holds out a reproducible slice of the dataset's trajectories (``--holdout``, default 10 %,
the tail in dataset order as TrajDeleter does): the agent never sees them, and audits later use them as the
non-member reference. Their IDs are recorded in the run's ``run.json``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rff_core.agents.checkpoint import checkpoint_config, checkpoint_step, load_agent
from rff_core.agents.diffusion_ql import DiffusionQL, DiffusionQLConfig
from rff_core.agents.training import (
    CHECKPOINT_DIR,
    RUN_FILE,
    TrainingResult,
    build_agent,
    reference_config,
    train,
    truncate_jsonl,
)
from rff_core.data.dataset import HoldoutStrategy, TrajectoryDataset
from rff_core.envs import TaskReturnRange, get_suite
from rff_core.evaluation import EvaluationResult, evaluate_policy
from rff_core.reporting import format_table, write_json

EVALS_FILE = "evals.jsonl"

__all__ = [
    "TrainRequest",
    "behaviour_summary",
    "config_for_dataset",
    "evaluate_agent",
    "evaluate_run",
    "parse_overrides",
    "task_return_range",
    "train_run",
]


@dataclass(frozen=True)
class TrainRequest:
    """Arguments of one training run."""

    data: Path
    out: Path
    steps: int
    seed: int = 0
    device: str = "auto"
    holdout: float = 0.1
    holdout_strategy: HoldoutStrategy = "stratified"
    """How the held-out trajectories are drawn (:meth:`TrajectoryDataset.split_holdout`); ``tail`` for old runs."""
    holdout_seed: int = 0
    checkpoint_every: int = 5000
    log_every: int = 1000
    overrides: tuple[tuple[str, Any], ...] = ()
    progress: bool = True
    eval_every: int = 0
    """Evaluate every this many steps (0: never) with ``eval_episodes`` seeded episodes; appended to evals.jsonl."""
    eval_episodes: int = 5


def parse_overrides(pairs: list[str]) -> tuple[tuple[str, Any], ...]:
    """``["eta=0.5", "max_q_backup=true"]`` → typed pairs (JSON literals, else strings)."""
    out = []
    for pair in pairs:
        if "=" not in pair:
            raise ValueError(f"override {pair!r} is not of the form key=value")
        key, raw = pair.split("=", 1)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out.append((key.strip(), value))
    return tuple(out)


def config_for_dataset(dataset: TrajectoryDataset, overrides: tuple[tuple[str, Any], ...] = ()) -> DiffusionQLConfig:
    """Diffusion-QL config sized for ``dataset`` with the reference's per-task gradient clip."""
    get_suite(dataset.env_id)  # an unknown env fails here, loudly
    config = reference_config(dataset)
    known = set(config.to_dict())
    bad = [k for k, _ in overrides if k not in known]
    if bad:
        raise ValueError(f"unknown config field(s) {', '.join(bad)}; valid: {', '.join(sorted(known))}")
    return replace(config, **dict(overrides))


def _check_same_holdout(run_dir: Path, holdout_ids: tuple[str, ...]) -> None:
    """A resumed run must keep the trajectories it held out: otherwise it would train on its own non-members."""
    info_file = run_dir / RUN_FILE
    if not info_file.exists():
        return
    info = json.loads(info_file.read_text())
    before = info.get("holdout_ids")
    if before is not None and list(before) != list(holdout_ids):
        raise ValueError(f"{run_dir} resumes a run with another held-out split ({len(before)} trajectories, "
                         f"strategy {info.get('holdout_strategy', 'tail')!r}); "
                         "pass the same --holdout, --holdout-strategy and --holdout-seed, or use a new --out")


def train_run(request: TrainRequest) -> tuple[DiffusionQL, TrainingResult, dict[str, Any]]:
    """Train (or resume) the run in ``request.out`` on the non-held-out part of the dataset."""
    dataset = TrajectoryDataset.load(request.data)
    split = dataset.split_holdout(request.holdout, request.holdout_seed, strategy=request.holdout_strategy)
    run_dir = Path(request.out)
    agent = None
    if (run_dir / CHECKPOINT_DIR).exists():
        _check_same_holdout(run_dir, split.holdout.ids)
        saved = checkpoint_config(run_dir / CHECKPOINT_DIR).to_dict()
        clashes = [f"{k}={v!r} (run has {saved.get(k)!r})" for k, v in request.overrides if saved.get(k) != v]
        if clashes:
            raise ValueError(f"{run_dir} resumes a run trained with another config: {', '.join(clashes)}; "
                             "use a new --out directory")
        truncate_jsonl(run_dir / EVALS_FILE, checkpoint_step(run_dir / CHECKPOINT_DIR))
    else:
        config = config_for_dataset(dataset, request.overrides)
        agent = build_agent(split.train, config, seed=request.seed, device=request.device)
    periodic = ()
    if request.eval_every > 0:
        periodic = ((request.eval_every, _periodic_evaluation(dataset, run_dir, request.eval_episodes)),)
    agent, result = train(
        split.train,
        run_dir,
        request.steps,
        agent=agent,
        seed=request.seed,
        device=request.device,
        checkpoint_every=request.checkpoint_every,
        log_every=request.log_every,
        progress=request.progress,
        periodic=periodic,
    )
    info = json.loads((run_dir / RUN_FILE).read_text())
    info.update(
        {
            "dataset_path": str(Path(request.data).resolve()),
            "holdout_fraction": request.holdout,
            "holdout_strategy": request.holdout_strategy,
            "holdout_seed": request.holdout_seed,
            "holdout_ids": list(split.holdout.ids),
            "train_trajectories": split.train.num_trajectories,
            "train_transitions": split.train.num_transitions,
        }
    )
    (run_dir / RUN_FILE).write_text(json.dumps(info, indent=2, sort_keys=True))
    summary = {
        "run_dir": str(run_dir),
        "steps": result.steps,
        "resumed_from": result.resumed_from,
        "wall_time_s": result.wall_time_s,
        "steps_per_second": result.steps_per_second,
        "final_metrics": result.final_metrics,
    }
    write_json(run_dir / "train_summary.json", summary)
    return agent, result, summary


def rollout_agent(agent: DiffusionQL, dataset: TrajectoryDataset, *, episodes: int, generator_seed: int,
                  seed: int = 100, record_positions: bool = False) -> EvaluationResult:
    """Seeded rollouts of ``agent`` in ``dataset``'s environment (multi-task suites normalised by the data's
    per-task return range), optionally recording the torso's positions (the visitation densities). It acts with
    its own generator, so the agent's training RNG streams are untouched."""
    suite = get_suite(dataset.env_id)
    return_range = task_return_range(dataset) if suite.multi_task else None
    generator = torch.Generator(device=agent.device).manual_seed(generator_seed)
    return evaluate_policy(lambda obs: agent.act(obs, generator=generator), suite.name, episodes=episodes,
                           seed=seed, return_range=return_range, record_positions=record_positions)


def evaluation_metrics(result: EvaluationResult) -> dict[str, Any]:
    """The JSON record of an evaluation: means, per-task means, and per-episode returns with each episode's task."""
    return {"mean_return": result.mean_return, "std_return": result.std_return,
            "mean_normalized": result.mean_normalized, "per_task": {str(k): v for k, v in result.per_task.items()},
            "episode_returns": [e.episode_return for e in result.episodes],
            "episode_tasks": [e.task for e in result.episodes],
            "episode_normalized": (None if result.mean_normalized is None
                                   else [e.normalized_score for e in result.episodes])}


def evaluate_agent(agent: DiffusionQL, dataset: TrajectoryDataset, *, episodes: int, generator_seed: int,
                   seed: int = 100) -> dict[str, Any]:
    """:func:`evaluation_metrics` of :func:`rollout_agent`."""
    return evaluation_metrics(rollout_agent(agent, dataset, episodes=episodes, generator_seed=generator_seed,
                                            seed=seed))


def _periodic_evaluation(dataset: TrajectoryDataset, run_dir: Path, episodes: int) -> Any:
    """An in-training evaluation hook, appending one row per call to evals.jsonl."""

    def evaluate(agent: DiffusionQL) -> None:
        t0 = time.perf_counter()
        row = {"step": agent.step, **evaluate_agent(agent, dataset, episodes=episodes, generator_seed=agent.step),
               "wall_time_s": time.perf_counter() - t0}
        with (Path(run_dir) / EVALS_FILE).open("a") as fh:
            fh.write(json.dumps(row) + "\n")

    return evaluate


def task_return_range(dataset: TrajectoryDataset) -> TaskReturnRange:
    """The behaviour data's per-task return range, which normalises multi-task returns."""
    ranges = sorted((int(k), v) for k, v in dataset.task_return_ranges().items())
    return TaskReturnRange(
        tasks=tuple(k for k, _ in ranges),
        min_returns=tuple(float(lo) for _, (lo, _) in ranges),
        max_returns=tuple(float(hi) for _, (_, hi) in ranges),
    )


def behaviour_summary(dataset: TrajectoryDataset) -> list[dict[str, Any]]:
    """Mean raw (and, where defined, normalised) return of the behaviour data per source and task."""
    suite = get_suite(dataset.env_id)
    returns = dataset.returns()
    groups: dict[tuple[str, int | None], list[float]] = {}
    for info in dataset.infos:
        groups.setdefault((info.source, info.task), []).append(float(returns[info.id]))
    rows = []
    for (source, task), values in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1] or 0)):
        row: dict[str, Any] = {"policy": f"behaviour:{source}", "task": task, "episodes": len(values),
                               "mean_return": float(np.mean(values))}
        if suite.d4rl_key is not None:
            from rff_core.envs import normalized_score

            row["normalized"] = float(normalized_score(suite.name, float(np.mean(values))))
        rows.append(row)
    return rows


def evaluate_run(
    run_dir: Path, *, episodes: int = 10, seed: int = 100, device: str = "auto", record_positions: bool = False
) -> tuple[EvaluationResult, dict[str, Any]]:
    """Evaluate the latest checkpoint of a run; multi-task suites are normalised by the data's return ranges."""
    info = json.loads((Path(run_dir) / RUN_FILE).read_text())
    agent, _, _ = load_agent(Path(run_dir) / CHECKPOINT_DIR, device=device)
    suite = get_suite(info["env_id"])
    return_range = None
    if suite.multi_task and "dataset_path" in info:
        return_range = task_return_range(TrajectoryDataset.load(info["dataset_path"]))
    t0 = time.perf_counter()
    result = evaluate_policy(
        agent.act, suite.name, episodes=episodes, seed=seed, record_positions=record_positions,
        return_range=return_range,
    )
    summary = {"run_dir": str(run_dir), "steps": agent.step, "wall_time_s": time.perf_counter() - t0,
               **result.to_dict()}
    write_json(Path(run_dir) / "eval_summary.json", summary)
    return result, summary


def evaluation_rows(result: EvaluationResult, label: str) -> list[dict[str, Any]]:
    """Table rows for an evaluation: one overall row, plus one per task on multi-task suites."""
    rows = [{"policy": label, "task": None, "episodes": len(result.episodes), "mean_return": result.mean_return,
             "normalized": result.mean_normalized}]
    if len(result.per_task) > 1:
        for task, value in result.per_task.items():
            rows.append({"policy": label, "task": task,
                         "episodes": sum(1 for e in result.episodes if e.task == task),
                         "mean_return": value, "normalized": result.per_task_normalized.get(task)})
    return rows


def print_table(rows: list[dict[str, Any]], title: str) -> None:
    print(format_table(rows, ["policy", "task", "episodes", "mean_return", "normalized"], title=title))
