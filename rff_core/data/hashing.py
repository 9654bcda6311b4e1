"""Canonical content hash of one trajectory.

The hash is SHA-256 over a byte string that depends only on that trajectory's six arrays, so it does
not change when the trajectory moves inside a dataset, when other trajectories are added or removed,
or when the dataset is saved and loaded in any of the supported formats.  Labels (ID, task, source,
tags, extra) are deliberately *not* hashed: the hash names the data, the ID names the request.

Encoding (version 1)::

    b"rff-trajectory-content-v1\\n"
    for field in FIELD_ORDER:                       # fixed order
        header = f"{field}|{dtype}|{d0},{d1},...\\n"  # dtype as numpy's little-endian str, e.g. '<f4', '|b1'
        header (utf-8) + uint64-le(len(payload)) + payload
    where payload = the array as C-contiguous little-endian bytes.
"""

from __future__ import annotations

import hashlib

import numpy as np

__all__ = ["FIELD_ORDER", "HASH_VERSION", "trajectory_content_hash"]

FIELD_ORDER: tuple[str, ...] = (
    "observations",
    "actions",
    "rewards",
    "next_observations",
    "terminals",
    "timeouts",
)
HASH_VERSION = 1
_PREFIX = b"rff-trajectory-content-v1\n"


def _canonical(a: np.ndarray) -> np.ndarray:
    """C-contiguous, little-endian (a no-op, no copy, for the usual native arrays on x86/ARM)."""
    a = np.asarray(a)
    return np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))


def trajectory_content_hash(
    observations: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    next_observations: np.ndarray,
    terminals: np.ndarray,
    timeouts: np.ndarray,
) -> str:
    """SHA-256 hex digest of one trajectory's arrays (see the module docstring for the encoding)."""
    h = hashlib.sha256(_PREFIX)
    for name, arr in zip(
        FIELD_ORDER, (observations, actions, rewards, next_observations, terminals, timeouts), strict=True
    ):
        a = _canonical(arr)
        dtype_str = a.dtype.str  # '<f4', '|b1': byte order explicit
        shape = ",".join(str(int(d)) for d in a.shape)
        payload = memoryview(a).cast("B") if a.size else b""
        h.update(f"{name}|{dtype_str}|{shape}\n".encode())
        h.update(len(payload).to_bytes(8, "little"))
        h.update(payload)
    return h.hexdigest()
