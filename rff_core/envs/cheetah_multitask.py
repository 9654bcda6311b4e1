"""Cheetah-Dir and Cheetah-Vel: multi-task HalfCheetah environments (Prompt-DT / MACAW task families).

Both are subclasses of gymnasium's ``HalfCheetahEnv`` (MuJoCo v5, ``half_cheetah.xml``, ``frame_skip=5``,
so ``dt = 5 × 0.01 s = 0.05 s``). Subclassing keeps the model file, the action space ``Box(-1, 1, (6,))``,
the simulation stepping and the reset distribution exactly those of ``HalfCheetah-v5``; only the
observation and the reward are replaced. Registered as ``rff/CheetahDir-v0`` and ``rff/CheetahVel-v0``
with 200-step episodes (see :mod:`rff_core.envs.registry`).

Rewards (``a`` is the action as passed to ``step``, ``x`` the root slide joint ``qpos[0]``)::

    v_x        = (x_after − x_before) / dt
    ctrl_cost  = 0.05 · ‖a‖²                       (written 0.5 · 1e-1 · Σa² in the original code)
    Cheetah-Dir: r = dir_k · v_x − ctrl_cost,       dir_k ∈ {+1 (task 0, forward), −1 (task 1, backward)}
    Cheetah-Vel: r = −|v_x − g_k| − ctrl_cost,      g_k = linspace(0.075, 3.0, 40)[k]

Neither env terminates; episodes end only by the 200-step time limit (truncation).

Observation (20 dims, float64): ``concat(qpos[1:] (8), qvel (9), torso position xyz (3))``.
The original code calls the last block ``get_body_com("torso")``; in mujoco-py and in gymnasium that
returns the body *frame* origin ``data.body("torso").xpos`` (not the inertial centre ``xipos``), so we
use ``xpos`` to match. (After ``mj_step``, ``xpos`` is from the kinematics computed before the last
physics substep, so it lags ``qpos`` by one substep — in the original as well.) The root x position
enters only through the torso's x coordinate, as in the original. The task is **not** in the observation.

Choices and departures:
- Reset noise is HalfCheetah-v5's (``qpos += U[−0.1, 0.1]``, ``qvel += 0.1 · N(0, 1)``, from the env's
  seeded ``np_random``), so ``reset(seed=s)`` is deterministic and identical across tasks.
- Observations are float64 like every gymnasium MuJoCo env; the original cast to float32.
- The Cheetah-Vel goals are the 40 values decoded from Prompt-DT's task files (linspace, step
  0.075), not a fresh U[0, 3] draw; its test split is tasks [2, 7, 15, 23, 26].
- Keyword arguments that would silently change the reward or the observation
  (``forward_reward_weight``, ``ctrl_cost_weight``, ``exclude_current_positions_from_observation``)
  are rejected; the rest (``reset_noise_scale``, ``render_mode``, ``xml_file``, …) pass to the base env.
- ``info`` from ``step``: ``task``, the task parameter (``direction`` / ``goal_velocity``),
  ``x_position``, ``x_velocity``, ``task_reward`` (the task-dependent term) and ``ctrl_cost``
  (positive), so that ``reward == task_reward − ctrl_cost``.
"""

from __future__ import annotations

from abc import abstractmethod
from typing import Any, ClassVar

import numpy as np
from gymnasium import utils
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.spaces import Box

from rff_core.envs.multitask import TaskSelectionMixin, validate_task

__all__ = [
    "CHEETAH_CTRL_COST_WEIGHT",
    "CHEETAH_DIR_DIRECTIONS",
    "CHEETAH_VEL_GOALS",
    "CheetahDirEnv",
    "CheetahVelEnv",
]

CHEETAH_CTRL_COST_WEIGHT = 0.05
"""Weight of ‖a‖² in both cheetah rewards (0.5 · 1e-1 in the original code)."""

CHEETAH_DIR_DIRECTIONS: tuple[float, ...] = (1.0, -1.0)
"""Cheetah-Dir task k runs in direction ``CHEETAH_DIR_DIRECTIONS[k]`` (task 0 forward, task 1 backward)."""

CHEETAH_VEL_GOALS: np.ndarray = np.linspace(0.075, 3.0, 40)
"""Cheetah-Vel task k targets forward velocity ``CHEETAH_VEL_GOALS[k]`` (m/s); read-only."""
CHEETAH_VEL_GOALS.setflags(write=False)

# Arguments of HalfCheetahEnv that would change the reward/observation defined above.
_FIXED_KWARGS = frozenset(
    {"forward_reward_weight", "ctrl_cost_weight", "exclude_current_positions_from_observation"}
)


class _MultiTaskCheetahEnv(TaskSelectionMixin, HalfCheetahEnv):
    """HalfCheetah-v5 with the 20-dim observation and a task-indexed velocity reward."""

    n_tasks: ClassVar[int]

    def __init__(self, task: int = 0, **kwargs: Any) -> None:
        fixed = _FIXED_KWARGS.intersection(kwargs)
        if fixed:
            raise TypeError(f"{type(self).__name__} fixes {sorted(fixed)}; they cannot be overridden")
        self._init_task(task)
        HalfCheetahEnv.__init__(
            self,
            ctrl_cost_weight=CHEETAH_CTRL_COST_WEIGHT,
            exclude_current_positions_from_observation=True,
            **kwargs,
        )
        # Re-record the constructor arguments so pickling rebuilds *this* class with its task.
        utils.EzPickle.__init__(self, task=self._task, **kwargs)
        obs_size = (self.data.qpos.size - 1) + self.data.qvel.size + 3
        self.observation_space = Box(low=-np.inf, high=np.inf, shape=(obs_size,), dtype=np.float64)
        self.observation_structure = {
            "skipped_qpos": 1,
            "qpos": self.data.qpos.size - 1,
            "qvel": self.data.qvel.size,
            "torso_xpos": 3,
        }

    @abstractmethod
    def _task_reward(self, x_velocity: float) -> float:
        """The task-dependent reward term for forward velocity ``x_velocity``."""

    def _get_obs(self) -> np.ndarray:
        return np.concatenate((self.data.qpos[1:], self.data.qvel, self.data.body("torso").xpos)).astype(
            np.float64
        )

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        x_before = float(self.data.qpos[0])
        self.do_simulation(action, self.frame_skip)
        x_after = float(self.data.qpos[0])
        x_velocity = (x_after - x_before) / self.dt
        task_reward = self._task_reward(x_velocity)
        ctrl_cost = float(self.control_cost(action))
        reward = task_reward - ctrl_cost
        info = {
            **self._task_info(),
            "x_position": x_after,
            "x_velocity": x_velocity,
            "task_reward": task_reward,
            "ctrl_cost": ctrl_cost,
        }
        if self.render_mode == "human":
            self.render()
        # Never terminates; the 200-step limit is the TimeLimit wrapper's (truncation).
        return self._get_obs(), reward, False, False, info


class CheetahDirEnv(_MultiTaskCheetahEnv):
    """Cheetah-Dir: r = dir·v_x − 0.05·‖a‖², task 0 forward (dir = +1), task 1 backward (dir = −1)."""

    n_tasks: ClassVar[int] = len(CHEETAH_DIR_DIRECTIONS)

    @classmethod
    def task_parameters(cls, task: int) -> np.ndarray:
        """``[direction]`` of ``task``."""
        return np.array([CHEETAH_DIR_DIRECTIONS[validate_task(task, cls.n_tasks)]], dtype=np.float64)

    @property
    def direction(self) -> float:
        """+1.0 (forward) or −1.0 (backward) for the current task."""
        return CHEETAH_DIR_DIRECTIONS[self._task]

    def _task_info(self) -> dict[str, Any]:
        return {"task": self._task, "direction": self.direction}

    def _task_reward(self, x_velocity: float) -> float:
        return self.direction * x_velocity


class CheetahVelEnv(_MultiTaskCheetahEnv):
    """Cheetah-Vel: r = −|v_x − v_goal| − 0.05·‖a‖², v_goal = linspace(0.075, 3.0, 40)[task]."""

    n_tasks: ClassVar[int] = len(CHEETAH_VEL_GOALS)

    @classmethod
    def task_parameters(cls, task: int) -> np.ndarray:
        """``[v_goal]`` of ``task``."""
        return np.array([CHEETAH_VEL_GOALS[validate_task(task, cls.n_tasks)]], dtype=np.float64)

    @property
    def goal_velocity(self) -> float:
        """Target forward velocity (m/s) of the current task."""
        return float(CHEETAH_VEL_GOALS[self._task])

    def _task_info(self) -> dict[str, Any]:
        return {"task": self._task, "goal_velocity": self.goal_velocity}

    def _task_reward(self, x_velocity: float) -> float:
        return -abs(x_velocity - self.goal_velocity)
