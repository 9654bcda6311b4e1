"""Minari (``minari==0.5.4``) local datasets.

:func:`to_minari` creates a **local** Minari dataset with ``minari.create_dataset_from_buffers`` from
one ``minari.data_collector.EpisodeBuffer`` per trajectory (``DataCollector`` is not used: it needs
jax).  :func:`from_minari` loads a local one with ``minari.load_dataset`` (never downloads).  The
dataset root is Minari's: ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``.

Conversion.  A Minari episode of ``L`` steps holds ``L + 1`` observations; ours holds ``observations``
and ``next_observations`` of ``L`` rows each.  Writing stores ``observations`` followed by the last
``next_observations`` row, which is lossless only when ``next_observations[:-1] == observations[1:]``
inside every trajectory (checked: with ``strict=True`` a trajectory that breaks it raises, with
``strict=False`` its inner successors are replaced by the following observations).  Reading takes
``observations = obs[:-1]`` and ``next_observations = obs[1:]``.  ``terminations``/``truncations`` are
our ``terminals``/``timeouts``.

Where the IDs go.  Minari episode IDs are integers, so our string IDs and labels are kept in the
Minari dataset's own metadata (``<root>/<dataset_id>/data/metadata.json``) under the key
``"rff_manifest"``: a JSON **string** holding the manifest of :mod:`rff_core.data.manifest`
(name, env_id, dataset metadata, boundaries, per-trajectory id/task/source/tags/extra/length/content
hash, fingerprint) with trajectory ``k`` being Minari episode ``k``.  :func:`from_minari` reads it back
and, with ``verify=True``, checks every content hash.  A Minari dataset without it (made elsewhere)
loads with generated IDs ``f"{name}/{episode_id:05d}"``, ``name`` defaulting to the Minari dataset ID.

Minari needs the observation and action spaces: pass ``env`` (an id, spec or env Minari can
``gym.make``) or the spaces; by default unbounded float32 ``Box`` spaces of the dataset's dims are used.
Minari dataset IDs look like ``[namespace/]name-v<version>``.

Reading with ``max_decoded_bytes`` (what the service does with uploads) first checks the dataset from its
metadata, reading no array: ``metadata.json`` (its size counts) must name the ``hdf5`` data format and
both spaces as Box spaces (without them Minari would ``gym.make`` the stored ``env_spec``, whose entry point
is whatever the file says; JPEG-encoded image spaces decode to more than their stored bytes and are refused
too), and every dataset of ``main_data.hdf5`` goes through
:func:`rff_core.data.decoded_size.check_hdf5` (shapes, chunks, filters, gzip chunks' inflated sizes).
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from typing import Any

import numpy as np

from rff_core.data.dataset import TrajectoryDataset, generated_id
from rff_core.data.decoded_size import check_hdf5, enforce_limit
from rff_core.data.episode import as_bool_array, as_float_array
from rff_core.data.errors import DatasetError, DatasetIntegrityError, format_id_list
from rff_core.data.manifest import build_manifest, dataset_from_manifest, decode_manifest, encode_manifest

__all__ = ["MINARI_MANIFEST_KEY", "from_minari", "to_minari"]

MINARI_MANIFEST_KEY = "rff_manifest"


def _minari():
    try:
        import minari
    except ImportError as e:  # pragma: no cover - minari is a core dependency
        raise DatasetError("minari is needed for Minari datasets (pip install minari==0.5.4)") from e
    return minari


def to_minari(
    dataset: TrajectoryDataset,
    dataset_id: str,
    *,
    env: Any = None,
    observation_space: Any = None,
    action_space: Any = None,
    algorithm_name: str | None = None,
    author: str | None = None,
    author_email: str | None = None,
    code_permalink: str | None = None,
    description: str | None = None,
    data_format: str | None = None,
    strict: bool = True,
) -> Any:
    """Create the local Minari dataset ``dataset_id`` from ``dataset``; returns the ``MinariDataset``.

    Fails (``ValueError`` from Minari) if a dataset with that ID already exists.  If creation fails
    half-way the partial Minari dataset directory is removed.
    """
    minari = _minari()
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer
    from minari.storage.datasets_root_dir import get_dataset_path

    arrays = dataset.transitions()
    b = dataset.boundaries
    inconsistent = []
    buffers = []
    for k, info in enumerate(dataset.infos):
        s, e = int(b[k]), int(b[k + 1])
        obs = arrays.observations[s:e]
        nxt = arrays.next_observations[s:e]
        if not np.array_equal(obs[1:], nxt[:-1]):
            inconsistent.append(info.id)
        buffers.append(
            EpisodeBuffer(
                observations=np.concatenate([obs, nxt[-1:]], axis=0),
                actions=np.array(arrays.actions[s:e]),
                rewards=np.array(arrays.rewards[s:e]),
                terminations=np.array(arrays.terminals[s:e]),
                truncations=np.array(arrays.timeouts[s:e]),
            )
        )
    if inconsistent and strict:
        raise DatasetError(
            f"{len(inconsistent)} trajectories have next_observations[t] != observations[t+1], which "
            f"Minari's L+1 observations cannot store: {format_id_list(inconsistent)} "
            "(strict=False stores them lossily)"
        )
    if env is None:
        if observation_space is None:
            observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(dataset.obs_dim,), dtype=np.float32)
        if action_space is None:
            action_space = gym.spaces.Box(-np.inf, np.inf, shape=(dataset.act_dim,), dtype=np.float32)
    existed = os.path.exists(get_dataset_path(dataset_id))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # Minari warns about every unset optional field
            mds = minari.create_dataset_from_buffers(
                dataset_id,
                buffers,
                env=env,
                observation_space=observation_space,
                action_space=action_space,
                algorithm_name=algorithm_name,
                author=author,
                author_email=author_email,
                code_permalink=code_permalink,
                description=description,
                data_format=data_format,
            )
        doc = build_manifest(dataset, "minari")
        mds.storage.update_metadata({MINARI_MANIFEST_KEY: encode_manifest(doc).decode("utf-8")})
    except BaseException:
        if not existed:
            shutil.rmtree(get_dataset_path(dataset_id), ignore_errors=True)
        raise
    return mds


def from_minari(
    dataset_id: str,
    *,
    name: str | None = None,
    env_id: str | None = None,
    verify: bool = True,
    source: str = "minari",
    max_decoded_bytes: int | None = None,
) -> TrajectoryDataset:
    """Load the local Minari dataset ``dataset_id`` (see the module docstring).

    ``max_decoded_bytes``: check the dataset from its metadata first and refuse
    (:class:`DecodedSizeError`), before reading any array, one that decodes to more bytes than this.
    """
    minari = _minari()
    where = f"minari:{dataset_id}"
    if max_decoded_bytes is not None:
        _check_decoded_size(dataset_id, max_decoded_bytes, where)
    mds = minari.load_dataset(dataset_id, download=False)
    raw_meta = mds.storage.metadata
    obs_l, act_l, rew_l, term_l, tout_l, lens, ep_ids = [], [], [], [], [], [], []
    for ep in mds.iterate_episodes():
        if not isinstance(ep.observations, np.ndarray) or not isinstance(ep.actions, np.ndarray):
            raise DatasetError(f"{where}: only flat Box observations/actions are supported")
        o = ep.observations.reshape(ep.observations.shape[0], -1)
        length = len(ep.rewards)
        if o.shape[0] != length + 1:
            raise DatasetError(f"{where}: episode {ep.id} has {o.shape[0]} observations for {length} steps")
        obs_l.append(o)
        act_l.append(ep.actions.reshape(length, -1))
        rew_l.append(np.asarray(ep.rewards).reshape(length))
        term_l.append(np.asarray(ep.terminations).reshape(length))
        tout_l.append(np.asarray(ep.truncations).reshape(length))
        lens.append(length)
        ep_ids.append(int(ep.id))
    if not lens:
        raise DatasetError(f"{where}: the Minari dataset has no episodes")
    full_obs = [as_float_array(o, "observations", 2, what=where) for o in obs_l]
    arrays = {
        "observations": np.concatenate([o[:-1] for o in full_obs]),
        "next_observations": np.concatenate([o[1:] for o in full_obs]),
        "actions": as_float_array(np.concatenate(act_l), "actions", 2, what=where),
        "rewards": as_float_array(np.concatenate(rew_l), "rewards", 1, what=where),
        "terminals": as_bool_array(np.concatenate(term_l), "terminations", what=where),
        "timeouts": as_bool_array(np.concatenate(tout_l), "truncations", what=where),
    }
    boundaries = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
    manifest = raw_meta.get(MINARI_MANIFEST_KEY)
    if manifest is not None:
        doc = decode_manifest(manifest, where=where)
        if len(doc["trajectories"]) != len(lens):
            raise DatasetIntegrityError(
                f"{where}: manifest lists {len(doc['trajectories'])} trajectories, Minari holds {len(lens)} "
                "episodes",
                path=where,
            )
        return dataset_from_manifest(
            arrays, doc, where=where, verify=verify, name=name, env_id=env_id, boundaries=boundaries
        )
    name = name or dataset_id
    if env_id is None:
        spec = mds.env_spec
        env_id = spec.id if spec is not None else "unknown"
    meta = {"imported_from": "minari", "minari_dataset_id": dataset_id}
    for key in ("algorithm_name", "description", "minari_version"):
        if isinstance(raw_meta.get(key), str):
            meta[f"minari_{key}"] = raw_meta[key]
    return TrajectoryDataset.from_arrays(
        name,
        env_id,
        **arrays,
        boundaries=boundaries,
        ids=[generated_id(name, i) for i in ep_ids],
        sources=source,
        metadata=json.loads(json.dumps(meta)),
    )


def _check_decoded_size(dataset_id: str, limit: int, where: str) -> None:
    """See the module docstring: metadata.json's format and spaces, then main_data.hdf5's datasets, unread."""
    import h5py
    from minari.dataset.minari_storage import is_image_space
    from minari.serialization import deserialize_space
    from minari.storage.datasets_root_dir import get_dataset_path

    data = get_dataset_path(dataset_id) / "data"
    meta_path, main = data / "metadata.json", data / "main_data.hdf5"
    if not meta_path.is_file():
        raise DatasetError(f"{where}: no data/metadata.json")
    meta_bytes = meta_path.stat().st_size
    enforce_limit(where, {"metadata.json": meta_bytes}, limit)
    try:
        meta = json.loads(meta_path.read_bytes())
    except ValueError as e:
        raise DatasetError(f"{where}: data/metadata.json is not JSON: {e}") from e
    if not isinstance(meta, dict) or meta.get("data_format", "hdf5") != "hdf5":
        fmt = meta.get("data_format") if isinstance(meta, dict) else None
        raise DatasetError(f"{where}: only Minari's 'hdf5' data format is accepted, not {fmt!r}")
    import gymnasium as gym

    for key in ("observation_space", "action_space"):
        text = meta.get(key)
        if not isinstance(text, str):
            raise DatasetError(f"{where}: data/metadata.json must hold the {key} (a serialised Box space)")
        try:
            space = deserialize_space(text)
        except Exception as e:  # minari raises assorted errors for a malformed space
            raise DatasetError(f"{where}: the {key} in data/metadata.json cannot be read: {e}") from e
        if not isinstance(space, gym.spaces.Box):
            raise DatasetError(f"{where}: only flat Box observations/actions are supported ({key}: {space})")
        if is_image_space(space) and bool(meta.get("jpeg_encoding", True)):
            raise DatasetError(f"{where}: JPEG-encoded image spaces are not accepted ({key}: {space})")
    if not main.is_file():
        raise DatasetError(f"{where}: no data/main_data.hdf5")
    try:
        f = h5py.File(main, "r")
    except OSError as e:
        raise DatasetIntegrityError(f"{where}: data/main_data.hdf5 cannot be opened as HDF5: {e}", path=where) from e
    with f:
        check_hdf5(f, None, limit, where=where, also={"metadata.json": meta_bytes})
