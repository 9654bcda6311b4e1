"""Decoded-size limits: how many bytes a dataset file's arrays take once read, found from its headers alone.

A few kilobytes of deflate, or an HDF5 dataset whose chunks were never written (read back as fill values), can
stand for gigabytes of zeros, and reading such a file to find out is the attack. The functions here read
metadata only — each NPZ member's zip entry and ``.npy`` header, each HDF5 dataset's shape, type, layout, filters
and chunk index — and :func:`enforce_limit` raises :class:`DecodedSizeError` when what a reader would
materialise exceeds the limit, before any array is read. The readers (:func:`~rff_core.data.formats.from_npz`,
:func:`~rff_core.data.formats.from_d4rl_hdf5`, :func:`~rff_core.data.formats.from_minari`) call them when given
``max_decoded_bytes``.

HDF5 needs one more step. libhdf5's deflate filter inflates a stored chunk for as long as its stream runs,
growing its buffer, whatever size the chunk is declared to have: a chunk declared as 1 MiB can hold a stream of
1 GiB, which no shape shows (measured: a 0.5 MB file took a reader to 557 MB before libhdf5 failed the read).
:func:`check_hdf5` therefore inflates every stored chunk of a deflate-filtered dataset first, into a buffer
bounded by the chunk's declared size, and refuses a chunk that runs past it (this costs one extra inflate pass
over the compressed data). Filters it cannot bound that way — anything but deflate (gzip), shuffle and fletcher32:
LZF, szip, plugins — are refused, and so are external links, external storage and virtual datasets, whose data
would come from other files on the reading machine.
"""

from __future__ import annotations

import math
import os
import zipfile
import zlib
from collections.abc import Iterable, Mapping
from typing import IO, Any

import numpy as np

from rff_core.data.errors import DatasetError, DatasetIntegrityError, DecodedSizeError

__all__ = ["MAX_NPZ_MEMBERS", "check_hdf5", "enforce_limit", "npy_header", "npz_decoded_bytes"]

MAX_NPZ_MEMBERS = 256
"""Most members an NPZ may hold (a dataset has fewer than ten; every member is read)."""

_DEFLATE, _SHUFFLE, _FLETCHER32 = 1, 2, 3
_FILTER_NAMES = {_DEFLATE: "gzip", _SHUFFLE: "shuffle", _FLETCHER32: "fletcher32"}
_VLEN_DISK_ITEM = 64
"""Upper bound of one variable-length element (string, sequence, reference) as stored in a chunk."""


def enforce_limit(where: str, parts: Mapping[str, int], limit: int | None, *, complete: bool = True) -> int:
    """The total of ``parts`` (bytes per array or file); :class:`DecodedSizeError` when it exceeds ``limit``.

    ``complete=False`` says ``parts`` stops at the first part past the limit (the total is then a lower bound).
    """
    total = sum(parts.values())
    if limit is not None and total > limit:
        largest = max(parts.items(), key=lambda kv: kv[1])
        raise DecodedSizeError(where, decoded_bytes=total, limit_bytes=limit, largest=largest, complete=complete)
    return total


def npy_header(fp: IO[bytes]) -> tuple[tuple[int, ...], np.dtype[Any], int]:
    """``(shape, dtype, header_length)`` of the ``.npy`` stream at ``fp``'s position, reading only its header."""
    start = fp.tell()
    version = np.lib.format.read_magic(fp)
    if version == (1, 0):
        shape, _, dtype = np.lib.format.read_array_header_1_0(fp)
    elif version in ((2, 0), (3, 0)):  # 3.0 differs from 2.0 only in the encoding of field names
        shape, _, dtype = np.lib.format.read_array_header_2_0(fp)
    else:  # pragma: no cover - read_magic refuses other versions itself
        raise ValueError(f"unsupported .npy format version {version}")
    return tuple(int(n) for n in shape), dtype, fp.tell() - start


def npz_decoded_bytes(path: str | os.PathLike[str]) -> dict[str, int]:
    """Bytes each member of the NPZ at ``path`` decodes to (``np.load`` reads every one), from headers only.

    Keys are member names. A member holding a ``.npy`` (by its magic, whatever its name) counts its array
    (shape × itemsize, from its header); any other member its uncompressed size. :class:`DatasetIntegrityError`
    for a file that is not a zip, holds more than :data:`MAX_NPZ_MEMBERS` members, or a ``.npy`` member whose
    header declares more data than the member holds.
    """
    where = str(path)
    parts: dict[str, int] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            infos = [i for i in zf.infolist() if not i.is_dir()]
            if len(infos) > MAX_NPZ_MEMBERS:
                raise DatasetIntegrityError(f"{where}: the NPZ holds {len(infos)} members; at most "
                                            f"{MAX_NPZ_MEMBERS} are read", path=where)
            for info in infos:
                with zf.open(info) as fp:  # opening checks the member's local header against the directory
                    is_npy = fp.read(len(np.lib.format.MAGIC_PREFIX)) == np.lib.format.MAGIC_PREFIX
                if not is_npy:  # np.load returns such a member's bytes as they are
                    parts[info.filename] = info.file_size
                    continue
                with zf.open(info) as fp:  # np.load parses any member holding a .npy, whatever its name
                    shape, dtype, header = npy_header(fp)
                nbytes = math.prod(shape) * dtype.itemsize
                if header + nbytes > info.file_size:
                    raise DatasetIntegrityError(
                        f"{where}: member {info.filename!r} declares a {dtype.str} array of shape {list(shape)} "
                        f"({nbytes} bytes) but holds only {max(info.file_size - header, 0)} bytes of data",
                        path=where)
                parts[info.filename] = nbytes
    except DatasetError:
        raise
    except zipfile.BadZipFile as exc:
        raise DatasetIntegrityError(f"{where}: not an .npz (zip) archive: {exc}", path=where) from exc
    except (zipfile.LargeZipFile, zlib.error, EOFError, ValueError, OSError, NotImplementedError,
            RuntimeError) as exc:  # unreadable member, unsupported compression, malformed .npy header
        raise DatasetIntegrityError(f"{where}: cannot be read as .npz: {exc}", path=where) from exc
    return parts


# ------------------------------------------------------------------------------------------------ HDF5
def check_hdf5(f: Any, keys: Iterable[str] | None, limit: int | None, *, where: str,
               also: Mapping[str, int] | None = None) -> int:
    """Check what reading datasets ``keys`` of the open h5py file ``f`` (``None``: every dataset) would decode to.

    Returns the decoded bytes, counting ``also`` (other parts the reader reads, e.g. a metadata file). Refuses
    (:class:`DatasetError`) external links, external storage, virtual datasets and filters other than
    gzip/shuffle/fletcher32; raises :class:`DecodedSizeError` past ``limit`` (shape × itemsize of each dataset, or
    its chunk size where that is larger); then inflates every stored chunk of each deflate-filtered dataset into a
    buffer of its declared size and refuses one that runs past it.
    """
    try:
        return _check_hdf5(f, keys, limit, where=where, also=also)
    except DatasetError:
        raise
    except (OSError, RuntimeError, SystemError, KeyError, TypeError, ValueError) as exc:  # h5py, on a corrupt file
        # (SystemError: an error inside a visit callback comes out of h5py's lock as one)
        raise DatasetIntegrityError(f"{where}: the HDF5 metadata cannot be read: {exc}", path=where) from exc


def _check_hdf5(f: Any, keys: Iterable[str] | None, limit: int | None, *, where: str,
                also: Mapping[str, int] | None) -> int:
    import h5py

    # Any external link anywhere would let a path (through soft links too) lead into another file: refuse them all.
    links: list[str] = []
    f.visititems_links(lambda name, link: links.append(name) if isinstance(link, h5py.ExternalLink) else None)
    if links:
        raise DatasetError(f"{where}: external links are not accepted: {links[:5]}")
    if keys is None:
        found: list[tuple[str, Any]] = []
        f.visititems(lambda name, obj: found.append((name, obj)) if isinstance(obj, h5py.Dataset) else None)
        datasets = found
    else:
        datasets = []
        for key in keys:
            if key in f:
                obj = f[key]
                if not isinstance(obj, h5py.Dataset):  # a group or a committed type where the reader wants data
                    raise DatasetError(f"{where}: {key!r} is not a dataset")
                datasets.append((key, obj))
    plans: list[tuple[str, Any, list[tuple[int, tuple[int, ...]]], int]] = []
    parts: dict[str, int] = dict(also or {})
    for name, ds in datasets:
        if ds.is_virtual or ds.external:
            raise DatasetError(f"{where}: {name!r} is a virtual or externally stored dataset, which is not accepted")
        item = max(ds.dtype.itemsize, ds.id.get_type().get_size())
        if ds.dtype.hasobject:
            item = max(item, _VLEN_DISK_ITEM)
        count = math.prod(ds.shape) if ds.shape else (0 if ds.shape is None else 1)
        chunk_bytes = math.prod(ds.chunks) * item if ds.chunks else 0
        parts[name] = max(count * item, chunk_bytes)
        plist = ds.id.get_create_plist()
        filters = []
        for i in range(plist.get_nfilters()):
            code, _, values, fname = plist.get_filter(i)
            if code not in _FILTER_NAMES:
                raise DatasetError(f"{where}: {name!r} uses the HDF5 filter {fname.decode(errors='replace')!r} "
                                   f"({code}); only gzip, shuffle and fletcher32 are accepted")
            filters.append((code, tuple(values)))
        if any(code == _DEFLATE for code, _ in filters):
            plans.append((name, ds, filters, chunk_bytes))
    total = enforce_limit(where, parts, limit)
    file_size = f.id.get_filesize()
    for name, ds, filters, chunk_bytes in plans:
        _check_chunks(ds, filters, chunk_bytes + 4 * len(filters), file_size, name=name, where=where)
    return total


def _check_chunks(ds: Any, filters: list[tuple[int, tuple[int, ...]]], bound: int, file_size: int, *,
                  name: str, where: str) -> None:
    def check(info: Any) -> None:
        if info.size > file_size:
            raise DatasetIntegrityError(f"{where}: chunk {info.chunk_offset} of {name!r} claims {info.size} bytes, "
                                        f"more than the file holds", path=where)
        mask, raw = ds.id.read_direct_chunk(info.chunk_offset)
        data = bytes(raw)
        for i in reversed(range(len(filters))):  # reading undoes the filters in reverse order
            if mask & (1 << i):
                continue  # this filter was skipped for this chunk
            if not any(code == _DEFLATE and not mask & (1 << j) for j, (code, _) in enumerate(filters[:i + 1])):
                break  # no inflating left: the rest cannot grow the chunk
            code, values = filters[i]
            if code == _FLETCHER32:
                data = data[:-4]
            elif code == _SHUFFLE:
                data = _unshuffle(data, values[0] if values else ds.dtype.itemsize)
            else:
                data = _inflate(data, bound, chunk=info.chunk_offset, name=name, where=where)

    if hasattr(ds.id, "chunk_iter"):  # h5py >= 3.8 on HDF5 >= 1.12.3: one pass over the chunk index
        ds.id.chunk_iter(check)
    else:  # pragma: no cover - older HDF5
        for i in range(ds.id.get_num_chunks()):
            check(ds.id.get_chunk_info(i))


def _unshuffle(data: bytes, element: int) -> bytes:
    n = len(data) // element if element > 1 else 0
    if n == 0:
        return data
    body = np.frombuffer(data, dtype=np.uint8, count=n * element).reshape(element, n).T.tobytes()
    return body + data[n * element:]


def _inflate(data: bytes, bound: int, *, chunk: tuple[int, ...], name: str, where: str) -> bytes:
    inflater = zlib.decompressobj()
    try:
        out = inflater.decompress(data, bound + 1)
    except zlib.error as exc:
        raise DatasetIntegrityError(f"{where}: chunk {chunk} of {name!r} is not a valid gzip stream: {exc}",
                                    path=where) from exc
    if len(out) > bound or inflater.unconsumed_tail:
        raise DatasetIntegrityError(
            f"{where}: chunk {chunk} of {name!r} inflates past its declared size of {bound} bytes (a decompression "
            "bomb)", path=where)
    return out
