"""Trajectory datasets with stable per-trajectory IDs (the unit a deletion request names).

Main entry points:

* :class:`Episode`, :class:`TrajectoryInfo` — one trajectory, and its array-free description;
* :class:`TrajectoryDataset` — contiguous storage + boundaries, views (``subset``, ``without``,
  ``forget_retain``, ``split_holdout``), selectors, content hashes and fingerprint, native
  ``save``/``load``;
* formats: :func:`to_npz`/:func:`from_npz`, :func:`to_d4rl_hdf5`/:func:`from_d4rl_hdf5`,
  :func:`to_minari`/:func:`from_minari`;
* :class:`TransitionSampler`/:class:`TransitionBatch` (torch; imported on first use) and
  :class:`ObservationNormalizer`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from rff_core.data.dataset import (
    ForgetRetainSplit,
    HoldoutSplit,
    TrajectoryDataset,
    TransitionArrays,
    concat,
    generated_id,
)
from rff_core.data.episode import Episode, TrajectoryInfo
from rff_core.data.errors import (
    DatasetError,
    DatasetIntegrityError,
    DecodedSizeError,
    DuplicateTrajectoryError,
    UnknownTrajectoryError,
)
from rff_core.data.formats import (
    from_d4rl_hdf5,
    from_flat_arrays,
    from_minari,
    from_npz,
    to_d4rl_hdf5,
    to_minari,
    to_npz,
)
from rff_core.data.hashing import FIELD_ORDER, trajectory_content_hash
from rff_core.data.native import load, save
from rff_core.data.normalizer import ObservationNormalizer

if TYPE_CHECKING:  # pragma: no cover
    from rff_core.data.sampler import TransitionBatch, TransitionSampler

__all__ = [
    "FIELD_ORDER",
    "DatasetError",
    "DatasetIntegrityError",
    "DecodedSizeError",
    "DuplicateTrajectoryError",
    "Episode",
    "ForgetRetainSplit",
    "HoldoutSplit",
    "ObservationNormalizer",
    "TrajectoryDataset",
    "TrajectoryInfo",
    "TransitionArrays",
    "TransitionBatch",
    "TransitionSampler",
    "UnknownTrajectoryError",
    "concat",
    "from_d4rl_hdf5",
    "from_flat_arrays",
    "from_minari",
    "from_npz",
    "generated_id",
    "load",
    "save",
    "to_d4rl_hdf5",
    "to_minari",
    "to_npz",
    "trajectory_content_hash",
]

_LAZY = {"TransitionBatch", "TransitionSampler"}  # torch is imported only when these are used


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from rff_core.data import sampler

        return getattr(sampler, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
