"""Exceptions raised by :mod:`rff_core.data`.

Every error of the package derives from :class:`DatasetError`, so callers (the deletion service above all)
can catch one type.  The errors that are about trajectory IDs carry the offending IDs in ``.ids`` and
name them in their message, because a "right to be forgotten" request that names an ID the dataset does
not hold must be answered with exactly which IDs were wrong.
"""

from __future__ import annotations

from collections.abc import Iterable

__all__ = [
    "DatasetError",
    "DatasetIntegrityError",
    "DecodedSizeError",
    "DuplicateTrajectoryError",
    "UnknownTrajectoryError",
    "format_id_list",
]

_MAX_LISTED = 20


def format_id_list(ids: Iterable[str], limit: int = _MAX_LISTED) -> str:
    """``'a', 'b', 'c'`` for the first ``limit`` IDs, then ``and N more``."""
    ids = list(ids)
    shown = ", ".join(repr(i) for i in ids[:limit])
    if len(ids) > limit:
        shown += f" and {len(ids) - limit} more"
    return shown


class DatasetError(Exception):
    """Base class of every error raised by :mod:`rff_core.data`."""


class UnknownTrajectoryError(DatasetError, KeyError):
    """One or more trajectory IDs are not in the dataset.

    Subclass of :class:`KeyError` (so ``dataset.info(id)`` behaves like a mapping lookup) and of
    :class:`DatasetError`.  ``.ids`` holds every unknown ID, in request order; the message lists the
    first 20 and says how many more there are.
    """

    def __init__(self, ids: Iterable[str], dataset_name: str | None = None):
        self.ids: tuple[str, ...] = tuple(ids)
        self.dataset_name = dataset_name
        where = f" in dataset {dataset_name!r}" if dataset_name is not None else ""
        noun = "ID" if len(self.ids) == 1 else "IDs"
        self.message = f"{len(self.ids)} unknown trajectory {noun}{where}: {format_id_list(self.ids)}"
        super().__init__(self.message)

    def __str__(self) -> str:  # KeyError.__str__ would repr() the message
        return self.message

    def __reduce__(self):  # picklable across processes (the default would pass the message as ids)
        return (type(self), (self.ids, self.dataset_name))


class DuplicateTrajectoryError(DatasetError, ValueError):
    """A trajectory ID occurs more than once (in a dataset being built, or in a request).

    ``.ids`` holds every duplicated ID once, in order of first occurrence.
    """

    def __init__(self, ids: Iterable[str], context: str = "trajectory IDs"):
        self.ids: tuple[str, ...] = tuple(ids)
        self.context = context
        noun = "ID" if len(self.ids) == 1 else "IDs"
        self.message = f"duplicate {context}: {len(self.ids)} {noun} occur more than once: " + format_id_list(
            self.ids, limit=len(self.ids)
        )
        super().__init__(self.message)

    def __str__(self) -> str:
        return self.message

    def __reduce__(self):
        return (type(self), (self.ids, self.context))


class DatasetIntegrityError(DatasetError):
    """Stored data does not match its manifest (a file hash, a trajectory content hash, a shape...).

    ``.path`` names the offending file where there is one, ``.trajectory_ids`` the offending
    trajectories where the check was per trajectory.
    """

    def __init__(self, message: str, *, path: str | None = None, trajectory_ids: Iterable[str] = ()):
        self.path = path
        self.trajectory_ids: tuple[str, ...] = tuple(trajectory_ids)
        self.message = message
        super().__init__(message)

    def __reduce__(self):
        return (_rebuild_integrity_error, (type(self), self.message, self.path, self.trajectory_ids))


def _rebuild_integrity_error(cls, message, path, trajectory_ids):
    return cls(message, path=path, trajectory_ids=trajectory_ids)


def find_duplicates(ids: Iterable[str]) -> list[str]:
    """Each ID occurring more than once, once, in order of first occurrence."""
    seen: set[str] = set()
    dup: dict[str, None] = {}
    for i in ids:
        if i in seen:
            dup[i] = None
        else:
            seen.add(i)
    return list(dup)


class DecodedSizeError(DatasetError):
    """A file's arrays would decode to more than the caller's limit (found from headers, before reading them).

    ``.decoded_bytes`` is what the file's headers declare in all, ``.limit_bytes`` the limit and ``.largest`` the
    biggest single part (``(name, bytes)``), so a message can say where the bytes are.
    """

    def __init__(self, where: str, *, decoded_bytes: int, limit_bytes: int, largest: tuple[str, int],
                 complete: bool = True):
        self.where = where
        self.decoded_bytes = decoded_bytes
        self.limit_bytes = limit_bytes
        self.largest = largest
        self.complete = complete
        """False when ``decoded_bytes`` is a lower bound (the headers were read only up to the limit)."""
        amount = f"{decoded_bytes} bytes" if complete else f"at least {decoded_bytes} bytes"
        self.message = (f"{where} decodes to {amount} (the largest part, {largest[0]!r}, to {largest[1]} bytes), "
                        f"over the limit of {limit_bytes} bytes")
        super().__init__(self.message)

    def __reduce__(self):
        return (_rebuild_decoded_size_error,
                (self.where, self.decoded_bytes, self.limit_bytes, self.largest, self.complete))


def _rebuild_decoded_size_error(where, decoded_bytes, limit_bytes, largest, complete):
    return DecodedSizeError(where, decoded_bytes=decoded_bytes, limit_bytes=limit_bytes, largest=tuple(largest),
                            complete=complete)
