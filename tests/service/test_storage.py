"""The artifact store's contract, run twice: on a local directory and on a real S3 API server (``moto`` in
server mode, a subprocess on a free port of 127.0.0.1, through s3fs). Whole-or-nothing writes, deduplication
that refreshes the age garbage collection reads, digest-only keys, digests verified on every read, bundles
materialised into local scratch, listing and (guarded) deletion."""

from __future__ import annotations

import hashlib
import json
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from service_support import S3_KEY, S3_REGION, S3_SECRET, create_bucket

from service.settings import Settings
from service.storage import ArtifactError, ArtifactStore


@pytest.fixture(params=["local", "s3"])
def store(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[ArtifactStore]:
    if request.param == "local":
        yield ArtifactStore(tmp_path / "artifacts")
        return
    endpoint = request.getfixturevalue("s3_endpoint")
    bucket = f"rff-{uuid.uuid4().hex[:12]}"
    create_bucket(endpoint, bucket)
    yield ArtifactStore(f"s3://{bucket}/prefix", scratch=tmp_path / "scratch",
                        storage_options={"endpoint_url": endpoint, "key": S3_KEY, "secret": S3_SECRET,
                                         "client_kwargs": {"region_name": S3_REGION}})


def _overwrite(store: ArtifactStore, digest: str, data: bytes) -> None:
    """Replace a blob's bytes behind the store's back (disk rot, a tampering operator)."""
    store.fs.pipe_file(store.key_of(digest), data)


def test_put_read_and_digest_only_keys(store: ArtifactStore) -> None:
    data = b"weights" * 1000
    digest = store.put_bytes(data)
    assert digest == hashlib.sha256(data).hexdigest()
    assert store.exists(digest) and store.read_bytes(digest) == data
    assert store.key_of(digest).endswith(f"/sha256/{digest[:2]}/{digest}")
    for bad in ("../../etc/passwd", "A" * 64, digest[:-1], "", digest + "/x"):
        with pytest.raises(ArtifactError, match="not a SHA-256 digest"):
            store.read_bytes(bad)
    missing = hashlib.sha256(b"never stored").hexdigest()
    assert not store.exists(missing)
    with pytest.raises(ArtifactError, match="not in the store"):
        store.read_bytes(missing)
    with pytest.raises(ArtifactError, match="not in the store"):
        store.verify(missing)


def test_put_stream_reports_size_and_refuses_past_the_limit(store: ArtifactStore) -> None:
    import io

    digest, size = store.put_stream(io.BytesIO(b"x" * 3_000_000))
    assert size == 3_000_000 and store.read_bytes(digest) == b"x" * 3_000_000
    with pytest.raises(ArtifactError, match="exceeds the limit of 1000 bytes"):
        store.put_stream(io.BytesIO(b"y" * 5000), max_bytes=1000)
    assert [d for d, _ in store.blobs()] == [digest]
    assert list(store.scratch.iterdir()) == []


def test_a_failing_writer_leaves_no_blob_and_no_staging_file(store: ArtifactStore) -> None:
    class Broken:
        def __init__(self) -> None:
            self.calls = 0

        def read(self, n: int) -> bytes:
            self.calls += 1
            if self.calls > 2:
                raise OSError("connection reset by peer")
            return b"z" * n

    with pytest.raises(OSError, match="connection reset"):
        store.put_stream(Broken())  # type: ignore[arg-type]
    assert list(store.blobs()) == []
    assert list(store.scratch.iterdir()) == []


def test_deduplication_refreshes_the_modification_time(store: ArtifactStore) -> None:
    digest = store.put_bytes(b"same content")
    first = store.modified(digest)
    assert first is not None and abs(first - time.time()) < 60
    time.sleep(1.1)  # S3's LastModified has a resolution of one second
    assert store.put_bytes(b"same content") == digest
    second = store.modified(digest)
    assert second is not None and second > first
    assert [d for d, _ in store.blobs()] == [digest]  # one blob, not two


def test_reads_verify_the_digest(store: ArtifactStore, tmp_path: Path) -> None:
    digest = store.put_bytes(b"the real checkpoint")
    _overwrite(store, digest, b"a substituted checkpoint")
    with pytest.raises(ArtifactError, match="corrupt"):
        store.read_bytes(digest)
    with pytest.raises(ArtifactError, match="corrupt"):
        store.verify(digest)
    dest = store.scratch / "job" / "checkpoint"
    with pytest.raises(ArtifactError, match="corrupt"):
        store.materialize({"weights.safetensors": digest}, dest)
    assert list(dest.iterdir()) == []  # no file, not even a partial one


def _png(size: tuple[int, int] = (12, 8)) -> bytes:
    import io

    from PIL import Image

    out = io.BytesIO()
    Image.new("RGB", size, (200, 30, 30)).save(out, format="PNG")
    return out.getvalue()


def test_pngs_are_admitted_only_when_they_are_whole_pngs(store: ArtifactStore) -> None:
    png = _png()
    digest = store.put_png(png)
    assert digest == hashlib.sha256(png).hexdigest() and store.read_png(digest) == png
    crc_broken = bytearray(png)
    crc_broken[29] ^= 0xFF  # the IHDR chunk's CRC
    posing = {
        "a GIF": b"GIF89a" + b"\x00" * 64,
        "the signature and then anything": png[:8] + b"<script>alert(1)</script>" * 4,
        "a PNG cut short": png[:-12],
        "a PNG with something appended": png + b"PK\x03\x04 a zip after the image",
        "a PNG with a bad CRC": bytes(crc_broken),
        "an empty file": b"",
    }
    for what, data in posing.items():
        with pytest.raises(ArtifactError, match="not a PNG"):
            store.put_png(data)
        assert not store.exists(hashlib.sha256(data).hexdigest()), what
    assert [d for d, _ in store.blobs()] == [digest]  # nothing but the real image went in
    assert list(store.scratch.iterdir()) == []
    # a blob that is not a PNG (put as bytes) is never read out as one
    other = store.put_bytes(posing["the signature and then anything"])
    with pytest.raises(ArtifactError, match="not a PNG"):
        store.read_png(other)


def test_bundles_round_trip_into_local_scratch(store: ArtifactStore, tmp_path: Path) -> None:
    src = tmp_path / "bundle-src"
    src.mkdir()
    (src / "manifest.json").write_text(json.dumps({"format": "rff-trajectory-dataset", "n": 3}))
    np.save(src / "observations.npy", np.arange(12, dtype=np.float32).reshape(3, 4))
    (src / "weights.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{}      ")
    bundle = store.put_bundle(src)
    assert sorted(bundle) == ["manifest.json", "observations.npy", "weights.safetensors"]
    assert {d for d, _ in store.blobs()} == set(bundle.values())
    out = store.materialize(bundle, store.scratch / "job-1" / "dataset")
    assert out.is_relative_to(store.scratch)
    for name in bundle:
        assert (out / name).is_file() and (out / name).read_bytes() == (src / name).read_bytes()
    assert np.load(out / "observations.npy", allow_pickle=False).shape == (3, 4)
    assert not [p for p in out.iterdir() if p.name.startswith(".partial-")]
    with pytest.raises(FileExistsError):
        store.materialize(bundle, out)
    for bad in ("../escape", "a/b", "", ".." * 60):
        with pytest.raises(ArtifactError, match="bad file name"):
            store.materialize({bad: bundle["manifest.json"]}, store.scratch / f"bad-{uuid.uuid4().hex}")
    (src / "nested").mkdir()
    with pytest.raises(ArtifactError, match="non-file entry"):
        store.put_bundle(src)


def test_listing_and_guarded_deletion(store: ArtifactStore) -> None:
    a, b, c = (store.put_bytes(x) for x in (b"a", b"b", b"c"))
    listed = dict(store.blobs())
    assert set(listed) == {a, b, c} and all(abs(t - time.time()) < 60 for t in listed.values())
    assert store.delete([a]) == [a]
    assert store.delete([a]) == []  # idempotent
    assert not store.exists(a)
    # a blob put again after the collector's cutoff is kept
    assert store.delete([b, c], older_than=time.time() - 3600) == []
    assert store.delete([b, c], older_than=time.time() + 5) == [b, c]
    assert list(store.blobs()) == []


def test_remote_blobs_have_no_local_path(store: ArtifactStore) -> None:
    digest = store.put_bytes(b"x")
    if store.remote:
        with pytest.raises(ArtifactError, match="remote"):
            store.path_of(digest)
        assert not (store.root / "sha256").exists()  # nothing of the store is kept on this machine
    else:
        assert store.path_of(digest).read_bytes() == b"x"


def test_settings_select_the_backend(tmp_path: Path, s3_endpoint: str) -> None:
    local = ArtifactStore.from_settings(Settings(_env_file=None, data_dir=tmp_path / "svc"))  # type: ignore[call-arg]
    assert not local.remote and local.root == (tmp_path / "svc" / "artifacts").resolve()
    assert local.scratch == local.root / "tmp"
    by_root = ArtifactStore.from_settings(Settings(_env_file=None, artifact_root=tmp_path / "a"))  # type: ignore[call-arg]
    assert by_root.root == (tmp_path / "a").resolve()
    by_url = ArtifactStore.from_settings(Settings(_env_file=None, artifact_url=f"file://{tmp_path}/b"))  # type: ignore[call-arg]
    assert not by_url.remote and by_url.root == (tmp_path / "b").resolve()

    bucket = f"rff-{uuid.uuid4().hex[:12]}"
    create_bucket(s3_endpoint, bucket)
    settings = Settings(_env_file=None, data_dir=tmp_path / "svc", artifact_url=f"s3://{bucket}/p",  # type: ignore[call-arg]
                        artifact_s3_endpoint_url=s3_endpoint, artifact_s3_access_key_id=S3_KEY,
                        artifact_s3_secret_access_key=S3_SECRET, artifact_s3_region=S3_REGION)
    remote = ArtifactStore.from_settings(settings)
    assert remote.remote and remote.scratch == (tmp_path / "svc" / "scratch" / "tmp").resolve()
    digest = remote.put_bytes(b"shared")
    # another machine with only the URL and the credentials reads it
    other = ArtifactStore.from_settings(settings.model_copy(update={"scratch_dir": tmp_path / "other-host"}))
    assert other.read_bytes(digest) == b"shared"


def test_production_refuses_a_placeholder_s3_secret() -> None:
    with pytest.raises(ValueError, match="RFF_ARTIFACT_S3_SECRET_ACCESS_KEY"):
        Settings(_env_file=None, env="production", secret_key="s" * 40,  # type: ignore[call-arg]
                 artifact_s3_secret_access_key="changethis")
