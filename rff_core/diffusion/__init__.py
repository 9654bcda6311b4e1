"""Diffusion policy pieces: schedules, the noise network, the forward process and the reverse sampler."""

from rff_core.diffusion.denoiser import NoiseMLP, sinusoidal_embedding
from rff_core.diffusion.process import (
    denoise_from,
    denoise_from_noise,
    denoising_loss,
    noise_actions,
    sample_differentiable,
    sample_no_grad,
)
from rff_core.diffusion.schedule import DiffusionSchedule, ScheduleKind, make_betas

__all__ = [
    "DiffusionSchedule",
    "NoiseMLP",
    "ScheduleKind",
    "denoise_from",
    "denoise_from_noise",
    "denoising_loss",
    "make_betas",
    "noise_actions",
    "sample_differentiable",
    "sample_no_grad",
    "sinusoidal_embedding",
]
