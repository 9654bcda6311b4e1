"""Optional native CPU kernels, compiled on first use with the system C compiler and loaded with ctypes.

Only elementwise kernels live here (currently Mish): eager PyTorch spends one memory pass and one dispatch
per elementwise op, and Mish with its derivative is ~14 of them, while a C loop does it in one pass. The
shared object is built from ``kernels/*.c`` into a cache directory (``RFF_KERNEL_CACHE``, default
``~/.cache/rff/kernels``) keyed by the source's SHA-256 and the machine, so the ~0.3 s compile happens
once per machine. Everything degrades gracefully: without a compiler, without the kernel source (package
data; an install that lost it), with ``RFF_NATIVE_KERNELS=0``, or for tensors that are not contiguous float32
on the CPU, callers use their pure-torch path (same maths).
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

import torch

__all__ = [
    "mish_bias_into",
    "mish_forward",
    "mish_forward_derivative",
    "mish_forward_derivative_into",
    "mish_forward_into",
    "native_kernels_available",
]

_LOG = logging.getLogger(__name__)
_SOURCE = Path(__file__).with_name("kernels") / "mish.c"
_FLAGS = ["-O3", "-ffast-math", "-march=native", "-fopenmp", "-fPIC", "-std=c11"]
"""Compile flags. ``-ffast-math`` is for code generation only: passed when *linking*, GCC adds crtfastmath.o, whose
constructor sets the CPU's flush-to-zero / denormals-are-zero modes for the whole process on load (every float
below 2⁻¹²⁶ becomes 0 in numpy, torch and Python from then on). So the object is compiled with it and linked
without it."""
_LINK_FLAGS = ["-shared", "-fopenmp"]


def _cache_dir() -> Path:
    return Path(os.environ.get("RFF_KERNEL_CACHE", Path.home() / ".cache" / "rff" / "kernels"))


def _compile(compiler: str, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        out, obj = Path(tmp) / target.name, Path(tmp) / "kernels.o"
        subprocess.run([compiler, *_FLAGS, "-c", str(_SOURCE), "-o", str(obj)], check=True, capture_output=True,
                       timeout=120)
        subprocess.run([compiler, *_LINK_FLAGS, str(obj), "-o", str(out), "-lm"], check=True, capture_output=True,
                       timeout=120)
        os.replace(out, target)  # atomic: concurrent first uses never load a half-written library


@cache
def _library() -> ctypes.CDLL | None:
    if os.environ.get("RFF_NATIVE_KERNELS", "1") == "0":
        return None
    compiler = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if compiler is None:
        _LOG.info("no C compiler found: using the pure-torch Mish")
        return None
    try:
        source = _SOURCE.read_bytes()
    except OSError as exc:  # an install that left the kernel source out: slower, same maths
        _LOG.warning("native kernel source unreadable (%s): using the pure-torch Mish", exc)
        return None
    key = hashlib.sha256(source + " ".join([*_FLAGS, *_LINK_FLAGS, platform.machine(), platform.node()]).encode())
    target = _cache_dir() / f"rff_kernels_{key.hexdigest()[:16]}.so"
    try:
        if not target.exists():
            _compile(compiler, target)
        lib = ctypes.CDLL(str(target))
    except (OSError, subprocess.SubprocessError) as exc:
        _LOG.warning("native kernels unavailable (%s): using the pure-torch Mish", exc)
        return None
    ptr, size, threads = ctypes.c_void_p, ctypes.c_ssize_t, ctypes.c_int
    lib.rff_mish_forward.argtypes = [ptr, ptr, size, threads]
    lib.rff_mish_forward_derivative.argtypes = [ptr, ptr, ptr, size, threads]
    lib.rff_mish_bias_forward.argtypes = [ptr, ptr, ptr, size, size, size, threads]
    lib.rff_mish_bias_forward_derivative.argtypes = [ptr, ptr, ptr, ptr, size, size, size, threads]
    return lib


def native_kernels_available() -> bool:
    return _library() is not None


def _eligible(x: torch.Tensor) -> bool:
    return x.device.type == "cpu" and x.dtype == torch.float32 and x.is_contiguous()


def mish_forward(x: torch.Tensor) -> torch.Tensor | None:
    """mish(x) in one pass, or ``None`` when the native path does not apply."""
    lib = _library()
    if lib is None or not _eligible(x):
        return None
    y = torch.empty_like(x)
    lib.rff_mish_forward(x.data_ptr(), y.data_ptr(), x.numel(), torch.get_num_threads())
    return y


def mish_forward_derivative(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
    """(mish(x), mish'(x)) in one pass, or ``None`` when the native path does not apply."""
    lib = _library()
    if lib is None or not _eligible(x):
        return None
    y, d = torch.empty_like(x), torch.empty_like(x)
    lib.rff_mish_forward_derivative(x.data_ptr(), y.data_ptr(), d.data_ptr(), x.numel(), torch.get_num_threads())
    return y, d


def mish_forward_into(x: torch.Tensor, y: torch.Tensor) -> bool:
    """Write mish(x) into the preallocated ``y`` (same shape, not overlapping ``x``); ``False`` if not applicable."""
    lib = _library()
    if lib is None or not (_eligible(x) and _eligible(y)) or y.shape != x.shape:
        return False
    lib.rff_mish_forward(x.data_ptr(), y.data_ptr(), x.numel(), torch.get_num_threads())
    return True


def mish_forward_derivative_into(x: torch.Tensor, y: torch.Tensor, d: torch.Tensor) -> bool:
    """Write mish(x) into ``y`` and mish'(x) into ``d`` (preallocated, not overlapping ``x``); ``False`` if not
    applicable."""
    lib = _library()
    if lib is None or not (_eligible(x) and _eligible(y) and _eligible(d)) or not x.shape == y.shape == d.shape:
        return False
    lib.rff_mish_forward_derivative(x.data_ptr(), y.data_ptr(), d.data_ptr(), x.numel(), torch.get_num_threads())
    return True


def mish_bias_into(x: torch.Tensor, bias: torch.Tensor, y: torch.Tensor, d: torch.Tensor | None = None) -> bool:
    """Write mish(x + bias) into ``y`` (and mish′ into ``d``); ``x`` is ``[..., C]`` and ``bias`` holds one row of
    C per leading group (``[C]``, or ``[G, 1, C]`` for ``x`` of shape ``[G, R, C]``). ``False`` if not applicable."""
    lib = _library()
    buffers = (x, bias, y) if d is None else (x, bias, y, d)
    if lib is None or not all(_eligible(t) for t in buffers) or y.shape != x.shape or (d is not None
                                                                                        and d.shape != x.shape):
        return False
    cols = x.shape[-1]
    groups = bias.numel() // cols
    if bias.shape[-1] != cols or x.numel() % (groups * cols) != 0 or (groups > 1 and x.shape[0] != groups):
        return False
    rows = x.numel() // (groups * cols)
    n_threads = torch.get_num_threads()
    if d is None:
        lib.rff_mish_bias_forward(x.data_ptr(), bias.data_ptr(), y.data_ptr(), groups, rows, cols, n_threads)
    else:
        lib.rff_mish_bias_forward_derivative(x.data_ptr(), bias.data_ptr(), y.data_ptr(), d.data_ptr(), groups,
                                             rows, cols, n_threads)
    return True
