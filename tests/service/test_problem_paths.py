"""No problem detail shows a server path: uploads that fail in the readers (which name the files they failed on:
the staged upload, the extraction directory) and job errors (which name artifact files) answer with the last
path component only."""

from __future__ import annotations

import io
import json
import tempfile
import zipfile
from pathlib import Path

import pytest
from test_api_support import make_client, make_tenant

from service.settings import Settings
from worker.problems import problem_for_exception


def _zip(files: dict[str, str]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, text in files.items():
            zf.writestr(name, text)
    return buf.getvalue()


def _server_dirs(settings: Settings) -> list[str]:
    return [str(settings.data_dir.resolve()), str(settings.resolved_artifact_root), tempfile.gettempdir(),
            str(Path(__file__).resolve().parents[2])]


@pytest.mark.parametrize("fmt, data, names", [
    ("native", _zip({"ds/readme.txt": "no manifest"}), "manifest.json"),
    ("native", _zip({"ds/manifest.json": "{"}), "manifest.json"),
    ("hdf5", b"not an HDF5 file", "cannot be opened as HDF5"),
])
def test_upload_problems_name_no_server_path(sqlite_settings: Settings, fmt: str, data: bytes, names: str) -> None:
    client, _ = make_client(sqlite_settings)
    tenant = make_tenant(sqlite_settings)
    r = client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": fmt, "name": "d"},
                    files={"file": ("upload.bin", data)})
    assert r.status_code == 422, r.text
    body = r.json()
    assert names in body["detail"]  # still says what is wrong
    text = json.dumps(body, ensure_ascii=False)
    for d in _server_dirs(sqlite_settings):
        assert d not in text, (d, body["detail"])
    assert "…/" in body["detail"]


def test_job_problems_name_no_server_path(sqlite_settings: Settings) -> None:
    blob = sqlite_settings.resolved_artifact_root / "blobs" / "ab" / "abcdef"
    exc = FileNotFoundError(2, "No such file or directory", str(blob))
    detail = problem_for_exception(exc, phase="load")["detail"]
    assert str(sqlite_settings.resolved_artifact_root) not in detail and "/tmp" not in detail
    assert detail == "FileNotFoundError: [Errno 2] No such file or directory: '…/abcdef'"
