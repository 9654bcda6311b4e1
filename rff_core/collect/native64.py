"""The optional C loop of the float64 actor's affine layers (``kernels/affine64.c``), loaded with ctypes.

:func:`rff_core.collect.policy64.affine64` spends most of a rollout's policy time in Python: two ufunc calls per
input feature (≈ 530 per lockstep step for a 256×256 actor). The C loop does the same operations in the same
order — each product and each sum one rounded IEEE 754 double operation, the input index ascending — so it
returns the same bits, only faster. It is compiled with ``-O3 -ffp-contract=off`` and no ``-ffast-math`` or
``-march``: no FMA contraction, no reassociation, and machine code that does not depend on which CPU compiled
it. ``tests/core/test_reproduction.py`` checks the two paths are bit-equal.

Built on first use with the system C compiler into the kernel cache (``RFF_KERNEL_CACHE``, default
``~/.cache/rff/kernels``), keyed by the source's and the flags' SHA-256. Without a compiler, without the source,
or with ``RFF_NATIVE_KERNELS=0``, :func:`native_affine64` returns None and the NumPy loop runs (same bits).
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from functools import cache
from pathlib import Path

import numpy as np

__all__ = ["native_affine64"]

_LOG = logging.getLogger(__name__)
_SOURCE = Path(__file__).with_name("kernels") / "affine64.c"
_FLAGS = ["-O3", "-ffp-contract=off", "-fno-fast-math", "-fPIC", "-std=c11", "-shared"]


def _cache_dir() -> Path:
    return Path(os.environ.get("RFF_KERNEL_CACHE", Path.home() / ".cache" / "rff" / "kernels"))


@cache
def _library() -> ctypes.CDLL | None:
    if os.environ.get("RFF_NATIVE_KERNELS", "1") == "0":
        return None
    compiler = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    try:
        source = _SOURCE.read_bytes()
    except OSError as exc:
        _LOG.warning("affine64 kernel source unreadable (%s): using the NumPy loop", exc)
        return None
    if compiler is None:
        _LOG.info("no C compiler found: the float64 actor uses its NumPy loop")
        return None
    key = hashlib.sha256(source + " ".join([*_FLAGS, platform.machine()]).encode()).hexdigest()[:16]
    target = _cache_dir() / f"rff_affine64_{key}.so"
    try:
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
                out = Path(tmp) / target.name
                subprocess.run([compiler, *_FLAGS, str(_SOURCE), "-o", str(out)], check=True, capture_output=True,
                               timeout=120)
                os.replace(out, target)  # atomic: a concurrent first use never loads half a library
        lib = ctypes.CDLL(str(target))
    except (OSError, subprocess.SubprocessError) as exc:
        _LOG.warning("affine64 kernel unavailable (%s): using the NumPy loop", exc)
        return None
    ptr, size = ctypes.c_void_p, ctypes.c_ssize_t
    lib.rff_affine64.argtypes = [ptr, ptr, ptr, ptr, size, size, size]
    lib.rff_affine64.restype = None
    return lib


def native_affine64(x: np.ndarray, wt: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """``b + Σ_i x[:, i] · wt[i]`` by the C loop, or None when the kernel is unavailable.

    ``x`` ``[B, n_in]``, ``wt`` ``[n_in, n_out]``, ``b`` ``[n_out]``, float64 (made C-contiguous here).
    """
    lib = _library()
    if lib is None:
        return None
    x = np.ascontiguousarray(x, dtype=np.float64)
    wt = np.ascontiguousarray(wt, dtype=np.float64)
    b = np.ascontiguousarray(b, dtype=np.float64)
    y = np.empty((x.shape[0], wt.shape[1]), dtype=np.float64)
    lib.rff_affine64(x.ctypes.data, wt.ctypes.data, b.ctypes.data, y.ctypes.data, x.shape[0], wt.shape[0],
                     wt.shape[1])
    return y
