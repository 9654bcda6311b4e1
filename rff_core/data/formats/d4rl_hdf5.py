"""D4RL-style HDF5 files.

Reading (:func:`from_d4rl_hdf5`): the flat datasets ``observations, actions, rewards, terminals,
timeouts`` (``timeouts`` may be absent: all false) and, if present, ``next_observations``.  Episodes
end where terminals or timeouts is true; a trailing partial episode is kept.  Without
``next_observations`` the successor is ``observations[t+1]`` within an episode and the last transition
of each episode is dropped as ``d4rl.qlearning_dataset`` does — the exact rule, including the kept
terminal transitions, is in :mod:`rff_core.data.formats.flat`.  An optional ``infos/trajectory_ids``
(one string per episode) keeps IDs; ``infos/boundaries`` (int64 ``[n+1]``), when present, replaces the
splitting rule.

Writing (:func:`to_d4rl_hdf5`): the same layout plus ``next_observations``, ``infos/trajectory_ids``,
``infos/boundaries`` and ``metadata/rff_manifest`` (the JSON manifest as a UTF-8 string), so that a
round trip keeps IDs, labels, metadata, and is verified by content hash.  Files written here are
readable by d4rl-style loaders (extra keys are ignored by them).

With ``max_decoded_bytes`` the datasets the reader will read are checked from their metadata first
(:func:`rff_core.data.decoded_size.check_hdf5`: shapes, chunks, filters, every gzip chunk's inflated
size), and a file that would decode to more is refused before any array is read.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from rff_core.data._atomic import atomic_file
from rff_core.data.dataset import TrajectoryDataset
from rff_core.data.decoded_size import check_hdf5
from rff_core.data.errors import DatasetError, DatasetIntegrityError
from rff_core.data.formats.flat import from_flat_arrays
from rff_core.data.hashing import FIELD_ORDER
from rff_core.data.manifest import build_manifest, dataset_from_manifest, decode_manifest, encode_manifest

__all__ = ["from_d4rl_hdf5", "to_d4rl_hdf5"]

_MANIFEST_KEY = "metadata/rff_manifest"
_IDS_KEY = "infos/trajectory_ids"
_BOUNDARIES_KEY = "infos/boundaries"


def _h5py():
    try:
        import h5py
    except ImportError as e:  # pragma: no cover - h5py is a core dependency
        raise DatasetError("h5py is needed for HDF5 files (pip install h5py)") from e
    return h5py


def to_d4rl_hdf5(
    dataset: TrajectoryDataset,
    path: str | os.PathLike[str],
    *,
    compression: str | None = None,
    overwrite: bool = False,
) -> Path:
    """Write ``dataset`` as a D4RL-style HDF5 file (atomically)."""
    h5py = _h5py()
    arrays = dataset.transitions().as_dict()
    doc = build_manifest(dataset, "d4rl-hdf5")
    with atomic_file(path, overwrite=overwrite) as tmp, h5py.File(tmp, "w") as f:
        for field in FIELD_ORDER:
            f.create_dataset(field, data=np.asarray(arrays[field]), compression=compression)
        f.create_dataset(_IDS_KEY, data=list(dataset.ids), dtype=h5py.string_dtype("utf-8"))
        f.create_dataset(_BOUNDARIES_KEY, data=np.asarray(dataset.boundaries, dtype=np.int64))
        f.create_dataset(
            _MANIFEST_KEY, data=encode_manifest(doc).decode("utf-8"), dtype=h5py.string_dtype("utf-8")
        )
    return Path(path)


def _read_str_scalar(ds: Any) -> str:
    v = ds[()]
    return v.decode("utf-8") if isinstance(v, bytes) else str(v)


def from_d4rl_hdf5(
    path: str | os.PathLike[str],
    name: str | None = None,
    env_id: str | None = None,
    *,
    verify: bool = True,
    source: str = "unknown",
    max_decoded_bytes: int | None = None,
) -> TrajectoryDataset:
    """Read a D4RL-style HDF5 file (see the module docstring).

    ``name`` defaults to the stored manifest's name or the file stem, ``env_id`` to the manifest's or
    ``"unknown"``; trajectories without a manifest get ``source``.  ``max_decoded_bytes``: refuse
    (:class:`DecodedSizeError`), before reading any array, a file whose read datasets decode to more.
    """
    h5py = _h5py()
    where = str(path)
    if not Path(path).exists():
        raise FileNotFoundError(where)
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetIntegrityError(f"{where}: cannot be opened as HDF5: {e}", path=where) from e
    with f:
        if max_decoded_bytes is not None:
            check_hdf5(f, (*FIELD_ORDER, _MANIFEST_KEY, _IDS_KEY, _BOUNDARIES_KEY), max_decoded_bytes, where=where)
        data: dict[str, Any] = {}
        for key in (*FIELD_ORDER,):
            if key in f:
                obj = f[key]
                if not isinstance(obj, h5py.Dataset):
                    raise DatasetError(f"{where}: {key!r} is not a dataset")
                data[key] = obj[()]
        manifest = _read_str_scalar(f[_MANIFEST_KEY]) if _MANIFEST_KEY in f else None
        ids = [s for s in f[_IDS_KEY].asstr()[()]] if _IDS_KEY in f else None
        stored_b = f[_BOUNDARIES_KEY][()] if _BOUNDARIES_KEY in f else None
    if manifest is not None:
        doc = decode_manifest(manifest, where=where)
        missing = [k for k in FIELD_ORDER if k not in data]
        if missing:
            raise DatasetIntegrityError(f"{where}: arrays {missing} missing", path=where)
        ds = dataset_from_manifest(
            data, doc, where=where, verify=verify, name=name, env_id=env_id, boundaries=stored_b
        )
        if ids is not None and list(ids) != list(ds.ids):
            raise DatasetIntegrityError(f"{where}: {_IDS_KEY} disagrees with the manifest", path=where)
        return ds
    if "observations" not in data:
        raise DatasetError(f"{where}: no 'observations' dataset; not a D4RL-style file")
    if stored_b is not None and "next_observations" not in data:
        stored_b = None  # boundaries only make sense with stored successors
    return from_flat_arrays(
        data,
        name=name or Path(path).stem,
        env_id=env_id or "unknown",
        ids=ids,
        boundaries=stored_b,
        source=source,
        metadata={"source_file": Path(path).name},
        origin="d4rl-hdf5",
    )
