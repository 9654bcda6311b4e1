"""A fused Mish activation, the same function as ``torch.nn.functional.mish`` but cheaper on CPU.

    mish(x) = x · tanh(softplus(x))

With e = exp(x) and n = e·(e + 2) one has tanh(softplus(x)) = n / (n + 2), so the forward pass needs a
single ``exp``; the derivative

    d mish / dx = tanh(softplus(x)) + x · (1 − tanh²(softplus(x))) · sigmoid(x)

is computed in the same pass and saved, so the backward pass is one multiply. On contiguous float32 CPU
tensors both passes use the single-loop C kernels of :mod:`rff_core.nn.native` when a C compiler is
available; elsewhere (GPU, other dtypes, no compiler) the same formulas run as torch ops. Measured on this
machine (one thread, 256×256 activations), forward+backward takes ~0.08 ms (C) / ~0.29 ms (torch ops)
against ~0.63–0.88 ms for ``F.mish``. Values agree with ``F.mish`` to float32 rounding (tested), so the
swap does not change the mathematics of Diffusion-QL. exp is clamped at x = 20, where
tanh(softplus(x)) == 1 in float32.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from rff_core.nn import native

_EXP_CLAMP = 20.0


def _mish_value(x: torch.Tensor) -> torch.Tensor:
    fast = native.mish_forward(x)
    if fast is not None:
        return fast
    n = torch.clamp(x, max=_EXP_CLAMP).exp_()
    n.mul_(n + 2.0)
    return n.div_(n + 2.0).mul_(x)


class _FusedMish(torch.autograd.Function):
    @staticmethod
    def forward(ctx: torch.autograd.function.FunctionCtx, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        fast = native.mish_forward_derivative(x)
        if fast is not None:
            y, derivative = fast
            ctx.save_for_backward(derivative)
            return y
        e = torch.clamp(x, max=_EXP_CLAMP).exp_()
        sigmoid = e / (e + 1.0)
        tsp = e.mul_(e + 2.0)
        tsp.div_(tsp + 2.0)  # tanh(softplus(x)), in place of e
        y = x * tsp
        derivative = (1.0 - tsp * tsp).mul_(sigmoid).mul_(x).add_(tsp)
        ctx.save_for_backward(derivative)
        return y

    @staticmethod
    def backward(ctx: torch.autograd.function.FunctionCtx, grad_output: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        (derivative,) = ctx.saved_tensors  # type: ignore[attr-defined]
        return grad_output * derivative


def mish(x: torch.Tensor) -> torch.Tensor:
    """Mish; takes the cheap value-only path when no gradient is needed.

    Inside ``torch.func`` transforms (vmap / grad, e.g. the per-sample gradients of :mod:`rff_core.fisher`)
    the fused kernel cannot run — it reads raw data pointers and its autograd.Function has no functorch
    rules — so wrapped tensors take ``F.mish`` (the same function to float32 rounding); so does code being
    traced by ``torch.compile``.
    """
    if torch.compiler.is_compiling() or torch._C._functorch.is_functorch_wrapped_tensor(x):
        return F.mish(x)  # (under torch.compile: traceable, and inductor fuses it itself)
    if torch.is_grad_enabled() and x.requires_grad:
        return _FusedMish.apply(x)
    return _mish_value(x)


def mish_into(x: torch.Tensor, out: torch.Tensor, derivative: torch.Tensor | None = None) -> None:
    """Write mish(x) into ``out`` and, if given, mish'(x) into ``derivative`` (no autograd; for hand-written
    backward passes over preallocated buffers, :mod:`rff_core.agents.fused_step`). The buffers must not overlap
    ``x``. Same formulas as :class:`_FusedMish` on either path."""
    if derivative is None:
        if not native.mish_forward_into(x, out):
            out.copy_(_mish_value(x))
        return
    if native.mish_forward_derivative_into(x, out, derivative):
        return
    with torch.no_grad():
        e = torch.clamp(x, max=_EXP_CLAMP).exp_()
        sigmoid = e / (e + 1.0)
        tsp = e.mul_(e + 2.0)
        tsp.div_(tsp + 2.0)
        torch.mul(x, tsp, out=out)
        derivative.copy_((1.0 - tsp * tsp).mul_(sigmoid).mul_(x).add_(tsp))


def mish_bias_into(x: torch.Tensor, bias: torch.Tensor, out: torch.Tensor,
                   derivative: torch.Tensor | None = None) -> None:
    """:func:`mish_into` of ``x + bias`` in one pass (``bias`` ``[C]`` or ``[G, 1, C]``, broadcast over rows): the
    activation of a layer whose GEMM ran without its bias."""
    if not native.mish_bias_into(x, bias, out, derivative):
        mish_into(x + bias, out, derivative)


class Mish(nn.Module):
    """Module wrapper of :func:`mish`."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return mish(x)
