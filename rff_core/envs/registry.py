"""The project's task suites: one table keyed by short name, gymnasium registration, and env factory.

Suites (``max_episode_steps`` is the episode length used for evaluation and data collection):

=============  ====================  =====  =======  ===  ===  ==========
name           gym id                steps  n_tasks  obs  act  D4RL key
=============  ====================  =====  =======  ===  ===  ==========
hopper         Hopper-v5             1000   1        11   3    hopper
halfcheetah    HalfCheetah-v5        1000   1        17   6    halfcheetah
walker2d       Walker2d-v5           1000   1        17   6    walker2d
ant            Ant-v5                1000   1        105  8    ant
cheetah-dir    rff/CheetahDir-v0     200    2        20   6    —
cheetah-vel    rff/CheetahVel-v0     200    40       20   6    —
ant-dir        rff/AntDir-v0         200    50       27   8    —
=============  ====================  =====  =======  ===  ===  ==========

Choices:
- The single-task suites are gymnasium's own MuJoCo v5 envs with their default arguments; ``ant`` is
  therefore Ant-v5's 105-dim observation (27 state + 78 clipped contact forces of the 13 non-world
  bodies), not D4RL's 111-dim Ant-v2 layout. Pass ``include_cfrc_ext_in_observation=False`` through
  :func:`make_env` for the 27-dim variant (``obs_dim`` then no longer describes it).
- The multi-task envs are registered under the ``rff`` namespace on ``import rff_core.envs``.
  :func:`register_envs` skips ids already present, so importing twice or calling it again neither
  warns ("Overriding environment …") nor fails. ``gymnasium.make("rff_core.envs:rff/AntDir-v0")``
  also works in a process that has not imported the package (gymnasium imports the module first).
- :func:`get_suite` accepts the short name or the gym id, exactly; anything else raises a
  ``ValueError`` listing the valid names, so a typo in a config fails loudly.
- Single-task suites have ``n_tasks == 1``: ``task`` may be ``None`` or ``0`` everywhere, so code
  can loop ``for task in range(suite.n_tasks)`` without special cases.
- :func:`task_parameters` is the vector a task-conditioned behaviour policy gets appended to its input
  (Cheetah-Dir ``[direction]``, Cheetah-Vel ``[v_goal]``, Ant-Dir ``[cos θ, sin θ]``, single-task
  ``[]``); the values come from the env classes, which are the single source of truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import gymnasium as gym
import numpy as np

from rff_core.envs.ant_dir import AntDirEnv
from rff_core.envs.cheetah_multitask import CheetahDirEnv, CheetahVelEnv
from rff_core.envs.multitask import TaskSelectionMixin, validate_task

__all__ = [
    "MULTI_TASK_EPISODE_STEPS",
    "SUITES",
    "TaskSuite",
    "get_suite",
    "make_env",
    "register_envs",
    "suite_names",
    "task_parameters",
]

MULTI_TASK_EPISODE_STEPS = 200
"""Episode length of every multi-task suite (Prompt-DT's ``_max_episode_steps``)."""


@dataclass(frozen=True)
class TaskSuite:
    """One benchmark task suite."""

    name: str
    """Short name used in configs and on the command line, e.g. ``"cheetah-vel"``."""
    gym_id: str
    """The gymnasium id it is made from, e.g. ``"rff/CheetahVel-v0"``."""
    max_episode_steps: int
    """Time limit of one episode (truncation), 1000 single-task, 200 multi-task."""
    n_tasks: int
    """Number of tasks (reward functions); 1 for single-task suites."""
    obs_dim: int
    """Observation dimension with the env's default arguments (the task is never included)."""
    act_dim: int
    """Action dimension; actions lie in [-1, 1]^act_dim for every suite."""
    d4rl_key: str | None
    """Key into the D4RL reference scores (:mod:`rff_core.envs.scores`), ``None`` where D4RL has none."""
    multi_task: bool
    """Whether the suite is a task family (its env takes ``task=`` and ``reset(options={"task": k})``)."""

    def __post_init__(self) -> None:
        if self.multi_task != (self.n_tasks > 1):
            raise ValueError(f"suite {self.name!r}: multi_task={self.multi_task} but n_tasks={self.n_tasks}")
        if self.multi_task and self.d4rl_key is not None:
            raise ValueError(f"suite {self.name!r}: multi-task suites have no D4RL reference")

    @property
    def task_param_dim(self) -> int:
        """Length of :func:`task_parameters` for this suite (0 for single-task suites)."""
        return task_parameters(self.name, 0).size


_SUITE_LIST = (
    TaskSuite("hopper", "Hopper-v5", 1000, 1, 11, 3, "hopper", False),
    TaskSuite("halfcheetah", "HalfCheetah-v5", 1000, 1, 17, 6, "halfcheetah", False),
    TaskSuite("walker2d", "Walker2d-v5", 1000, 1, 17, 6, "walker2d", False),
    TaskSuite("ant", "Ant-v5", 1000, 1, 105, 8, "ant", False),
    TaskSuite(
        "cheetah-dir", "rff/CheetahDir-v0", MULTI_TASK_EPISODE_STEPS, CheetahDirEnv.n_tasks, 20, 6, None, True
    ),
    TaskSuite(
        "cheetah-vel", "rff/CheetahVel-v0", MULTI_TASK_EPISODE_STEPS, CheetahVelEnv.n_tasks, 20, 6, None, True
    ),
    TaskSuite("ant-dir", "rff/AntDir-v0", MULTI_TASK_EPISODE_STEPS, AntDirEnv.n_tasks, 27, 8, None, True),
)

SUITES: MappingProxyType[str, TaskSuite] = MappingProxyType({s.name: s for s in _SUITE_LIST})
"""All suites by short name (read-only)."""

_BY_GYM_ID = MappingProxyType({s.gym_id: s for s in _SUITE_LIST})

# Env class of each multi-task suite, and the entry point gymnasium registers for it.
_MULTI_TASK_CLASSES: MappingProxyType[str, type[TaskSelectionMixin]] = MappingProxyType(
    {"cheetah-dir": CheetahDirEnv, "cheetah-vel": CheetahVelEnv, "ant-dir": AntDirEnv}
)


def suite_names() -> tuple[str, ...]:
    """Short names of all suites, in table order."""
    return tuple(SUITES)


def get_suite(name: str) -> TaskSuite:
    """The suite called ``name`` (short name or gym id); ``ValueError`` listing valid names otherwise."""
    suite = SUITES.get(name) or _BY_GYM_ID.get(name)
    if suite is None:
        raise ValueError(
            f"unknown task suite {name!r}; valid names: {', '.join(SUITES)} "
            f"(or their gym ids: {', '.join(_BY_GYM_ID)})"
        )
    return suite


def register_envs() -> None:
    """Register the multi-task envs with gymnasium; idempotent (already registered ids are skipped)."""
    for name, cls in _MULTI_TASK_CLASSES.items():
        suite = SUITES[name]
        if suite.gym_id in gym.registry:
            continue
        gym.register(
            id=suite.gym_id,
            entry_point=f"{cls.__module__}:{cls.__name__}",
            max_episode_steps=suite.max_episode_steps,
        )


def _check_task(suite: TaskSuite, task: int | None) -> int:
    return 0 if task is None else validate_task(task, suite.n_tasks)


def make_env(
    name: str, *, task: int | None = None, max_episode_steps: int | None = None, **kwargs: Any
) -> gym.Env:
    """Make the suite's env through ``gymnasium.make`` (so it carries the usual wrappers).

    ``task`` selects the task of a multi-task suite (default 0); for a single-task suite it must be
    ``None`` or ``0``. ``max_episode_steps`` overrides the suite's time limit; ``kwargs`` go to the env.
    """
    suite = get_suite(name)
    index = _check_task(suite, task)
    if suite.multi_task:
        register_envs()  # cheap no-op normally; guards against a registry someone cleared
        kwargs["task"] = index
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    return gym.make(suite.gym_id, **kwargs)


def task_parameters(name: str, task: int | None = None) -> np.ndarray:
    """The task's parameter vector (float64): what a task-conditioned policy gets appended to its input.

    Cheetah-Dir ``[direction]``, Cheetah-Vel ``[v_goal]``, Ant-Dir ``[cos θ, sin θ]``; an empty vector
    for single-task suites. ``task`` defaults to 0 and is range-checked.
    """
    suite = get_suite(name)
    index = _check_task(suite, task)
    if not suite.multi_task:
        return np.zeros(0, dtype=np.float64)
    return _MULTI_TASK_CLASSES[suite.name].task_parameters(index)
