"""Step a SAC behaviour policy through seeded episodes (shared by evaluation and dataset rollouts).

Choices:

* **Fixed seeds per episode.** Episode ``j`` of task ``k`` for source ``s`` under run seed ``seed``
  gets its own ``SeedSequence([seed, crc32(s), k, j])``: one integer seeds the env reset, a child
  generator draws the policy's Gaussian noise. An episode therefore does not depend on which
  other episodes are rolled out with it, or in which order.
* **Our own sampling of the SAC policy.** SB3's ``predict`` samples from torch's global RNG. We
  read the actor's mean and log-std and squash ``mean + std·ε`` with ε from the episode's
  generator, then rescale to the action bounds exactly as SB3 does (tanh → [low, high]). The
  deterministic path takes ``tanh(mean)``, i.e. SB3's ``predict(deterministic=True)``.
* **Two ways to compute the actor.** A :class:`~rff_core.collect.policy64.Float64Actor` (the
  exported policy, float64 with a fixed operation order: bit-identical on every CPU and for any
  batch composition) is what dataset rollouts use. An SB3 ``SAC`` model is run by torch in float32
  (ε cast to float32): fast, and what SAC training's evaluations use, but its bits depend on the
  CPU's BLAS kernels, so no dataset is made that way.
* **Lockstep batching.** ``n_envs`` episodes are stepped together so the actor runs on a batch;
  a finished slot takes the next pending episode. The policy runs under ``torch.no_grad``.
* **Semantics.** ``terminals`` = the env reported ``terminated``; ``timeouts`` = ``truncated``
  and not ``terminated`` (the D4RL convention: a time-limit cut that is not a true end).
* **Multi-task.** The policy sees the observation with the task parameters appended
  (:class:`~rff_core.collect.task_conditioning.TaskConditionedEnv`); the logged observation is
  the suite's own observation, without them. Each episode is tagged with its task.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import gymnasium as gym
import numpy as np

from rff_core.collect.policy64 import rescale
from rff_core.collect.task_conditioning import TaskConditionedEnv
from rff_core.envs import get_suite, make_env

if TYPE_CHECKING:
    from stable_baselines3 import SAC

__all__ = [
    "BatchActor",
    "RawEpisode",
    "as_batch_actor",
    "episode_seed_sequence",
    "load_policy",
    "make_policy_env",
    "run_episodes",
    "run_policy",
]


@dataclass(frozen=True)
class RawEpisode:
    """One rolled-out episode before it becomes a dataset :class:`~rff_core.data.Episode`."""

    observations: np.ndarray
    """``[L, obs_dim]`` float32 logged observations (without task parameters)."""
    actions: np.ndarray
    """``[L, act_dim]`` float32 actions sent to the env."""
    rewards: np.ndarray
    """``[L]`` float32 rewards."""
    next_observations: np.ndarray
    """``[L, obs_dim]`` float32 observations after each action."""
    terminals: np.ndarray
    """``[L]`` bool, True only at a step where the env reported ``terminated``."""
    timeouts: np.ndarray
    """``[L]`` bool, True only at a final step that was truncated and not terminated."""
    task: int | None
    """Task index on a multi-task suite, None on a single-task env."""
    env_seed: int
    """The seed the env was reset with."""

    @property
    def episode_return(self) -> float:
        """Undiscounted return (summed in float64)."""
        return float(np.sum(self.rewards, dtype=np.float64))


def episode_seed_sequence(seed: int, source: str, task: int | None, index: int) -> np.random.SeedSequence:
    """The seed sequence of one episode (see the module docstring)."""
    task_key = 0 if task is None else task + 1
    return np.random.SeedSequence([seed, zlib.crc32(source.encode()), task_key, index])


def load_policy(path: str | Path) -> SAC:
    """Load an SB3 SAC checkpoint (a private cache written by :mod:`rff_core.collect.sac`)."""
    from stable_baselines3 import SAC

    return SAC.load(str(path), device="cpu")


class BatchActor(Protocol):
    """What the runner steps: a batch of observations (and noise) → squashed actions in [−1, 1]."""

    @property
    def obs_dim(self) -> int: ...

    def squashed_actions(self, obs: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
        """``tanh(mean)`` or ``tanh(mean + exp(log_std)·noise)`` for ``obs`` ``[B, obs_dim]`` (float32)."""
        ...


class _TorchActor:
    """An SB3 SAC model's actor run by torch in float32 (evaluation during SAC training)."""

    def __init__(self, model: SAC) -> None:
        self.model = model
        self.obs_dim = int(np.prod(model.observation_space.shape))

    def squashed_actions(self, obs: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
        import torch

        with torch.no_grad():
            mean, log_std, _ = self.model.actor.get_action_dist_params(torch.as_tensor(obs, dtype=torch.float32))
            pre = mean if noise is None else mean + log_std.exp() * torch.as_tensor(noise, dtype=torch.float32)
            return torch.tanh(pre).numpy().astype(np.float64)


def as_batch_actor(policy: SAC | BatchActor) -> BatchActor:
    """``policy`` itself when it is a :class:`BatchActor`, else the torch runner of an SB3 model."""
    return policy if hasattr(policy, "squashed_actions") else _TorchActor(policy)  # type: ignore[arg-type]


def make_policy_env(suite: str, max_episode_steps: int | None, *, seed: int | None = None) -> gym.Env:
    """The env a behaviour policy acts in: the suite's env, task-conditioned for multi-task suites."""
    env = make_env(suite, max_episode_steps=max_episode_steps)
    if get_suite(suite).multi_task:
        return TaskConditionedEnv(env, suite, seed=seed)
    return env


@dataclass
class _Slot:
    """Book-keeping of one episode in flight."""

    order: int
    task: int | None
    env_seed: int
    noise: np.random.Generator
    obs: np.ndarray
    steps: list[tuple[np.ndarray, np.ndarray, float, np.ndarray, bool, bool]]


def run_episodes(
    policy: SAC | BatchActor,
    suite: str,
    specs: Sequence[tuple[int | None, np.random.SeedSequence]],
    *,
    stochastic: bool,
    max_episode_steps: int | None = None,
    n_envs: int = 1,
) -> list[RawEpisode]:
    """Run one episode per ``(task, seed_sequence)`` spec; results in the order of ``specs``."""
    actor = as_batch_actor(policy)
    multi_task = get_suite(suite).multi_task
    n_envs = max(1, min(n_envs, len(specs)))
    envs = [make_policy_env(suite, max_episode_steps) for _ in range(n_envs)]
    try:
        policy_dim = actor.obs_dim
        env_dim = int(np.prod(envs[0].observation_space.shape))
        if policy_dim != env_dim:
            raise ValueError(
                f"policy expects {policy_dim}-dim observations but {suite!r} gives {env_dim} "
                f"(was it trained on another suite?)"
            )
        space = envs[0].action_space
        assert isinstance(space, gym.spaces.Box)
        low, high = space.low.astype(np.float64), space.high.astype(np.float64)
        act_dim = int(np.prod(space.shape))
        logged_dim = envs[0].inner_obs_dim if multi_task else env_dim  # type: ignore[attr-defined]

        pending = list(enumerate(specs))[::-1]  # pop() from the end keeps spec order
        results: list[RawEpisode | None] = [None] * len(specs)
        slots: list[_Slot | None] = [None] * n_envs

        def start(i: int) -> None:
            order, (task, seq) = pending.pop()
            env_seed = int(seq.generate_state(1)[0] & 0x7FFFFFFF)
            options = {"task": task} if multi_task else None
            obs, _ = envs[i].reset(seed=env_seed, options=options)
            slots[i] = _Slot(order, task, env_seed, np.random.default_rng(seq.spawn(1)[0]),
                             np.asarray(obs, dtype=np.float32), [])

        for i in range(n_envs):
            start(i)
        while any(s is not None for s in slots):
            active = [i for i, s in enumerate(slots) if s is not None]
            batch = np.stack([slots[i].obs for i in active])  # type: ignore[union-attr]
            noise = None
            if stochastic:
                noise = np.stack([slots[i].noise.standard_normal(act_dim) for i in active])  # type: ignore[union-attr]
            actions = rescale(actor.squashed_actions(batch, noise), low, high)
            for row, i in enumerate(active):
                slot = slots[i]
                assert slot is not None
                next_obs, reward, terminated, truncated, _ = envs[i].step(actions[row])
                next_obs = np.asarray(next_obs, dtype=np.float32)
                slot.steps.append((slot.obs, actions[row], float(reward), next_obs,
                                   bool(terminated), bool(truncated)))
                slot.obs = next_obs
                if terminated or truncated:
                    results[slot.order] = _finish(slot, logged_dim)
                    slots[i] = None
                    if pending:
                        start(i)
    finally:
        for env in envs:
            env.close()
    return [r for r in results if r is not None]


def _finish(slot: _Slot, logged_dim: int) -> RawEpisode:
    obs, act, rew, nxt, term, trunc = zip(*slot.steps, strict=True)
    terminals = np.asarray(term, dtype=bool)
    return RawEpisode(
        observations=np.stack(obs)[:, :logged_dim].copy(),
        actions=np.stack(act),
        rewards=np.asarray(rew, dtype=np.float32),
        next_observations=np.stack(nxt)[:, :logged_dim].copy(),
        terminals=terminals,
        timeouts=np.asarray(trunc, dtype=bool) & ~terminals,
        task=slot.task,
        env_seed=slot.env_seed,
    )


def run_policy(
    policy: SAC | BatchActor | str | Path,
    suite: str,
    *,
    n_episodes: int,
    seed: int,
    source: str,
    stochastic: bool = True,
    tasks: Sequence[int] | None = None,
    max_episode_steps: int | None = None,
    n_envs: int = 1,
) -> list[RawEpisode]:
    """Roll ``policy`` out for ``n_episodes`` episodes (per task on a multi-task suite).

    ``tasks`` defaults to every task of a multi-task suite and must be None on a single-task
    env. Episodes come task-major: all episodes of the first task, then the next.
    """
    model = load_policy(policy) if isinstance(policy, str | Path) else policy
    spec = get_suite(suite)
    if spec.multi_task:
        task_list: list[int | None] = list(range(spec.n_tasks) if tasks is None else tasks)
    elif tasks is not None:
        raise ValueError(f"suite {suite!r} is single-task; tasks must be None")
    else:
        task_list = [None]
    specs = [(k, episode_seed_sequence(seed, source, k, j)) for k in task_list for j in range(n_episodes)]
    return run_episodes(model, suite, specs, stochastic=stochastic,
                        max_episode_steps=max_episode_steps, n_envs=n_envs)
