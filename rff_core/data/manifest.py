"""The JSON manifest shared by every on-disk format (native, NPZ, HDF5, Minari).

A manifest holds everything that is not an array: dataset name, env_id, metadata, boundaries and, per
trajectory, the ID, labels, length and content hash; plus the dataset fingerprint.  Readers rebuild
the :class:`~rff_core.data.dataset.TrajectoryDataset` from the arrays and the manifest and, with
``verify=True``, recompute every content hash and the fingerprint.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

import numpy as np

from rff_core.data.dataset import TrajectoryDataset, TransitionArrays
from rff_core.data.episode import TrajectoryInfo
from rff_core.data.errors import DatasetError, DatasetIntegrityError
from rff_core.data.hashing import HASH_VERSION

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "build_manifest",
    "dataset_from_manifest",
    "decode_manifest",
    "encode_manifest",
]

FORMAT_NAME = "rff-trajectory-dataset"
FORMAT_VERSION = 1


def build_manifest(dataset: TrajectoryDataset, container: str, **extra: Any) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "container": container,
        "name": dataset.name,
        "env_id": dataset.env_id,
        "metadata": dataset.metadata,
        "num_trajectories": dataset.num_trajectories,
        "num_transitions": dataset.num_transitions,
        "obs_dim": dataset.obs_dim,
        "act_dim": dataset.act_dim,
        "content_hash": {"algorithm": "sha256", "version": HASH_VERSION},
        "fingerprint": dataset.fingerprint(),
        "boundaries": [int(b) for b in dataset.boundaries],
        "trajectories": [info.to_json() for info in dataset.infos],
    }
    doc.update(extra)
    return doc


def encode_manifest(doc: Mapping[str, Any], *, indent: int | None = None) -> bytes:
    return json.dumps(doc, indent=indent, allow_nan=False, ensure_ascii=False).encode("utf-8")


def decode_manifest(raw: bytes | str, *, where: str) -> dict[str, Any]:
    """Parse and check the header of a manifest; :class:`DatasetIntegrityError` when malformed."""
    try:
        doc = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetIntegrityError(f"{where}: manifest is not valid JSON: {e}", path=where) from e
    if not isinstance(doc, dict) or doc.get("format") != FORMAT_NAME:
        raise DatasetIntegrityError(
            f"{where}: not an {FORMAT_NAME} manifest "
            f"(format={doc.get('format') if isinstance(doc, dict) else None!r})",
            path=where,
        )
    version = doc.get("format_version")
    if version != FORMAT_VERSION:
        raise DatasetError(
            f"{where}: manifest format_version {version!r} is not supported (want {FORMAT_VERSION})"
        )
    hv = (doc.get("content_hash") or {}).get("version")
    if hv != HASH_VERSION:
        raise DatasetError(f"{where}: content hash version {hv!r} is not supported (want {HASH_VERSION})")
    for key in ("name", "env_id", "boundaries", "trajectories"):
        if key not in doc:
            raise DatasetIntegrityError(f"{where}: manifest lacks {key!r}", path=where)
    return doc


def dataset_from_manifest(
    arrays: TransitionArrays | Mapping[str, Any],
    doc: Mapping[str, Any],
    *,
    where: str,
    verify: bool = True,
    name: str | None = None,
    env_id: str | None = None,
    boundaries: Any = None,
) -> TrajectoryDataset:
    """Rebuild a dataset; with ``verify`` recompute every content hash and the fingerprint.

    ``boundaries``, when the container stores them separately (NPZ), must equal the manifest's.
    """
    b = np.asarray(doc["boundaries"], dtype=np.int64)
    if boundaries is not None and not np.array_equal(np.asarray(boundaries), b):
        raise DatasetIntegrityError(f"{where}: stored boundaries disagree with the manifest", path=where)
    try:
        infos = [TrajectoryInfo.from_json(t) for t in doc["trajectories"]]
    except DatasetError as e:
        raise DatasetIntegrityError(f"{where}: bad trajectory entry in manifest: {e}", path=where) from e
    try:
        ds = TrajectoryDataset(
            doc["name"],
            doc["env_id"],
            arrays,
            b,
            infos,
            doc.get("metadata") or {},
            check_values=verify,
        )
    except DatasetIntegrityError:
        raise
    except DatasetError as e:
        raise DatasetIntegrityError(
            f"{where}: stored data disagrees with its manifest: {e}", path=where
        ) from e
    if verify:
        try:
            ds.verify()
        except DatasetIntegrityError as e:
            raise DatasetIntegrityError(f"{where}: {e}", path=where, trajectory_ids=e.trajectory_ids) from e
        want = doc.get("fingerprint")
        if want is not None and want != ds.fingerprint():
            raise DatasetIntegrityError(
                f"{where}: dataset fingerprint {ds.fingerprint()} != manifest fingerprint {want}", path=where
            )
    if name is not None and name != ds.name:
        ds = ds.with_name(name)
    if env_id is not None and env_id != ds.env_id:
        raise DatasetError(f"{where}: stored env_id is {ds.env_id!r}, caller expected {env_id!r}")
    return ds
