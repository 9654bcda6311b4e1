"""Named budgets for behaviour-policy training and dataset collection.

A :class:`CollectProfile` fixes everything that decides how much compute a collection run spends:
the SAC training budget and its hyperparameters, how often the policy is evaluated (the medium
checkpoint is chosen among these evaluations), and how many episodes are rolled out per source.

Three profiles are named:

``tiny``
    Seconds. For tests only: a few hundred SAC steps on 50-step episodes, 2 + 2 episodes. The
    policies are untrained; the point is to exercise every stage.

``small``
    A few minutes on 2 cores, for the demo: 8k SAC steps on HalfCheetah (≈ 2 min at the ~65
    steps/s measured below), then 10 medium + 10 expert episodes of 1000 steps (20k transitions),
    ≈ 2.5 min in all. The policy is only partly trained; the data has the right shape and provenance.

``bench``
    Reduced-scale benchmark data. D4RL trained its SAC behaviour policies for 1M steps and logged
    1M (medium, expert) or 2M (medium-expert) transitions. SB3 SAC (256×256, batch 256, one
    update per step) runs at ≈ 94 steps/s with 2 torch threads (DESIGN) and ≈ 65 steps/s with the
    single thread we give it so that a second process can use the other core (measured on
    HalfCheetah, 2-core machine, otherwise idle), so 1M steps would take 3–4 h. We keep a fifth:
    200k SAC steps (≈ 50 min at 65 steps/s; HalfCheetah reaches an eval return ≈ 2.6k by 40k). The
    medium-expert set has D4RL's shape in trajectories: 500 medium + 500 expert episodes (up to 1M
    transitions; rollouts are cheap next to SAC training), so that a 1 % forget set holds 10
    trajectories and a 5 % one 50 — what an audit needs to give a rate an interval. Multi-task
    suites train one task-conditioned SAC for the same 200k steps (1000 episodes of 200 steps,
    25 per task on Cheetah-Vel) and log 25 episodes per task per source (Cheetah-Vel:
    40 × 25 × 200 = 200k transitions).

Profiles are frozen dataclasses so a resolved profile can be saved beside the data it produced
(:meth:`CollectProfile.to_dict`) and compared on resume.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

__all__ = ["PROFILES", "CollectProfile", "get_profile"]


@dataclass(frozen=True)
class CollectProfile:
    """Compute budget and hyperparameters of one collection run."""

    name: str
    """Profile name, recorded in the dataset metadata."""

    sac_steps: int
    """Environment steps of SAC training (one SB3 ``learn`` budget, resumed across restarts)."""

    eval_every: int
    """Evaluate the deterministic policy and keep its checkpoint every this many env steps."""

    eval_episodes: int
    """Evaluation episodes per evaluation on a single-task environment."""

    eval_episodes_per_task: int
    """Evaluation episodes per task on a multi-task suite (the reported return is the task mean)."""

    checkpoint_every: int
    """Save model + replay buffer (the resume point) every this many env steps."""

    medium_return_fraction: float
    """The medium policy is the evaluated checkpoint whose return is closest to this fraction of the
    way from the first to the final evaluation return (D4RL: "medium" ≈ a third of the expert's)."""

    medium_episodes: int
    """Medium episodes rolled out on a single-task environment."""

    expert_episodes: int
    """Expert episodes rolled out on a single-task environment."""

    episodes_per_task: int
    """Episodes per task and per source (medium / expert) on a multi-task suite."""

    max_episode_steps: int | None
    """Episode length cap for training, evaluation and rollouts; None keeps the env's default
    (1000 for the MuJoCo locomotion tasks, 200 for the multi-task suites)."""

    learning_starts: int
    """SAC: uniformly random actions for this many steps before the first gradient update."""

    batch_size: int
    """SAC: minibatch size of each gradient step."""

    buffer_size: int
    """SAC: replay buffer capacity in transitions."""

    net_arch: tuple[int, ...]
    """SAC: hidden layer sizes of the actor and of each critic."""

    learning_rate: float
    """SAC: Adam learning rate of actor, critics and entropy coefficient."""

    gamma: float
    """SAC: discount factor."""

    tau: float
    """SAC: Polyak coefficient of the target critics."""

    train_freq: int
    """SAC: env steps between gradient phases."""

    gradient_steps: int
    """SAC: gradient steps per gradient phase."""

    stochastic_rollouts: bool
    """Roll datasets out by sampling the squashed-Gaussian SAC policy (as D4RL did) instead of
    taking its mean action."""

    n_rollout_envs: int
    """Episodes stepped in lockstep during rollouts, so that the policy runs on a batch."""

    def __post_init__(self) -> None:
        positive = (
            "sac_steps", "eval_every", "checkpoint_every", "eval_episodes", "eval_episodes_per_task",
            "batch_size", "buffer_size", "train_freq", "gradient_steps", "n_rollout_envs",
        )
        for field in positive:
            if getattr(self, field) <= 0:
                raise ValueError(f"CollectProfile.{field} must be positive, got {getattr(self, field)}")
        for field in ("medium_episodes", "expert_episodes", "episodes_per_task", "learning_starts"):
            if getattr(self, field) < 0:
                raise ValueError(f"CollectProfile.{field} must be >= 0, got {getattr(self, field)}")
        if self.max_episode_steps is not None and self.max_episode_steps <= 0:
            raise ValueError(f"CollectProfile.max_episode_steps must be positive or None, got "
                             f"{self.max_episode_steps}")
        if not 0.0 < self.medium_return_fraction < 1.0:
            raise ValueError("CollectProfile.medium_return_fraction must lie in (0, 1), got "
                             f"{self.medium_return_fraction}")
        if not self.net_arch or any(h <= 0 for h in self.net_arch):
            raise ValueError(f"CollectProfile.net_arch must be non-empty positive sizes, got {self.net_arch}")

    def replace(self, **changes: Any) -> CollectProfile:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of every field."""
        out = dataclasses.asdict(self)
        out["net_arch"] = list(self.net_arch)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CollectProfile:
        """Inverse of :meth:`to_dict`."""
        data = dict(data)
        data["net_arch"] = tuple(data["net_arch"])
        return cls(**data)


_SAC_DEFAULTS: dict[str, Any] = {
    "learning_rate": 3e-4,
    "gamma": 0.99,
    "tau": 0.005,
    "train_freq": 1,
    "gradient_steps": 1,
    "medium_return_fraction": 1.0 / 3.0,
    "stochastic_rollouts": True,
}

PROFILES: dict[str, CollectProfile] = {
    "tiny": CollectProfile(
        name="tiny", sac_steps=300, eval_every=100, eval_episodes=1, eval_episodes_per_task=1,
        checkpoint_every=100, medium_episodes=2, expert_episodes=2, episodes_per_task=1,
        max_episode_steps=50, learning_starts=100, batch_size=32, buffer_size=1_000,
        net_arch=(32, 32), n_rollout_envs=2, **_SAC_DEFAULTS,
    ),
    "small": CollectProfile(
        name="small", sac_steps=8_000, eval_every=1_000, eval_episodes=2, eval_episodes_per_task=1,
        checkpoint_every=4_000, medium_episodes=10, expert_episodes=10, episodes_per_task=2,
        max_episode_steps=None, learning_starts=1_000, batch_size=256, buffer_size=8_000,
        net_arch=(256, 256), n_rollout_envs=5, **_SAC_DEFAULTS,
    ),
    "bench": CollectProfile(
        # buffer_size = sac_steps: the agent keeps its whole history, as D4RL's SAC (1M buffer, 1M steps).
        name="bench", sac_steps=200_000, eval_every=10_000, eval_episodes=5, eval_episodes_per_task=1,
        checkpoint_every=10_000, medium_episodes=500, expert_episodes=500, episodes_per_task=25,
        max_episode_steps=None, learning_starts=10_000, batch_size=256, buffer_size=200_000,
        net_arch=(256, 256), n_rollout_envs=50, **_SAC_DEFAULTS,
    ),
}


def get_profile(profile: str | CollectProfile) -> CollectProfile:
    """The named profile (a :class:`CollectProfile` passes through unchanged)."""
    if isinstance(profile, CollectProfile):
        return profile
    try:
        return PROFILES[profile]
    except KeyError:
        raise ValueError(
            f"unknown collection profile {profile!r}; known profiles: {', '.join(sorted(PROFILES))}"
        ) from None
