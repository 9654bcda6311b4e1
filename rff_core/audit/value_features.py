"""TrajAuditor's trajectory feature: windowed discounted sums of Q along the trajectory (anchors §2.5).

For one trajectory s₀…s_{L−1}, a *pairing* (a policy agent, a critic agent) and one perturbation draw:

    a_t      = π_policy(s_t)                              actions on the CLEAN raw states
    ξ_t      = (N(0, I) − 0.5) · 0.08                      per observation entry: mean −0.04, std 0.08
    v_t      = ½ (Q₁ + Q₂)(norm_critic(s_t + ξ_t), a_t)    noise on the RAW state, then the critic's normaliser
    windows  [0, 128), [128, 256), …, the last one possibly short
    A        ← v_t + γ·A for t from the window's end down to its start (A = 0 before the window's last step),
               each A appended as it is formed, so each window contributes in reversed time order

The feature is the concatenation of the windows' lists (length L). Within one trajectory every list has
the same length and order, so lists can be averaged elementwise (TrajAuditor's reference distribution).

Reference symbol ↔ code name:

    ==================================  ==================================================
    policyModel / algo                  ``ValuePairing.policy`` (a :class:`DiffusionQL`)
    criticModel / algo_critic           ``ValuePairing.critic`` (its ``.critic`` and normaliser)
    predict_value (ensemble mean)       ``critic.critic(...)`` averaged over the two heads
    WINDOW_SIZE = 128                   ``window``
    algo.gamma = 0.99                   ``gamma``
    noise (N(0,1) − 0.5)·0.08           :func:`perturbation` with ``shift`` 0.5, ``scale`` 0.08
    ==================================  ==================================================

Departures from the reference:

1. The reference's policy is deterministic (d3rlpy ``predict``); ours samples. Actions come from one
   reverse-chain draw of the policy's online actor (``sample_actions``, action_mode ``"sample"``) with a
   generator fixed per trajectory and shared by every model, or from ``act`` (50 candidates picked by the
   *policy agent's* target critic, action_mode ``"act"``). The actions are drawn once per (policy,
   trajectory) and reused by all noisy evaluations, as a deterministic policy would give.
2. Values come from the critic agent's *online* twin critic (d3rlpy's ``predict_value`` reads the online Q
   functions with mean reduction), through the critic agent's own observation normaliser.
3. The noise for a whole trajectory is drawn at once from an explicit generator (the reference draws it
   window by window from numpy's global RNG); the distribution is the same.
4. Values are accumulated in float64 (the network runs in float32).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from rff_core.agents.diffusion_ql import DiffusionQL

__all__ = [
    "ActionMode",
    "ValuePairing",
    "pairing_values",
    "perturbation",
    "policy_actions",
    "windowed_discounted_sums",
]

ActionMode = Literal["sample", "act"]


@dataclass(frozen=True, eq=False)
class ValuePairing:
    """Which networks produce one value list: actions from ``policy``, values from ``critic``'s critic.

    ``label`` names the pairing in reports (e.g. ``"audited policy + original critic"``).
    """

    policy: DiffusionQL
    critic: DiffusionQL
    label: str


def windowed_discounted_sums(values: np.ndarray | list[float], window: int, gamma: float) -> np.ndarray:
    """Backward discounted cumulative sums inside consecutive windows, each window in reversed time order."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    out = np.empty_like(v)
    k = 0
    for start in range(0, v.size, window):
        acc = 0.0
        for t in range(min(start + window, v.size) - 1, start - 1, -1):
            acc = v[t] + gamma * acc
            out[k] = acc
            k += 1
    return out


def perturbation(
    shape: tuple[int, ...], generator: torch.Generator, *, scale: float, shift: float, device: torch.device
) -> torch.Tensor:
    """(N(0, 1) − shift) · scale per entry, float32, drawn from ``generator``."""
    return (torch.randn(shape, generator=generator, device=device, dtype=torch.float32) - shift) * scale


@torch.no_grad()
def policy_actions(
    policy: DiffusionQL, raw_observations: torch.Tensor, generator: torch.Generator, mode: ActionMode
) -> torch.Tensor:
    """a = π(s) for raw observations ``[L, obs_dim]`` (the policy agent normalises them)."""
    if mode == "sample":
        return policy.sample_actions(raw_observations, generator)
    if mode == "act":
        chosen = policy.act(raw_observations.cpu().numpy(), generator)
        return torch.as_tensor(chosen, device=raw_observations.device).reshape(raw_observations.shape[0], -1)
    raise ValueError(f"action mode must be 'sample' or 'act', got {mode!r}")


@torch.no_grad()
def pairing_values(
    critic: DiffusionQL, raw_observations: torch.Tensor, actions: torch.Tensor, noise: torch.Tensor
) -> np.ndarray:
    """v_t = mean over heads of ``critic.critic(normalise(s_t + ξ_t), a_t)`` as float64 ``[L]``."""
    states = critic.normalize(raw_observations + noise)
    q = critic.critic(states, actions.to(states.device, states.dtype))
    return q.mean(dim=0).reshape(-1).double().cpu().numpy()
