"""rff_core.data.native: .npy directory + manifest.json; bit-exact round trip, tampering, atomicity."""

from __future__ import annotations

import hashlib
import json
import mmap as mmap_module
import os

import numpy as np
import pytest

from rff_core.data import DatasetIntegrityError, Episode, TrajectoryDataset, load, native, save
from rff_core.data.hashing import FIELD_ORDER


def make_dataset(seed=0, n=6, name="nat"):
    rng = np.random.default_rng(seed)
    eps = []
    for k in range(n):
        length = 3 + k
        obs = rng.standard_normal((length + 1, 4)).astype(np.float32)
        term = np.zeros(length, bool)
        tout = np.zeros(length, bool)
        (term if k % 2 else tout)[-1] = True
        eps.append(
            Episode(
                obs[:-1],
                rng.uniform(-1, 1, (length, 2)),
                rng.standard_normal(length),
                obs[1:],
                term,
                tout,
                id=None if k % 3 == 0 else f"user-{k}",
                task=k % 2,
                source="sac-expert" if k < 3 else "sac-medium",
                tags=("medium",) if k % 2 else (),
                extra={"seed": k, "note": "ünïcode"},
            )
        )
    return TrajectoryDataset.from_episodes(
        name, "HalfCheetah-v5", eps, metadata={"collector": {"steps": 123}}
    )


@pytest.fixture
def ds():
    return make_dataset()


def tmp_entries(parent):
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


class TestRoundTrip:
    @pytest.mark.parametrize("mmap", [False, True])
    def test_bit_exact(self, tmp_path, ds, mmap):
        path = tmp_path / "d"
        ds.save(path)
        back = TrajectoryDataset.load(path, mmap=mmap)
        assert back.equals(ds)
        assert back.fingerprint() == ds.fingerprint()
        assert back.content_hashes() == ds.content_hashes()
        assert back.infos == ds.infos and back.metadata == ds.metadata
        for a, b in zip(back.transitions().as_tuple(), ds.transitions().as_tuple(), strict=True):
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
        if mmap:  # the arrays are backed by the file, not copied into memory
            base = back.transitions().observations
            while isinstance(base, np.ndarray):
                base = base.base
            assert isinstance(base, mmap_module.mmap)
        assert not back.transitions().observations.flags.writeable
        # views of a loaded dataset still work
        assert (
            back.forget_retain(where={"task": 1}).forget.ids == ds.forget_retain(where={"task": 1}).forget.ids
        )

    def test_layout_and_manifest(self, tmp_path, ds):
        path = save(ds, tmp_path / "d")
        names = sorted(p.name for p in path.iterdir())
        assert names == sorted([f"{f}.npy" for f in FIELD_ORDER] + ["manifest.json"])
        doc = json.loads((path / "manifest.json").read_text())
        assert doc["format"] == "rff-trajectory-dataset" and doc["format_version"] == 1
        assert doc["name"] == "nat" and doc["env_id"] == "HalfCheetah-v5"
        assert doc["metadata"] == {"collector": {"steps": 123}}
        assert doc["boundaries"] == ds.boundaries.tolist()
        assert [t["id"] for t in doc["trajectories"]] == list(ds.ids)
        assert [t["content_hash"] for t in doc["trajectories"]] == [ds.content_hash(i) for i in ds.ids]
        assert doc["trajectories"][1]["extra"] == {"seed": 1, "note": "ünïcode"}
        assert doc["fingerprint"] == ds.fingerprint()
        for field in FIELD_ORDER:
            entry = doc["files"][field]
            data = (path / entry["file"]).read_bytes()
            assert entry["sha256"] == hashlib.sha256(data).hexdigest()
            arr = np.load(path / entry["file"], allow_pickle=False)  # no pickle needed anywhere
            assert arr.dtype.str == entry["dtype"] and list(arr.shape) == entry["shape"]

    def test_module_level_functions(self, tmp_path, ds):
        save(ds, tmp_path / "d")
        assert load(tmp_path / "d").equals(ds)
        assert native.is_native_dataset(tmp_path / "d") and not native.is_native_dataset(tmp_path)

    def test_refuses_to_overwrite_unless_asked(self, tmp_path, ds):
        ds.save(tmp_path / "d")
        with pytest.raises(FileExistsError):
            ds.save(tmp_path / "d")
        other = make_dataset(seed=9, n=3, name="other")
        other.save(tmp_path / "d", overwrite=True)
        assert TrajectoryDataset.load(tmp_path / "d").equals(other)
        assert tmp_entries(tmp_path) == []  # neither temp dir nor backup left behind

    def test_permissions_follow_umask(self, tmp_path, ds):
        (tmp_path / "plain").mkdir()
        (tmp_path / "plain" / "f").write_bytes(b"x")
        path = ds.save(tmp_path / "d")
        assert path.stat().st_mode & 0o777 == (tmp_path / "plain").stat().st_mode & 0o777
        assert (path / "manifest.json").stat().st_mode & 0o777 == (
            tmp_path / "plain" / "f"
        ).stat().st_mode & 0o777

    def test_missing_dataset(self, tmp_path):
        with pytest.raises(FileNotFoundError):
            load(tmp_path / "nothing")


class TestTamper:
    def test_edited_npy_byte(self, tmp_path, ds):
        path = ds.save(tmp_path / "d")
        assert path == tmp_path / "d"
        f = path / "observations.npy"
        raw = bytearray(f.read_bytes())
        raw[-7] ^= 0x01  # one bit of one float in the data section
        f.write_bytes(bytes(raw))
        with pytest.raises(DatasetIntegrityError, match=r"observations\.npy") as ei:
            load(tmp_path / "d")
        assert ei.value.path == str(f)
        # without verification the tampered data loads (that is what verify is for)
        assert not load(tmp_path / "d", verify=False).equals(ds)

    def test_edited_array_with_forged_file_hash_names_trajectory(self, tmp_path, ds):
        root = tmp_path / "d"
        ds.save(root)
        f = root / "rewards.npy"
        arr = np.load(f, allow_pickle=False).copy()
        row = ds.slice_of("user-4").start + 1
        arr[row] += 1.0
        f.unlink()
        np.save(f, arr, allow_pickle=False)
        doc = json.loads((root / "manifest.json").read_text())
        doc["files"]["rewards"]["sha256"] = hashlib.sha256(f.read_bytes()).hexdigest()
        (root / "manifest.json").write_text(json.dumps(doc))
        with pytest.raises(DatasetIntegrityError, match="user-4") as ei:
            load(root)
        assert ei.value.trajectory_ids == ("user-4",)

    def test_edited_manifest_hash(self, tmp_path, ds):
        root = tmp_path / "d"
        ds.save(root)
        doc = json.loads((root / "manifest.json").read_text())
        doc["trajectories"][0]["content_hash"] = "f" * 64
        (root / "manifest.json").write_text(json.dumps(doc))
        with pytest.raises(DatasetIntegrityError, match=ds.ids[0]):
            load(root)

    def test_missing_or_truncated_file(self, tmp_path, ds):
        root = tmp_path / "d"
        ds.save(root)
        (root / "timeouts.npy").unlink()
        with pytest.raises(DatasetIntegrityError, match=r"timeouts\.npy"):
            load(root)
        ds.save(tmp_path / "e")
        f = tmp_path / "e" / "actions.npy"
        f.write_bytes(f.read_bytes()[:-8])
        with pytest.raises(DatasetIntegrityError, match=r"actions\.npy"):
            load(tmp_path / "e")
        with pytest.raises(DatasetIntegrityError, match=r"actions\.npy"):
            load(tmp_path / "e", verify=False)  # the .npy header no longer matches its size

    def test_garbage_manifest(self, tmp_path, ds):
        root = tmp_path / "d"
        ds.save(root)
        (root / "manifest.json").write_text("{not json")
        with pytest.raises(DatasetIntegrityError, match="manifest"):
            load(root)
        (root / "manifest.json").write_text(json.dumps({"format": "something-else"}))
        with pytest.raises(DatasetIntegrityError, match="not an rff-trajectory-dataset"):
            load(root)


class TestAtomicWrite:
    def crash_on(self, monkeypatch, name, at_call):
        real = getattr(native, name)
        calls = {"n": 0}

        def boom(*args, **kwargs):
            calls["n"] += 1
            if calls["n"] == at_call:
                raise OSError("simulated crash (disk full)")
            return real(*args, **kwargs)

        monkeypatch.setattr(native, name, boom)

    @pytest.mark.parametrize("name, at_call", [("_write_array", 1), ("_write_array", 4), ("_write_bytes", 1)])
    def test_crash_leaves_no_dataset(self, tmp_path, monkeypatch, ds, name, at_call):
        self.crash_on(monkeypatch, name, at_call)
        with pytest.raises(OSError, match="simulated crash"):
            ds.save(tmp_path / "d")
        assert not (tmp_path / "d").exists()
        assert tmp_entries(tmp_path) == []  # the temporary directory was cleaned up

    def test_crash_while_overwriting_keeps_old_dataset(self, tmp_path, monkeypatch, ds):
        ds.save(tmp_path / "d")
        before = {p.name: p.read_bytes() for p in (tmp_path / "d").iterdir()}
        self.crash_on(monkeypatch, "_write_array", 3)
        with pytest.raises(OSError, match="simulated crash"):
            make_dataset(seed=5, name="new").save(tmp_path / "d", overwrite=True)
        assert {p.name: p.read_bytes() for p in (tmp_path / "d").iterdir()} == before
        assert load(tmp_path / "d").equals(ds)
        assert tmp_entries(tmp_path) == []

    def test_crash_at_final_rename_keeps_old_dataset(self, tmp_path, monkeypatch, ds):
        ds.save(tmp_path / "d")
        real_rename = os.rename

        def rename(src, dst):
            if ".tmp-" in os.fspath(src):
                raise OSError("simulated crash at rename")
            return real_rename(src, dst)

        monkeypatch.setattr(native.os, "rename", rename)
        with pytest.raises(OSError, match="simulated crash at rename"):
            make_dataset(seed=5, name="new").save(tmp_path / "d", overwrite=True)
        monkeypatch.undo()
        assert load(tmp_path / "d").equals(ds)
        assert tmp_entries(tmp_path) == []
