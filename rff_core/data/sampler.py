"""Transition batches on a torch device.

:class:`TransitionSampler` moves a dataset's transitions to the device once (observations already
normalised when a normaliser is given) and then draws batches there:

* :meth:`~TransitionSampler.sample` — uniform with replacement, ``torch.randint(..., generator=g,
  device=device)``;
* :meth:`~TransitionSampler.iter_batches` / :meth:`~TransitionSampler.iterate_epoch` — one full pass in
  ``torch.randperm(..., generator=g)`` order (or in storage order with ``shuffle=False``), e.g. for
  Fisher estimation.

Everything is a function of the generator's state: the same state gives the same batches.  The
generator must live on the sampler's device.

``not_dones = 1 - terminals``: time-limit truncations (``timeouts``) are **not** terminals and keep
``not_done = 1`` (the Diffusion-QL / d4rl ``qlearning_dataset`` convention).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from rff_core.data.dataset import TrajectoryDataset, TransitionArrays
from rff_core.data.errors import DatasetError
from rff_core.data.normalizer import ObservationNormalizer

__all__ = ["TransitionBatch", "TransitionSampler"]


@dataclass(frozen=True, eq=False)
class TransitionBatch:
    observations: torch.Tensor  # [B, obs_dim]
    actions: torch.Tensor  # [B, act_dim]
    rewards: torch.Tensor  # [B, 1]
    next_observations: torch.Tensor  # [B, obs_dim]
    not_dones: torch.Tensor  # [B, 1], 1 - terminal

    def __len__(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def device(self) -> torch.device:
        return self.observations.device

    def to(self, device: torch.device | str) -> TransitionBatch:
        return TransitionBatch(
            *(
                t.to(device)
                for t in (
                    self.observations,
                    self.actions,
                    self.rewards,
                    self.next_observations,
                    self.not_dones,
                )
            )
        )


def _resolve_device(device: torch.device | str) -> torch.device:
    d = torch.device(device)
    if d.type == "cuda" and d.index is None:
        d = torch.device("cuda", torch.cuda.current_device())
    return d


def _as_arrays(data: Any) -> TransitionArrays:
    if isinstance(data, TrajectoryDataset):
        return data.transitions()
    if isinstance(data, TransitionArrays):
        return data
    if isinstance(data, Mapping):
        return TransitionArrays.from_mapping(data)
    raise DatasetError(
        f"TransitionSampler needs a TrajectoryDataset, TransitionArrays or mapping, got {type(data).__name__}"
    )


class TransitionSampler:
    """Uniform transition sampler over a dataset held on ``device`` (see the module docstring)."""

    def __init__(
        self,
        dataset_or_arrays: TrajectoryDataset | TransitionArrays | Mapping[str, Any],
        batch_size: int,
        generator: torch.Generator,
        device: torch.device | str = "cpu",
        normalizer: ObservationNormalizer | None = None,
    ):
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise DatasetError(f"batch_size must be an int >= 1, got {batch_size!r}")
        if not isinstance(generator, torch.Generator):
            raise DatasetError(f"generator must be a torch.Generator, got {type(generator).__name__}")
        self._device = _resolve_device(device)
        if _resolve_device(generator.device) != self._device:
            raise DatasetError(
                f"the generator lives on {generator.device}, the sampler on {self._device}; create it with "
                f"torch.Generator(device={str(self._device)!r})"
            )
        arrays = _as_arrays(dataset_or_arrays)
        n = len(arrays)
        if n == 0:
            raise DatasetError("cannot sample from an empty dataset")
        obs = np.asarray(arrays.observations, dtype=np.float32)
        nxt = np.asarray(arrays.next_observations, dtype=np.float32)
        if normalizer is not None:
            if normalizer.obs_dim != obs.shape[1]:
                raise DatasetError(
                    f"normalizer obs_dim {normalizer.obs_dim} != dataset obs_dim {obs.shape[1]}"
                )
            obs = normalizer.normalize(obs)
            nxt = normalizer.normalize(nxt)

        def put(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.array(a, dtype=np.float32, copy=True)).to(self._device)

        self._obs = put(obs)
        self._act = put(np.asarray(arrays.actions))
        self._rew = put(np.asarray(arrays.rewards).reshape(n, 1))
        self._nxt = put(nxt)
        self._not_done = put(1.0 - np.asarray(arrays.terminals, dtype=np.float32).reshape(n, 1))
        self._n = n
        self._batch_size = batch_size
        self._generator = generator
        self._normalizer = normalizer

    # ------------------------------------------------------------------------------------------
    @property
    def num_transitions(self) -> int:
        return self._n

    def __len__(self) -> int:
        return self._n

    @property
    def batch_size(self) -> int:
        return self._batch_size

    @property
    def device(self) -> torch.device:
        return self._device

    @property
    def generator(self) -> torch.Generator:
        return self._generator

    @property
    def normalizer(self) -> ObservationNormalizer | None:
        return self._normalizer

    def batches_per_epoch(self, *, drop_last: bool = False, batch_size: int | None = None) -> int:
        bs = batch_size or self._batch_size
        return self._n // bs if drop_last else -(-self._n // bs)

    # ------------------------------------------------------------------------------------------
    def gather(self, indices: torch.Tensor) -> TransitionBatch:
        """The batch of the given transition rows (an int64 tensor on the sampler's device)."""
        return TransitionBatch(
            self._obs[indices],
            self._act[indices],
            self._rew[indices],
            self._nxt[indices],
            self._not_done[indices],
        )

    def sample_indices(self, batch_size: int | None = None) -> torch.Tensor:
        bs = batch_size or self._batch_size
        return torch.randint(0, self._n, (bs,), generator=self._generator, device=self._device)

    def sample(self, batch_size: int | None = None) -> TransitionBatch:
        """Uniform with replacement."""
        return self.gather(self.sample_indices(batch_size))

    def iter_batches(
        self, shuffle: bool = True, *, drop_last: bool = False, batch_size: int | None = None
    ) -> Iterator[TransitionBatch]:
        """One pass over every transition exactly once (the last batch may be short unless ``drop_last``)."""
        bs = batch_size or self._batch_size
        if shuffle:
            order = torch.randperm(self._n, generator=self._generator, device=self._device)
        else:
            order = torch.arange(self._n, device=self._device)
        for start in range(0, self._n, bs):
            idx = order[start : start + bs]
            if drop_last and idx.shape[0] < bs:
                break
            yield self.gather(idx)

    def iterate_epoch(
        self, shuffle: bool = True, *, drop_last: bool = False, batch_size: int | None = None
    ) -> Iterator[TransitionBatch]:
        """Alias of :meth:`iter_batches`."""
        return self.iter_batches(shuffle, drop_last=drop_last, batch_size=batch_size)
