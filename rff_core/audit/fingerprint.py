"""Identity of an in-memory agent: a SHA-256 over its config, normaliser and every network tensor.

Shadow sets and audit reports name the models they were made for by this fingerprint, so reusing shadows
with another model version (or a model whose weights changed in place) is refused instead of silently
producing a wrong audit. It hashes what determines the agent's outputs — ``config``, ``normalizer`` and
the state dicts of ``actor``, ``ema_actor``, ``critic`` and ``critic_target`` (name, dtype, shape, bytes)
— not optimiser state or RNG streams, which a copy with fresh optimisers (``clone_agent``) does not keep.
:func:`policy_fingerprint` hashes the policy networks only, for the audit that must never read a critic.
"""

from __future__ import annotations

import hashlib
import json

import torch

from rff_core.agents.diffusion_ql import DiffusionQL

__all__ = ["POLICY_MODULES", "agent_fingerprint", "policy_fingerprint"]

_PREFIX = b"rff-agent-fingerprint-v1"

POLICY_MODULES = ("actor", "ema_actor")
"""The networks that make up the policy (the critic-free identity used by the policy-only audit)."""


def agent_fingerprint(agent: DiffusionQL, modules: tuple[str, ...] | None = None) -> str:
    """Hex SHA-256 of the agent's config, normaliser and network weights (see the module docstring).

    ``modules`` restricts the hash to some networks (by their ``agent.modules()`` name); only those are read.
    """
    names = ("actor", "critic", "critic_target", "ema_actor") if modules is None else tuple(modules)
    digest = hashlib.sha256(_PREFIX + b"|" + ",".join(sorted(names)).encode())
    meta = {
        "config": agent.config.to_dict(),
        "normalizer": None if agent.normalizer is None else agent.normalizer.to_dict(),
    }
    digest.update(json.dumps(meta, sort_keys=True, separators=(",", ":")).encode("utf-8"))
    for module_name in sorted(names):
        module = getattr(agent, module_name)
        for key, tensor in sorted(module.state_dict().items()):
            flat = tensor.detach().cpu().contiguous().reshape(-1)
            digest.update(f"|{module_name}.{key}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
            digest.update(flat.view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def policy_fingerprint(agent: DiffusionQL) -> str:
    """:func:`agent_fingerprint` over the policy networks only (never reads a critic)."""
    return agent_fingerprint(agent, POLICY_MODULES)
