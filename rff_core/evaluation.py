"""Seeded policy rollouts: returns, normalised scores, per-task returns and state visitation.

Episodes run side by side (one env per episode) so each environment step makes a single batched call to the
policy — the 50-candidate Diffusion-QL action selection is far cheaper per state in a batch. Episode ``k`` is
reset with seed ``seed + k`` (Diffusion-QL evaluates with ``seed + 100``; pass that as ``seed``), so two
evaluations with the same arguments see the same initial states.

Normalised scores: D4RL's (R − R_random)/(R_expert − R_random)·100 for single-task suites
(:func:`rff_core.envs.normalized_score`); for the multi-task suites a :class:`TaskReturnRange` fitted on the
behaviour data gives the per-task equivalent. State visitation records the torso's planar position
(``qpos[:2]``; for the cheetah, x and z) at every step, for the density plots of the paper's Figs. 1 and 4.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from rff_core.envs import TaskReturnRange, get_suite, make_env, normalized_score

__all__ = ["EpisodeRecord", "EvaluationResult", "Policy", "evaluate_policy"]

Policy = Callable[[np.ndarray], np.ndarray]
"""Maps a batch of raw observations ``[B, obs_dim]`` to actions ``[B, act_dim]``."""


@dataclass(frozen=True)
class EpisodeRecord:
    """One evaluation episode."""

    task: int
    seed: int
    episode_return: float
    length: int
    normalized_score: float | None
    positions: list[list[float]] | None = None


@dataclass(frozen=True)
class EvaluationResult:
    """Summary of an evaluation; ``per_task`` maps task → mean raw return."""

    suite: str
    episodes: tuple[EpisodeRecord, ...]
    mean_return: float
    std_return: float
    mean_normalized: float | None
    std_normalized: float | None
    per_task: dict[int, float] = field(default_factory=dict)
    per_task_normalized: dict[int, float] = field(default_factory=dict)

    def to_dict(self, include_positions: bool = False) -> dict[str, Any]:
        out = asdict(self)
        if not include_positions:
            for episode in out["episodes"]:
                episode.pop("positions", None)
        out["per_task"] = {str(k): v for k, v in self.per_task.items()}
        out["per_task_normalized"] = {str(k): v for k, v in self.per_task_normalized.items()}
        return out

    def positions(self, tasks: Sequence[int] | None = None) -> np.ndarray:
        """All recorded positions ``[n, 2]`` (optionally of some tasks only)."""
        rows = [
            np.asarray(e.positions, dtype=np.float64)
            for e in self.episodes
            if e.positions and (tasks is None or e.task in tasks)
        ]
        return np.concatenate(rows) if rows else np.zeros((0, 2))


def _position(env: Any) -> list[float]:
    # qpos[:2] is (x, y) for the ant and (x, z) for the planar robots (cheetah, hopper, walker).
    qpos = env.unwrapped.data.qpos
    return [float(qpos[0]), float(qpos[1])]


def evaluate_policy(
    policy: Policy,
    suite: str,
    *,
    episodes: int = 10,
    seed: int = 100,
    tasks: Sequence[int] | None = None,
    max_episode_steps: int | None = None,
    record_positions: bool = False,
    return_range: TaskReturnRange | None = None,
) -> EvaluationResult:
    """Roll ``policy`` out for ``episodes`` episodes on each task in ``tasks`` (default: every task)."""
    spec = get_suite(suite)
    task_list = list(range(spec.n_tasks)) if tasks is None else list(tasks)
    if episodes < 1:
        raise ValueError(f"episodes must be ≥ 1, got {episodes}")
    plan = [(task, seed + k) for task in task_list for k in range(episodes)]
    envs = [make_env(spec.name, task=task if spec.multi_task else None, max_episode_steps=max_episode_steps)
            for task, _ in plan]
    obs = np.stack([env.reset(seed=s)[0] for env, (_, s) in zip(envs, plan, strict=True)])
    returns = np.zeros(len(plan))
    lengths = np.zeros(len(plan), dtype=np.int64)
    alive = np.ones(len(plan), dtype=bool)
    positions: list[list[list[float]]] = [[] for _ in plan]
    try:
        while alive.any():
            index = np.flatnonzero(alive)
            actions = np.asarray(policy(obs[index].astype(np.float32)))
            for row, i in enumerate(index):
                next_obs, reward, terminated, truncated, _ = envs[i].step(actions[row])
                returns[i] += float(reward)
                lengths[i] += 1
                obs[i] = next_obs
                if record_positions:
                    positions[i].append(_position(envs[i]))
                if terminated or truncated:
                    alive[i] = False
    finally:
        for env in envs:
            env.close()

    def score(task: int, value: float) -> float | None:
        if spec.d4rl_key is not None:
            return float(normalized_score(spec.name, value))
        if return_range is not None:
            return float(return_range.normalize(task, value))
        return None

    records = tuple(
        EpisodeRecord(
            task=task,
            seed=s,
            episode_return=float(returns[i]),
            length=int(lengths[i]),
            normalized_score=score(task, float(returns[i])),
            positions=positions[i] if record_positions else None,
        )
        for i, (task, s) in enumerate(plan)
    )
    scores = [r.normalized_score for r in records if r.normalized_score is not None]
    per_task = {t: float(np.mean([r.episode_return for r in records if r.task == t])) for t in task_list}
    per_task_norm: dict[int, float] = {}
    if len(scores) == len(records):
        per_task_norm = {
            t: float(np.mean([r.normalized_score for r in records if r.task == t])) for t in task_list  # type: ignore[misc]
        }
    return EvaluationResult(
        suite=spec.name,
        episodes=records,
        mean_return=float(returns.mean()),
        std_return=float(returns.std()),
        mean_normalized=float(np.mean(scores)) if len(scores) == len(records) else None,
        std_normalized=float(np.std(scores)) if len(scores) == len(records) else None,
        per_task=per_task,
        per_task_normalized=per_task_norm,
    )
