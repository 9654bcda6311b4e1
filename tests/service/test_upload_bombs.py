"""Decompression bombs against the real API: a server process (``python -m service.api_server``, embedded SQLite,
default settings) takes one bomb of each format — NPZ, D4RL-style HDF5 (unwritten gzip chunks, and a chunk whose
gzip stream inflates far past its declared size), Minari, native — each a few MB at most and standing for 2–3 GiB
of zeros. Each is refused with a problem naming the limit and the size, and the server's peak resident memory
(VmHWM from /proc) stays under 300 MB; a normal upload still works afterwards.

Before the decoded-size checks the first bomb alone took the server past 3 GB.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from service_support import free_port
from test_api_support import npz_bytes
from upload_bombs import hdf5_chunk_bomb, hdf5_fill_bomb, minari_bomb, native_bomb, npz_bomb

from service.problems import PROBLEM_JSON

ROOT = Path(__file__).resolve().parents[2]
GIB = 1 << 30
PEAK_RSS_LIMIT = 300 * 1024 * 1024

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/<pid>/status")


@dataclass
class Server:
    proc: subprocess.Popen[str]
    url: str
    headers: dict[str, str]
    data_dir: Path

    def peak_rss(self) -> int:
        """The server process's peak resident set (VmHWM), in bytes."""
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
        raise AssertionError("no VmHWM in /proc status")


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Server]:
    from service.auth import bootstrap
    from service.serve import migrate
    from service.settings import Settings

    data = tmp_path / "svc"
    settings = Settings(env="development", data_dir=data)
    migrate(settings)
    key = bootstrap(settings, "bombs")
    env = {k: v for k, v in os.environ.items() if not k.startswith("RFF_")}
    env.update(RFF_ENV="development", RFF_DATA_DIR=str(data))  # every limit at its default
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "service.api_server", "--port", str(port), "--workers", "1"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            assert proc.poll() is None, f"the API exited with {proc.returncode}: {proc.communicate()[1]}"
            try:
                if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "the API did not come up"
            time.sleep(0.2)
        yield Server(proc, url, {"Authorization": f"Bearer {key}"}, data)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()


def _upload(server: Server, fmt: str, name: str, content: bytes, **fields: str) -> httpx.Response:
    return httpx.post(f"{server.url}/v1/datasets", headers=server.headers, timeout=120,
                      data={"format": fmt, "name": name, **fields}, files={"file": (f"{name}.bin", content)})


def test_bombs_of_every_format_are_refused_unread_and_the_api_stays_small(server: Server, tmp_path: Path,
                                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    start_rss = server.peak_rss()
    bombs = {
        "npz": npz_bomb(3),
        "hdf5": hdf5_fill_bomb(tmp_path / "fill.h5", 3).read_bytes(),
        "minari": minari_bomb(tmp_path, monkeypatch, 3),
        "native": native_bomb(3),
    }
    assert all(len(b) < 4 * 1024 * 1024 for b in bombs.values()), {k: len(b) for k, b in bombs.items()}
    assert len(bombs["hdf5"]) < 16 * 1024  # the "2 KB gzip HDF5"
    for fmt, content in bombs.items():
        r = _upload(server, fmt, f"bomb-{fmt}", content, env_id="halfcheetah")
        assert r.status_code == 413, (fmt, r.status_code, r.text)
        assert r.headers["content-type"] == PROBLEM_JSON
        body = r.json()
        assert body["type"] == "/problems/decoded-too-large" and body["limit_bytes"] == GIB, body
        assert 3 * GIB <= body["decoded_bytes"] < 3 * GIB + 1024 * 1024, body
        assert f"{GIB} bytes" in body["detail"] and str(body["decoded_bytes"]) in body["detail"]
        assert "observations" in body["detail"] and "RFF_MAX_DECODED_BYTES" in body["detail"], body["detail"]

    # The shape says 1 MiB; the chunk's gzip stream says 2 GiB. libhdf5 would inflate all of it.
    chunk = hdf5_chunk_bomb(tmp_path / "chunk.h5", 2048).read_bytes()
    r = _upload(server, "hdf5", "bomb-chunk", chunk, env_id="halfcheetah")
    assert r.status_code == 422 and r.json()["type"] == "/problems/invalid-upload", r.text
    assert "chunk (0, 0) of 'observations' inflates past its declared size of 1048580 bytes" in r.json()["detail"]

    peak = server.peak_rss()
    print(f"API peak RSS: {start_rss / 2**20:.0f} MiB after start, {peak / 2**20:.0f} MiB after the bombs")
    assert peak <= PEAK_RSS_LIMIT, f"the API's peak RSS reached {peak / 2**20:.0f} MiB"

    r = _upload(server, "npz", "fine", npz_bytes(tmp_path, ["a", "b", "c"]))
    assert r.status_code == 201, r.text
    assert r.json()["latest_version"]["env_id"] == "HalfCheetah-v5"
    assert list((server.data_dir / "artifacts" / "tmp").iterdir()) == []  # no staging file left behind
    r = httpx.get(f"{server.url}/v1/datasets", headers=server.headers)
    assert [d["name"] for d in r.json()["items"]] == ["fine"]


def test_a_native_tar_bomb_is_refused_at_its_first_header(tmp_path: Path) -> None:
    """A tar's headers are spread through its stream: the listing stops at the first member past the limit, so the
    3 GiB of zeros behind it are never inflated (nor unpacked), and the size is reported as a lower bound."""
    import gzip
    import tarfile

    from upload_bombs import native_tar_bomb

    from service import lineage

    path = tmp_path / "bomb.tar.gz"
    path.write_bytes(native_tar_bomb(3))
    assert path.stat().st_size < 4 * 1024 * 1024
    with gzip.open(path) as gz, tarfile.open(fileobj=gz, mode="r|") as tf:  # a real tar.gz
        first = next(iter(tf))
        assert first.name == "bomb/observations.npy" and first.size == 3 * GIB
    started = time.perf_counter()
    with pytest.raises(lineage.DecodedTooLargeError) as info:
        lineage.import_dataset_file(path, "native", "x", max_bytes=8 * GIB, max_decoded_bytes=GIB)
    assert time.perf_counter() - started < 2  # inflating 3 GiB would take several seconds
    assert not info.value.complete and info.value.decoded_bytes == 3 * GIB and info.value.limit_bytes == GIB
    assert f"at least {3 * GIB} bytes" in str(info.value)


@pytest.mark.parametrize("fmt", ["npz", "hdf5"])
def test_corrupted_files_through_the_checks_are_import_errors_never_crashes(tmp_path: Path, fmt: str) -> None:
    """Random byte flips in real (gzip) files: the header checks run first on every upload, so whatever they meet
    must come out as a DatasetImportError (a 422), never as another exception (a 500). 200 seeded cases each."""
    import random

    from test_api_support import make_dataset

    from rff_core.data import to_d4rl_hdf5, to_npz
    from service import lineage

    ds = make_dataset([f"t{i}" for i in range(8)])
    src = tmp_path / "src"
    if fmt == "npz":
        to_npz(ds, src, compressed=True)
    else:
        to_d4rl_hdf5(ds, src, compression="gzip")
    base, rng, path = src.read_bytes(), random.Random(0), tmp_path / "f"
    outcomes = {"ok": 0, "refused": 0}
    for _ in range(200):
        corrupt = bytearray(base)
        for _ in range(rng.randint(1, 8)):
            corrupt[rng.randrange(len(corrupt))] = rng.randrange(256)
        path.write_bytes(corrupt)
        try:
            lineage.import_dataset_file(path, fmt, "x", max_decoded_bytes=GIB, env_id="halfcheetah")
            outcomes["ok"] += 1
        except lineage.DatasetImportError:
            outcomes["refused"] += 1
    assert outcomes["refused"] > 50, outcomes
