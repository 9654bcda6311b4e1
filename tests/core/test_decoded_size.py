"""Decoded-size checks of the readers (rff_core.data.decoded_size): real files that pass with their exact sizes,
real bombs refused before anything is read, lying headers, and the HDF5 features refused outright (external links
and storage, virtual datasets, filters whose output cannot be bounded, Minari metadata that would gym.make)."""

from __future__ import annotations

import json
import pickle
import zlib
from pathlib import Path

import h5py
import numpy as np
import pytest
from upload_bombs import MIB, deflate_zeros, hdf5_chunk_bomb, hdf5_fill_bomb, minari_bomb, npy_member, npz_bomb, zip_of

from rff_core.data import (
    DatasetError,
    DatasetIntegrityError,
    DecodedSizeError,
    Episode,
    TrajectoryDataset,
    from_d4rl_hdf5,
    from_minari,
    from_npz,
    to_d4rl_hdf5,
    to_minari,
    to_npz,
)
from rff_core.data.decoded_size import check_hdf5, npz_decoded_bytes

GIB = 1 << 30


def _dataset(n: int = 6) -> TrajectoryDataset:
    rng = np.random.default_rng(0)
    episodes = []
    for k in range(n):
        length = 3 + k
        obs = rng.standard_normal((length + 1, 4)).astype(np.float32)
        term = np.zeros(length, bool)
        term[-1] = True
        episodes.append(Episode(obs[:-1], rng.uniform(-1, 1, (length, 2)).astype(np.float32),
                                rng.standard_normal(length).astype(np.float32), obs[1:], term, np.zeros(length, bool),
                                id=f"traj/{k}"))
    return TrajectoryDataset.from_episodes("d", "HalfCheetah-v5", episodes)


@pytest.mark.parametrize("compressed", [False, True])
def test_npz_passes_at_exactly_its_decoded_size_and_is_refused_one_byte_below(tmp_path: Path, compressed: bool) -> None:
    ds = _dataset()
    path = to_npz(ds, tmp_path / "d.npz", compressed=compressed)
    parts = npz_decoded_bytes(path)
    arrays = ds.transitions().as_dict()
    assert {k: parts[f"{k}.npy"] for k in arrays} == {k: v.nbytes for k, v in arrays.items()}
    total = sum(parts.values())
    assert from_npz(path, max_decoded_bytes=total).equals(ds)
    with pytest.raises(DecodedSizeError) as info:
        from_npz(path, max_decoded_bytes=total - 1)
    assert info.value.decoded_bytes == total and info.value.limit_bytes == total - 1
    assert pickle.loads(pickle.dumps(info.value)).message == info.value.message


def test_npz_bomb_is_refused_from_its_headers(tmp_path: Path) -> None:
    path = tmp_path / "bomb.npz"
    path.write_bytes(npz_bomb(3))
    assert path.stat().st_size < 4 * MIB
    with pytest.raises(DecodedSizeError) as info:
        from_npz(path, max_decoded_bytes=GIB)
    assert info.value.decoded_bytes == 3 * GIB and info.value.largest == ("observations.npy", 3 * GIB)
    assert f"decodes to {3 * GIB} bytes" in str(info.value) and f"limit of {GIB} bytes" in str(info.value)


def test_npz_member_declaring_more_than_it_holds_and_non_zips_are_integrity_errors(tmp_path: Path) -> None:
    name, stream, crc, size = npy_member("observations.npy", (2 * MIB // 4,))
    liar = tmp_path / "liar.npz"
    liar.write_bytes(zip_of([(name, stream, crc, size - MIB)]))  # the zip entry says 1 MiB less than the header
    with pytest.raises(DatasetIntegrityError, match=r"declares a <f4 array of shape \[524288\].*holds only"):
        from_npz(liar, max_decoded_bytes=GIB)
    # a member holding a .npy under another name is parsed by np.load all the same, so it is checked the same
    unnamed = tmp_path / "unnamed.npz"
    unnamed.write_bytes(zip_of([("observations", stream, crc, size - MIB)]))
    with pytest.raises(DatasetIntegrityError, match="member 'observations' declares"):
        from_npz(unnamed, max_decoded_bytes=GIB)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"\x93NUMPY not a zip")
    with pytest.raises(DatasetIntegrityError, match=r"not an \.npz"):
        from_npz(junk, max_decoded_bytes=GIB)


def test_hdf5_with_every_accepted_filter_and_small_chunks_reads_within_its_size(tmp_path: Path) -> None:
    ds = _dataset()
    path = tmp_path / "d.h5"
    with h5py.File(path, "w") as f:
        for key, value in ds.transitions().as_dict().items():
            f.create_dataset(key, data=value, chunks=(5, *value.shape[1:]), compression="gzip", shuffle=True,
                             fletcher32=True)
        f.create_dataset("infos/trajectory_ids", data=list(ds.ids), dtype=h5py.string_dtype(), compression="gzip",
                         chunks=(2,))
        f.create_dataset("infos/qpos", data=np.zeros((10**6, 4)), compression="gzip")  # not read, not counted
    loaded = from_d4rl_hdf5(path, max_decoded_bytes=ds.transitions().observations.nbytes * 10)
    assert loaded.ids == ds.ids and loaded.num_transitions == ds.num_transitions
    gz = to_d4rl_hdf5(ds, tmp_path / "w.h5", compression="gzip")
    assert from_d4rl_hdf5(gz, max_decoded_bytes=GIB).equals(ds)


def test_hdf5_fill_value_bomb_is_refused_from_its_shape(tmp_path: Path) -> None:
    path = hdf5_fill_bomb(tmp_path / "fill.h5", 3)
    assert path.stat().st_size < 16 * 1024
    with pytest.raises(DecodedSizeError) as info:
        from_d4rl_hdf5(path, max_decoded_bytes=GIB)
    assert info.value.largest == ("observations", 3 * GIB) and info.value.decoded_bytes == 3 * GIB + 32


@pytest.mark.parametrize("shuffle", [False, True])
def test_hdf5_chunk_inflating_past_its_declared_size_is_refused(tmp_path: Path, shuffle: bool) -> None:
    path = tmp_path / "chunk.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("observations", shape=(MIB // 16, 4), dtype="<f4", chunks=(MIB // 16, 4),
                         compression="gzip", shuffle=shuffle).id.write_direct_chunk((0, 0), deflate_zeros(64, wbits=15))
    with pytest.raises(DatasetIntegrityError, match=r"chunk \(0, 0\) of 'observations' inflates past its declared"):
        from_d4rl_hdf5(path, max_decoded_bytes=GIB)
    # the same shape with an honest chunk of zeros reads
    with h5py.File(path, "w") as f:
        f.create_dataset("observations", shape=(MIB // 16, 4), dtype="<f4", chunks=(MIB // 16, 4),
                         compression="gzip", shuffle=shuffle).id.write_direct_chunk((0, 0), zlib.compress(bytes(MIB)))
    with h5py.File(path) as f:
        assert check_hdf5(f, ["observations"], GIB, where="x") == MIB


def test_hdf5_bomb_from_the_helper_is_two_megabytes_for_two_gib(tmp_path: Path) -> None:
    path = hdf5_chunk_bomb(tmp_path / "c.h5", 2048)
    assert path.stat().st_size < 3 * MIB
    with pytest.raises(DatasetIntegrityError, match="decompression bomb"):
        from_d4rl_hdf5(path, max_decoded_bytes=GIB)


def test_hdf5_external_links_storage_virtual_datasets_and_other_filters_are_refused(tmp_path: Path) -> None:
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["observations"] = np.zeros((4, 3), np.float32)
    raw = tmp_path / "raw.bin"
    raw.write_bytes(bytes(48))
    cases = {
        "link": lambda f: f.__setitem__("observations", h5py.ExternalLink(str(other), "observations")),
        "nested": lambda f: (f.create_dataset("observations", data=np.zeros((4, 3), np.float32)),
                             f.__setitem__("infos", h5py.ExternalLink(str(other), "/"))),  # infos/... leads out
        "storage": lambda f: f.create_dataset("observations", shape=(4, 3), dtype="<f4", external=[(str(raw), 0, 48)]),
        "virtual": lambda f: f.create_virtual_dataset("observations", _layout(other)),
        "lzf": lambda f: f.create_dataset("observations", data=np.zeros((4, 3), np.float32), compression="lzf"),
    }
    messages = {"link": "external link", "nested": "external link", "storage": "externally stored",
                "virtual": "virtual", "lzf": "only gzip, shuffle and fletcher32"}
    for case, make in cases.items():
        path = tmp_path / f"{case}.h5"
        with h5py.File(path, "w") as f:
            make(f)
        with pytest.raises(DatasetError, match=messages[case]):
            from_d4rl_hdf5(path, max_decoded_bytes=GIB)


def _layout(source: Path) -> h5py.VirtualLayout:
    layout = h5py.VirtualLayout(shape=(4, 3), dtype="<f4")
    layout[:] = h5py.VirtualSource(str(source), "observations", shape=(4, 3))
    return layout


def test_minari_round_trip_within_the_limit_and_its_bomb_refused(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    ds = _dataset()
    to_minari(ds, "ok/d-v0")
    assert from_minari("ok/d-v0", max_decoded_bytes=GIB).equals(ds)
    with pytest.raises(DecodedSizeError):
        from_minari("ok/d-v0", max_decoded_bytes=1024)

    minari_bomb(tmp_path, monkeypatch, 3)  # leaves the dataset bomb/m-v0 in place
    with pytest.raises(DecodedSizeError) as info:
        from_minari("bomb/m-v0", max_decoded_bytes=GIB)
    assert info.value.largest == ("episode_0/observations", 3 * GIB)


def test_minari_metadata_without_spaces_is_refused_before_minari_would_make_its_env(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    to_minari(_dataset(), "ok/d-v0")
    meta_path = tmp_path / "minari" / "ok" / "d-v0" / "data" / "metadata.json"
    meta = json.loads(meta_path.read_text())
    del meta["observation_space"]
    meta["env_spec"] = json.dumps({"id": "Evil-v0", "entry_point": "os:system", "kwargs": {}})
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="must hold the observation_space"):
        from_minari("ok/d-v0", max_decoded_bytes=GIB)
    meta["observation_space"], meta["data_format"] = "{}", "arrow"
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="only Minari's 'hdf5' data format"):
        from_minari("ok/d-v0", max_decoded_bytes=GIB)
