"""Noise schedules of the diffusion policy, computed in float64 and then cast.

Forward process (Ho et al. 2020), with step index t ∈ {0, …, N−1} in code (the paper's i = t + 1):

    q(aᵗ | a⁰) = N(√ᾱ_t · a⁰, (1 − ᾱ_t) I),      ᾱ_t = ∏_{k ≤ t} (1 − β_k)

Schedules (Diffusion-QL, anchors §1.2):
    linear  β = linspace(1e-4, 2e-2, N)
    cosine  Nichol & Dhariwal with s = 0.008, β clipped to ≤ 0.999
    vp      α_t = exp(−β_min/N − ½(β_max − β_min)(2t − 1)/N²), t = 1..N, β_min = 0.1, β_max = 10; β = 1 − α

Diffusion-QL's reported runs use ``vp`` with N = 5, which is our default. The posterior
q(aᵗ⁻¹ | aᵗ, a⁰) = N(c₁·a⁰ + c₂·aᵗ, σ̃²_t) coefficients used by the reverse sampler are precomputed here too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

ScheduleKind = Literal["vp", "linear", "cosine"]

__all__ = ["DiffusionSchedule", "ScheduleKind", "StepCoefficients", "make_betas"]


def make_betas(kind: ScheduleKind, n_steps: int) -> np.ndarray:
    """β_1..β_N in float64."""
    if n_steps < 1:
        raise ValueError(f"n_steps must be ≥ 1, got {n_steps}")
    if kind == "linear":
        return np.linspace(1e-4, 2e-2, n_steps, dtype=np.float64)
    if kind == "cosine":
        s = 0.008
        steps = np.arange(n_steps + 1, dtype=np.float64) / n_steps
        f = np.cos((steps + s) / (1 + s) * math.pi / 2) ** 2
        alphas_cumprod = f / f[0]
        return np.clip(1.0 - alphas_cumprod[1:] / alphas_cumprod[:-1], 0.0, 0.999)
    if kind == "vp":
        beta_min, beta_max = 0.1, 10.0
        t = np.arange(1, n_steps + 1, dtype=np.float64)
        alpha = np.exp(-beta_min / n_steps - 0.5 * (beta_max - beta_min) * (2 * t - 1) / n_steps**2)
        return 1.0 - alpha
    raise ValueError(f"unknown beta schedule {kind!r}; expected one of 'vp', 'linear', 'cosine'")


@dataclass(frozen=True)
class StepCoefficients:
    """The reverse-step coefficients of one step t as Python floats (from the float64 schedule)."""

    sqrt_recip_alphas_cumprod: float
    sqrt_recipm1_alphas_cumprod: float
    posterior_mean_coef1: float
    posterior_mean_coef2: float
    posterior_std: float


@dataclass(frozen=True)
class DiffusionSchedule:
    """All per-step coefficients as 1-D tensors of length N (float32 by default, on one device)."""

    kind: str
    betas: torch.Tensor
    alphas_cumprod: torch.Tensor
    sqrt_alphas_cumprod: torch.Tensor
    sqrt_one_minus_alphas_cumprod: torch.Tensor
    sqrt_recip_alphas_cumprod: torch.Tensor
    sqrt_recipm1_alphas_cumprod: torch.Tensor
    posterior_mean_coef1: torch.Tensor
    posterior_mean_coef2: torch.Tensor
    posterior_std: torch.Tensor

    step_coefficients: tuple[StepCoefficients, ...] = ()

    @property
    def n_steps(self) -> int:
        return int(self.betas.shape[0])

    def scalars(self, t: int) -> StepCoefficients:
        """Coefficients of step ``t`` as floats, for scalar-times-tensor arithmetic in the sampler."""
        return self.step_coefficients[t]

    @classmethod
    def create(
        cls,
        kind: ScheduleKind = "vp",
        n_steps: int = 5,
        *,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> DiffusionSchedule:
        betas = make_betas(kind, n_steps)
        alphas = 1.0 - betas
        ac = np.cumprod(alphas)
        ac_prev = np.concatenate([[1.0], ac[:-1]])
        posterior_variance = betas * (1.0 - ac_prev) / (1.0 - ac)
        # Diffusion-QL clamps the variance at 1e-20 inside the log; σ̃ = exp(½ log σ̃²) is what multiplies z.
        posterior_std = np.exp(0.5 * np.log(np.maximum(posterior_variance, 1e-20)))
        values = {
            "betas": betas,
            "alphas_cumprod": ac,
            "sqrt_alphas_cumprod": np.sqrt(ac),
            "sqrt_one_minus_alphas_cumprod": np.sqrt(1.0 - ac),
            "sqrt_recip_alphas_cumprod": np.sqrt(1.0 / ac),
            "sqrt_recipm1_alphas_cumprod": np.sqrt(1.0 / ac - 1.0),
            "posterior_mean_coef1": betas * np.sqrt(ac_prev) / (1.0 - ac),
            "posterior_mean_coef2": (1.0 - ac_prev) * np.sqrt(alphas) / (1.0 - ac),
            "posterior_std": posterior_std,
        }
        tensors = {k: torch.as_tensor(v, dtype=dtype, device=device) for k, v in values.items()}
        scalars = tuple(
            StepCoefficients(*(float(values[name][t]) for name in StepCoefficients.__dataclass_fields__))
            for t in range(n_steps)
        )
        return cls(kind=kind, step_coefficients=scalars, **tensors)

    def to(self, device: torch.device | str) -> DiffusionSchedule:
        skip = ("kind", "step_coefficients")
        fields = {k: getattr(self, k).to(device) for k in self.__dataclass_fields__ if k not in skip}
        return DiffusionSchedule(kind=self.kind, step_coefficients=self.step_coefficients, **fields)
