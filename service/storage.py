"""Content-addressed artifact store: every blob is an object named by its SHA-256, in a local directory or an
object store, reached through ``fsspec``.

Layout: ``<location>/sha256/<first two hex>/<64 hex>``, where the location is a local directory (the default,
``RFF_ARTIFACT_ROOT``) or an fsspec URL such as ``s3://bucket/prefix`` (``RFF_ARTIFACT_URL``, S3-compatible
servers through ``s3fs``), so the API and workers on other machines share one store. The guarantees hold on
both backends:

* **no half-written blob**: a blob is first written and fsynced to a local staging file while it is hashed,
  then published whole — renamed into place locally, one PUT (or completed multipart upload) remotely;
* **deduplication**: a blob that already exists is not rewritten; its modification time is refreshed, so the
  age-based garbage collection (``service.lineage.collect_garbage``) never takes a blob that a writer has just
  put and is about to reference;
* **digests are verified on every read** (``read_bytes``, ``materialize``): a corrupt or substituted object is
  an :class:`ArtifactError`, never data;
* **paths are derived from digests only** — no caller-supplied name reaches the filesystem or a key — and only
  safetensors, ``.npy`` (loaded with ``allow_pickle=False``), JSON and PNG images ever go in: the store holds no
  pickles. PNGs (the evidence plots a job renders) go in through :meth:`ArtifactStore.put_png` and come out
  through :meth:`ArtifactStore.read_png`, which both check the PNG structure (:func:`check_png`), so bytes that
  merely claim to be an image are never stored or served as one.

A *bundle* is a flat directory of files (a checkpoint, a native dataset) stored as ``{file name: sha256}``;
:meth:`ArtifactStore.materialize` rebuilds it (hard links into a local store; a verified download from a
remote one). Everything local a process needs — staging files, job work directories, materialised bundles —
lives under :attr:`ArtifactStore.scratch`: the store's own ``tmp/`` when local (same filesystem, so renames
and hard links work), the machine's own scratch directory (``RFF_SCRATCH_DIR``) when remote. There is no
local cache of remote blobs: a cache would keep erased trajectories on every worker's disk.
"""

from __future__ import annotations

import hashlib
import io
import os
import re
import shutil
import tempfile
import time
from collections.abc import Iterable, Iterator, Mapping
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import fsspec

if TYPE_CHECKING:
    from service.settings import Settings

__all__ = ["PNG_SIGNATURE", "ArtifactError", "ArtifactStore", "check_png", "is_remote_url"]

_DIGEST = re.compile(r"^[0-9a-f]{64}$")
_BUNDLE_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,100}$")
_CHUNK = 1 << 20


class ArtifactError(RuntimeError):
    """A missing, corrupt or malformed artifact."""


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_MAX_BYTES = 8 << 20
"""An evidence plot is tens of kilobytes; a larger "image" is refused."""


def check_png(data: bytes) -> None:
    """Raise :class:`ArtifactError` unless ``data`` is a whole PNG file: the 8-byte signature, a 13-byte ``IHDR``
    chunk first, every chunk's CRC-32 right, and ``IEND`` last with nothing after it (RFC 2083 §3, §4.1). A file
    that only starts like a PNG, is cut short or has something appended fails."""
    import zlib

    if not isinstance(data, bytes | bytearray | memoryview):
        raise ArtifactError(f"a PNG must be bytes, not {type(data).__name__}")
    data = bytes(data)
    if len(data) > _PNG_MAX_BYTES:
        raise ArtifactError(f"PNG of {len(data)} bytes exceeds the limit of {_PNG_MAX_BYTES}")
    if not data.startswith(PNG_SIGNATURE):
        raise ArtifactError("not a PNG: the file does not start with the PNG signature")
    pos, first = len(PNG_SIGNATURE), True
    while True:
        if pos + 12 > len(data):
            raise ArtifactError("not a PNG: truncated (no IEND chunk)")
        length = int.from_bytes(data[pos:pos + 4], "big")
        kind = data[pos + 4:pos + 8]
        end = pos + 12 + length
        if length > len(data) or end > len(data):
            raise ArtifactError(f"not a PNG: chunk {kind!r} runs past the end of the file")
        if zlib.crc32(data[pos + 4:pos + 8 + length]) != int.from_bytes(data[end - 4:end], "big"):
            raise ArtifactError(f"not a PNG: chunk {kind!r} fails its CRC")
        if first and (kind != b"IHDR" or length != 13):
            raise ArtifactError("not a PNG: the first chunk is not a 13-byte IHDR")
        first = False
        pos = end
        if kind == b"IEND":
            break
    if pos != len(data):
        raise ArtifactError(f"not a PNG: {len(data) - pos} byte(s) after the IEND chunk")


def is_remote_url(location: str | os.PathLike[str]) -> bool:
    """True for an fsspec URL of a non-local filesystem (``s3://…``); False for a path or a ``file://`` URL."""
    text = os.fspath(location)
    return "://" in text and not text.startswith(("file://", "local://"))


def _mtime(info: Mapping[str, Any]) -> float:
    """Modification time (seconds since the epoch) of an fsspec ``info`` entry, local or S3."""
    value = info.get("mtime", info.get("LastModified", info.get("last_modified")))
    if isinstance(value, datetime):
        return value.timestamp()
    if value is None:
        raise ArtifactError(f"the store does not report a modification time for {info.get('name')!r}")
    return float(value)


class ArtifactStore:
    """A content-addressed store at ``location`` (a local directory, or an fsspec URL with ``scratch`` naming
    this machine's local scratch directory and ``storage_options`` the filesystem's options, e.g. s3fs's
    ``endpoint_url`` / ``key`` / ``secret``)."""

    def __init__(self, location: str | os.PathLike[str], *, scratch: str | os.PathLike[str] | None = None,
                 storage_options: Mapping[str, Any] | None = None) -> None:
        self.remote = is_remote_url(location)
        if self.remote:
            if scratch is None:
                raise ArtifactError(f"a remote artifact store ({location}) needs a local scratch directory")
            options = {"use_listings_cache": False, **(storage_options or {})}  # other hosts write and delete too
            self.fs, base = fsspec.core.url_to_fs(os.fspath(location), **options)
            self._base = base.rstrip("/")
            self.url = os.fspath(location)
            # The local directory this process works in; ``root / "tmp"`` is the scratch directory on both backends.
            self.root = Path(scratch).resolve()
        else:
            text = os.fspath(location)
            self.root = Path(text.split("://", 1)[1] if "://" in text else text).resolve()
            self.fs = fsspec.filesystem("file")
            self._base = self.root.as_posix()
            self.url = self._base
            (self.root / "sha256").mkdir(parents=True, exist_ok=True)
        self.scratch = self.root / "tmp"
        self.scratch.mkdir(parents=True, exist_ok=True)

    @classmethod
    def from_settings(cls, settings: Settings) -> ArtifactStore:
        """The store the settings name: ``artifact_url`` (remote, with ``scratch_dir``) or the local root."""
        if settings.artifact_url and is_remote_url(settings.artifact_url):
            return cls(settings.artifact_url, scratch=settings.resolved_scratch_dir,
                       storage_options=settings.artifact_storage_options)
        return cls(settings.resolved_artifact_root)

    def __repr__(self) -> str:
        return f"ArtifactStore({self.url!r})"

    # -- naming ---------------------------------------------------------------------------------------------------

    def key_of(self, digest: str) -> str:
        """The blob's path inside the filesystem (derived from the digest alone)."""
        if not isinstance(digest, str) or not _DIGEST.match(digest):
            raise ArtifactError(f"not a SHA-256 digest: {digest!r}")
        return f"{self._base}/sha256/{digest[:2]}/{digest}"

    def path_of(self, digest: str) -> Path:
        """The blob's local file (a local store only)."""
        if self.remote:
            raise ArtifactError(f"artifact store {self.url} is remote: its blobs have no local path")
        return Path(self.key_of(digest))

    def exists(self, digest: str) -> bool:
        return bool(self.fs.isfile(self.key_of(digest)))

    # -- writing --------------------------------------------------------------------------------------------------

    def put_stream(self, stream: BinaryIO, *, max_bytes: int | None = None) -> tuple[str, int]:
        """Store a stream; returns (sha256, size). Raises :class:`ArtifactError` past ``max_bytes``."""
        h, size = hashlib.sha256(), 0
        fd, tmp = tempfile.mkstemp(dir=self.scratch)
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
            self._publish(tmp, digest)
            return digest, size
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)

    def _publish(self, tmp: str, digest: str) -> None:
        """Make the staged file ``tmp`` (already hashed to ``digest``) the blob, whole or not at all."""
        key = self.key_of(digest)
        if self.remote:
            if self.fs.isfile(key):
                self._touch_remote(key)
            else:
                self.fs.put_file(tmp, key)  # one PUT / a multipart upload: visible only once complete
            return
        target = Path(key)
        if target.is_file():
            os.utime(target)  # deduplicated: refresh the age the garbage collector reads
            return
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp, target)
        dir_fd = os.open(target.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)  # the rename itself survives a crash
        finally:
            os.close(dir_fd)

    def _touch_remote(self, key: str) -> None:
        setxattr = getattr(self.fs, "setxattr", None)
        if setxattr is None:
            raise ArtifactError(f"artifact store {self.url} cannot refresh an existing blob's modification time")
        setxattr(key, rff_refreshed=str(int(time.time())))  # S3: a copy onto itself, LastModified = now

    def put_file(self, path: str | os.PathLike[str]) -> str:
        with open(path, "rb") as f:
            return self.put_stream(f)[0]

    def put_bytes(self, data: bytes) -> str:
        return self.put_stream(io.BytesIO(data))[0]

    def put_png(self, data: bytes) -> str:
        """Store a PNG image (checked whole first, :func:`check_png`; nothing is written otherwise); its sha256."""
        check_png(data)
        return self.put_bytes(bytes(data))

    def put_bundle(self, directory: str | os.PathLike[str]) -> dict[str, str]:
        """Store every regular file of a flat directory; returns ``{file name: sha256}``."""
        out: dict[str, str] = {}
        for entry in sorted(Path(directory).iterdir()):
            if not entry.is_file():
                raise ArtifactError(f"bundle {directory} holds a non-file entry {entry.name!r}")
            out[entry.name] = self.put_file(entry)
        return out

    # -- reading --------------------------------------------------------------------------------------------------

    def _open(self, digest: str) -> BinaryIO:
        try:
            return self.fs.open(self.key_of(digest), "rb")  # type: ignore[no-any-return]
        except FileNotFoundError:
            raise ArtifactError(f"artifact {digest} is not in the store") from None

    @staticmethod
    def _check(digest: str, h: Any) -> None:
        if h.hexdigest() != digest:
            raise ArtifactError(f"artifact {digest} is corrupt (its content hashes to {h.hexdigest()})")

    def read_bytes(self, digest: str) -> bytes:
        """The blob's content, verified against its digest."""
        with self._open(digest) as f:
            data = f.read()
        self._check(digest, hashlib.sha256(data))
        return data

    def read_png(self, digest: str) -> bytes:
        """A stored PNG, verified against its digest and checked to be a PNG (:func:`check_png`)."""
        data = self.read_bytes(digest)
        check_png(data)
        return data

    def verify(self, digest: str) -> None:
        """Raise unless the blob exists and still hashes to its name."""
        h = hashlib.sha256()
        with self._open(digest) as f:
            while chunk := f.read(_CHUNK):
                h.update(chunk)
        self._check(digest, h)

    def _download(self, digest: str, target: Path) -> None:
        """Copy the blob to the local file ``target``, verifying it on the way; nothing is left on a mismatch."""
        h = hashlib.sha256()
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=".partial-")
        try:
            with os.fdopen(fd, "wb") as out, self._open(digest) as src:
                while chunk := src.read(_CHUNK):
                    h.update(chunk)
                    out.write(chunk)
            self._check(digest, h)
            os.replace(tmp, target)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)

    def materialize(self, bundle: Mapping[str, str], dest: str | os.PathLike[str]) -> Path:
        """Rebuild a bundle's directory at ``dest`` (a local path that must not exist); every blob is verified."""
        target = Path(dest)
        for name in bundle:
            if not isinstance(name, str) or not _BUNDLE_NAME.match(name):
                raise ArtifactError(f"bad file name in bundle: {name!r}")
        target.mkdir(parents=True, exist_ok=False)
        for name, digest in bundle.items():
            if self.remote:
                self._download(digest, target / name)
                continue
            self.verify(digest)
            try:
                os.link(self.path_of(digest), target / name)
            except OSError:
                shutil.copyfile(self.path_of(digest), target / name)
        return target

    # -- listing and deleting (garbage collection, purges) ---------------------------------------------------------

    def blobs(self) -> Iterator[tuple[str, float]]:
        """Every blob in the store with its modification time (seconds since the epoch)."""
        prefix = f"{self._base}/sha256"
        if not self.remote and not Path(prefix).is_dir():
            return
        for path, info in self.fs.find(prefix, detail=True).items():
            name = path.rstrip("/").rsplit("/", 1)[-1]
            if _DIGEST.match(name) and path.rstrip("/").endswith(f"/{name[:2]}/{name}"):
                yield name, _mtime(info)

    def modified(self, digest: str) -> float | None:
        """The blob's modification time, or None when it is not in the store."""
        try:
            return _mtime(self.fs.info(self.key_of(digest)))
        except FileNotFoundError:
            return None

    def delete(self, digests: Iterable[str], *, older_than: float | None = None) -> list[str]:
        """Remove blobs (idempotent); returns the ones that existed and were removed. With ``older_than`` (seconds
        since the epoch), a blob modified since then — put again by a writer — is kept."""
        removed = []
        for digest in digests:
            key = self.key_of(digest)
            mtime = self.modified(digest)
            if mtime is None or (older_than is not None and mtime >= older_than):
                continue
            try:
                self.fs.rm_file(key)
            except FileNotFoundError:
                continue
            removed.append(digest)
        return removed
