"""rff_core.data.formats: NPZ, D4RL-style HDF5 and Minari, plus flat-array episode splitting."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from rff_core.data import (
    DatasetError,
    DatasetIntegrityError,
    Episode,
    TrajectoryDataset,
    from_d4rl_hdf5,
    from_flat_arrays,
    from_minari,
    from_npz,
    to_d4rl_hdf5,
    to_minari,
    to_npz,
)
from rff_core.data.formats.flat import episode_ends
from rff_core.data.hashing import FIELD_ORDER


def make_dataset(seed=0, n=5, name="fmt", env_id="HalfCheetah-v5"):
    """Consistent episodes (next_observations[t] == observations[t+1]), as collected from an env."""
    rng = np.random.default_rng(seed)
    eps = []
    for k in range(n):
        length = 2 + 2 * k
        obs = rng.standard_normal((length + 1, 3)).astype(np.float32)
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
                id=None if k == 0 else f"req-{k}",
                task=k % 3,
                source="sac-expert",
                tags=("medium",) if k % 2 else (),
                extra={"k": k},
            )
        )
    return TrajectoryDataset.from_episodes(name, env_id, eps, metadata={"origin": "unit-test"})


@pytest.fixture
def ds():
    return make_dataset()


def hand_built(with_next: bool):
    """10 rows; terminal at 2, timeout at 6, trailing partial episode 7..9.  obs[t] = [t, 100 + t]."""
    t = np.arange(10, dtype=np.float32)
    arrays = {
        "observations": np.stack([t, 100 + t], axis=1),
        "actions": (t / 10).reshape(10, 1),
        "rewards": t * 2,
        "terminals": np.array([0, 0, 1, 0, 0, 0, 0, 0, 0, 0], dtype=np.float32),  # D4RL stores floats
        "timeouts": np.array([0, 0, 0, 0, 0, 0, 1, 0, 0, 0], dtype=bool),
    }
    if with_next:
        arrays["next_observations"] = np.stack([t + 1, 101 + t], axis=1)
    return arrays


def obs_index(ds):
    """The t of every stored observation / next observation row (obs[t] = [t, 100 + t])."""
    tr = ds.transitions()
    return tr.observations[:, 0].astype(int).tolist(), tr.next_observations[:, 0].astype(int).tolist()


# ------------------------------------------------------------------------------------------------
# splitting rule
# ------------------------------------------------------------------------------------------------
class TestFlatSplitting:
    def test_episode_ends(self):
        term = np.array([0, 0, 1, 0, 0, 0, 0, 0, 0, 0], bool)
        tout = np.array([0, 0, 0, 0, 0, 0, 1, 0, 0, 0], bool)
        assert episode_ends(term, tout).tolist() == [3, 7, 10]
        tout[-1] = True
        assert episode_ends(term, tout).tolist() == [3, 7, 10]

    def test_with_next_observations(self):
        d = from_flat_arrays(hand_built(True), name="h", env_id="E-v0")
        assert d.lengths.tolist() == [3, 4, 3]
        assert d.ids == ("h/00000", "h/00001", "h/00002")
        obs, nxt = obs_index(d)
        assert obs == list(range(10)) and nxt == list(range(1, 11))
        assert d.metadata["import"]["next_observations"] == "stored"

    def test_without_next_observations_drops_last_transition(self):
        d = from_flat_arrays(hand_built(False), name="h", env_id="E-v0")
        # ep0 ends in a terminal: kept whole (3); ep1 ends in a timeout: 4 -> 3; trailing ep2: 3 -> 2
        assert d.lengths.tolist() == [3, 3, 2]
        obs, nxt = obs_index(d)
        assert obs == [0, 1, 2, 3, 4, 5, 7, 8]  # rows 6 (timeout) and 9 (end of file) dropped
        assert nxt == [1, 2, 2, 4, 5, 6, 8, 9]  # successor = obs[t+1]; the terminal row's is a placeholder
        tr = d.transitions()
        assert tr.terminals.tolist() == [False, False, True, False, False, False, False, False]
        assert not tr.timeouts.any()  # the only timeout row was the dropped one
        assert tr.rewards.tolist() == [0, 2, 4, 6, 8, 10, 14, 16]
        assert d.metadata["import"]["dropped_transitions"] == 2
        assert d.metadata["import"]["dropped_episodes"] == 0

    def test_one_step_episode_vanishes_and_terminal_with_timeout_is_dropped(self):
        arrays = {
            "observations": np.arange(6, dtype=np.float32).reshape(6, 1),
            "actions": np.zeros((6, 1)),
            "rewards": np.ones(6),
            "terminals": np.array([0, 0, 0, 1, 0, 1], bool),
            "timeouts": np.array([1, 0, 0, 1, 0, 0], bool),
        }
        d = from_flat_arrays(arrays, name="v", env_id="E-v0")
        assert d.ids == ("v/00001", "v/00002")  # generated from the episode's index in the file
        assert d.lengths.tolist() == [2, 2]
        obs, nxt = obs_index(d)
        assert obs == [1, 2, 4, 5] and nxt == [2, 3, 5, 5]
        assert d.metadata["import"]["dropped_episodes"] == 1
        assert d.metadata["import"]["dropped_transitions"] == 2

    def test_missing_timeouts_and_errors(self):
        arrays = hand_built(True)
        del arrays["timeouts"]
        d = from_flat_arrays(arrays, name="h", env_id="E-v0")
        assert d.lengths.tolist() == [3, 7]
        bad = hand_built(True)
        bad["rewards"] = bad["rewards"][:-1]
        with pytest.raises(DatasetError, match="mismatched lengths"):
            from_flat_arrays(bad, name="h", env_id="E-v0")
        with pytest.raises(DatasetError, match="missing required"):
            from_flat_arrays({"observations": np.zeros((3, 1))}, name="h", env_id="E-v0")


# ------------------------------------------------------------------------------------------------
# NPZ
# ------------------------------------------------------------------------------------------------
class TestNpz:
    @pytest.mark.parametrize("compressed", [False, True])
    def test_round_trip(self, tmp_path, ds, compressed):
        path = to_npz(ds, tmp_path / "d.npz", compressed=compressed)
        back = from_npz(path)
        assert back.equals(ds) and back.fingerprint() == ds.fingerprint()
        with np.load(path, allow_pickle=False) as z:
            assert set(z.files) == {*FIELD_ORDER, "boundaries", "manifest"}
            assert z["manifest"].dtype == np.uint8
            assert z["boundaries"].tolist() == ds.boundaries.tolist()
            doc = json.loads(z["manifest"].tobytes())
            assert [t["id"] for t in doc["trajectories"]] == list(ds.ids)

    def test_exact_path_and_overwrite(self, tmp_path, ds):
        to_npz(ds, tmp_path / "noext")
        assert (tmp_path / "noext").is_file() and not (tmp_path / "noext.npz").exists()
        with pytest.raises(FileExistsError):
            to_npz(ds, tmp_path / "noext")
        to_npz(make_dataset(seed=3), tmp_path / "noext", overwrite=True)
        assert from_npz(tmp_path / "noext").equals(make_dataset(seed=3))
        assert [p.name for p in tmp_path.iterdir()] == ["noext"]

    def test_str_manifest_accepted(self, tmp_path, ds):
        to_npz(ds, tmp_path / "d.npz")
        with np.load(tmp_path / "d.npz") as z:
            data = {k: z[k] for k in z.files}
        data["manifest"] = np.array(data["manifest"].tobytes().decode("utf-8"))
        np.savez(tmp_path / "s.npz", **data)
        assert from_npz(tmp_path / "s.npz").equals(ds)

    def test_tampered_array_names_trajectory(self, tmp_path, ds):
        to_npz(ds, tmp_path / "d.npz")
        with np.load(tmp_path / "d.npz") as z:
            data = {k: z[k].copy() for k in z.files}
        data["actions"][ds.slice_of("req-3").start] += 0.5
        np.savez(tmp_path / "t.npz", **data)
        with pytest.raises(DatasetIntegrityError, match="req-3") as ei:
            from_npz(tmp_path / "t.npz")
        assert ei.value.trajectory_ids == ("req-3",)
        data["actions"] = np.load(tmp_path / "d.npz")["actions"]
        data["boundaries"] = data["boundaries"].copy()
        data["boundaries"][1] += 1
        np.savez(tmp_path / "b.npz", **data)
        with pytest.raises(DatasetIntegrityError, match="boundaries"):
            from_npz(tmp_path / "b.npz")

    def test_crash_mid_write_leaves_nothing(self, tmp_path, monkeypatch, ds):
        to_npz(ds, tmp_path / "old.npz")
        before = (tmp_path / "old.npz").read_bytes()

        def boom(f, **arrays):
            f.write(b"partial")
            raise OSError("simulated crash")

        monkeypatch.setattr(np, "savez", boom)
        with pytest.raises(OSError, match="simulated crash"):
            to_npz(ds, tmp_path / "new.npz")
        with pytest.raises(OSError, match="simulated crash"):
            to_npz(make_dataset(seed=4), tmp_path / "old.npz", overwrite=True)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["old.npz"]
        assert (tmp_path / "old.npz").read_bytes() == before

    def test_plain_d4rl_npz(self, tmp_path):
        np.savez(tmp_path / "plain.npz", **hand_built(False))
        d = from_npz(tmp_path / "plain.npz", env_id="Hopper-v5", source="d4rl")
        assert d.name == "plain" and d.env_id == "Hopper-v5"
        assert d.lengths.tolist() == [3, 3, 2]
        assert obs_index(d)[0] == [0, 1, 2, 3, 4, 5, 7, 8]
        assert {i.source for i in d.infos} == {"d4rl"}
        np.savez(tmp_path / "plain_next.npz", **hand_built(True))
        assert from_npz(tmp_path / "plain_next.npz").lengths.tolist() == [3, 4, 3]

    def test_object_arrays_refused(self, tmp_path):
        np.savez(tmp_path / "obj.npz", observations=np.array([{"a": 1}], dtype=object))
        with pytest.raises(DatasetIntegrityError, match="pickle"):
            from_npz(tmp_path / "obj.npz")


# ------------------------------------------------------------------------------------------------
# D4RL-style HDF5
# ------------------------------------------------------------------------------------------------
def write_h5(path, arrays, ids=None):
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
        if ids is not None:
            f.create_dataset("infos/trajectory_ids", data=ids, dtype=h5py.string_dtype("utf-8"))
        f.create_dataset("infos/qpos", data=np.zeros((len(arrays["rewards"]), 2)))  # D4RL extra, ignored
        f.create_group("metadata").attrs["algorithm"] = "SAC"  # as D4RL files have
    return path


class TestD4rlHdf5:
    def test_hand_built_with_and_without_next_observations(self, tmp_path):
        d = from_d4rl_hdf5(write_h5(tmp_path / "n.hdf5", hand_built(True)))
        assert d.lengths.tolist() == [3, 4, 3] and d.name == "n" and d.env_id == "unknown"
        assert obs_index(d) == (list(range(10)), list(range(1, 11)))
        d = from_d4rl_hdf5(write_h5(tmp_path / "p.hdf5", hand_built(False)), name="hop", env_id="Hopper-v5")
        assert d.lengths.tolist() == [3, 3, 2]
        assert obs_index(d) == ([0, 1, 2, 3, 4, 5, 7, 8], [1, 2, 2, 4, 5, 6, 8, 9])
        assert d.ids == ("hop/00000", "hop/00001", "hop/00002") and d.env_id == "Hopper-v5"

    def test_trajectory_ids_kept(self, tmp_path):
        path = write_h5(tmp_path / "i.hdf5", hand_built(True), ids=["u-a", "u-b", "u-c"])
        d = from_d4rl_hdf5(path)
        assert d.ids == ("u-a", "u-b", "u-c")
        path = write_h5(tmp_path / "j.hdf5", hand_built(True), ids=["u-a", "u-b"])
        with pytest.raises(DatasetError, match="2 trajectory ids for 3 episodes"):
            from_d4rl_hdf5(path)

    def test_round_trip(self, tmp_path, ds):
        path = to_d4rl_hdf5(ds, tmp_path / "r.hdf5", compression="gzip")
        back = from_d4rl_hdf5(path)
        assert back.equals(ds) and back.fingerprint() == ds.fingerprint()
        with h5py.File(path, "r") as f:
            for k in (*FIELD_ORDER, "infos/trajectory_ids", "infos/boundaries", "metadata/rff_manifest"):
                assert k in f
            assert f["observations"].shape == (ds.num_transitions, ds.obs_dim)
            assert f["rewards"].shape == (ds.num_transitions,)
            assert list(f["infos/trajectory_ids"].asstr()[()]) == list(ds.ids)

    def test_ids_survive_without_manifest(self, tmp_path, ds):
        path = to_d4rl_hdf5(ds, tmp_path / "r.hdf5")
        with h5py.File(path, "a") as f:
            del f["metadata/rff_manifest"]
        back = from_d4rl_hdf5(path, name="fmt", env_id=ds.env_id)
        assert back.ids == ds.ids
        assert np.array_equal(back.boundaries, ds.boundaries)
        assert back.content_hashes() == ds.content_hashes()

    def test_tampered(self, tmp_path, ds):
        path = to_d4rl_hdf5(ds, tmp_path / "r.hdf5")
        with h5py.File(path, "a") as f:
            f["observations"][ds.slice_of("req-2").start + 1, 0] += 1.0
        with pytest.raises(DatasetIntegrityError, match="req-2"):
            from_d4rl_hdf5(path)
        assert from_d4rl_hdf5(path, verify=False).ids == ds.ids

    def test_crash_mid_write_leaves_nothing(self, tmp_path, monkeypatch, ds):
        def boom(*args, **kwargs):
            raise OSError("simulated crash")

        monkeypatch.setattr(h5py.Group, "create_dataset", boom)
        with pytest.raises(OSError, match="simulated crash"):
            to_d4rl_hdf5(ds, tmp_path / "r.hdf5")
        assert list(tmp_path.iterdir()) == []

    def test_not_hdf5(self, tmp_path):
        (tmp_path / "x.hdf5").write_bytes(b"not an hdf5 file")
        with pytest.raises(DatasetIntegrityError):
            from_d4rl_hdf5(tmp_path / "x.hdf5")
        with pytest.raises(FileNotFoundError):
            from_d4rl_hdf5(tmp_path / "missing.hdf5")


# ------------------------------------------------------------------------------------------------
# Minari
# ------------------------------------------------------------------------------------------------
@pytest.fixture
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


class TestMinari:
    def test_round_trip(self, minari_root, ds):
        import minari

        mds = to_minari(ds, "rff/fmt-v0", author="unit", description="toy")
        assert (minari_root / "rff" / "fmt-v0" / "data").is_dir()
        assert mds.total_episodes == ds.num_trajectories and mds.total_steps == ds.num_transitions
        loaded = minari.load_dataset("rff/fmt-v0")
        for k, ep in enumerate(loaded.iterate_episodes()):
            mine = ds.episode(ds.ids[k])
            assert ep.observations.shape == (len(mine) + 1, ds.obs_dim)  # L + 1 observations
            assert np.array_equal(ep.observations[:-1], mine.observations)
            assert np.array_equal(ep.observations[1:], mine.next_observations)
            assert np.array_equal(ep.terminations, mine.terminals)
            assert np.array_equal(ep.truncations, mine.timeouts)
        assert "rff_manifest" in loaded.storage.metadata
        back = from_minari("rff/fmt-v0")
        assert back.equals(ds)
        assert back.ids == ds.ids and back.tasks == ds.tasks
        assert [i.tags for i in back.infos] == [i.tags for i in ds.infos]
        for a, b in zip(back.transitions().as_tuple(), ds.transitions().as_tuple(), strict=True):
            assert a.dtype == b.dtype and np.array_equal(a, b)

    def test_existing_id_refused(self, minari_root, ds):
        to_minari(ds, "fmt-v0")
        with pytest.raises(ValueError, match="already exists"):
            to_minari(ds, "fmt-v0")
        assert from_minari("fmt-v0").equals(ds)  # the first one is untouched

    def test_inconsistent_successors(self, minari_root, ds):
        ep = ds.episode("req-2")
        nxt = ep.next_observations.copy()
        nxt[0] += 1.0
        bad = TrajectoryDataset.from_episodes("b", ds.env_id, [ep.replace(next_observations=nxt)])
        with pytest.raises(DatasetError, match="req-2"):
            to_minari(bad, "bad-v0")
        assert not (minari_root / "bad-v0").exists()
        to_minari(bad, "lossy-v0", strict=False)
        with pytest.raises(DatasetIntegrityError, match="req-2"):
            from_minari("lossy-v0")  # the manifest hash catches the lossy conversion

    def test_foreign_minari_dataset(self, minari_root):
        import gymnasium as gym
        import minari
        from minari.data_collector import EpisodeBuffer

        rng = np.random.default_rng(0)
        buffers = [
            EpisodeBuffer(
                observations=rng.standard_normal((L + 1, 2)).astype(np.float32),
                actions=rng.standard_normal((L, 1)).astype(np.float32),
                rewards=np.ones(L),
                terminations=np.eye(L, dtype=bool)[-1],
                truncations=np.zeros(L, dtype=bool),
            )
            for L in (3, 5)
        ]
        space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        act = gym.spaces.Box(-1, 1, (1,), np.float32)
        with pytest.warns(UserWarning):
            minari.create_dataset_from_buffers(
                "ext/foreign-v1", buffers, observation_space=space, action_space=act
            )
        d = from_minari("ext/foreign-v1")
        assert d.ids == ("ext/foreign-v1/00000", "ext/foreign-v1/00001")
        assert d.lengths.tolist() == [3, 5] and d.env_id == "unknown"
        assert {i.source for i in d.infos} == {"minari"}
        assert d.transitions().terminals.tolist() == [False, False, True, False, False, False, False, True]
        assert d.metadata["minari_dataset_id"] == "ext/foreign-v1"

    def test_missing_dataset_is_not_downloaded(self, minari_root):
        with pytest.raises(FileNotFoundError):
            from_minari("nothing/here-v0")
