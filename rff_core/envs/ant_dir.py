"""Ant-Dir: the 50-task goal-direction Ant environment (Prompt-DT / MACAW task family).

A subclass of gymnasium's ``AntEnv`` (MuJoCo v5, ``ant.xml``, ``frame_skip=5`` so ``dt = 0.05 s``).
Subclassing keeps the model, the action space ``Box(-1, 1, (8,))``, the contact-force computation
(gymnasium calls ``mj_rnePostConstraint`` after each step so ``cfrc_ext`` is filled), the health test
and the reset distribution of ``Ant-v5``; the observation and the reward are replaced.
Registered as ``rff/AntDir-v0`` with 200-step episodes (see :mod:`rff_core.envs.registry`).

Reward for task k with goal angle θ_k and unit goal direction u_k = (cos θ_k, sin θ_k)::

    v_xy          = (xy_torso_after − xy_torso_before) / dt     (torso = data.body("torso").xpos)
    forward_vel   = v_xy · u_k
    ctrl_cost     = 0.5 · ‖a‖²
    contact_cost  = 0.5e-3 · ‖clip(cfrc_ext, −1, 1)‖²             (all bodies; the world body's row is 0)
    r             = forward_vel − ctrl_cost − contact_cost + 1.0

``xpos`` is what the original's ``get_body_com("torso")`` and Ant-v5 read. After ``mj_step`` it holds
the kinematics computed *before* the last of the 5 physics substeps (MuJoCo integrates ``qpos`` after
computing positions), so it lags ``qpos[:2]`` by one substep; both ends of Δxy lag alike, so v_xy is
the same 5-substep average displacement, shifted by one substep. We keep ``xpos`` to match the source.

Termination: the episode terminates when the state ``concat(qpos, qvel)`` is non-finite or the torso
height ``qpos[2] ∉ [0.2, 1.0]`` after the step. Otherwise episodes are truncated at 200 steps.

Observation (27 dims, float64): ``concat(qpos[2:] (13), qvel (14))`` — no contact forces, no task.

Goal angles: the original 50 angles θ ~ U[0, 2π) live in Prompt-DT's ``config_ant_dir_task{i}.pkl``
files, which we do not have (the only value known here is task 0 = 1.2034 rad), so they cannot be
reproduced. We draw our own 50 angles once, at import, from a fixed generator::

    ANT_DIR_GOAL_ANGLES = np.random.default_rng(ANT_DIR_ANGLE_SEED).uniform(0.0, 2π, size=50),
    ANT_DIR_ANGLE_SEED = 20250          (so task 0 is ≈ 5.5735 rad, not the original 1.2034)

NumPy guarantees the PCG64 stream of ``default_rng(seed)`` is stable, so these angles are identical
across processes and machines. Results on Ant-Dir are therefore comparable within this project, but
per-task numbers are not comparable task-by-task with Prompt-DT's.

Choices and departures:
- The survive bonus is the constant 1.0 of the original (``survive_reward = 1.0``), not Ant-v5's
  ``healthy_reward · is_healthy``: the two differ only on the terminating step.
- Reset noise is Ant-v5's (``qpos += U[−0.1, 0.1]``, ``qvel += 0.1 · N(0, 1)`` from the seeded
  ``np_random``), matching the original's and making ``reset(seed=s)`` deterministic.
- The 2-task forward/backward variant (θ ∈ {0, π}) of the original code is not provided: the
  project's Ant-Dir suite is the 50-task one.
- Keyword arguments that would change the reward, termination or observation are rejected; the rest
  (``reset_noise_scale``, ``render_mode``, …) pass to the base env.
- ``info`` from ``step``: ``task``, ``goal_angle``, ``x_position``, ``y_position``, ``x_velocity``,
  ``y_velocity``, ``forward_velocity`` (= ``task_reward``), ``ctrl_cost``, ``contact_cost`` (both
  positive) and ``survive_reward``, so that
  ``reward == task_reward − ctrl_cost − contact_cost + survive_reward``.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
from gymnasium import utils
from gymnasium.envs.mujoco.ant_v5 import AntEnv

from rff_core.envs.multitask import TaskSelectionMixin, validate_task

__all__ = [
    "ANT_DIR_ANGLE_SEED",
    "ANT_DIR_CONTACT_COST_WEIGHT",
    "ANT_DIR_CTRL_COST_WEIGHT",
    "ANT_DIR_GOAL_ANGLES",
    "ANT_DIR_HEALTHY_Z_RANGE",
    "ANT_DIR_N_TASKS",
    "ANT_DIR_SURVIVE_REWARD",
    "AntDirEnv",
]

ANT_DIR_N_TASKS = 50
ANT_DIR_ANGLE_SEED = 20250
"""Seed of the generator that draws the 50 goal angles (see module docstring)."""

ANT_DIR_GOAL_ANGLES: np.ndarray = np.random.default_rng(ANT_DIR_ANGLE_SEED).uniform(
    0.0, 2.0 * np.pi, size=ANT_DIR_N_TASKS
)
"""Goal angle θ_k (radians, in [0, 2π)) of Ant-Dir task k; read-only."""
ANT_DIR_GOAL_ANGLES.setflags(write=False)

ANT_DIR_CTRL_COST_WEIGHT = 0.5
ANT_DIR_CONTACT_COST_WEIGHT = 0.5e-3
ANT_DIR_SURVIVE_REWARD = 1.0
ANT_DIR_HEALTHY_Z_RANGE: tuple[float, float] = (0.2, 1.0)

# Arguments of AntEnv that would change the reward, termination or observation defined above.
_FIXED_KWARGS = frozenset(
    {
        "forward_reward_weight",
        "ctrl_cost_weight",
        "contact_cost_weight",
        "healthy_reward",
        "main_body",
        "terminate_when_unhealthy",
        "healthy_z_range",
        "contact_force_range",
        "exclude_current_positions_from_observation",
        "include_cfrc_ext_in_observation",
    }
)


class AntDirEnv(TaskSelectionMixin, AntEnv):
    """Ant-Dir: run in goal direction θ_k; r = v_xy·(cos θ_k, sin θ_k) − 0.5‖a‖² − 0.5e-3‖clip(cfrc)‖² + 1."""

    n_tasks: ClassVar[int] = ANT_DIR_N_TASKS

    def __init__(self, task: int = 0, **kwargs: Any) -> None:
        fixed = _FIXED_KWARGS.intersection(kwargs)
        if fixed:
            raise TypeError(f"AntDirEnv fixes {sorted(fixed)}; they cannot be overridden")
        self._init_task(task)
        AntEnv.__init__(
            self,
            ctrl_cost_weight=ANT_DIR_CTRL_COST_WEIGHT,
            contact_cost_weight=ANT_DIR_CONTACT_COST_WEIGHT,
            healthy_reward=ANT_DIR_SURVIVE_REWARD,
            main_body="torso",
            terminate_when_unhealthy=True,
            healthy_z_range=ANT_DIR_HEALTHY_Z_RANGE,
            contact_force_range=(-1.0, 1.0),
            exclude_current_positions_from_observation=True,
            include_cfrc_ext_in_observation=False,
            **kwargs,
        )
        # Re-record the constructor arguments so pickling rebuilds *this* class with its task.
        utils.EzPickle.__init__(self, task=self._task, **kwargs)

    @classmethod
    def task_parameters(cls, task: int) -> np.ndarray:
        """``[cos θ, sin θ]`` of ``task``'s goal angle."""
        # math (glibc), not np.cos/np.sin: NumPy has AVX-512 variants of those that may round differently on
        # another CPU, and this vector is in the reward and in the behaviour policy's input (reproducible data).
        theta = float(ANT_DIR_GOAL_ANGLES[validate_task(task, cls.n_tasks)])
        return np.array([math.cos(theta), math.sin(theta)], dtype=np.float64)

    @property
    def goal_angle(self) -> float:
        """Goal angle θ (radians) of the current task."""
        return float(ANT_DIR_GOAL_ANGLES[self._task])

    def _task_info(self) -> dict[str, Any]:
        return {"task": self._task, "goal_angle": self.goal_angle}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        torso = self.data.body("torso")
        xy_before = torso.xpos[:2].copy()
        self.do_simulation(action, self.frame_skip)
        xy_velocity = (torso.xpos[:2] - xy_before) / self.dt
        direction = self.task_parameters(self._task)
        # Two products and one sum in a fixed order (``@`` goes through BLAS, whose kernel depends on the CPU).
        forward_velocity = float(xy_velocity[0] * direction[0] + xy_velocity[1] * direction[1])
        ctrl_cost = float(self.control_cost(action))
        contact_cost = float(self.contact_cost)
        reward = forward_velocity - ctrl_cost - contact_cost + ANT_DIR_SURVIVE_REWARD
        terminated = not self.is_healthy
        info = {
            **self._task_info(),
            "x_position": float(self.data.qpos[0]),
            "y_position": float(self.data.qpos[1]),
            "x_velocity": float(xy_velocity[0]),
            "y_velocity": float(xy_velocity[1]),
            "forward_velocity": forward_velocity,
            "task_reward": forward_velocity,
            "ctrl_cost": ctrl_cost,
            "contact_cost": contact_cost,
            "survive_reward": ANT_DIR_SURVIVE_REWARD,
        }
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), reward, bool(terminated), False, info
