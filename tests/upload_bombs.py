"""Decompression bombs for the upload tests (no tests here): real files, small on the wire, whose arrays decode to
gigabytes of zeros, built in milliseconds.

Deflating gigabytes of zeros would take seconds, so the streams are assembled instead: after a full flush the
deflate state is reset, so the output for each further MiB of zeros is the same bytes, repeated. The zip CRC-32 of
the result comes from zlib's crc32_combine (ported below); the zlib (HDF5) stream's Adler-32 of n zeros is
``(n mod 65521) << 16 | 1``. Every bomb is a valid file that readers would inflate in full.
"""

from __future__ import annotations

import io
import json
import struct
import tarfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

MIB = 1 << 20


def deflate_zeros(n_mib: int, *, prefix: bytes = b"", wbits: int = -15) -> bytes:
    """A deflate stream of ``prefix`` followed by ``n_mib`` MiB of zeros (raw deflate; ``wbits=15``: zlib format,
    valid only without a prefix)."""
    assert n_mib >= 2 and (wbits < 0 or not prefix)
    c = zlib.compressobj(9, zlib.DEFLATED, wbits)
    head = c.compress(prefix) + c.flush(zlib.Z_FULL_FLUSH) if prefix else c.compress(b"")
    zeros = bytes(MIB)
    first = c.compress(zeros) + c.flush(zlib.Z_FULL_FLUSH)
    block = c.compress(zeros) + c.flush(zlib.Z_FULL_FLUSH)
    tail = c.flush()
    if wbits > 0:  # replace the trailer's Adler-32 (computed over 2 MiB) by that of n_mib MiB of zeros
        n = n_mib * MIB
        tail = tail[:-4] + struct.pack(">I", ((n % 65521) << 16) | 1)
    return head + first + block * (n_mib - 1) + tail


def _gf2_times(mat: list[int], vec: int) -> int:
    total, i = 0, 0
    while vec:
        if vec & 1:
            total ^= mat[i]
        vec >>= 1
        i += 1
    return total


def _gf2_square(mat: list[int]) -> list[int]:
    return [_gf2_times(mat, mat[n]) for n in range(32)]


def crc32_combine(crc1: int, crc2: int, len2: int) -> int:
    """CRC-32 of A+B from crc32(A), crc32(B) and len(B) (zlib's crc32_combine)."""
    if len2 <= 0:
        return crc1
    odd = [0xEDB88320] + [1 << n for n in range(31)]  # one zero bit
    even = _gf2_square(odd)  # two
    odd = _gf2_square(even)  # four
    while True:
        even = _gf2_square(odd)
        if len2 & 1:
            crc1 = _gf2_times(even, crc1)
        len2 >>= 1
        if not len2:
            break
        odd = _gf2_square(even)
        if len2 & 1:
            crc1 = _gf2_times(odd, crc1)
        len2 >>= 1
        if not len2:
            break
    return crc1 ^ crc2


def crc32_zeros(prefix: bytes, n_mib: int) -> int:
    """CRC-32 of ``prefix`` followed by ``n_mib`` MiB of zeros."""
    block, length, crc_zeros = zlib.crc32(bytes(MIB)), MIB, 0
    remaining, total_len = n_mib, 0
    while remaining:  # binary doubling of the MiB block
        if remaining & 1:
            crc_zeros = crc32_combine(crc_zeros, block, length) if total_len else block
            total_len += length
        remaining >>= 1
        if remaining:
            block, length = crc32_combine(block, block, length), 2 * length
    return crc32_combine(zlib.crc32(prefix), crc_zeros, total_len)


def zip_of(members: list[tuple[str, bytes, int, int]]) -> bytes:
    """A zip archive of pre-deflated members ``(name, deflate stream, crc32, uncompressed size)`` (each < 4 GiB)."""
    out, central = bytearray(), bytearray()
    for name, stream, crc, size in members:
        offset, raw = len(out), name.encode()
        out += struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, 0x21, crc, len(stream), size, len(raw), 0)
        out += raw + stream
        central += struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 8, 0, 0x21, crc, len(stream), size,
                               len(raw), 0, 0, 0, 0, 0, offset) + raw
    out += central + struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(members), len(members), len(central),
                                 len(out), 0)
    return bytes(out)


def npy_member(name: str, shape: tuple[int, ...], dtype: str = "<f4") -> tuple[str, bytes, int, int]:
    """A zip member ``name`` holding a real ``.npy`` of zeros of ``shape`` (its data a whole number of MiB)."""
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": dtype, "fortran_order": False, "shape": shape})
    nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
    assert nbytes % MIB == 0
    prefix = header.getvalue()
    return name, deflate_zeros(nbytes // MIB, prefix=prefix), crc32_zeros(prefix, nbytes // MIB), len(prefix) + nbytes


def npz_bomb(gib: int = 3) -> bytes:
    """An NPZ whose ``observations`` member is ``gib`` GiB of float32 zeros (about 1 MB per GiB)."""
    rows = gib * (1 << 30) // (16 * 4)
    return zip_of([npy_member("observations.npy", (rows, 16))])


def native_bomb(gib: int = 3) -> bytes:
    """A zip of a native dataset directory whose ``observations.npy`` is ``gib`` GiB of zeros."""
    rows = gib * (1 << 30) // (16 * 4)
    manifest = json.dumps({"format": "rff-trajectory-dataset", "name": "bomb"}).encode()
    return zip_of([("bomb/manifest.json", zlib.compress(manifest)[2:-4], zlib.crc32(manifest), len(manifest)),
                   npy_member("bomb/observations.npy", (rows, 16))])


def native_tar_bomb(gib: int = 3) -> bytes:
    """A .tar.gz of a native dataset directory whose ``observations.npy`` member is ``gib`` GiB of zeros: one tar
    header, then zeros (the member's data, then the end-of-archive blocks), in a gzip wrapper built by hand."""
    info = tarfile.TarInfo("bomb/observations.npy")
    info.size = gib * (1 << 30)
    header = info.tobuf(format=tarfile.GNU_FORMAT)
    n_mib = gib * 1024 + 1  # the data, then a MiB of zeros for the end-of-archive blocks
    deflated = deflate_zeros(n_mib, prefix=header)
    size = len(header) + n_mib * MIB
    return (b"\x1f\x8b\x08\x00\x00\x00\x00\x00\x00\xff" + deflated
            + struct.pack("<II", crc32_zeros(header, n_mib), size & 0xFFFFFFFF))


def hdf5_fill_bomb(path: Path, gib: int = 3, key: str = "observations") -> Path:
    """A D4RL-style HDF5 file whose gzip, chunked ``key`` of ``gib`` GiB was never written (about 2 KB: reading it
    materialises the fill value, zeros)."""
    import h5py

    with h5py.File(path, "w") as f:
        f.create_dataset(key, shape=(gib * (1 << 30) // 64, 16), dtype="<f4", chunks=(16384, 16),
                         compression="gzip")
        f.create_dataset("actions", data=np.zeros((4, 2), np.float32))
    return path


def hdf5_chunk_bomb(path: Path, inflated_mib: int = 2048) -> Path:
    """A D4RL-style HDF5 file whose ``observations`` (a 1 MiB float32 dataset of one chunk) holds a gzip stream of
    ``inflated_mib`` MiB of zeros in that chunk: the shape says 1 MiB, libhdf5 inflates it all."""
    import h5py

    with h5py.File(path, "w") as f:
        ds = f.create_dataset("observations", shape=(MIB // 16, 4), dtype="<f4", chunks=(MIB // 16, 4),
                              compression="gzip")
        ds.id.write_direct_chunk((0, 0), deflate_zeros(inflated_mib, wbits=15))
        f.create_dataset("actions", data=np.zeros((4, 2), np.float32))
    return path


def minari_bomb(tmp: Path, monkeypatch: Any, gib: int = 3) -> bytes:
    """A .tar.gz of a real Minari dataset (made by rff_core's to_minari) whose first episode's observations were
    replaced by an unwritten gzip dataset of ``gib`` GiB."""
    import h5py

    from rff_core.data import Episode, TrajectoryDataset, to_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp / "minari"))
    episodes = [Episode(np.zeros((3, 16), np.float32), np.zeros((3, 2), np.float32), np.zeros(3, np.float32),
                        np.zeros((3, 16), np.float32), np.array([False, False, True]), np.zeros(3, bool),
                        id=f"m{k}") for k in range(2)]
    to_minari(TrajectoryDataset.from_episodes("m", "HalfCheetah-v5", episodes), "bomb/m-v0")
    root = tmp / "minari" / "bomb" / "m-v0"
    with h5py.File(root / "data" / "main_data.hdf5", "a") as f:
        del f["episode_0/observations"]
        f["episode_0"].create_dataset("observations", shape=(gib * (1 << 30) // 64, 16), dtype="<f4",
                                      chunks=(16384, 16), compression="gzip")
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        tf.add(root, arcname="m-v0")
    return buf.getvalue()
