"""The one interface every unlearning method implements, and the records it returns (rules: CONTRIBUTING.md).

    (trained agent, dataset D, forget IDs or selector, method config, progress callback)
        → (new agent, UnlearningResult)

A method never modifies the agent it is given: it works on :func:`clone_agent`'s copy (fresh optimisers,
fresh RNG streams derived from the request's seed), so the production model stays intact if a job fails
half-way. D is the data the agent was trained on (without the held-out audit split); the request is
resolved against it into D_f (forget) and D_r = D \\ D_f (retain) by
:meth:`TrajectoryDataset.forget_retain`, which names unknown IDs in its error.

Methods receive a :class:`ProgressReporter` and call it once per gradient step; it records the loss
breakdown, counts gradient steps, and forwards :class:`ProgressEvent` s to the caller's callback (the
service's worker turns them into job progress).
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.data.dataset import ForgetRetainSplit, TrajectoryDataset

__all__ = [
    "ForgetRequest",
    "ProgressCallback",
    "ProgressEvent",
    "ProgressReporter",
    "UnlearningResult",
    "clone_agent",
    "resolve_request",
]


@dataclass(frozen=True)
class ForgetRequest:
    """What to forget: explicit trajectory IDs, or a behaviour selector such as ``{"task": 1}``."""

    ids: tuple[str, ...] | None = None
    where: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        if (self.ids is None) == (self.where is None):
            raise ValueError("a ForgetRequest needs exactly one of ids= or where=")

    @classmethod
    def of(cls, ids: Iterable[str] | None = None, where: Mapping[str, Any] | None = None) -> ForgetRequest:
        return cls(ids=None if ids is None else tuple(ids), where=None if where is None else dict(where))

    def to_dict(self) -> dict[str, Any]:
        return {"ids": None if self.ids is None else list(self.ids),
                "where": None if self.where is None else dict(self.where)}


def resolve_request(dataset: TrajectoryDataset, request: ForgetRequest) -> ForgetRetainSplit:
    """D_f and D_r for ``request`` (errors name unknown / duplicate IDs, or an empty selector)."""
    return dataset.forget_retain(ids=request.ids, where=request.where)


@dataclass(frozen=True)
class ProgressEvent:
    """One gradient step of an unlearning run, as reported to the caller."""

    method: str
    phase: str
    step: int
    total_steps: int
    metrics: Mapping[str, float]

    @property
    def fraction(self) -> float:
        return min(1.0, self.step / self.total_steps) if self.total_steps > 0 else 1.0


ProgressCallback = Callable[[ProgressEvent], None]


class ProgressReporter:
    """Counts gradient steps, keeps the per-step loss history and phase timings, forwards events."""

    def __init__(self, method: str, total_steps: int, callback: ProgressCallback | None = None) -> None:
        self.method = method
        self.total_steps = total_steps
        self.callback = callback
        self.steps = 0
        self.history: list[dict[str, float | str]] = []
        self.phase_seconds: dict[str, float] = {}
        self._phase: str | None = None
        self._phase_start = 0.0

    def phase(self, name: str) -> None:
        """Start timing phase ``name`` (ends the previous one)."""
        now = time.perf_counter()
        if self._phase is not None:
            self.phase_seconds[self._phase] = self.phase_seconds.get(self._phase, 0.0) + now - self._phase_start
        self._phase, self._phase_start = name, now

    def close(self) -> None:
        if self._phase is not None:
            self.phase(self._phase)
            self._phase = None

    def step(self, metrics: Mapping[str, float], phase: str | None = None, gradient_steps: int = 1) -> None:
        """Record one update.

        A *gradient step* is one iteration on one batch — a critic update and/or an actor update — as
        :meth:`DiffusionQL.update` and the paper's Table 2 count ("RFF 75, Retrain 100k"); every method
        counts this way so budgets are matched. ``gradient_steps`` > 1 only for a record covering several
        such iterations.
        """
        self.steps += gradient_steps
        label = phase or self._phase or "update"
        # a record with gradient_steps=0 belongs to the step in progress (e.g. the actor half of an iteration)
        step = self.steps if gradient_steps > 0 else self.steps + 1
        self.history.append({"step": step, "phase": label, **{k: float(v) for k, v in metrics.items()}})
        if self.callback is not None:
            self.callback(ProgressEvent(self.method, label, self.steps, self.total_steps, dict(metrics)))


@dataclass(frozen=True)
class UnlearningResult:
    """Everything a caller (and an auditor) needs to know about one unlearning run; JSON-serialisable."""

    method: str
    config: dict[str, Any]
    request: dict[str, Any]
    forget_ids: tuple[str, ...]
    num_forget_transitions: int
    num_retain_transitions: int
    gradient_steps: int
    wall_time_s: float
    phase_seconds: dict[str, float]
    losses: list[dict[str, Any]]
    fisher_summary: dict[str, Any] | None = None
    adjustments: list[dict[str, Any]] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["forget_ids"] = list(self.forget_ids)
        return out


def clone_agent(agent: DiffusionQL, *, seed: int, actor_lr: float | None = None,
                critic_lr: float | None = None) -> DiffusionQL:
    """A deep copy of ``agent`` with fresh Adam optimisers and RNG streams seeded from ``seed``.

    The trained agent's optimiser moments belong to its training run, not to the unlearning run: every
    method starts from the same weights with a clean optimiser, as the paper's "all methods start from the
    same pre-trained diffusion policy and critic".
    """
    twin = copy.copy(agent)
    for name in ("actor", "ema_actor", "critic", "critic_target"):
        setattr(twin, name, copy.deepcopy(getattr(agent, name)))
    twin.actor_optimizer = torch.optim.Adam(
        twin.actor.parameters(), lr=agent.config.actor_lr if actor_lr is None else actor_lr, fused=True
    )
    twin.critic_optimizer = torch.optim.Adam(
        twin.critic.parameters(), lr=agent.config.critic_lr if critic_lr is None else critic_lr, fused=True
    )
    twin.actor_scheduler = None
    twin.critic_scheduler = None
    twin.train_generator = torch.Generator(device=agent.device).manual_seed(seed + 11)
    twin.act_generator = torch.Generator(device=agent.device).manual_seed(seed + 12)
    twin.seed = seed
    return twin
