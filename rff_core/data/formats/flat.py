"""Flat D4RL-style arrays -> trajectories (shared by the NPZ and HDF5 readers).

Episode rule: an episode ends at every step where ``terminals`` or ``timeouts`` is true; rows after the
last such step form one more (trailing, partial) episode, which is kept.

Without ``next_observations``, ``next_observations[t] = observations[t + 1]`` inside an episode, and —
as ``d4rl.qlearning_dataset`` does — the last transition of an episode, whose successor state the file
does not hold, is **dropped** when the episode ends by a timeout or is the trailing partial one.  An
episode that ends in a terminal (and not a timeout) keeps its last transition, as d4rl does, since it
carries the terminal signal; its successor is unknown too, and where d4rl uses the first observation of
the *following* episode we store a copy of that transition's own observation, so that a trajectory's
rows (and content hash) depend on nothing outside it.  The placeholder is never used: not_done = 0
masks it in any TD target.  (d4rl also drops the very last row of the file even when it is terminal;
we keep it.)  An episode of one transition that loses it vanishes; the dataset metadata counts the
dropped transitions and episodes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from rff_core.data.dataset import TrajectoryDataset, generated_id
from rff_core.data.episode import as_bool_array, as_float_array
from rff_core.data.errors import DatasetError

__all__ = ["D4RL_KEYS", "episode_ends", "from_flat_arrays"]

D4RL_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")


def episode_ends(terminals: np.ndarray, timeouts: np.ndarray) -> np.ndarray:
    """Exclusive end row of every episode (the trailing partial episode included)."""
    n = terminals.shape[0]
    ends = np.flatnonzero(terminals | timeouts) + 1
    if n and (ends.size == 0 or ends[-1] != n):
        ends = np.append(ends, n)
    return ends.astype(np.int64)


def from_flat_arrays(
    arrays: Mapping[str, Any],
    *,
    name: str,
    env_id: str,
    ids: Sequence[str | None] | None = None,
    boundaries: Any = None,
    source: str = "unknown",
    metadata: Mapping[str, Any] | None = None,
    origin: str = "flat",
) -> TrajectoryDataset:
    """Build a dataset from flat arrays (``next_observations`` and ``timeouts`` optional).

    ``boundaries`` (optional) replaces the terminals|timeouts splitting rule; it requires
    ``next_observations``.  ``ids`` (optional) has one entry per episode *before* any episode is
    dropped; missing IDs are ``f"{name}/{k:05d}"`` with ``k`` the episode's index in the file.
    """
    missing = [k for k in ("observations", "actions", "rewards", "terminals") if k not in arrays]
    if missing:
        raise DatasetError(f"{origin}: missing required arrays {missing}")
    what = origin
    obs = as_float_array(arrays["observations"], "observations", 2, what=what)
    act = as_float_array(arrays["actions"], "actions", 2, what=what)
    rew = as_float_array(arrays["rewards"], "rewards", 1, what=what)
    term = as_bool_array(arrays["terminals"], "terminals", what=what)
    notes: dict[str, Any] = {"imported_from": origin}
    if arrays.get("timeouts") is not None:
        tout = as_bool_array(arrays["timeouts"], "timeouts", what=what)
    else:
        tout = np.zeros_like(term)
        notes["timeouts"] = "absent (all false)"
    n = obs.shape[0]
    lens = {
        "observations": n,
        "actions": act.shape[0],
        "rewards": rew.shape[0],
        "terminals": term.shape[0],
        "timeouts": tout.shape[0],
    }
    nxt_given = arrays.get("next_observations")
    if nxt_given is not None:
        nxt = as_float_array(nxt_given, "next_observations", 2, what=what)
        lens["next_observations"] = nxt.shape[0]
    if len(set(lens.values())) != 1:
        raise DatasetError(f"{origin}: arrays have mismatched lengths ({lens})")
    if n == 0:
        raise DatasetError(f"{origin}: no transitions")

    if boundaries is not None:
        if nxt_given is None:
            raise DatasetError(f"{origin}: boundaries given without next_observations")
        ends = np.asarray(boundaries, dtype=np.int64)[1:]
    else:
        ends = episode_ends(term, tout)
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    n_eps = ends.shape[0]
    if ids is not None and len(ids) != n_eps:
        raise DatasetError(f"{origin}: {len(ids)} trajectory ids for {n_eps} episodes")
    id_list = [
        (ids[k] if ids is not None and ids[k] is not None else generated_id(name, k)) for k in range(n_eps)
    ]

    if nxt_given is None:
        nxt = np.empty_like(obs)
        nxt[:-1] = obs[1:]
        last = ends - 1
        keep_last = term[last] & ~tout[last]  # ends in a terminal: keep, placeholder successor
        nxt[last[keep_last]] = obs[last[keep_last]]
        drop_rows = last[~keep_last]
        keep = np.ones(n, dtype=bool)
        keep[drop_rows] = False
        new_lens = (ends - starts) - (~keep_last).astype(np.int64)
        alive = new_lens > 0
        obs, act, rew, nxt, term, tout = (a[keep] for a in (obs, act, rew, nxt, term, tout))
        new_lens = new_lens[alive]
        id_list = [i for i, a in zip(id_list, alive, strict=True) if a]
        notes["next_observations"] = "reconstructed from observations[t+1]"
        notes["dropped_transitions"] = int(drop_rows.size)
        notes["dropped_episodes"] = int((~alive).sum())
        if new_lens.size == 0:
            raise DatasetError(
                f"{origin}: every episode was dropped (all had one transition and no successor)"
            )
        b = np.concatenate([[0], np.cumsum(new_lens)]).astype(np.int64)
    else:
        notes["next_observations"] = "stored"
        b = np.concatenate([[0], ends]).astype(np.int64)

    meta = dict(metadata or {})
    meta.setdefault("import", notes)
    return TrajectoryDataset.from_arrays(
        name,
        env_id,
        observations=obs,
        actions=act,
        rewards=rew,
        next_observations=nxt,
        terminals=term,
        timeouts=tout,
        boundaries=b,
        ids=id_list,
        sources=source,
        metadata=meta,
    )
