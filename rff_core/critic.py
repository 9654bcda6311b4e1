"""Twin Q critic with a Polyak-averaged target (Diffusion-QL, anchors §1.3).

    Q_k(s, a) = Linear(256→1) ∘ (Mish ∘ Linear)×3 (concat[s, a]),   k ∈ {1, 2}, no shared trunk
    target:    φ̂ ← (1 − τ)·φ̂ + τ·φ,   τ = 0.005, every gradient step

The two heads are independent networks, as in the reference, but their weights are stacked so both are
evaluated by one batched matmul per layer (:class:`rff_core.nn.BatchedLinear`). The first layer is
applied in two column blocks W·[s, a] = W_s·s + W_a·a, which lets callers that score many actions for
the same states (50-candidate action selection) compute W_s·s once.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from rff_core.nn import BatchedLinear, mish

__all__ = ["TwinQ", "polyak_update"]


class TwinQ(nn.Module):
    """Two Q heads; :meth:`forward` returns a ``[2, B, 1]`` tensor (head 0 = Q1, head 1 = Q2)."""

    def __init__(self, state_dim: int, action_dim: int, hidden_dim: int = 256, heads: int = 2) -> None:
        super().__init__()
        self.state_dim = state_dim
        self.action_dim = action_dim
        self.heads = heads
        self.layer1 = BatchedLinear(heads, state_dim + action_dim, hidden_dim)
        self.layer2 = BatchedLinear(heads, hidden_dim, hidden_dim)
        self.layer3 = BatchedLinear(heads, hidden_dim, hidden_dim)
        self.final = BatchedLinear(heads, hidden_dim, 1)

    def _trunk(self, h: torch.Tensor) -> torch.Tensor:
        h = mish(h)
        h = mish(self.layer2(h))
        h = mish(self.layer3(h))
        return self.final(h)

    def forward(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        x = torch.cat([states, actions], dim=-1)
        return self._trunk(self.layer1(x))

    def q_min(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """min(Q1, Q2): ``[B, 1]``."""
        return self.forward(states, actions).min(dim=0).values

    def state_features(self, states: torch.Tensor) -> torch.Tensor:
        """W_s·s + b per head: ``[2, B, hidden]``."""
        w_state = self.layer1.weight[:, : self.state_dim, :]
        return torch.baddbmm(self.layer1.bias, states.unsqueeze(0).expand(self.heads, -1, -1), w_state)

    def forward_from_state_features(
        self, state_features: torch.Tensor, actions: torch.Tensor, repeats: int = 1
    ) -> torch.Tensor:
        """Q for ``repeats`` actions per state; ``actions`` is ``[B·repeats, A]`` grouped state-major."""
        w_action = self.layer1.weight[:, self.state_dim :, :]
        sf = state_features.repeat_interleave(repeats, dim=1) if repeats > 1 else state_features
        h = torch.baddbmm(sf, actions.unsqueeze(0).expand(self.heads, -1, -1), w_action)
        return self._trunk(h)

    def copy(self) -> TwinQ:
        target = copy.deepcopy(self)
        target.requires_grad_(False)
        return target


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """φ̂ ← (1 − τ)·φ̂ + τ·φ over matching parameters (also used for the EMA actor)."""
    t_params = list(target.parameters())
    s_params = list(source.parameters())
    torch._foreach_lerp_(t_params, s_params, tau)
