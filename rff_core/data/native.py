"""Native on-disk format: a directory of ``.npy`` files plus ``manifest.json``.

Layout::

    <path>/
        observations.npy  actions.npy  rewards.npy  next_observations.npy  terminals.npy  timeouts.npy
        manifest.json     # format + version, name, env_id, metadata, boundaries, per-trajectory infos
                          # (ids, labels, lengths, content hashes), fingerprint, per-file SHA-256/dtype/shape

:func:`save` is atomic: it writes everything into a fresh temporary directory next to the target,
fsyncs every file and the directory, and only then renames it onto ``path`` (with ``overwrite=True`` an
existing dataset is first renamed aside and removed after the swap).  A crash at any point leaves
either no dataset or the previous one at ``path``, never a half-written one; a left-over temporary
directory is named ``.<name>.tmp-*`` and can be deleted.

:func:`load` never unpickles (``allow_pickle=False``).  With ``verify=True`` (default) it checks every
file's SHA-256, dtype and shape against the manifest, then every trajectory's content hash and the
fingerprint, and raises :class:`DatasetIntegrityError` naming the bad file or trajectories.
``mmap=True`` memory-maps the arrays read-only (``mmap_mode="r"``).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from rff_core.data._atomic import fsync_dir as _fsync_dir
from rff_core.data.dataset import TrajectoryDataset, TransitionArrays
from rff_core.data.errors import DatasetError, DatasetIntegrityError
from rff_core.data.hashing import FIELD_ORDER
from rff_core.data.manifest import build_manifest, dataset_from_manifest, decode_manifest, encode_manifest

__all__ = ["MANIFEST_NAME", "load", "save"]

MANIFEST_NAME = "manifest.json"
_CHUNK = 1 << 20


class _HashingWriter:
    """File-like wrapper that SHA-256s every byte written through it."""

    def __init__(self, f: BinaryIO):
        self._f = f
        self.sha = hashlib.sha256()

    def write(self, b: Any) -> int:
        mv = memoryview(b).cast("B")
        self.sha.update(mv)
        return self._f.write(mv)

    def flush(self) -> None:
        self._f.flush()


def _write_array(path: Path, arr: np.ndarray) -> str:
    """Write one ``.npy`` (no pickle), fsync it, return its SHA-256."""
    with open(path, "xb") as f:
        w = _HashingWriter(f)
        np.lib.format.write_array(w, np.ascontiguousarray(arr), allow_pickle=False)  # type: ignore[arg-type]
        f.flush()
        os.fsync(f.fileno())
    return w.sha.hexdigest()


def _write_bytes(path: Path, data: bytes) -> str:
    with open(path, "xb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    return hashlib.sha256(data).hexdigest()


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def save(dataset: TrajectoryDataset, path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """Write ``dataset`` atomically as a directory at ``path``; returns the path.

    ``FileExistsError`` when ``path`` exists and ``overwrite`` is false.
    """
    target = Path(path)
    parent = target.parent
    parent.mkdir(parents=True, exist_ok=True)
    if target.exists() and not overwrite:
        raise FileExistsError(f"{target} exists (pass overwrite=True to replace it)")
    # not tempfile.mkdtemp: its 0700 mode would stick to the published directory
    tmp = parent / f".{target.name}.tmp-{uuid.uuid4().hex[:16]}"
    tmp.mkdir()
    try:
        files: dict[str, Any] = {}
        for field, arr in dataset.transitions().as_dict().items():
            fname = f"{field}.npy"
            sha = _write_array(tmp / fname, arr)
            files[field] = {"file": fname, "sha256": sha, "dtype": arr.dtype.str, "shape": list(arr.shape)}
        doc = build_manifest(dataset, "native-npy-dir", files=files)
        _write_bytes(tmp / MANIFEST_NAME, encode_manifest(doc, indent=1))
        _fsync_dir(tmp)
        if target.exists():
            backup = parent / f".{target.name}.old-{uuid.uuid4().hex[:12]}"
            os.rename(target, backup)
            try:
                os.rename(tmp, target)
            except BaseException:
                os.rename(backup, target)
                raise
            _fsync_dir(parent)
            shutil.rmtree(backup, ignore_errors=True)
        else:
            os.rename(tmp, target)
        _fsync_dir(parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


def read_manifest(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The parsed ``manifest.json`` of a native dataset (no array is read)."""
    mpath = Path(path) / MANIFEST_NAME
    if not mpath.is_file():
        if not Path(path).exists():
            raise FileNotFoundError(f"no dataset at {path}")
        raise DatasetIntegrityError(f"{mpath}: manifest missing", path=str(mpath))
    return decode_manifest(mpath.read_bytes(), where=str(mpath))


def load(path: str | os.PathLike[str], *, verify: bool = True, mmap: bool = False) -> TrajectoryDataset:
    """Read a native dataset directory (see the module docstring for what ``verify`` checks)."""
    root = Path(path)
    doc = read_manifest(root)
    files = doc.get("files")
    if not isinstance(files, dict) or set(files) != set(FIELD_ORDER):
        raise DatasetIntegrityError(
            f"{root / MANIFEST_NAME}: 'files' must list {list(FIELD_ORDER)}", path=str(root / MANIFEST_NAME)
        )
    arrays: dict[str, np.ndarray] = {}
    for field in FIELD_ORDER:
        entry = files[field]
        fname = entry.get("file") if isinstance(entry, dict) else None
        if not isinstance(fname, str) or os.path.basename(fname) != fname or not fname.endswith(".npy"):
            raise DatasetIntegrityError(f"{root}: bad file entry for {field!r}: {entry!r}", path=str(root))
        fpath = root / fname
        if not fpath.is_file():
            raise DatasetIntegrityError(f"{fpath}: file missing", path=str(fpath))
        if verify:
            sha = _file_sha256(fpath)
            if sha != entry.get("sha256"):
                raise DatasetIntegrityError(
                    f"{fpath}: SHA-256 {sha} does not match the manifest ({entry.get('sha256')}); "
                    "the file was modified or corrupted",
                    path=str(fpath),
                )
        try:
            arr = np.load(fpath, mmap_mode="r" if mmap else None, allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise DatasetIntegrityError(f"{fpath}: cannot be read as .npy: {e}", path=str(fpath)) from e
        if arr.dtype.str != entry.get("dtype") or list(arr.shape) != list(entry.get("shape", [])):
            raise DatasetIntegrityError(
                f"{fpath}: dtype/shape {arr.dtype.str} {list(arr.shape)} != manifest "
                f"{entry.get('dtype')} {entry.get('shape')}",
                path=str(fpath),
            )
        arrays[field] = arr
    try:
        return dataset_from_manifest(
            TransitionArrays.from_mapping(arrays), doc, where=str(root), verify=verify
        )
    except DatasetIntegrityError:
        raise
    except DatasetError as e:  # pragma: no cover - dataset_from_manifest wraps these already
        raise DatasetIntegrityError(f"{root}: {e}", path=str(root)) from e


def is_native_dataset(path: str | os.PathLike[str]) -> bool:
    """True when ``path`` is a directory with an rff manifest."""
    mpath = Path(path) / MANIFEST_NAME
    if not mpath.is_file():
        return False
    try:
        return json.loads(mpath.read_bytes()).get("format") == "rff-trajectory-dataset"
    except (ValueError, AttributeError):
        return False
