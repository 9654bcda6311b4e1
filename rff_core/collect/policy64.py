"""The SAC behaviour actor in float64 NumPy with a fixed operation order: bit-identical on every CPU.

Datasets are regenerated from committed behaviour policies on whatever machine a session gets (an Intel
with AVX-512/AMX one day, an AMD EPYC with AVX2 the next) and must match a committed SHA-256. Torch and
BLAS cannot promise that: a matrix product's summation order depends on the kernel the library picks for
the CPU and the batch size. This module computes SB3's ``Actor`` with only operations whose result is
fixed by IEEE 754 or by one named library, in an order fixed by this code.

Equations (SB3 ``sac.policies.Actor``, ``net_arch`` = hidden sizes h_1 … h_L, ReLU)::

    z_0 = s                                        (the policy input, float32 → float64 exactly)
    z_l = max(0, b_l + Σ_{i=0}^{n_{l-1}-1} z_{l-1,i} · W_l[i])       l = 1 … L
    μ   = b_μ + Σ_i z_{L,i} · W_μ[i]
    ℓ   = clip(b_σ + Σ_i z_{L,i} · W_σ[i], −20, 2)                   (SB3's LOG_STD_MIN, LOG_STD_MAX)
    u   = μ                     (deterministic: SB3 ``predict(deterministic=True)``)
    u   = μ + exp(ℓ) · ε        (stochastic, ε ~ N(0, I) from the caller's generator)
    a   = tanh(u)               (in [−1, 1]; the runner rescales to the action bounds)

Symbols ↔ code: s ``obs``; W_l ``self._hidden[l][0]`` stored transposed, ``[n_in, n_out]``; b_l
``self._hidden[l][1]``; W_μ, W_σ side by side in ``self._head`` (columns ``:act_dim`` and ``act_dim:``); ε
``noise``; a the return value of :meth:`Float64Actor.squashed_actions`.

Why each step is the same on every CPU:

1. **Sums.** Σ runs over the input index i in ascending order, one rounded multiply and one rounded add per
   term, starting from the bias: ``y = b; for i: y = y + x[:, i] ⊗ W[i]``. Each term is a NumPy elementwise
   ufunc (``np.multiply`` / ``np.add``); IEEE 754 makes each element's result exact-then-rounded whatever
   vector width the ufunc's CPU variant uses, and two separate ufuncs cannot be fused into an FMA. No
   ``np.matmul`` / ``np.dot`` / ``@`` / ``einsum`` (OpenBLAS and NumPy's SIMD reductions choose the summation
   order per CPU). A consequence: each row is computed on its own, so an episode's actions do not depend on
   how many episodes share the batch. The same loop in C (:mod:`rff_core.collect.native64`, compiled with
   ``-ffp-contract=off``, no fast-math, no ``-march``) gives the same bits without the Python overhead; the
   NumPy loop (:func:`affine64_numpy`) is the definition and the fallback.
2. **ReLU and clip** are comparisons (``np.maximum`` / ``np.minimum``): exact.
3. **exp and tanh** are evaluated per element by Python's :mod:`math` (glibc's ``exp`` / ``tanh``), never by
   NumPy's ``np.exp`` / ``np.tanh``, which have AVX-512 variants (``numpy.lib.introspect.opt_func_info``
   lists ``X86_V4`` for them) that may round differently from the AVX2 ones. glibc picks its own variant of
   ``exp`` by ifunc on FMA + AVX2, which both CPU kinds have, so they run the same code. That is no new
   dependency: MuJoCo's physics, which produces the observations, calls the same glibc functions.
4. **Noise** comes from NumPy's ``Generator`` (PCG64 and its normal sampler are platform-independent).

Weights are stored as SB3 trained them (float32, exact) and widened to float64 on load, so a policy
exported in memory during collection and one read back from its committed file compute the same bits.
The NumPy loop costs ``Σ_l n_{l-1}`` pairs of ufunc calls per step (≈ 530 for Hopper's 256×256 actor).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rff_core.collect.native64 import native_affine64

__all__ = ["INFERENCE", "LOG_STD_MAX", "LOG_STD_MIN", "Float64Actor", "affine64", "affine64_numpy", "rescale"]

LOG_STD_MIN = -20.0
"""SB3's lower clamp of the actor's log standard deviation."""
LOG_STD_MAX = 2.0
"""SB3's upper clamp of the actor's log standard deviation."""

INFERENCE = "float64-fixed-order-v1"
"""Name of this inference scheme, recorded in exported policies and in the datasets they roll out."""


def affine64_numpy(x: np.ndarray, wt: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``b + Σ_i x[:, i] · wt[i]`` in float64, accumulated over ``i`` in ascending order (module docstring, 1).

    ``x`` is ``[B, n_in]``, ``wt`` ``[n_in, n_out]`` (the transpose of torch's ``Linear.weight``), ``b``
    ``[n_out]``; all float64. The reference definition: :func:`affine64` computes the same bits, faster when
    the C loop of :mod:`rff_core.collect.native64` is available.
    """
    n_in = wt.shape[0]
    if x.shape[1] != n_in:
        raise ValueError(f"input has {x.shape[1]} features, the layer expects {n_in}")
    columns = np.ascontiguousarray(x.T)[:, :, None]  # columns[i] = x[:, i:i+1], contiguous
    y = np.empty((x.shape[0], wt.shape[1]), dtype=np.float64)
    y[...] = b
    term = np.empty_like(y)
    for i in range(n_in):
        np.multiply(columns[i], wt[i], out=term)
        np.add(y, term, out=y)
    return y


def affine64(x: np.ndarray, wt: np.ndarray, b: np.ndarray) -> np.ndarray:
    """:func:`affine64_numpy`'s result, by the C loop when it is available (same operations, same order)."""
    if x.shape[1] != wt.shape[0]:
        raise ValueError(f"input has {x.shape[1]} features, the layer expects {wt.shape[0]}")
    y = native_affine64(x, wt, b)
    return affine64_numpy(x, wt, b) if y is None else y


def _map_math(fn: Any, values: np.ndarray) -> np.ndarray:
    """``fn`` (a :mod:`math` function) applied to every element, in float64."""
    flat = values.ravel().tolist()
    return np.fromiter(map(fn, flat), dtype=np.float64, count=len(flat)).reshape(values.shape)


@dataclass(frozen=True)
class Float64Actor:
    """A squashed-Gaussian SAC actor evaluated in float64 with a fixed operation order.

    Built from float32 tensors named as SB3's actor ``state_dict`` (see :meth:`from_tensors`); everything
    else (suite, level, bounds, provenance) is carried in ``meta``.
    """

    hidden: tuple[tuple[np.ndarray, np.ndarray], ...]
    """Per hidden layer ``(W, b)`` as stored: ``W`` ``[n_out, n_in]`` float32 (torch layout), ``b`` ``[n_out]``."""
    mu: tuple[np.ndarray, np.ndarray]
    """The mean head ``(W, b)``."""
    log_std: tuple[np.ndarray, np.ndarray]
    """The log-std head ``(W, b)``."""
    meta: Mapping[str, Any] = field(default_factory=dict)
    """Descriptive fields (suite, level, policy_step, action bounds, source); not used by the arithmetic."""

    def __post_init__(self) -> None:
        dims = [self.obs_dim]
        for k, (w, b) in enumerate(self.hidden):
            if w.ndim != 2 or b.shape != (w.shape[0],) or w.shape[1] != dims[-1]:
                raise ValueError(f"hidden layer {k}: weight {w.shape} / bias {b.shape} do not follow {dims[-1]}")
            dims.append(w.shape[0])
        for name, (w, b) in (("mu", self.mu), ("log_std", self.log_std)):
            if w.ndim != 2 or w.shape[1] != dims[-1] or b.shape != (w.shape[0],):
                raise ValueError(f"{name} head: weight {w.shape} / bias {b.shape} do not follow {dims[-1]}")
        if self.mu[0].shape != self.log_std[0].shape:
            raise ValueError(f"mu head {self.mu[0].shape} and log_std head {self.log_std[0].shape} differ")
        wide = [(np.ascontiguousarray(np.asarray(w, np.float64).T), np.asarray(b, np.float64))
                for w, b in self.hidden]
        head_w = np.concatenate([np.asarray(self.mu[0], np.float64), np.asarray(self.log_std[0], np.float64)])
        head_b = np.concatenate([np.asarray(self.mu[1], np.float64), np.asarray(self.log_std[1], np.float64)])
        object.__setattr__(self, "_hidden", wide)
        object.__setattr__(self, "_head", (np.ascontiguousarray(head_w.T), head_b))

    # ------------------------------------------------------------------ construction
    @staticmethod
    def tensor_names(n_hidden: int) -> list[str]:
        """The tensor names of an actor with ``n_hidden`` hidden layers (SB3's ``actor.state_dict()`` keys)."""
        names = []
        for k in range(n_hidden):
            names += [f"latent_pi.{2 * k}.weight", f"latent_pi.{2 * k}.bias"]
        return [*names, "mu.weight", "mu.bias", "log_std.weight", "log_std.bias"]

    @classmethod
    def from_tensors(cls, tensors: Mapping[str, np.ndarray], meta: Mapping[str, Any] | None = None) -> Float64Actor:
        """Build from SB3-named tensors: ``latent_pi.{0,2,4…}.{weight,bias}``, ``mu.*``, ``log_std.*``."""
        n_hidden = 0
        while f"latent_pi.{2 * n_hidden}.weight" in tensors:
            n_hidden += 1
        expected = set(cls.tensor_names(n_hidden))
        actor_keys = {k for k in tensors if k.startswith(("latent_pi.", "mu.", "log_std."))}
        if actor_keys != expected:
            raise ValueError(f"actor tensors {sorted(actor_keys)} are not an SB3 MLP actor's {sorted(expected)}")
        for key in expected:
            if tensors[key].dtype != np.float32:
                raise ValueError(f"tensor {key!r} is {tensors[key].dtype}, expected float32 (SB3's weights)")
        hidden = tuple((np.array(tensors[f"latent_pi.{2 * k}.weight"]), np.array(tensors[f"latent_pi.{2 * k}.bias"]))
                       for k in range(n_hidden))
        return cls(hidden, (np.array(tensors["mu.weight"]), np.array(tensors["mu.bias"])),
                   (np.array(tensors["log_std.weight"]), np.array(tensors["log_std.bias"])), dict(meta or {}))

    def tensors(self) -> dict[str, np.ndarray]:
        """The float32 tensors, named as SB3's actor ``state_dict`` (inverse of :meth:`from_tensors`)."""
        out: dict[str, np.ndarray] = {}
        for k, (w, b) in enumerate(self.hidden):
            out[f"latent_pi.{2 * k}.weight"], out[f"latent_pi.{2 * k}.bias"] = w, b
        out["mu.weight"], out["mu.bias"] = self.mu
        out["log_std.weight"], out["log_std.bias"] = self.log_std
        return out

    # ------------------------------------------------------------------ shape
    @property
    def obs_dim(self) -> int:
        """Policy input size (a multi-task policy's includes the appended task parameters)."""
        return int(self.hidden[0][0].shape[1] if self.hidden else self.mu[0].shape[1])

    @property
    def act_dim(self) -> int:
        """Action size."""
        return int(self.mu[0].shape[0])

    @property
    def net_arch(self) -> tuple[int, ...]:
        """Hidden layer sizes."""
        return tuple(int(w.shape[0]) for w, _ in self.hidden)

    # ------------------------------------------------------------------ inference
    def _check_obs(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"expected observations [B, {self.obs_dim}], got {obs.shape}")
        return obs.astype(np.float64)

    def mean_and_log_std(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(μ, ℓ)`` for a batch ``[B, obs_dim]``, float64 (ℓ clipped to [−20, 2])."""
        z = self._check_obs(obs)
        for wt, b in self._hidden:  # type: ignore[attr-defined]
            z = np.maximum(affine64(z, wt, b), 0.0)
        head = affine64(z, *self._head)  # type: ignore[attr-defined]
        a = self.act_dim
        log_std = np.minimum(np.maximum(head[:, a:], LOG_STD_MIN), LOG_STD_MAX)
        return np.ascontiguousarray(head[:, :a]), log_std

    def squashed_actions(self, obs: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """``tanh(μ)`` (``noise`` None) or ``tanh(μ + exp(ℓ)·ε)``, float64 in [−1, 1], shape ``[B, act_dim]``."""
        mean, log_std = self.mean_and_log_std(obs)
        if noise is None:
            pre = mean
        else:
            noise = np.asarray(noise, dtype=np.float64)
            if noise.shape != mean.shape:
                raise ValueError(f"noise has shape {noise.shape}, the actions {mean.shape}")
            pre = mean + _map_math(math.exp, log_std) * noise
        return _map_math(math.tanh, pre)

    def describe(self) -> dict[str, Any]:
        """Shape facts for the export's JSON (``architecture`` and ``activation``)."""
        return {"obs_dim": self.obs_dim, "act_dim": self.act_dim, "net_arch": list(self.net_arch)}


def rescale(squashed: np.ndarray, low: Sequence[float] | np.ndarray, high: Sequence[float] | np.ndarray) -> np.ndarray:
    """SB3's ``unscale_action`` in float64: ``low + 0.5 · (a + 1) · (high − low)``, then float32."""
    lo, hi = np.asarray(low, np.float64), np.asarray(high, np.float64)
    return (lo + 0.5 * (squashed + 1.0) * (hi - lo)).astype(np.float32)
