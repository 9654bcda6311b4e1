"""One trajectory (episode) and its per-trajectory labels.

An :class:`Episode` holds the six transition arrays of one trajectory plus the labels that a deletion
request can select on (``id``, ``task``, ``source``, ``tags``) and free-form JSON ``extra``.  A
:class:`TrajectoryInfo` is the array-free description of one trajectory inside a
:class:`~rff_core.data.dataset.TrajectoryDataset` (labels + length + content hash).
"""

from __future__ import annotations

import copy
import json
import numbers
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rff_core.data.errors import DatasetError
from rff_core.data.hashing import trajectory_content_hash

__all__ = ["Episode", "TrajectoryInfo"]


# --------------------------------------------------------------------------------------------------
# validation helpers (shared with the dataset, which validates its contiguous arrays the same way)
# --------------------------------------------------------------------------------------------------


def _readonly(a: np.ndarray) -> np.ndarray:
    """A read-only *view* (never flips the flag of an array the caller owns)."""
    v = a.view()
    v.flags.writeable = False
    return v


def as_float_array(x: Any, name: str, ndim: int, *, what: str = "episode") -> np.ndarray:
    """``x`` as float32 of exactly ``ndim`` dims (rewards given as [L, 1] are accepted as [L])."""
    try:
        a = np.asarray(x)
    except Exception as e:  # pragma: no cover - exotic inputs
        raise DatasetError(f"{what}: {name} cannot be read as an array: {e}") from e
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == np.bool_):
        raise DatasetError(f"{what}: {name} must be numeric, got dtype {a.dtype}")
    if ndim == 1 and a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    if a.ndim != ndim:
        want = "[L]" if ndim == 1 else "[L, dim]"
        raise DatasetError(f"{what}: {name} must have shape {want}, got shape {a.shape}")
    if a.dtype != np.float32:
        with np.errstate(over="ignore"):
            a = a.astype(np.float32)
    if a.size and not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a.reshape(a.shape[0], -1)))[0, 0]
        raise DatasetError(f"{what}: {name} holds non-finite values (first at step {int(bad)})")
    return a


def as_bool_array(x: Any, name: str, *, what: str = "episode") -> np.ndarray:
    """``x`` as a 1-D bool array; numeric input must hold only 0 and 1."""
    a = np.asarray(x)
    if a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    if a.ndim != 1:
        raise DatasetError(f"{what}: {name} must have shape [L], got shape {a.shape}")
    if a.dtype == np.bool_:
        return a
    if a.dtype == object or not np.issubdtype(a.dtype, np.number):
        raise DatasetError(f"{what}: {name} must be bool or 0/1 numbers, got dtype {a.dtype}")
    if a.size and not np.isin(a, (0, 1)).all():
        raise DatasetError(f"{what}: {name} must hold only 0/1 (or bool) values")
    return a.astype(np.bool_)


def check_json(value: Any, name: str) -> Any:
    """``value`` after a JSON round trip: a deep copy, exactly what a saved-and-loaded copy will hold
    (tuples become lists, keys must be str)."""
    if isinstance(value, Mapping):
        bad = [k for k in value if not isinstance(k, str)]
        if bad:
            raise DatasetError(f"{name} must have str keys, got {bad[:5]!r}")
    try:
        text = json.dumps(value, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{name} must be JSON-serialisable (no NaN/inf): {e}") from e
    return json.loads(text)


def normalize_task(task: Any, *, what: str = "episode") -> int | None:
    if task is None:
        return None
    if isinstance(task, bool) or not isinstance(task, numbers.Integral):
        raise DatasetError(f"{what}: task must be an int or None, got {task!r}")
    return int(task)


def normalize_tags(tags: Any, *, what: str = "episode") -> tuple[str, ...]:
    if isinstance(tags, str):
        raise DatasetError(f"{what}: tags must be a sequence of str, not a single str ({tags!r})")
    if not isinstance(tags, Iterable):
        raise DatasetError(f"{what}: tags must be a sequence of str, got {tags!r}")
    out = tuple(tags)
    for t in out:
        if not isinstance(t, str) or not t:
            raise DatasetError(f"{what}: every tag must be a non-empty str, got {t!r}")
    return out


def normalize_id(traj_id: Any, *, what: str = "episode", allow_none: bool = True) -> str | None:
    if traj_id is None and allow_none:
        return None
    if not isinstance(traj_id, str) or not traj_id:
        raise DatasetError(f"{what}: trajectory id must be a non-empty str, got {traj_id!r}")
    return traj_id


def normalize_source(source: Any, *, what: str = "episode") -> str:
    if not isinstance(source, str) or not source:
        raise DatasetError(f"{what}: source must be a non-empty str, got {source!r}")
    return source


def normalize_extra(extra: Any, *, what: str = "episode") -> dict[str, Any]:
    if extra is None:
        return {}
    if not isinstance(extra, Mapping):
        raise DatasetError(f"{what}: extra must be a mapping, got {type(extra).__name__}")
    if not all(isinstance(k, str) for k in extra):
        raise DatasetError(f"{what}: extra keys must be str")
    return check_json(dict(extra), f"{what}: extra")


# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Episode:
    """One trajectory: ``L`` transitions ``(o_t, a_t, r_t, o_{t+1}, terminal_t, timeout_t)``.

    Arrays are cast on construction (float32 for the first four, bool for the flags) and exposed as
    read-only views; construction fails with :class:`DatasetError` on a wrong rank, mismatched lengths
    or dims, ``L == 0``, or a NaN/inf.  ``timeouts`` marks time-limit truncation, which is *not* a
    terminal (the sampler bootstraps through it).

    ``id`` is the stable name a deletion request uses; ``None`` lets the dataset generate one.
    ``extra`` must be JSON-serialisable (it is stored in every on-disk manifest); it is deep-copied.

    ``Episode`` compares by identity (arrays make ``==`` ambiguous); use :meth:`equals`.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    id: str | None = None
    task: int | None = None
    source: str = "unknown"
    tags: tuple[str, ...] = ()
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        what = f"episode {self.id!r}" if isinstance(self.id, str) else "episode"
        obs = as_float_array(self.observations, "observations", 2, what=what)
        act = as_float_array(self.actions, "actions", 2, what=what)
        rew = as_float_array(self.rewards, "rewards", 1, what=what)
        nxt = as_float_array(self.next_observations, "next_observations", 2, what=what)
        term = as_bool_array(self.terminals, "terminals", what=what)
        tout = as_bool_array(self.timeouts, "timeouts", what=what)
        lengths = {
            "observations": obs.shape[0],
            "actions": act.shape[0],
            "rewards": rew.shape[0],
            "next_observations": nxt.shape[0],
            "terminals": term.shape[0],
            "timeouts": tout.shape[0],
        }
        if len(set(lengths.values())) != 1:
            detail = ", ".join(f"{k}={v}" for k, v in lengths.items())
            raise DatasetError(f"{what}: arrays have mismatched lengths ({detail})")
        if obs.shape[0] == 0:
            raise DatasetError(f"{what}: an episode needs at least one transition (L == 0)")
        if nxt.shape[1] != obs.shape[1]:
            raise DatasetError(
                f"{what}: next_observations dim {nxt.shape[1]} != observations dim {obs.shape[1]}"
            )
        if obs.shape[1] == 0 or act.shape[1] == 0:
            raise DatasetError(
                f"{what}: obs_dim and act_dim must be >= 1, got {obs.shape[1]}, {act.shape[1]}"
            )
        set_ = object.__setattr__
        set_(self, "observations", _readonly(obs))
        set_(self, "actions", _readonly(act))
        set_(self, "rewards", _readonly(rew))
        set_(self, "next_observations", _readonly(nxt))
        set_(self, "terminals", _readonly(term))
        set_(self, "timeouts", _readonly(tout))
        set_(self, "id", normalize_id(self.id, what=what))
        set_(self, "task", normalize_task(self.task, what=what))
        set_(self, "source", normalize_source(self.source, what=what))
        set_(self, "tags", normalize_tags(self.tags, what=what))
        set_(self, "extra", normalize_extra(self.extra, what=what))

    # ----------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def length(self) -> int:
        return len(self)

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[1])

    @property
    def episode_return(self) -> float:
        """Undiscounted return (sum of rewards, accumulated in float64)."""
        return float(self.rewards.sum(dtype=np.float64))

    def arrays(self) -> tuple[np.ndarray, ...]:
        """The six arrays in :data:`~rff_core.data.hashing.FIELD_ORDER`."""
        return (
            self.observations,
            self.actions,
            self.rewards,
            self.next_observations,
            self.terminals,
            self.timeouts,
        )

    def content_hash(self) -> str:
        """Same value as ``TrajectoryDataset.content_hash(id)`` once this episode is in a dataset."""
        return trajectory_content_hash(*self.arrays())

    def replace(self, **changes: Any) -> Episode:
        """A copy with some fields changed (re-validated)."""
        kw = {
            "observations": self.observations,
            "actions": self.actions,
            "rewards": self.rewards,
            "next_observations": self.next_observations,
            "terminals": self.terminals,
            "timeouts": self.timeouts,
            "id": self.id,
            "task": self.task,
            "source": self.source,
            "tags": self.tags,
            "extra": self.extra,
        }
        kw.update(changes)
        return Episode(**kw)

    def equals(self, other: object) -> bool:
        """Bit-exact equality of arrays and labels."""
        if not isinstance(other, Episode):
            return False
        return (
            self.id == other.id
            and self.task == other.task
            and self.source == other.source
            and self.tags == other.tags
            and dict(self.extra) == dict(other.extra)
            and all(np.array_equal(a, b) for a, b in zip(self.arrays(), other.arrays(), strict=True))
        )

    def __repr__(self) -> str:
        return (
            f"Episode(id={self.id!r}, length={len(self)}, obs_dim={self.obs_dim}, act_dim={self.act_dim}, "
            f"task={self.task!r}, source={self.source!r}, tags={self.tags!r})"
        )


@dataclass(frozen=True)
class TrajectoryInfo:
    """Array-free description of one trajectory of a dataset (what selectors and manifests see)."""

    id: str
    task: int | None
    source: str
    tags: tuple[str, ...]
    extra: Mapping[str, Any]
    length: int
    content_hash: str

    def __post_init__(self) -> None:
        what = f"trajectory {self.id!r}"
        set_ = object.__setattr__
        set_(self, "id", normalize_id(self.id, what=what, allow_none=False))
        set_(self, "task", normalize_task(self.task, what=what))
        set_(self, "source", normalize_source(self.source, what=what))
        set_(self, "tags", normalize_tags(self.tags, what=what))
        set_(self, "extra", normalize_extra(self.extra, what=what))
        if isinstance(self.length, bool) or not isinstance(self.length, numbers.Integral) or self.length < 1:
            raise DatasetError(f"{what}: length must be an int >= 1, got {self.length!r}")
        set_(self, "length", int(self.length))
        h = self.content_hash
        if not (isinstance(h, str) and len(h) == 64 and all(c in "0123456789abcdef" for c in h)):
            raise DatasetError(f"{what}: content_hash must be a 64-char lowercase SHA-256 hex, got {h!r}")

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "task": self.task,
            "source": self.source,
            "tags": list(self.tags),
            "extra": copy.deepcopy(dict(self.extra)),
            "length": self.length,
            "content_hash": self.content_hash,
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> TrajectoryInfo:
        try:
            return cls(
                id=d["id"],
                task=d.get("task"),
                source=d.get("source", "unknown"),
                tags=tuple(d.get("tags", ())),
                extra=d.get("extra") or {},
                length=d["length"],
                content_hash=d["content_hash"],
            )
        except KeyError as e:
            raise DatasetError(f"trajectory entry lacks the key {e.args[0]!r}: {dict(d)!r}") from e
