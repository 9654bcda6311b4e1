"""A stack of independent linear layers evaluated with one batched matmul.

Used for the twin Q heads: the reference keeps two separate MLPs (no shared trunk); holding their weights
as one ``[H, in, out]`` tensor computes both heads with a single ``baddbmm`` per layer instead of two
``addmm`` calls, which is the same mathematics with half the kernel launches. Each head is initialised
exactly as ``torch.nn.Linear`` would initialise it (U(−1/√in, 1/√in) for weights and biases).
"""

from __future__ import annotations

import math

import torch
from torch import nn


class BatchedLinear(nn.Module):
    """``heads`` independent ``Linear(in_features, out_features)`` layers; input ``[H, B, in]`` → ``[H, B, out]``."""

    def __init__(self, heads: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.heads = heads
        self.in_features = in_features
        self.out_features = out_features
        self.weight = nn.Parameter(torch.empty(heads, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(heads, 1, out_features))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # nn.Linear's default: kaiming_uniform(a=√5) on the weight == U(−1/√in, 1/√in), same bound for the bias.
        bound = 1.0 / math.sqrt(self.in_features)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:  # shared input for every head: broadcast without copying
            x = x.unsqueeze(0).expand(self.heads, -1, -1)
        return torch.baddbmm(self.bias, x, self.weight)

    def extra_repr(self) -> str:
        return f"heads={self.heads}, in_features={self.in_features}, out_features={self.out_features}"
