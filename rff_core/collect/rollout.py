"""Dataset rollouts: a SAC policy checkpoint → labelled :class:`~rff_core.data.Episode` objects.

The stepping itself (seeds per episode, lockstep batching, squashed-Gaussian sampling, the
terminal/timeout convention, dropping the task input from logged observations) lives in
:mod:`rff_core.collect.runner`, shared with evaluation. This module adds the dataset labels:
the source name (``"sac-medium"`` / ``"sac-expert"``), the D4RL-style tag, the task, and in
``extra`` the env seed and the policy step, so every trajectory says where it came from.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from stable_baselines3 import SAC

from rff_core.collect.runner import RawEpisode, run_policy
from rff_core.data import Episode

__all__ = ["SOURCES", "rollout_episodes", "to_episode"]

SOURCES: dict[str, tuple[str, tuple[str, ...]]] = {
    "medium": ("sac-medium", ("medium",)),
    "expert": ("sac-expert", ("expert",)),
}
"""Policy level → (episode source name, episode tags)."""


def to_episode(raw: RawEpisode, *, level: str, policy_step: int | None = None) -> Episode:
    """Label one rolled-out episode as medium or expert data (the ID is left to the dataset)."""
    source, tags = SOURCES[level]
    extra: dict[str, int] = {"env_seed": raw.env_seed}
    if policy_step is not None:
        extra["policy_step"] = policy_step
    return Episode(
        observations=raw.observations, actions=raw.actions, rewards=raw.rewards,
        next_observations=raw.next_observations, terminals=raw.terminals, timeouts=raw.timeouts,
        task=raw.task, source=source, tags=tags, extra=extra,
    )


def rollout_episodes(
    policy: SAC | str | Path,
    suite: str,
    *,
    level: str,
    n_episodes: int,
    seed: int,
    stochastic: bool = True,
    tasks: Sequence[int] | None = None,
    max_episode_steps: int | None = None,
    n_envs: int = 1,
    policy_step: int | None = None,
) -> list[Episode]:
    """Roll ``policy`` out as ``level`` ("medium" or "expert") data.

    ``n_episodes`` per task on a multi-task suite (every task unless ``tasks`` is given), in
    total on a single-task env. Episode seeds depend on ``seed`` and the source name, so medium
    and expert rollouts never share start states by construction.
    """
    if level not in SOURCES:
        raise ValueError(f"unknown policy level {level!r}; expected one of {sorted(SOURCES)}")
    raws = run_policy(policy, suite, n_episodes=n_episodes, seed=seed, source=SOURCES[level][0],
                      stochastic=stochastic, tasks=tasks, max_episode_steps=max_episode_steps, n_envs=n_envs)
    return [to_episode(raw, level=level, policy_step=policy_step) for raw in raws]
