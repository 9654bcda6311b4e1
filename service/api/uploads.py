"""Staging of uploaded files: streamed in 1 MiB chunks into the artifact store's staging directory under a
server-generated name (the client's file name never reaches the filesystem), capped at
``settings.max_upload_bytes``, and removed once parsed.

The raw upload is deliberately *not* kept as a blob: it holds every trajectory, and only the native bundle that
lineage registers is purged when trajectories are erased. Keeping the upload would keep erased data.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from fastapi import UploadFile

from service.problems import ProblemError
from service.storage import ArtifactStore

__all__ = ["staged_upload"]

_CHUNK = 1 << 20


@contextlib.contextmanager
def staged_upload(upload: UploadFile, store: ArtifactStore, max_bytes: int) -> Iterator[tuple[Path, int]]:
    """The upload as a staging file ``(path, size)``; 413 problem past ``max_bytes``; deleted on exit."""
    fd, name = tempfile.mkstemp(prefix="upload-", dir=store.root / "tmp")
    path = Path(name)
    try:
        size = 0
        with os.fdopen(fd, "wb") as out:
            while chunk := upload.file.read(_CHUNK):
                size += len(chunk)
                if size > max_bytes:
                    raise ProblemError(413, "content-too-large",
                                       f"The uploaded file exceeds the limit of {max_bytes} bytes.",
                                       limit_bytes=max_bytes)
                out.write(chunk)
        if size == 0:
            raise ProblemError(422, "invalid-upload", "The uploaded file is empty.",
                               errors=[{"location": ["body", "file"], "field": "file", "message": "empty file",
                                        "type": "empty_upload"}])
        yield path, size
    finally:
        path.unlink(missing_ok=True)
