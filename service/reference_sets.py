"""The membership audit's reference set as a model version's artifact: a directory tree ↔ a flat bundle.

``rff_core.audit.membership.ReferenceSet.save`` writes a manifest and one checkpoint directory per reference
agent. The artifact store keeps flat bundles (``{file name: sha256}``), so a file ``reference_03/weights.safetensors``
is stored under the name ``reference_03__weights.safetensors`` and put back where it was on materialisation.
The set belongs to the version it audits (``ModelVersion.reference_bundle``): built by the train job, reused by
every request on the version, purged with the data it was trained on.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

from service.storage import ArtifactError, ArtifactStore

__all__ = ["materialize_reference_set", "put_reference_set"]

_SEP = "__"


def put_reference_set(store: ArtifactStore, directory: Path) -> dict[str, str]:
    """Store every file of a reference-set directory (one level of subdirectories) as one flat bundle."""
    flat = Path(tempfile.mkdtemp(prefix="refset-", dir=store.root / "tmp"))
    try:
        for path in sorted(directory.rglob("*")):
            if path.is_dir():
                continue
            parts = path.relative_to(directory).parts
            if len(parts) > 2 or any(_SEP in p for p in parts):
                raise ArtifactError(f"reference set {directory}: unexpected file {path.relative_to(directory)}")
            try:
                os.link(path, flat / _SEP.join(parts))
            except OSError:  # another file system
                shutil.copyfile(path, flat / _SEP.join(parts))
        return store.put_bundle(flat)
    finally:
        shutil.rmtree(flat, ignore_errors=True)


@contextmanager
def materialize_reference_set(store: ArtifactStore, bundle: Mapping[str, str], parent: Path) -> Iterator[Path]:
    """The reference set's directory rebuilt under ``parent`` (every blob verified), removed afterwards."""
    flat = store.materialize(bundle, Path(tempfile.mkdtemp(prefix="refset-", dir=parent)) / "flat")
    target = flat.parent / "references"
    try:
        for name in bundle:
            dest = target.joinpath(*name.split(_SEP, 1))
            dest.parent.mkdir(parents=True, exist_ok=True)
            (flat / name).rename(dest)
        yield target
    finally:
        shutil.rmtree(flat.parent, ignore_errors=True)
