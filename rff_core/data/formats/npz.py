"""NPZ: one ``.npz`` archive of flat D4RL-like arrays.

Written by :func:`to_npz`: ``observations, actions, rewards, next_observations, terminals, timeouts``
(flat, all trajectories back to back), ``boundaries`` (int64 ``[n+1]``) and ``manifest`` (the JSON
manifest of :mod:`rff_core.data.manifest` as a uint8 array of UTF-8 bytes).  Nothing is pickled.

:func:`from_npz` also reads a *plain* NPZ with only the D4RL arrays (``next_observations`` and
``timeouts`` optional, no ``boundaries``): it is split into episodes by terminals|timeouts, following
:mod:`rff_core.data.formats.flat`.  A ``boundaries`` array without a manifest is used as given.
With ``max_decoded_bytes`` every member's zip entry and ``.npy`` header is read first
(:mod:`rff_core.data.decoded_size`), and a file whose arrays would decode to more is refused unread.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from rff_core.data._atomic import atomic_file
from rff_core.data.dataset import TrajectoryDataset
from rff_core.data.decoded_size import enforce_limit, npz_decoded_bytes
from rff_core.data.errors import DatasetError, DatasetIntegrityError
from rff_core.data.formats.flat import from_flat_arrays
from rff_core.data.hashing import FIELD_ORDER
from rff_core.data.manifest import build_manifest, dataset_from_manifest, decode_manifest, encode_manifest

__all__ = ["from_npz", "to_npz"]


def to_npz(
    dataset: TrajectoryDataset,
    path: str | os.PathLike[str],
    *,
    compressed: bool = False,
    overwrite: bool = False,
) -> Path:
    """Write ``dataset`` to exactly ``path`` (no ``.npz`` suffix is added), atomically."""
    arrays: dict[str, Any] = dict(dataset.transitions().as_dict())
    arrays["boundaries"] = np.asarray(dataset.boundaries, dtype=np.int64)
    doc = build_manifest(dataset, "npz")
    arrays["manifest"] = np.frombuffer(encode_manifest(doc), dtype=np.uint8)
    writer = np.savez_compressed if compressed else np.savez
    with atomic_file(path, overwrite=overwrite) as tmp, open(tmp, "wb") as f:
        writer(f, **arrays)
    return Path(path)


def _manifest_bytes(arr: np.ndarray, where: str) -> bytes:
    if arr.dtype == np.uint8:
        return arr.tobytes()
    if arr.dtype.kind == "U":
        return "".join(arr.reshape(-1).tolist()).encode("utf-8")
    if arr.dtype.kind == "S":
        return b"".join(arr.reshape(-1).tolist())
    raise DatasetIntegrityError(
        f"{where}: 'manifest' must be uint8 bytes or a str array, got {arr.dtype}", path=where
    )


def from_npz(
    path: str | os.PathLike[str],
    *,
    name: str | None = None,
    env_id: str | None = None,
    verify: bool = True,
    source: str = "unknown",
    max_decoded_bytes: int | None = None,
) -> TrajectoryDataset:
    """Read an NPZ written by :func:`to_npz` (verified) or a plain D4RL-style NPZ (split by flags).

    For a plain file ``name`` defaults to the file stem, ``env_id`` to ``"unknown"`` and every
    trajectory gets ``source``.  ``max_decoded_bytes``: refuse (:class:`DecodedSizeError`), before
    reading any array, a file whose members decode to more bytes than this.
    """
    where = str(path)
    if max_decoded_bytes is not None:
        if not Path(path).exists():
            raise FileNotFoundError(where)
        enforce_limit(where, npz_decoded_bytes(path), max_decoded_bytes)
    try:
        z = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as e:
        if isinstance(e, FileNotFoundError):
            raise
        raise DatasetIntegrityError(f"{where}: cannot be read as .npz: {e}", path=where) from e
    with z:
        keys = set(z.files)
        try:
            data = {k: z[k] for k in keys}
        except ValueError as e:  # an object array would need pickle
            raise DatasetIntegrityError(f"{where}: {e}", path=where) from e
    if "manifest" in data:
        doc = decode_manifest(_manifest_bytes(data["manifest"], where), where=where)
        missing = [f for f in FIELD_ORDER if f not in data]
        if missing:
            raise DatasetIntegrityError(f"{where}: arrays {missing} missing", path=where)
        return dataset_from_manifest(
            {f: data[f] for f in FIELD_ORDER},
            doc,
            where=where,
            verify=verify,
            name=name,
            env_id=env_id,
            boundaries=data.get("boundaries"),
        )
    if "observations" not in data:
        raise DatasetError(f"{where}: no 'observations' array; not a trajectory NPZ (keys: {sorted(keys)})")
    return from_flat_arrays(
        data,
        name=name or Path(path).stem,
        env_id=env_id or "unknown",
        boundaries=data.get("boundaries"),
        source=source,
        metadata={"source_file": Path(path).name},
        origin="npz",
    )
