"""Trajectory dataset with stable per-trajectory IDs.

A :class:`TrajectoryDataset` stores all transitions contiguously (one array per field) and cuts them
into trajectories with ``boundaries`` (int64, ``[n_trajectories + 1]``, ``boundaries[0] == 0``,
``boundaries[-1] == num_transitions``): trajectory ``i`` is rows ``boundaries[i]:boundaries[i+1]``.
Every trajectory has a string ID, unique in the dataset, that a "right to be forgotten" request names;
:meth:`TrajectoryDataset.forget_retain` turns such a request into the forget and retain datasets.

Datasets are immutable: the arrays are read-only and every operation returns a new dataset.  Views
(``subset``, ``without``, ``forget_retain``, ``split_holdout``) keep the dataset order of the
trajectories they keep, their IDs and labels and their content hashes.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from rff_core.data.episode import (
    Episode,
    TrajectoryInfo,
    _readonly,
    as_bool_array,
    as_float_array,
    check_json,
    normalize_extra,
    normalize_id,
    normalize_source,
    normalize_tags,
    normalize_task,
)
from rff_core.data.errors import (
    DatasetError,
    DatasetIntegrityError,
    DuplicateTrajectoryError,
    UnknownTrajectoryError,
    find_duplicates,
    format_id_list,
)
from rff_core.data.hashing import FIELD_ORDER, trajectory_content_hash

__all__ = [
    "HOLDOUT_STRATEGIES",
    "ForgetRetainSplit",
    "HoldoutSplit",
    "HoldoutStrategy",
    "Selector",
    "TrajectoryDataset",
    "TransitionArrays",
    "concat",
    "generated_id",
]

Selector = Mapping[str, Any] | Callable[[TrajectoryInfo], bool]
SELECTOR_KEYS = ("id", "task", "source", "tag", "tags", "extra")
_FINGERPRINT_PREFIX = "rff-dataset-fingerprint-v1"


def generated_id(name: str, index: int) -> str:
    """The ID given to a trajectory that has none: ``f"{name}/{index:05d}"``."""
    return f"{name}/{index:05d}"


@dataclass(frozen=True, eq=False)
class TransitionArrays:
    """The six contiguous transition arrays of a dataset (``N`` rows each; no copies are made)."""

    observations: np.ndarray  # [N, obs_dim] float32
    actions: np.ndarray  # [N, act_dim] float32
    rewards: np.ndarray  # [N] float32
    next_observations: np.ndarray  # [N, obs_dim] float32
    terminals: np.ndarray  # [N] bool
    timeouts: np.ndarray  # [N] bool

    def __len__(self) -> int:
        return int(self.rewards.shape[0])

    def as_tuple(self) -> tuple[np.ndarray, ...]:
        return tuple(getattr(self, f) for f in FIELD_ORDER)

    def as_dict(self) -> dict[str, np.ndarray]:
        return {f: getattr(self, f) for f in FIELD_ORDER}

    @classmethod
    def from_mapping(cls, arrays: Mapping[str, Any]) -> TransitionArrays:
        missing = [f for f in FIELD_ORDER if f not in arrays]
        if missing:
            raise DatasetError(f"transition arrays lack the fields {missing}")
        return cls(**{f: arrays[f] for f in FIELD_ORDER})


@dataclass(frozen=True)
class ForgetRetainSplit:
    """The answer to a deletion request: what to forget, what to keep, and the IDs forgotten."""

    forget: TrajectoryDataset
    retain: TrajectoryDataset
    forget_ids: tuple[str, ...]  # dataset order

    @property
    def retain_ids(self) -> tuple[str, ...]:
        return self.retain.ids


HoldoutStrategy = Literal["stratified", "tail", "random"]
HOLDOUT_STRATEGIES: tuple[str, ...] = ("stratified", "tail", "random")


@dataclass(frozen=True)
class HoldoutSplit:
    """A reproducible train / held-out split by trajectory."""

    train: TrajectoryDataset
    holdout: TrajectoryDataset

    @property
    def holdout_ids(self) -> tuple[str, ...]:
        return self.holdout.ids


def _validate_arrays(arrays: TransitionArrays, *, check_values: bool, what: str) -> TransitionArrays:
    """Cast/validate; ``check_values`` also scans for NaN/inf (skipped for already-validated data)."""
    if check_values:
        obs = as_float_array(arrays.observations, "observations", 2, what=what)
        act = as_float_array(arrays.actions, "actions", 2, what=what)
        rew = as_float_array(arrays.rewards, "rewards", 1, what=what)
        nxt = as_float_array(arrays.next_observations, "next_observations", 2, what=what)
        term = as_bool_array(arrays.terminals, "terminals", what=what)
        tout = as_bool_array(arrays.timeouts, "timeouts", what=what)
    else:
        obs, act, rew, nxt, term, tout = (np.asarray(a) for a in arrays.as_tuple())
        want = {
            "observations": (obs, np.float32, 2),
            "actions": (act, np.float32, 2),
            "rewards": (rew, np.float32, 1),
            "next_observations": (nxt, np.float32, 2),
            "terminals": (term, np.bool_, 1),
            "timeouts": (tout, np.bool_, 1),
        }
        for name, (a, dt, nd) in want.items():
            if a.dtype != dt or a.ndim != nd:
                raise DatasetError(
                    f"{what}: {name} must be {np.dtype(dt).name} with {nd} dims, got {a.dtype} {a.shape}"
                )
    lens = {f: a.shape[0] for f, a in zip(FIELD_ORDER, (obs, act, rew, nxt, term, tout), strict=True)}
    if len(set(lens.values())) != 1:
        raise DatasetError(f"{what}: arrays have mismatched lengths ({lens})")
    if nxt.shape[1] != obs.shape[1]:
        raise DatasetError(f"{what}: next_observations dim {nxt.shape[1]} != observations dim {obs.shape[1]}")
    if obs.shape[1] == 0 or act.shape[1] == 0:
        raise DatasetError(f"{what}: obs_dim and act_dim must be >= 1")
    return TransitionArrays(*(_readonly(a) for a in (obs, act, rew, nxt, term, tout)))


def _validate_boundaries(boundaries: Any, n_transitions: int, *, what: str) -> np.ndarray:
    b = np.asarray(boundaries)
    if b.ndim != 1 or b.shape[0] < 1:
        raise DatasetError(f"{what}: boundaries must be 1-D with n_trajectories + 1 entries, got {b.shape}")
    if not np.issubdtype(b.dtype, np.integer):
        raise DatasetError(f"{what}: boundaries must be integers, got dtype {b.dtype}")
    b = b.astype(np.int64)
    if b[0] != 0 or b[-1] != n_transitions:
        raise DatasetError(
            f"{what}: boundaries must start at 0 and end at num_transitions={n_transitions}, "
            f"got {int(b[0])}..{int(b[-1])}"
        )
    if b.shape[0] > 1 and not (np.diff(b) > 0).all():
        bad = int(np.argmin(np.diff(b) > 0))
        raise DatasetError(
            f"{what}: boundaries must be strictly increasing (every trajectory L >= 1); "
            f"trajectory {bad} is empty or negative"
        )
    return _readonly(b)


class TrajectoryDataset:
    """Immutable offline-RL dataset of trajectories with stable string IDs.

    Build one with :meth:`from_episodes` or :meth:`from_arrays`; the constructor itself takes the
    already-assembled parts (arrays, boundaries, infos with content hashes) and validates their
    consistency (not the hashes: see :meth:`verify`).
    """

    def __init__(
        self,
        name: str,
        env_id: str,
        arrays: TransitionArrays | Mapping[str, Any],
        boundaries: Any,
        infos: Sequence[TrajectoryInfo],
        metadata: Mapping[str, Any] | None = None,
        *,
        check_values: bool = True,
    ):
        if not isinstance(name, str) or not name:
            raise DatasetError(f"dataset name must be a non-empty str, got {name!r}")
        if not isinstance(env_id, str) or not env_id:
            raise DatasetError(f"env_id must be a non-empty str, got {env_id!r}")
        what = f"dataset {name!r}"
        if not isinstance(arrays, TransitionArrays):
            arrays = TransitionArrays.from_mapping(arrays)
        self._arrays = _validate_arrays(arrays, check_values=check_values, what=what)
        n = len(self._arrays)
        self._boundaries = _validate_boundaries(boundaries, n, what=what)
        infos = tuple(infos)
        for info in infos:
            if not isinstance(info, TrajectoryInfo):
                raise DatasetError(f"{what}: infos must be TrajectoryInfo, got {type(info).__name__}")
        if len(infos) != self._boundaries.shape[0] - 1:
            raise DatasetError(f"{what}: {len(infos)} infos for {self._boundaries.shape[0] - 1} trajectories")
        lengths = np.diff(self._boundaries)
        wrong = [i.id for i, length in zip(infos, lengths, strict=True) if i.length != int(length)]
        if wrong:
            raise DatasetError(f"{what}: info length disagrees with boundaries for {format_id_list(wrong)}")
        dups = find_duplicates(i.id for i in infos)
        if dups:
            raise DuplicateTrajectoryError(dups, context=f"trajectory IDs in {what}")
        self._infos = infos
        self._index = {info.id: k for k, info in enumerate(infos)}
        self._name = name
        self._env_id = env_id
        self._metadata = check_json(dict(metadata or {}), f"{what}: metadata")
        self._fingerprint: str | None = None

    # ------------------------------------------------------------------------------------------
    # construction
    # ------------------------------------------------------------------------------------------
    @classmethod
    def from_episodes(
        cls,
        name: str,
        env_id: str,
        episodes: Iterable[Episode],
        metadata: Mapping[str, Any] | None = None,
    ) -> TrajectoryDataset:
        """Concatenate episodes; an episode without ID gets ``f"{name}/{index:05d}"`` (its list position).

        Raises :class:`DuplicateTrajectoryError` naming every ID that occurs twice (given or generated).
        """
        episodes = list(episodes)
        if not episodes:
            raise DatasetError("from_episodes needs at least one episode (the dims come from the data)")
        for k, ep in enumerate(episodes):
            if not isinstance(ep, Episode):
                raise DatasetError(f"episode {k} is a {type(ep).__name__}, not an Episode")
        obs_dim, act_dim = episodes[0].obs_dim, episodes[0].act_dim
        bad = [k for k, ep in enumerate(episodes) if (ep.obs_dim, ep.act_dim) != (obs_dim, act_dim)]
        if bad:
            k = bad[0]
            raise DatasetError(
                f"episode {k} ({episodes[k].id!r}) has obs_dim/act_dim "
                f"{episodes[k].obs_dim}/{episodes[k].act_dim}, episode 0 has {obs_dim}/{act_dim} "
                f"({len(bad)} episodes differ)"
            )
        ids = [ep.id if ep.id is not None else generated_id(name, k) for k, ep in enumerate(episodes)]
        dups = find_duplicates(ids)
        if dups:
            raise DuplicateTrajectoryError(dups)
        arrays = TransitionArrays(
            *(np.concatenate([ep.arrays()[f] for ep in episodes]) for f in range(len(FIELD_ORDER)))
        )
        lengths = np.array([len(ep) for ep in episodes], dtype=np.int64)
        boundaries = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        infos = [
            TrajectoryInfo(
                id=i,
                task=ep.task,
                source=ep.source,
                tags=ep.tags,
                extra=ep.extra,
                length=len(ep),
                content_hash=ep.content_hash(),
            )
            for i, ep in zip(ids, episodes, strict=True)
        ]
        return cls(name, env_id, arrays, boundaries, infos, metadata, check_values=False)

    @classmethod
    def from_arrays(
        cls,
        name: str,
        env_id: str,
        *,
        observations: Any,
        actions: Any,
        rewards: Any,
        next_observations: Any,
        terminals: Any,
        timeouts: Any,
        boundaries: Any,
        ids: Sequence[str | None] | None = None,
        tasks: Sequence[int | None] | None = None,
        sources: Sequence[str] | str = "unknown",
        tags: Sequence[Sequence[str]] | None = None,
        extras: Sequence[Mapping[str, Any]] | None = None,
        metadata: Mapping[str, Any] | None = None,
    ) -> TrajectoryDataset:
        """Build from contiguous arrays + boundaries; per-trajectory labels are optional sequences.

        Missing IDs (``ids=None`` or ``None`` entries) are generated as ``f"{name}/{index:05d}"``.
        Content hashes are computed here.
        """
        what = f"dataset {name!r}"
        arrays = _validate_arrays(
            TransitionArrays(observations, actions, rewards, next_observations, terminals, timeouts),
            check_values=True,
            what=what,
        )
        b = _validate_boundaries(boundaries, len(arrays), what=what)
        n = b.shape[0] - 1

        def per_traj(values: Any, label: str, default: Any) -> list[Any]:
            if values is None:
                return [default] * n
            values = list(values)
            if len(values) != n:
                raise DatasetError(f"{what}: {len(values)} {label} for {n} trajectories")
            return values

        id_list = per_traj(ids, "ids", None)
        id_list = [
            generated_id(name, k) if i is None else normalize_id(i, what=what, allow_none=False)
            for k, i in enumerate(id_list)
        ]
        dups = find_duplicates(id_list)
        if dups:
            raise DuplicateTrajectoryError(dups)
        task_list = per_traj(tasks, "tasks", None)
        source_list = [sources] * n if isinstance(sources, str) else per_traj(sources, "sources", "unknown")
        tag_list = per_traj(tags, "tag tuples", ())
        extra_list = per_traj(extras, "extras", {})
        infos = []
        for k in range(n):
            s, e = int(b[k]), int(b[k + 1])
            h = trajectory_content_hash(*(a[s:e] for a in arrays.as_tuple()))
            infos.append(
                TrajectoryInfo(
                    id=id_list[k],
                    task=task_list[k],
                    source=source_list[k],
                    tags=tuple(tag_list[k]),
                    extra=extra_list[k] or {},
                    length=e - s,
                    content_hash=h,
                )
            )
        return cls(name, env_id, arrays, b, infos, metadata, check_values=False)

    @classmethod
    def concat(
        cls,
        datasets: Sequence[TrajectoryDataset],
        *,
        name: str | None = None,
        metadata: Mapping[str, Any] | None = None,
    ) -> TrajectoryDataset:
        """Trajectories of all datasets in order.  Same ``env_id`` and dims required; IDs must be unique
        across them (:class:`DuplicateTrajectoryError` otherwise).  ``name``/``metadata`` default to the
        first dataset's."""
        datasets = list(datasets)
        if not datasets:
            raise DatasetError("concat needs at least one dataset")
        first = datasets[0]
        for d in datasets[1:]:
            if d.env_id != first.env_id:
                raise DatasetError(f"cannot concat env_id {d.env_id!r} with {first.env_id!r}")
            if (d.obs_dim, d.act_dim) != (first.obs_dim, first.act_dim):
                raise DatasetError(
                    f"cannot concat dims {d.obs_dim}/{d.act_dim} ({d.name!r}) with "
                    f"{first.obs_dim}/{first.act_dim} ({first.name!r})"
                )
        infos = [info for d in datasets for info in d.infos]
        dups = find_duplicates(i.id for i in infos)
        if dups:
            raise DuplicateTrajectoryError(dups, context="trajectory IDs across the concatenated datasets")
        arrays = TransitionArrays(
            *(np.concatenate([d._arrays.as_tuple()[f] for d in datasets]) for f in range(len(FIELD_ORDER)))
        )
        lengths = np.concatenate([d.lengths for d in datasets])
        boundaries = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        return cls(
            name or first.name,
            first.env_id,
            arrays,
            boundaries,
            infos,
            first.metadata if metadata is None else metadata,
            check_values=False,
        )

    # ------------------------------------------------------------------------------------------
    # basic properties
    # ------------------------------------------------------------------------------------------
    @property
    def name(self) -> str:
        return self._name

    @property
    def env_id(self) -> str:
        return self._env_id

    @property
    def metadata(self) -> dict[str, Any]:
        """Dataset-level JSON metadata (a fresh deep copy on every access)."""
        return check_json(self._metadata, "metadata")

    @property
    def infos(self) -> tuple[TrajectoryInfo, ...]:
        return self._infos

    @property
    def boundaries(self) -> np.ndarray:
        return self._boundaries

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(i.id for i in self._infos)

    @property
    def num_trajectories(self) -> int:
        return len(self._infos)

    def __len__(self) -> int:
        return len(self._infos)

    @property
    def num_transitions(self) -> int:
        return len(self._arrays)

    @property
    def obs_dim(self) -> int:
        return int(self._arrays.observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self._arrays.actions.shape[1])

    @property
    def lengths(self) -> np.ndarray:
        """int64 ``[n_trajectories]``."""
        return _readonly(np.diff(self._boundaries))

    @property
    def tasks(self) -> tuple[int | None, ...]:
        return tuple(i.task for i in self._infos)

    def __contains__(self, traj_id: object) -> bool:
        return isinstance(traj_id, str) and traj_id in self._index

    def __iter__(self) -> Iterator[str]:
        """Iterates over trajectory IDs (like a mapping)."""
        return iter(self.ids)

    def __repr__(self) -> str:
        return (
            f"TrajectoryDataset(name={self._name!r}, env_id={self._env_id!r}, "
            f"trajectories={self.num_trajectories}, transitions={self.num_transitions}, "
            f"obs_dim={self.obs_dim}, act_dim={self.act_dim})"
        )

    # ------------------------------------------------------------------------------------------
    # per-trajectory access
    # ------------------------------------------------------------------------------------------
    def index_of(self, traj_id: str) -> int:
        """Position of the trajectory in dataset order."""
        try:
            return self._index[traj_id]
        except (KeyError, TypeError):
            raise UnknownTrajectoryError([traj_id], self._name) from None

    def slice_of(self, traj_id: str) -> slice:
        """Rows of the trajectory in the contiguous arrays."""
        k = self.index_of(traj_id)
        return slice(int(self._boundaries[k]), int(self._boundaries[k + 1]))

    def info(self, traj_id: str) -> TrajectoryInfo:
        return self._infos[self.index_of(traj_id)]

    def episode(self, traj_id: str) -> Episode:
        """The trajectory as an :class:`Episode` (arrays are read-only views, not copies)."""
        info = self.info(traj_id)
        sl = self.slice_of(traj_id)
        a = self._arrays
        return Episode(
            a.observations[sl],
            a.actions[sl],
            a.rewards[sl],
            a.next_observations[sl],
            a.terminals[sl],
            a.timeouts[sl],
            id=info.id,
            task=info.task,
            source=info.source,
            tags=info.tags,
            extra=info.extra,
        )

    def episodes(self) -> Iterator[Episode]:
        for i in self.ids:
            yield self.episode(i)

    def transitions(self) -> TransitionArrays:
        """The six contiguous arrays (read-only, no copy)."""
        return self._arrays

    def transition_indices(self, ids: Iterable[str]) -> np.ndarray:
        """int64 row indices (sorted, dataset order) of every transition of the named trajectories."""
        pos = self._positions(ids)
        return self._rows(pos)

    # ------------------------------------------------------------------------------------------
    # hashes
    # ------------------------------------------------------------------------------------------
    def content_hash(self, traj_id: str) -> str:
        """SHA-256 of the trajectory's arrays (see :mod:`rff_core.data.hashing`); position-independent."""
        return self.info(traj_id).content_hash

    def content_hashes(self) -> dict[str, str]:
        return {i.id: i.content_hash for i in self._infos}

    def compute_content_hash(self, traj_id: str) -> str:
        """Recompute the hash from the arrays (``content_hash`` returns the recorded one)."""
        sl = self.slice_of(traj_id)
        return trajectory_content_hash(*(a[sl] for a in self._arrays.as_tuple()))

    def verify(self) -> None:
        """Recompute every content hash; :class:`DatasetIntegrityError` names the trajectories that differ."""
        bad = [i.id for i in self._infos if self.compute_content_hash(i.id) != i.content_hash]
        if bad:
            raise DatasetIntegrityError(
                f"dataset {self._name!r}: content hash mismatch for {len(bad)} trajectories: "
                f"{format_id_list(bad)}",
                trajectory_ids=bad,
            )

    def fingerprint(self) -> str:
        """SHA-256 over env_id and the ordered (id, content hash) pairs: names one dataset version."""
        if self._fingerprint is None:
            doc = {
                "format": _FINGERPRINT_PREFIX,
                "env_id": self._env_id,
                "trajectories": [[i.id, i.content_hash] for i in self._infos],
            }
            text = json.dumps(doc, separators=(",", ":"), ensure_ascii=True)
            self._fingerprint = hashlib.sha256(text.encode("ascii")).hexdigest()
        return self._fingerprint

    # ------------------------------------------------------------------------------------------
    # returns
    # ------------------------------------------------------------------------------------------
    def return_of(self, traj_id: str) -> float:
        """Undiscounted return of one trajectory (float64 accumulation)."""
        return float(self._arrays.rewards[self.slice_of(traj_id)].sum(dtype=np.float64))

    def returns_array(self) -> np.ndarray:
        """float64 ``[n_trajectories]`` undiscounted returns in dataset order."""
        if self.num_trajectories == 0:
            return np.zeros(0, dtype=np.float64)
        r = self._arrays.rewards.astype(np.float64)
        return np.add.reduceat(r, self._boundaries[:-1])

    def returns(self) -> dict[str, float]:
        """``{id: undiscounted return}`` in dataset order."""
        return {i: float(v) for i, v in zip(self.ids, self.returns_array(), strict=True)}

    def task_return_ranges(self) -> dict[int, tuple[float, float]]:
        """``{task: (min return, max return)}`` over trajectories with a task, sorted by task."""
        out: dict[int, list[float]] = {}
        for info, ret in zip(self._infos, self.returns_array(), strict=True):
            if info.task is not None:
                out.setdefault(info.task, []).append(float(ret))
        return {t: (min(v), max(v)) for t, v in sorted(out.items())}

    # ------------------------------------------------------------------------------------------
    # views
    # ------------------------------------------------------------------------------------------
    def _positions(self, ids: Iterable[str], *, what: str = "trajectory IDs in the request") -> np.ndarray:
        """Sorted positions of ``ids``; unknown -> UnknownTrajectoryError, repeated -> Duplicate..."""
        if isinstance(ids, str):
            ids = [ids]
        ids = list(ids)
        for i in ids:
            if not isinstance(i, str):
                raise DatasetError(f"trajectory IDs must be str, got {i!r} ({type(i).__name__})")
        dups = find_duplicates(ids)
        if dups:
            raise DuplicateTrajectoryError(dups, context=what)
        unknown = [i for i in ids if i not in self._index]
        if unknown:
            raise UnknownTrajectoryError(unknown, self._name)
        return np.array(sorted(self._index[i] for i in ids), dtype=np.int64)

    def _rows(self, pos: np.ndarray) -> np.ndarray:
        starts = self._boundaries[pos]
        lens = self._boundaries[pos + 1] - starts
        total = int(lens.sum())
        if total == 0:
            return np.zeros(0, dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(lens)[:-1]])
        return np.repeat(starts - offsets, lens) + np.arange(total, dtype=np.int64)

    def _take(self, pos: np.ndarray, name: str | None = None) -> TrajectoryDataset:
        pos = np.asarray(pos, dtype=np.int64)
        rows = self._rows(pos)
        arrays = TransitionArrays(*(np.ascontiguousarray(a[rows]) for a in self._arrays.as_tuple()))
        lens = self._boundaries[pos + 1] - self._boundaries[pos]
        boundaries = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
        infos = [self._infos[int(k)] for k in pos]
        return TrajectoryDataset(
            name or self._name, self._env_id, arrays, boundaries, infos, self._metadata, check_values=False
        )

    def subset(self, ids: Iterable[str], *, name: str | None = None) -> TrajectoryDataset:
        """The named trajectories, in *dataset* order (not request order)."""
        return self._take(self._positions(ids), name)

    def without(self, ids: Iterable[str], *, name: str | None = None) -> TrajectoryDataset:
        """Every trajectory except the named ones (which must all exist)."""
        drop = self._positions(ids)
        keep = np.setdiff1d(np.arange(self.num_trajectories, dtype=np.int64), drop, assume_unique=True)
        return self._take(keep, name)

    def select_ids(self, where: Selector) -> tuple[str, ...]:
        """IDs (dataset order) of the trajectories matching ``where``; may be empty.

        ``where`` is a callable ``TrajectoryInfo -> bool`` or a mapping whose items must all hold:

        * ``"id"``, ``"task"``, ``"source"``: equality; a list/tuple/set value means "any of".
        * ``"tag"``: the trajectory has that tag (a list/tuple/set value: any of them).
        * ``"tags"``: the trajectory has all of these tags.
        * ``"extra"``: a mapping; each of its items must equal the trajectory's ``extra`` item.
        """
        return tuple(i.id for i in self._infos if _matcher(where)(i))

    def forget_retain(
        self, ids: Iterable[str] | None = None, where: Selector | None = None
    ) -> ForgetRetainSplit:
        """Split into the trajectories to forget (named by ``ids`` or matched by ``where``) and the rest.

        Exactly one of ``ids``/``where``.  Unknown IDs raise :class:`UnknownTrajectoryError` (listing
        them), repeated IDs :class:`DuplicateTrajectoryError`, an empty request or a selector matching
        nothing a :class:`DatasetError`.  Both parts keep dataset order; together they partition the
        dataset.
        """
        if (ids is None) == (where is None):
            raise DatasetError("forget_retain needs exactly one of ids= or where=")
        if ids is not None:
            pos = self._positions(ids)
            if pos.size == 0:
                raise DatasetError("the deletion request names no trajectory (empty ids)")
        else:
            match = _matcher(where)
            pos = np.array([k for k, i in enumerate(self._infos) if match(i)], dtype=np.int64)
            if pos.size == 0:
                raise DatasetError(
                    f"selector {_describe(where)} matches no trajectory of dataset {self._name!r} "
                    f"({self.num_trajectories} trajectories)"
                )
        keep = np.setdiff1d(np.arange(self.num_trajectories, dtype=np.int64), pos, assume_unique=True)
        forget = self._take(pos)
        return ForgetRetainSplit(forget=forget, retain=self._take(keep), forget_ids=forget.ids)

    def split_holdout(
        self,
        fraction: float = 0.1,
        seed: int = 0,
        *,
        strategy: HoldoutStrategy = "stratified",
        stratify_by: Literal["task"] | None = None,
    ) -> HoldoutSplit:
        """Hold out ``fraction`` of the trajectories (deterministic; train and holdout partition the data).

        * ``strategy="stratified"`` (default): a seeded draw within strata of source policy, task and return
          decile that does not depend on dataset order (:mod:`rff_core.data.strata`); ``stratify_by`` is
          implied (the task is part of every stratum).
        * ``strategy="tail"``: the *last* ``k`` trajectories in dataset order are held out (as TrajDeleter
          keeps its last 10%); ``seed`` is unused. Kept by name for old runs: on a file sorted by source it
          holds out one source only.
        * ``strategy="random"``: ``np.random.default_rng(seed).permutation`` picks them.
        * ``stratify_by="task"`` (tail and random): the rule is applied within each task (trajectories without
          a task form one more group); groups are visited in ascending task order, ``None`` last.

        ``k = ceil(n * fraction)``, clipped to ``[1, n - 1]`` when ``fraction > 0`` and the group has
        ``n >= 2`` trajectories; a group of one trajectory keeps it for training.  Both parts keep
        dataset order.
        """
        if not (0.0 <= float(fraction) < 1.0):
            raise DatasetError(f"fraction must be in [0, 1), got {fraction!r}")
        if strategy not in HOLDOUT_STRATEGIES:
            raise DatasetError(f"strategy must be one of {', '.join(HOLDOUT_STRATEGIES)}, got {strategy!r}")
        if stratify_by not in (None, "task"):
            raise DatasetError(f"stratify_by must be None or 'task', got {stratify_by!r}")
        n = self.num_trajectories
        if strategy == "stratified":
            from rff_core.data.strata import stratified_choice

            held_ids = set(stratified_choice(self, _holdout_count(n, float(fraction)), seed=seed, salt="holdout"))
            hold = np.array([k for k, i in enumerate(self.ids) if i in held_ids], dtype=np.int64)
            train = np.setdiff1d(np.arange(n, dtype=np.int64), hold, assume_unique=True)
            return HoldoutSplit(train=self._take(train), holdout=self._take(hold))
        if stratify_by is None:
            groups = [np.arange(n, dtype=np.int64)]
        else:
            by_task: dict[int | None, list[int]] = {}
            for k, info in enumerate(self._infos):
                by_task.setdefault(info.task, []).append(k)
            order = sorted(by_task, key=lambda t: (t is None, t if t is not None else 0))
            groups = [np.array(by_task[t], dtype=np.int64) for t in order]
        rng = np.random.default_rng(seed)
        held: list[np.ndarray] = []
        for g in groups:
            k = _holdout_count(len(g), float(fraction))
            if k == 0:
                continue
            if strategy == "tail":
                held.append(g[len(g) - k :])
            else:
                held.append(g[rng.permutation(len(g))[:k]])
        hold = np.sort(np.concatenate(held)) if held else np.zeros(0, dtype=np.int64)
        train = np.setdiff1d(np.arange(n, dtype=np.int64), hold, assume_unique=True)
        return HoldoutSplit(train=self._take(train), holdout=self._take(hold))

    # ------------------------------------------------------------------------------------------
    # comparison, persistence
    # ------------------------------------------------------------------------------------------
    def equals(self, other: object) -> bool:
        """Bit-exact equality of arrays, boundaries, labels, name, env_id and metadata."""
        if not isinstance(other, TrajectoryDataset):
            return False
        return (
            self._name == other._name
            and self._env_id == other._env_id
            and self._metadata == other._metadata
            and self._infos == other._infos
            and np.array_equal(self._boundaries, other._boundaries)
            and all(
                a.dtype == b.dtype and np.array_equal(a, b)
                for a, b in zip(self._arrays.as_tuple(), other._arrays.as_tuple(), strict=True)
            )
        )

    def with_name(self, name: str) -> TrajectoryDataset:
        return TrajectoryDataset(
            name,
            self._env_id,
            self._arrays,
            self._boundaries,
            self._infos,
            self._metadata,
            check_values=False,
        )

    def with_env_id(self, env_id: str) -> TrajectoryDataset:
        """The same trajectories labelled with another environment (the fingerprint changes with it)."""
        return TrajectoryDataset(
            self._name,
            env_id,
            self._arrays,
            self._boundaries,
            self._infos,
            self._metadata,
            check_values=False,
        )

    def with_metadata(self, metadata: Mapping[str, Any]) -> TrajectoryDataset:
        return TrajectoryDataset(
            self._name,
            self._env_id,
            self._arrays,
            self._boundaries,
            self._infos,
            metadata,
            check_values=False,
        )

    def save(self, path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
        """Native on-disk format (see :mod:`rff_core.data.native`), written atomically; returns the path."""
        from rff_core.data import native

        return native.save(self, path, overwrite=overwrite)

    @classmethod
    def load(
        cls, path: str | os.PathLike[str], *, verify: bool = True, mmap: bool = False
    ) -> TrajectoryDataset:
        from rff_core.data import native

        return native.load(path, verify=verify, mmap=mmap)


def concat(
    datasets: Sequence[TrajectoryDataset],
    *,
    name: str | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> TrajectoryDataset:
    """Function form of :meth:`TrajectoryDataset.concat`."""
    return TrajectoryDataset.concat(datasets, name=name, metadata=metadata)


# ----------------------------------------------------------------------------------------------
# selectors and holdout helpers
# ----------------------------------------------------------------------------------------------
def _holdout_count(n: int, fraction: float) -> int:
    if n < 2 or fraction <= 0.0:
        return 0
    k = math.ceil(n * fraction - 1e-9)
    return min(max(k, 1), n - 1)


def _as_choice(value: Any) -> tuple[Any, ...] | None:
    if isinstance(value, list | tuple | set | frozenset):
        return tuple(value)
    return None


def _describe(where: Any) -> str:
    if callable(where) and not isinstance(where, Mapping):
        return f"callable {getattr(where, '__name__', repr(where))}"
    return repr(dict(where))


def _matcher(where: Any) -> Callable[[TrajectoryInfo], bool]:
    if isinstance(where, Mapping):
        if not where:
            raise DatasetError("an empty selector would match every trajectory; name at least one key")
        unknown = [k for k in where if k not in SELECTOR_KEYS]
        if unknown:
            raise DatasetError(f"unknown selector keys {unknown}; allowed: {list(SELECTOR_KEYS)}")
        tests: list[Callable[[TrajectoryInfo], bool]] = []
        for key, value in where.items():
            tests.append(_key_test(key, value))
        return lambda info: all(t(info) for t in tests)
    if callable(where):
        fn = where

        def call(info: TrajectoryInfo) -> bool:
            out = fn(info)
            if not isinstance(out, bool | np.bool_):
                raise DatasetError(f"selector callable must return bool, got {type(out).__name__}")
            return bool(out)

        return call
    raise DatasetError(f"where must be a mapping or a callable, got {type(where).__name__}")


def _key_test(key: str, value: Any) -> Callable[[TrajectoryInfo], bool]:
    choice = _as_choice(value)
    if key in ("id", "task", "source"):
        if key == "task":
            vals = choice if choice is not None else (value,)
            for v in vals:
                normalize_task(v, what="selector")
        elif key == "id":
            for v in choice if choice is not None else (value,):
                normalize_id(v, what="selector", allow_none=False)
        else:
            for v in choice if choice is not None else (value,):
                normalize_source(v, what="selector")
        if choice is not None:
            allowed = set(choice)
            return lambda info: getattr(info, key) in allowed
        return lambda info: getattr(info, key) == value
    if key == "tag":
        wanted = normalize_tags(choice if choice is not None else (value,), what="selector")
        return lambda info: any(t in info.tags for t in wanted)
    if key == "tags":
        if choice is None:
            raise DatasetError(
                "selector 'tags' takes a list of tags (all must be present); use 'tag' for one"
            )
        wanted = normalize_tags(choice, what="selector")
        return lambda info: all(t in info.tags for t in wanted)
    # key == "extra"
    if not isinstance(value, Mapping) or not value:
        raise DatasetError("selector 'extra' takes a non-empty mapping of extra-key -> value")
    items = dict(normalize_extra(value, what="selector"))
    sentinel = object()
    return lambda info: all(info.extra.get(k, sentinel) == v for k, v in items.items())
