"""The D4RL-style dataset kinds a collection can make, and which one a suite gets by default.

Kept apart from :mod:`rff_core.collect.pipeline` so that building ``rff data collect``'s argument parser does
not import the SAC stack (torch, stable-baselines3).
"""

from __future__ import annotations

from rff_core.envs import get_suite

__all__ = ["KINDS", "default_kind"]

KINDS: dict[str, tuple[str, ...]] = {
    "medium": ("medium",),
    "expert": ("expert",),
    "medium-expert": ("medium", "expert"),
}
"""Dataset kind → the policy levels it is made of, in dataset order."""


def default_kind(suite: str) -> str:
    """``"expert"`` for multi-task suites (Prompt-DT), ``"medium-expert"`` otherwise."""
    return "expert" if get_suite(suite).multi_task else "medium-expert"
