"""Task-conditioned observations for one behaviour policy over a whole multi-task suite.

Prompt-DT / MACAW trained one SAC per task (40 or 50 runs). We train one SAC for the suite
instead: at every reset a task is drawn uniformly (or taken from ``options["task"]``) and the
task's parameters (``rff_core.envs.task_parameters``) are appended to the observation the policy
sees. The suite's own observation does not contain the task, so the *logged* datasets are made
from the inner observation only (see :mod:`rff_core.collect.rollout`); the offline learner then
faces the usual multi-task problem of inferring the task from behaviour.

The sampler is a NumPy generator reseeded whenever ``reset`` receives a seed, so SB3's
``env.seed(seed)`` makes the task sequence reproducible along with the MuJoCo reset noise.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from rff_core.envs import get_suite, task_parameters

__all__ = ["TaskConditionedEnv", "task_parameter_table"]

# Separates the task-sampler stream from the env's own reset stream seeded with the same integer.
_SAMPLER_SALT = 0x7A5C


def task_parameter_table(suite: str) -> np.ndarray:
    """``[n_tasks, p]`` float32 array: row k is ``task_parameters(suite, k)`` flattened."""
    n_tasks = get_suite(suite).n_tasks
    rows = [np.asarray(task_parameters(suite, k), dtype=np.float64).reshape(-1) for k in range(n_tasks)]
    return np.stack(rows).astype(np.float32)


class TaskConditionedEnv(gym.ObservationWrapper):
    """Appends the current task's parameters to each observation; samples a task per reset.

    ``reset(options={"task": k})`` pins task k for that episode; without it a task is drawn
    uniformly. The current task is ``self.task`` and ``info["task"]``.
    """

    def __init__(self, env: gym.Env, suite: str, *, seed: int | None = None) -> None:
        super().__init__(env)
        self.suite = suite
        self.params = task_parameter_table(suite)
        self.n_tasks = self.params.shape[0]
        self.inner_obs_dim = int(np.prod(env.observation_space.shape))
        self._rng = np.random.default_rng(None if seed is None else [seed, _SAMPLER_SALT])
        inner = env.observation_space
        assert isinstance(inner, gym.spaces.Box), "task conditioning expects a Box observation space"
        # Bounds of the appended part are the range over the suite's tasks (the policy never sees others).
        low = np.concatenate([inner.low.reshape(-1), self.params.min(axis=0)]).astype(np.float32)
        high = np.concatenate([inner.high.reshape(-1), self.params.max(axis=0)]).astype(np.float32)
        self.observation_space = gym.spaces.Box(low=low, high=high, dtype=np.float32)
        self.task = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng([seed, _SAMPLER_SALT])
        options = dict(options or {})
        if "task" in options:
            task = int(options["task"])
            if not 0 <= task < self.n_tasks:
                raise ValueError(f"task {task} out of range for suite {self.suite!r} ({self.n_tasks} tasks)")
        else:
            task = int(self._rng.integers(self.n_tasks))
        options["task"] = task
        self.task = task
        obs, info = super().reset(seed=seed, options=options)
        info["task"] = task
        return obs, info

    def observation(self, observation: np.ndarray) -> np.ndarray:
        flat = np.asarray(observation, dtype=np.float32).reshape(-1)
        return np.concatenate([flat, self.params[self.task]])
