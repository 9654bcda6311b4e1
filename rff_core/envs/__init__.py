"""Environments of the RFF project: gymnasium MuJoCo v5 suites, multi-task suites and score normalisation.

Importing this package registers the multi-task environments with gymnasium (idempotently):
``rff/CheetahDir-v0`` (2 tasks), ``rff/CheetahVel-v0`` (40 tasks) and ``rff/AntDir-v0`` (50 tasks), all
with 200-step episodes. Modules:

- :mod:`~rff_core.envs.registry` — the :class:`TaskSuite` table, :func:`make_env`, :func:`task_parameters`;
- :mod:`~rff_core.envs.cheetah_multitask` — Cheetah-Dir and Cheetah-Vel (rewards in its docstring);
- :mod:`~rff_core.envs.ant_dir` — Ant-Dir (reward, termination and the fixed goal-angle seed);
- :mod:`~rff_core.envs.multitask` — task selection shared by the multi-task envs;
- :mod:`~rff_core.envs.scores` — D4RL normalised scores and per-task return ranges.
"""

from __future__ import annotations

from rff_core.envs.ant_dir import ANT_DIR_ANGLE_SEED, ANT_DIR_GOAL_ANGLES, AntDirEnv
from rff_core.envs.cheetah_multitask import (
    CHEETAH_DIR_DIRECTIONS,
    CHEETAH_VEL_GOALS,
    CheetahDirEnv,
    CheetahVelEnv,
)
from rff_core.envs.mujoco_log import route_mujoco_warnings
from rff_core.envs.multitask import TaskSelectionMixin, validate_task
from rff_core.envs.registry import (
    MULTI_TASK_EPISODE_STEPS,
    SUITES,
    TaskSuite,
    get_suite,
    make_env,
    register_envs,
    suite_names,
    task_parameters,
)
from rff_core.envs.scores import D4RL_REF_SCORES, TaskReturnRange, normalized_score

__all__ = [
    "ANT_DIR_ANGLE_SEED",
    "ANT_DIR_GOAL_ANGLES",
    "CHEETAH_DIR_DIRECTIONS",
    "CHEETAH_VEL_GOALS",
    "D4RL_REF_SCORES",
    "MULTI_TASK_EPISODE_STEPS",
    "SUITES",
    "AntDirEnv",
    "CheetahDirEnv",
    "CheetahVelEnv",
    "TaskReturnRange",
    "TaskSelectionMixin",
    "TaskSuite",
    "get_suite",
    "make_env",
    "normalized_score",
    "register_envs",
    "route_mujoco_warnings",
    "suite_names",
    "task_parameters",
    "validate_task",
]

register_envs()
route_mujoco_warnings()
