"""Dataset rollouts: a SAC policy checkpoint → labelled :class:`~rff_core.data.Episode` objects.

The stepping itself (seeds per episode, lockstep batching, squashed-Gaussian sampling, the
terminal/timeout convention, dropping the task input from logged observations) lives in
:mod:`rff_core.collect.runner`, shared with evaluation. This module adds the dataset labels:
the source name (``"sac-medium"`` / ``"sac-expert"``), the D4RL-style tag, the task, and in
``extra`` the env seed and the policy step, so every trajectory says where it came from.

Dataset rollouts always run the policy as a :class:`~rff_core.collect.policy64.Float64Actor` (an SB3
model or checkpoint is exported in memory first, :func:`~rff_core.collect.export.actor_from_sb3`), so the
data made right after SAC training and the data regenerated later from the committed export
(:mod:`rff_core.collect.reproduction`) are the same bits on any CPU.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import gymnasium as gym
import numpy as np

from rff_core.collect.policy64 import Float64Actor
from rff_core.collect.runner import RawEpisode, make_policy_env, run_policy
from rff_core.data import Episode

if TYPE_CHECKING:
    from stable_baselines3 import SAC

__all__ = ["SOURCES", "check_action_bounds", "rollout_episodes", "to_episode"]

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


def check_action_bounds(actor: Float64Actor, suite: str) -> None:
    """Refuse an exported actor whose recorded action bounds are not the suite env's."""
    if "action_low" not in actor.meta:
        return
    env = make_policy_env(suite, None)
    try:
        space = env.action_space
        assert isinstance(space, gym.spaces.Box)
        low, high = space.low.astype(np.float64).tolist(), space.high.astype(np.float64).tolist()
    finally:
        env.close()
    if (low, high) != (list(actor.meta["action_low"]), list(actor.meta["action_high"])):
        raise ValueError(f"policy action bounds {actor.meta['action_low']}..{actor.meta['action_high']} are not "
                         f"{suite!r}'s {low}..{high}")


def rollout_episodes(
    policy: SAC | Float64Actor | str | Path,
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
    and expert rollouts never share start states by construction. ``policy`` runs as a
    :class:`Float64Actor` (an SB3 model or checkpoint path is exported in memory first).
    """
    if level not in SOURCES:
        raise ValueError(f"unknown policy level {level!r}; expected one of {sorted(SOURCES)}")
    if isinstance(policy, Float64Actor):
        actor = policy
    else:
        from rff_core.collect.export import actor_from_sb3

        actor = actor_from_sb3(policy, suite, level=level, policy_step=policy_step)
    check_action_bounds(actor, suite)
    raws = run_policy(actor, suite, n_episodes=n_episodes, seed=seed, source=SOURCES[level][0],
                      stochastic=stochastic, tasks=tasks, max_episode_steps=max_episode_steps, n_envs=n_envs)
    return [to_episode(raw, level=level, policy_step=policy_step) for raw in raws]
