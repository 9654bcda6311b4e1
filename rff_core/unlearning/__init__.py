"""Unlearning for trained Diffusion-QL agents: one interface, a registry by name, one module per method.

Methods: ``rff`` (Relative Fisher Forgetting), ``retrain``, ``finetune``, ``random_reward``,
``trajdeleter``, ``erasediff``. Run any of them with :func:`unlearn`. Contributors: read CONTRIBUTING.md (repo root).
"""

from rff_core.unlearning.base import (
    ForgetRequest,
    ProgressCallback,
    ProgressEvent,
    ProgressReporter,
    UnlearningResult,
    clone_agent,
    resolve_request,
)
from rff_core.unlearning.registry import (
    MethodOutput,
    MethodSpec,
    available_methods,
    build_config,
    get_method,
    register_method,
    unlearn,
)

__all__ = [
    "ForgetRequest",
    "MethodOutput",
    "MethodSpec",
    "ProgressCallback",
    "ProgressEvent",
    "ProgressReporter",
    "UnlearningResult",
    "available_methods",
    "build_config",
    "clone_agent",
    "get_method",
    "register_method",
    "resolve_request",
    "unlearn",
]
