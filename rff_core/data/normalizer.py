"""Per-dimension observation normaliser, ``(x - mean) / std``, saved beside policy checkpoints.

``fit`` uses the population standard deviation of the dataset's ``observations`` (not
``next_observations``) plus ``eps`` (TD3+BC / Diffusion-QL convention: ``std = obs.std(0) + 1e-3``),
accumulated in float64 and stored as float32.  ``normalize``/``denormalize`` accept numpy arrays
(returned as float32 numpy) and torch tensors (returned on the tensor's device, in its floating dtype).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rff_core.data.errors import DatasetError

__all__ = ["ObservationNormalizer"]

_KIND = "rff-observation-normalizer"
_VERSION = 1


def _vec(x: Any, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1 or a.shape[0] == 0:
        raise DatasetError(f"normalizer {name} must be a non-empty 1-D vector, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise DatasetError(f"normalizer {name} holds non-finite values")
    out = a.astype(np.float32)
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)
class ObservationNormalizer:
    mean: np.ndarray  # [obs_dim] float32
    std: np.ndarray  # [obs_dim] float32, > 0
    _torch_cache: dict = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        mean = _vec(self.mean, "mean")
        std = _vec(self.std, "std")
        if mean.shape != std.shape:
            raise DatasetError(f"normalizer mean {mean.shape} and std {std.shape} differ in shape")
        if not (std > 0).all():
            raise DatasetError("normalizer std must be > 0 everywhere")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "std", std)

    # ------------------------------------------------------------------------------------------
    @classmethod
    def fit(cls, data: Any, eps: float = 1e-3) -> ObservationNormalizer:
        """From a ``TrajectoryDataset``, ``TransitionArrays`` or an ``[N, obs_dim]`` array."""
        obs = getattr(data, "observations", None)
        if obs is None and hasattr(data, "transitions"):
            obs = data.transitions().observations
        if obs is None:
            obs = data
        a = np.asarray(obs)
        if a.ndim != 2 or a.shape[0] == 0:
            raise DatasetError(f"fit needs a non-empty [N, obs_dim] array, got shape {a.shape}")
        if eps < 0:
            raise DatasetError(f"eps must be >= 0, got {eps}")
        a64 = a.astype(np.float64)
        mean = a64.mean(axis=0)
        std = a64.std(axis=0) + float(eps)
        if not (std > 0).all():
            raise DatasetError("some observation dims are constant; fit with eps > 0")
        return cls(mean, std)

    @classmethod
    def identity(cls, obs_dim: int) -> ObservationNormalizer:
        if int(obs_dim) < 1:
            raise DatasetError(f"obs_dim must be >= 1, got {obs_dim}")
        return cls(np.zeros(int(obs_dim)), np.ones(int(obs_dim)))

    @property
    def obs_dim(self) -> int:
        return int(self.mean.shape[0])

    @property
    def is_identity(self) -> bool:
        return bool((self.mean == 0).all() and (self.std == 1).all())

    # ------------------------------------------------------------------------------------------
    def _check_dim(self, x: Any) -> None:
        if x.shape[-1] != self.obs_dim:
            raise DatasetError(f"normalizer expects last dim {self.obs_dim}, got shape {tuple(x.shape)}")

    def _torch_stats(self, x: Any) -> tuple[Any, Any]:
        key = (str(x.device), x.dtype)
        stats = self._torch_cache.get(key)
        if stats is None:
            import torch

            stats = (
                torch.from_numpy(self.mean.copy()).to(device=x.device, dtype=x.dtype),
                torch.from_numpy(self.std.copy()).to(device=x.device, dtype=x.dtype),
            )
            self._torch_cache[key] = stats
        return stats

    @staticmethod
    def _is_torch(x: Any) -> bool:
        return type(x).__module__.startswith("torch") and hasattr(x, "device")

    def normalize(self, x: Any) -> Any:
        if self._is_torch(x):
            self._check_dim(x)
            if not x.is_floating_point():
                x = x.float()
            mean, std = self._torch_stats(x)
            return (x - mean) / std
        a = np.asarray(x, dtype=np.float32)
        self._check_dim(a)
        return ((a - self.mean) / self.std).astype(np.float32, copy=False)

    def denormalize(self, x: Any) -> Any:
        if self._is_torch(x):
            self._check_dim(x)
            if not x.is_floating_point():
                x = x.float()
            mean, std = self._torch_stats(x)
            return x * std + mean
        a = np.asarray(x, dtype=np.float32)
        self._check_dim(a)
        return (a * self.std + self.mean).astype(np.float32, copy=False)

    __call__ = normalize

    # ------------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-able; float32 values survive the round trip exactly."""
        return {
            "kind": _KIND,
            "version": _VERSION,
            "mean": [float(v) for v in self.mean],
            "std": [float(v) for v in self.std],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ObservationNormalizer:
        if d.get("kind", _KIND) != _KIND:
            raise DatasetError(f"not an observation normalizer: kind={d.get('kind')!r}")
        if d.get("version", _VERSION) != _VERSION:
            raise DatasetError(f"unsupported normalizer version {d.get('version')!r}")
        try:
            return cls(d["mean"], d["std"])
        except KeyError as e:
            raise DatasetError(f"normalizer dict lacks {e.args[0]!r}") from e

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ObservationNormalizer):
            return NotImplemented
        return bool(np.array_equal(self.mean, other.mean) and np.array_equal(self.std, other.std))

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"ObservationNormalizer(obs_dim={self.obs_dim}, identity={self.is_identity})"
