"""Reproducible randomness for audits: per-trajectory generator streams and fixed trajectory samples.

Both auditors must draw the *same* random numbers for the same trajectory whichever model they score
(common random numbers: a difference between two models is then a difference of the models, not of the
draws), and must not depend on the order in which trajectories are visited. So every stream is keyed by
names rather than by a running generator:

    seed(stream, base_seed, trajectory_id, *indices) = first 8 bytes of SHA-256("rff-audit|stream|seed|id|i…")

and a fresh ``torch.Generator`` is seeded with it. :func:`sample_ids` is the fixed-shuffle trajectory
sample that TrajAuditor takes of the retain set (the reference keeps 30 % of ``train_episodes`` with
``train_test_split(test_size=0.7, shuffle=True)``).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence

import numpy as np
import torch

__all__ = ["sample_ids", "stream_generator", "stream_seed"]


def stream_seed(stream: str, base_seed: int, trajectory_id: str, *indices: int) -> int:
    """A 63-bit seed named by (stream, base seed, trajectory ID, indices); independent of visiting order."""
    key = "|".join(["rff-audit", stream, str(int(base_seed)), trajectory_id, *(str(int(i)) for i in indices)])
    return int.from_bytes(hashlib.sha256(key.encode("utf-8")).digest()[:8], "big") >> 1


def stream_generator(
    stream: str, base_seed: int, trajectory_id: str, *indices: int, device: torch.device | str = "cpu"
) -> torch.Generator:
    """A fresh ``torch.Generator`` on ``device`` seeded with :func:`stream_seed`."""
    return torch.Generator(device=device).manual_seed(stream_seed(stream, base_seed, trajectory_id, *indices))


def sample_ids(ids: Sequence[str], fraction: float, seed: int) -> tuple[str, ...]:
    """A fixed-shuffle sample of ``ids``: ``n − ceil((1 − fraction)·n)`` of them (at least one), in input order.

    The size matches scikit-learn's ``train_test_split(test_size=1 − fraction)`` train part, which is what
    the reference keeps; the permutation is ``np.random.default_rng(seed)``'s (the reference does not fix it).
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction!r}")
    n = len(ids)
    if n == 0:
        return ()
    k = max(1, n - math.ceil(round((1.0 - fraction) * n, 9)))
    chosen = np.sort(np.random.default_rng(seed).permutation(n)[:k])
    return tuple(ids[int(i)] for i in chosen)
