"""Task selection shared by the multi-task MuJoCo environments (Cheetah-Dir, Cheetah-Vel, Ant-Dir).

A multi-task environment is one MuJoCo body with a *family* of reward functions indexed by an integer
task ``k ∈ {0, …, n_tasks − 1}``. Only the reward depends on the task; dynamics, observation and reset
distribution do not, and the task index is **never** part of the observation (an offline policy must
infer it, or be given it explicitly by the caller, e.g. through :func:`rff_core.envs.task_parameters`).

:class:`TaskSelectionMixin` gives every such env the same three ways of choosing the task:

1. the constructor keyword ``task: int = 0`` (so ``gymnasium.make(id, task=k)`` works);
2. ``env.unwrapped.set_task(k)``, effective from the next ``step``;
3. ``env.reset(options={"task": k})``, applied *before* the reset and kept for all later resets
   (a reset without the option keeps the current task, as the brief requires).

Choices:
- The index is validated eagerly (type and range) so a typo fails at the call site with the valid
  range in the message, instead of surfacing as an ``IndexError`` deep in a reward computation.
  ``bool`` is rejected although it is an ``int`` subclass: ``task=True`` is almost surely a bug.
- ``set_task`` also rewrites the ``task`` entry of the ``EzPickle`` constructor kwargs, so a pickled or
  deep-copied env (vector-env workers) comes back on the task it was on, not its constructor's.
- ``info`` from ``reset`` carries ``"task"`` and the task's parameters; reward components only exist
  after a transition, so they appear in ``step``'s ``info`` (added by each env).
"""

from __future__ import annotations

import numbers
from abc import ABC, abstractmethod
from typing import Any, ClassVar

import numpy as np

__all__ = ["TaskSelectionMixin", "validate_task"]


def validate_task(task: object, n_tasks: int) -> int:
    """Return ``task`` as a plain ``int`` after checking it indexes one of ``n_tasks`` tasks.

    Raises ``TypeError`` for non-integers (including ``bool``) and ``ValueError`` when out of range.
    """
    if isinstance(task, bool) or not isinstance(task, numbers.Integral):
        raise TypeError(
            f"task must be an integer in [0, {n_tasks - 1}], got {task!r} ({type(task).__name__})"
        )
    index = int(task)
    if not 0 <= index < n_tasks:
        raise ValueError(
            f"task index {index} is out of range: valid tasks are 0..{n_tasks - 1} ({n_tasks} tasks)"
        )
    return index


class TaskSelectionMixin(ABC):
    """Mixin holding the current task of a multi-task gymnasium env; put it first in the bases.

    Subclasses set the class variable ``n_tasks`` and implement :meth:`task_parameters` and
    :meth:`_task_info`. They must call :meth:`_init_task` before the MuJoCo base constructor runs
    (the base constructor may already call ``_get_obs``/``step``-related code).
    """

    n_tasks: ClassVar[int]
    _task: int

    @classmethod
    @abstractmethod
    def task_parameters(cls, task: int) -> np.ndarray:
        """The task's parameter vector (what a task-conditioned policy would be given)."""

    @abstractmethod
    def _task_info(self) -> dict[str, Any]:
        """Task description merged into every ``info`` dict (``"task"`` plus its parameters)."""

    def _init_task(self, task: object) -> None:
        self._task = validate_task(task, self.n_tasks)

    @property
    def task(self) -> int:
        """Index of the task whose reward the env currently computes."""
        return self._task

    def set_task(self, task: int) -> None:
        """Switch to ``task``; the next ``step`` uses its reward. Does not reset the simulation."""
        self._task = validate_task(task, self.n_tasks)
        # Keep EzPickle's recorded constructor kwargs current (see module docstring).
        kwargs = getattr(self, "_ezpickle_kwargs", None)
        if isinstance(kwargs, dict):
            kwargs["task"] = self._task

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        # Switch first so a bad index raises before the simulation state is touched.
        if options is not None and "task" in options:
            self.set_task(options["task"])
        observation, info = super().reset(seed=seed, options=options)  # type: ignore[misc]
        return observation, {**info, **self._task_info()}
