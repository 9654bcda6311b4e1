"""Content-addressed artifact store: every blob is a file named by its SHA-256 under the artifact root.

Layout: ``<root>/sha256/<first two hex>/<64 hex>``. Writes go to a temporary file in the same directory, are
fsynced and renamed into place, so a crash leaves no half-written blob; a blob that already exists is not
rewritten (deduplication). A *bundle* is a directory of files (a checkpoint, a native dataset) stored as
``{file name: sha256}``; :meth:`ArtifactStore.materialize` rebuilds the directory (hard links where possible).

Only safetensors, ``.npy`` (loaded with ``allow_pickle=False``) and JSON ever go in: the store never holds
pickles. Paths are derived from digests only — no caller-supplied name reaches the filesystem.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import BinaryIO

__all__ = ["ArtifactError", "ArtifactStore"]

_DIGEST = re.compile(r"^[0-9a-f]{64}$")
_BUNDLE_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,100}$")
_CHUNK = 1 << 20


class ArtifactError(RuntimeError):
    """A missing, corrupt or malformed artifact."""


class ArtifactStore:
    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root).resolve()
        (self.root / "sha256").mkdir(parents=True, exist_ok=True)
        (self.root / "tmp").mkdir(parents=True, exist_ok=True)

    def path_of(self, digest: str) -> Path:
        if not _DIGEST.match(digest):
            raise ArtifactError(f"not a SHA-256 digest: {digest!r}")
        return self.root / "sha256" / digest[:2] / digest

    def exists(self, digest: str) -> bool:
        return self.path_of(digest).is_file()

    def put_stream(self, stream: BinaryIO, *, max_bytes: int | None = None) -> tuple[str, int]:
        """Store a stream; returns (sha256, size). Raises :class:`ArtifactError` past ``max_bytes``."""
        h, size = hashlib.sha256(), 0
        fd, tmp = tempfile.mkstemp(dir=self.root / "tmp")
        try:
            with os.fdopen(fd, "wb") as out:
                while chunk := stream.read(_CHUNK):
                    size += len(chunk)
                    if max_bytes is not None and size > max_bytes:
                        raise ArtifactError(f"upload exceeds the limit of {max_bytes} bytes")
                    h.update(chunk)
                    out.write(chunk)
                out.flush()
                os.fsync(out.fileno())
            digest = h.hexdigest()
            target = self.path_of(digest)
            if target.exists():
                os.unlink(tmp)
            else:
                target.parent.mkdir(parents=True, exist_ok=True)
                os.replace(tmp, target)
            return digest, size
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    def put_file(self, path: str | os.PathLike[str]) -> str:
        with open(path, "rb") as f:
            return self.put_stream(f)[0]

    def put_bytes(self, data: bytes) -> str:
        import io

        return self.put_stream(io.BytesIO(data))[0]

    def read_bytes(self, digest: str) -> bytes:
        path = self.path_of(digest)
        if not path.is_file():
            raise ArtifactError(f"artifact {digest} is not in the store")
        return path.read_bytes()

    def verify(self, digest: str) -> None:
        """Raise unless the blob exists and still hashes to its name."""
        path = self.path_of(digest)
        if not path.is_file():
            raise ArtifactError(f"artifact {digest} is not in the store")
        h = hashlib.sha256()
        with open(path, "rb") as f:
            while chunk := f.read(_CHUNK):
                h.update(chunk)
        if h.hexdigest() != digest:
            raise ArtifactError(f"artifact {digest} is corrupt (its content hashes to {h.hexdigest()})")

    def put_bundle(self, directory: str | os.PathLike[str]) -> dict[str, str]:
        """Store every regular file of a flat directory; returns ``{file name: sha256}``."""
        out: dict[str, str] = {}
        for entry in sorted(Path(directory).iterdir()):
            if not entry.is_file():
                raise ArtifactError(f"bundle {directory} holds a non-file entry {entry.name!r}")
            out[entry.name] = self.put_file(entry)
        return out

    def materialize(self, bundle: Mapping[str, str], dest: str | os.PathLike[str]) -> Path:
        """Rebuild a bundle's directory at ``dest`` (which must not exist); every blob is verified first."""
        target = Path(dest)
        target.mkdir(parents=True, exist_ok=False)
        for name, digest in bundle.items():
            if not _BUNDLE_NAME.match(name):
                raise ArtifactError(f"bad file name in bundle: {name!r}")
            self.verify(digest)
            try:
                os.link(self.path_of(digest), target / name)
            except OSError:
                shutil.copyfile(self.path_of(digest), target / name)
        return target

    def blobs(self) -> Iterator[tuple[str, float]]:
        """Every blob in the store with its modification time (seconds since the epoch)."""
        for sub in (self.root / "sha256").iterdir():
            for path in sub.iterdir():
                if _DIGEST.match(path.name):
                    yield path.name, path.stat().st_mtime

    def delete(self, digests: Iterable[str]) -> list[str]:
        """Remove blobs (idempotent); returns the ones that existed."""
        removed = []
        for digest in digests:
            path = self.path_of(digest)
            if path.exists():
                path.unlink()
                removed.append(digest)
        return removed
