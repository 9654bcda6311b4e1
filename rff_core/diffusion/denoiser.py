"""The noise-prediction network ε_θ(aᵗ, t, s) of Diffusion-QL (anchors §1.1).

    t_emb = Linear(32→16) ∘ Mish ∘ Linear(16→32) ∘ sinusoidal₁₆(t)
    h₀    = concat[aᵗ, t_emb, s]                       (in that order)
    ε̂     = Linear(256→|A|) ∘ (Mish ∘ Linear)×3 (h₀),   widths 256

The sinusoidal embedding takes 8 frequencies exp(−log(10⁴)·k/7), k = 0..7, times the integer step and
concatenates [sin, cos].

Speed without changing the function: the first trunk layer's weight over the concatenated input is held as
its three column blocks, W·[a, e, s] + b = W_a·a + W_e·e + (W_s·s + b) (``in_action``, ``in_time``,
``in_state``, ``in_bias``; initialised as one ``nn.Linear`` over the concatenation would be, i.e. with the
full fan-in). There are only N distinct steps, so the time branch is evaluated once per call on the N×16
table, and the state block is computed once per state batch and reused by every step of the reverse chain
(:meth:`NoiseMLP.state_features`); the action block is one ``addmm`` onto their sum. Mish is the fused
kernel of :mod:`rff_core.nn.activations`.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from rff_core.nn import mish

__all__ = ["NoiseMLP", "sinusoidal_embedding"]


def sinusoidal_embedding(steps: torch.Tensor, dim: int = 16) -> torch.Tensor:
    """[sin(t·f_k), cos(t·f_k)] with f_k = exp(−log(10⁴)·k/(dim/2 − 1)), k = 0..dim/2−1."""
    half = dim // 2
    freqs = torch.exp(
        -math.log(10000.0) * torch.arange(half, device=steps.device, dtype=torch.float32) / (half - 1)
    )
    angles = steps.to(torch.float32)[:, None] * freqs[None, :]
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class NoiseMLP(nn.Module):
    """ε_θ(aᵗ, t, s); ``t`` is an integer step index in [0, n_steps)."""

    def __init__(
        self, state_dim: int, action_dim: int, n_steps: int, hidden_dim: int = 256, t_dim: int = 16
    ) -> None:
        super().__init__()
        self.state_dim = state_dim
        self.action_dim = action_dim
        self.n_steps = n_steps
        self.t_dim = t_dim
        self.time_in = nn.Linear(t_dim, 2 * t_dim)
        self.time_out = nn.Linear(2 * t_dim, t_dim)
        self.in_action = nn.Parameter(torch.empty(hidden_dim, action_dim))
        self.in_time = nn.Parameter(torch.empty(hidden_dim, t_dim))
        self.in_state = nn.Parameter(torch.empty(hidden_dim, state_dim))
        self.in_bias = nn.Parameter(torch.empty(hidden_dim))
        bound = 1.0 / math.sqrt(action_dim + t_dim + state_dim)  # nn.Linear's init over the concatenation
        for p in (self.in_action, self.in_time, self.in_state, self.in_bias):
            nn.init.uniform_(p, -bound, bound)
        self.layer2 = nn.Linear(hidden_dim, hidden_dim)
        self.layer3 = nn.Linear(hidden_dim, hidden_dim)
        self.final = nn.Linear(hidden_dim, action_dim)
        self.register_buffer(
            "_step_embedding", sinusoidal_embedding(torch.arange(n_steps), t_dim), persistent=False
        )

    def time_features(self) -> torch.Tensor:
        """W_e · t_emb(t) for every t: [n_steps, hidden]."""
        emb = self.time_out(mish(self.time_in(self._step_embedding)))
        return F.linear(emb, self.in_time)

    def state_features(self, state: torch.Tensor) -> torch.Tensor:
        """W_s · s + b: [B, hidden]; reusable across the steps of one reverse chain."""
        return F.linear(state, self.in_state, self.in_bias)

    def forward_features(
        self,
        noisy_action: torch.Tensor,
        steps: torch.Tensor | int,
        state_features: torch.Tensor,
        time_features: torch.Tensor,
    ) -> torch.Tensor:
        """ε̂ from precomputed state and time features; ``steps`` is an int (shared) or a [B] index tensor."""
        if isinstance(steps, int):
            base = state_features + time_features[steps]
        else:
            # one-hot matmul rather than indexing: the backward of advanced indexing is a slow index_put
            # (comparison rather than F.one_hot, which validates with .item(): a GPU sync, and no vmap)
            one_hot = (steps[:, None] == torch.arange(self.n_steps, device=steps.device)).to(time_features.dtype)
            base = torch.addmm(state_features, one_hot, time_features)
        h = mish(torch.addmm(base, noisy_action, self.in_action.t()))
        h = mish(self.layer2(h))
        h = mish(self.layer3(h))
        return self.final(h)

    def first_layer_weight(self) -> torch.Tensor:
        """W of the reference's ``Linear(|A| + 16 + |S| → hidden)`` over concat[aᵗ, t_emb, s]."""
        return torch.cat([self.in_action, self.in_time, self.in_state], dim=1)

    def forward(self, noisy_action: torch.Tensor, steps: torch.Tensor | int, state: torch.Tensor) -> torch.Tensor:
        return self.forward_features(noisy_action, steps, self.state_features(state), self.time_features())
