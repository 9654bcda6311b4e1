"""Offline RL agents: Diffusion-QL, its checkpoints and its training loop."""

from rff_core.agents.checkpoint import CheckpointError, load_agent, save_agent, weights_sha256
from rff_core.agents.diffusion_ql import DiffusionQL, DiffusionQLConfig, UpdateMetrics, grad_norm_for
from rff_core.agents.training import TrainingResult, build_agent, train

__all__ = [
    "CheckpointError",
    "DiffusionQL",
    "DiffusionQLConfig",
    "TrainingResult",
    "UpdateMetrics",
    "build_agent",
    "grad_norm_for",
    "load_agent",
    "save_agent",
    "train",
    "weights_sha256",
]
