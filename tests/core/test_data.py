"""rff_core.data: episodes, the trajectory dataset, views, selectors, errors, hashes, holdout splits."""

from __future__ import annotations

import numpy as np
import pytest

from rff_core.data import (
    DatasetError,
    DatasetIntegrityError,
    DuplicateTrajectoryError,
    Episode,
    ForgetRetainSplit,
    TrajectoryDataset,
    TrajectoryInfo,
    UnknownTrajectoryError,
    concat,
    trajectory_content_hash,
)

OBS_DIM, ACT_DIM = 3, 2


def make_episode(rng, length, *, id=None, task=None, source="unknown", tags=(), end="timeout", extra=None):
    obs = rng.standard_normal((length + 1, OBS_DIM)).astype(np.float32)
    terminals = np.zeros(length, dtype=bool)
    timeouts = np.zeros(length, dtype=bool)
    if end == "terminal":
        terminals[-1] = True
    elif end == "timeout":
        timeouts[-1] = True
    return Episode(
        observations=obs[:-1],
        actions=rng.uniform(-1, 1, (length, ACT_DIM)).astype(np.float32),
        rewards=rng.standard_normal(length).astype(np.float32),
        next_observations=obs[1:],
        terminals=terminals,
        timeouts=timeouts,
        id=id,
        task=task,
        source=source,
        tags=tags,
        extra=extra or {},
    )


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture
def episodes(rng):
    """Eight episodes: tasks 0/1/2, two sources, tags; mixes given and generated IDs."""
    spec = [
        (5, "alice-0", 0, "sac-expert", ("medium",)),
        (3, None, 0, "sac-expert", ()),
        (7, "bob-0", 1, "sac-medium", ("medium", "replay")),
        (4, None, 1, "sac-medium", ("replay",)),
        (6, "alice-1", 1, "sac-expert", ()),
        (2, None, 2, "sac-expert", ("medium",)),
        (5, "carol-0", 2, "sac-medium", ()),
        (4, None, 2, "sac-medium", ("replay",)),
    ]
    return [
        make_episode(
            rng, length, id=i, task=t, source=s, tags=tags, end="terminal" if k % 3 == 0 else "timeout"
        )
        for k, (length, i, t, s, tags) in enumerate(spec)
    ]


@pytest.fixture
def ds(episodes):
    return TrajectoryDataset.from_episodes(
        "toy", "rff/CheetahDir-v0", episodes, metadata={"collector": "unit"}
    )


def rows_of(dataset, traj_id):
    return tuple(a.copy() for a in dataset.episode(traj_id).arrays())


# ------------------------------------------------------------------------------------------------
# Episode
# ------------------------------------------------------------------------------------------------
class TestEpisode:
    def test_casts_dtypes_and_shapes(self, rng):
        L = 4
        ep = Episode(
            observations=rng.standard_normal((L, 3)),  # float64
            actions=rng.standard_normal((L, 2)),
            rewards=rng.standard_normal((L, 1)),  # [L, 1] accepted
            next_observations=rng.standard_normal((L, 3)),
            terminals=np.array([0, 0, 0, 1]),  # ints
            timeouts=[False] * L,
        )
        assert ep.observations.dtype == np.float32 and ep.actions.dtype == np.float32
        assert ep.rewards.shape == (L,) and ep.rewards.dtype == np.float32
        assert ep.terminals.dtype == np.bool_ and ep.terminals.tolist() == [False, False, False, True]
        assert ep.timeouts.dtype == np.bool_
        assert len(ep) == L and ep.obs_dim == 3 and ep.act_dim == 2
        assert ep.id is None and ep.source == "unknown" and ep.tags == () and dict(ep.extra) == {}

    def test_arrays_read_only_without_freezing_caller_array(self, rng):
        obs = rng.standard_normal((3, 3)).astype(np.float32)
        ep = Episode(obs, np.zeros((3, 1)), np.zeros(3), obs, np.zeros(3, bool), np.zeros(3, bool))
        with pytest.raises(ValueError):
            ep.observations[0, 0] = 1.0
        obs[0, 0] = 5.0  # the caller's array stays writable
        assert obs.flags.writeable

    def test_mismatched_lengths(self, rng):
        with pytest.raises(DatasetError, match=r"mismatched lengths.*actions=3"):
            Episode(
                np.zeros((4, 3)), np.zeros((3, 2)), np.zeros(4), np.zeros((4, 3)), np.zeros(4), np.zeros(4)
            )

    def test_empty_episode(self):
        with pytest.raises(DatasetError, match="L == 0"):
            Episode(
                np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3)), np.zeros(0), np.zeros(0)
            )

    @pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
    @pytest.mark.parametrize("field", ["observations", "actions", "rewards", "next_observations"])
    def test_non_finite(self, rng, field, bad):
        ep = make_episode(rng, 4)
        arr = getattr(ep, field).copy()
        arr.reshape(-1)[2] = bad
        with pytest.raises(DatasetError, match=f"{field} holds non-finite"):
            ep.replace(**{field: arr})

    def test_bad_shapes_and_labels(self, rng):
        ep = make_episode(rng, 3)
        with pytest.raises(DatasetError, match="observations must have shape"):
            ep.replace(observations=np.zeros(3))
        with pytest.raises(DatasetError, match="next_observations dim"):
            ep.replace(next_observations=np.zeros((3, 4)))
        with pytest.raises(DatasetError, match="0/1"):
            ep.replace(terminals=np.array([0, 2, 0]))
        with pytest.raises(DatasetError, match="JSON"):
            ep.replace(extra={"x": object()})
        with pytest.raises(DatasetError, match="JSON"):
            ep.replace(extra={"x": float("nan")})
        with pytest.raises(DatasetError, match="single str"):
            ep.replace(tags="medium")
        with pytest.raises(DatasetError, match="task must be an int"):
            ep.replace(task="3")
        with pytest.raises(DatasetError, match="non-empty str"):
            ep.replace(id="")

    def test_extra_is_copied(self, rng):
        extra = {"seed": 3, "nested": {"a": [1, 2]}}
        ep = make_episode(rng, 2, extra=extra)
        extra["nested"]["a"].append(3)
        assert ep.extra["nested"]["a"] == [1, 2]

    def test_equals_and_hash(self, rng):
        ep = make_episode(rng, 3, id="a")
        same = ep.replace()
        assert ep.equals(same) and ep.content_hash() == same.content_hash()
        assert not ep.equals(ep.replace(id="b"))
        assert (
            ep.content_hash() == ep.replace(id="b", task=4, tags=("x",)).content_hash()
        )  # labels not hashed


# ------------------------------------------------------------------------------------------------
# construction and basic access
# ------------------------------------------------------------------------------------------------
class TestConstruction:
    def test_ids_kept_and_generated(self, ds):
        assert ds.ids == (
            "alice-0",
            "toy/00001",
            "bob-0",
            "toy/00003",
            "alice-1",
            "toy/00005",
            "carol-0",
            "toy/00007",
        )

    def test_shape_properties(self, ds, episodes):
        assert len(ds) == ds.num_trajectories == 8
        assert ds.num_transitions == sum(len(e) for e in episodes) == 36
        assert (ds.obs_dim, ds.act_dim) == (OBS_DIM, ACT_DIM)
        assert ds.lengths.tolist() == [5, 3, 7, 4, 6, 2, 5, 4]
        assert ds.boundaries.dtype == np.int64
        assert ds.boundaries.tolist() == [0, 5, 8, 15, 19, 25, 27, 32, 36]
        assert ds.name == "toy" and ds.env_id == "rff/CheetahDir-v0"
        assert ds.metadata == {"collector": "unit"}
        assert all(isinstance(i, TrajectoryInfo) for i in ds.infos)

    def test_contiguous_storage(self, ds, episodes):
        tr = ds.transitions()
        assert tr.observations.shape == (36, OBS_DIM) and tr.observations.dtype == np.float32
        assert tr.rewards.shape == (36,) and tr.terminals.dtype == np.bool_
        assert np.array_equal(tr.observations, np.concatenate([e.observations for e in episodes]))
        assert ds.transitions().observations is tr.observations  # no copy
        with pytest.raises(ValueError):
            tr.rewards[0] = 1.0

    def test_episode_and_info(self, ds, episodes):
        for k, traj_id in enumerate(ds.ids):
            ep = ds.episode(traj_id)
            src = episodes[k]
            assert all(np.array_equal(a, b) for a, b in zip(ep.arrays(), src.arrays(), strict=True))
            assert (
                ep.id == traj_id and ep.task == src.task and ep.source == src.source and ep.tags == src.tags
            )
            info = ds.info(traj_id)
            assert info.length == len(src) and info.task == src.task
            assert traj_id in ds
        assert "nope" not in ds and 3 not in ds
        with pytest.raises(UnknownTrajectoryError, match="'nope'"):
            ds.episode("nope")
        with pytest.raises(KeyError):
            ds.info("nope")
        assert list(ds) == list(ds.ids)
        assert ds.slice_of("bob-0") == slice(8, 15)
        assert ds.index_of("bob-0") == 2

    def test_duplicate_ids_name_every_duplicate(self, rng):
        eps = [make_episode(rng, 2, id=i) for i in ["a", "b", "a", "c", "b", "d"]]
        with pytest.raises(DuplicateTrajectoryError) as ei:
            TrajectoryDataset.from_episodes("n", "E-v0", eps)
        assert ei.value.ids == ("a", "b")
        assert "'a'" in str(ei.value) and "'b'" in str(ei.value) and "'c'" not in str(ei.value)
        assert isinstance(ei.value, DatasetError)

    def test_generated_id_collides_with_given(self, rng):
        eps = [make_episode(rng, 2, id="n/00001"), make_episode(rng, 2)]
        with pytest.raises(DuplicateTrajectoryError, match="n/00001"):
            TrajectoryDataset.from_episodes("n", "E-v0", eps)

    def test_bad_inputs(self, rng):
        with pytest.raises(DatasetError, match="at least one episode"):
            TrajectoryDataset.from_episodes("n", "E-v0", [])
        a = make_episode(rng, 2)
        b = Episode(np.zeros((2, 5)), np.zeros((2, ACT_DIM)), np.zeros(2), np.zeros((2, 5)), [0, 0], [0, 1])
        with pytest.raises(DatasetError, match="obs_dim/act_dim"):
            TrajectoryDataset.from_episodes("n", "E-v0", [a, b])
        with pytest.raises(DatasetError, match="JSON"):
            TrajectoryDataset.from_episodes("n", "E-v0", [a], metadata={"x": {1, 2}})
        with pytest.raises(DatasetError, match="env_id"):
            TrajectoryDataset.from_episodes("n", "", [a])

    def test_json_labels_normalised_as_on_disk(self, rng):
        ep = make_episode(rng, 2, extra={"pair": (1, 2)})
        assert ep.extra == {"pair": [1, 2]}  # what a saved-and-loaded copy holds
        d = TrajectoryDataset.from_episodes("n", "E-v0", [ep], metadata={"t": (1,)})
        assert d.metadata == {"t": [1]}
        with pytest.raises(DatasetError, match="str keys"):
            TrajectoryDataset.from_episodes("n", "E-v0", [ep], metadata={1: "x"})

    def test_errors_pickle(self):
        import pickle

        for err in (
            UnknownTrajectoryError(["a", "b"], "toy"),
            DuplicateTrajectoryError(["a"], context="request"),
            DatasetIntegrityError("bad", path="/x", trajectory_ids=["t"]),
        ):
            back = pickle.loads(pickle.dumps(err))
            assert type(back) is type(err) and str(back) == str(err)
            assert getattr(back, "ids", None) == getattr(err, "ids", None)
            assert getattr(back, "trajectory_ids", None) == getattr(err, "trajectory_ids", None)

    def test_metadata_is_a_copy(self, ds):
        m = ds.metadata
        m["collector"] = "changed"
        assert ds.metadata == {"collector": "unit"}

    def test_from_arrays_and_low_level_constructor(self, ds):
        tr = ds.transitions()
        again = TrajectoryDataset.from_arrays(
            "toy",
            ds.env_id,
            **tr.as_dict(),
            boundaries=ds.boundaries,
            ids=[i if not i.startswith("toy/") else None for i in ds.ids],
            tasks=ds.tasks,
            sources=[i.source for i in ds.infos],
            tags=[i.tags for i in ds.infos],
            metadata=ds.metadata,
        )
        assert again.equals(ds)
        with pytest.raises(DatasetError, match="strictly increasing"):
            TrajectoryDataset(ds.name, ds.env_id, tr, [0, 5, 5, 36], ds.infos[:3])
        with pytest.raises(DatasetError, match="end at num_transitions"):
            TrajectoryDataset(ds.name, ds.env_id, tr, [0, 5, 30], ds.infos[:2])
        with pytest.raises(DatasetError, match="infos for"):
            TrajectoryDataset(ds.name, ds.env_id, tr, ds.boundaries, ds.infos[:3])


# ------------------------------------------------------------------------------------------------
# views
# ------------------------------------------------------------------------------------------------
class TestViews:
    def check_partition(self, ds, split: ForgetRetainSplit, forget_ids):
        f, r = split.forget, split.retain
        # dataset order kept in both parts
        order = {i: k for k, i in enumerate(ds.ids)}
        assert list(f.ids) == sorted(f.ids, key=order.get)
        assert list(r.ids) == sorted(r.ids, key=order.get)
        assert set(f.ids) == set(forget_ids) and split.forget_ids == f.ids
        assert set(f.ids).isdisjoint(r.ids) and set(f.ids) | set(r.ids) == set(ds.ids)
        assert f.num_transitions + r.num_transitions == ds.num_transitions
        for part in (f, r):
            assert part.boundaries.tolist() == [0, *np.cumsum(part.lengths).tolist()]
            assert part.env_id == ds.env_id and part.name == ds.name and part.metadata == ds.metadata
            for traj_id in part.ids:
                got, want = rows_of(part, traj_id), rows_of(ds, traj_id)
                assert all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))
                assert part.info(traj_id) == ds.info(traj_id)
        # no transition lost or duplicated: the row multiset is the original one
        both = np.concatenate([f.transitions().observations, r.transitions().observations])
        assert np.array_equal(np.sort(both, axis=0), np.sort(ds.transitions().observations, axis=0))

    def test_forget_by_ids(self, ds):
        request = ["carol-0", "toy/00001", "bob-0"]  # not in dataset order
        split = ds.forget_retain(ids=request)
        self.check_partition(ds, split, request)
        assert split.forget_ids == ("toy/00001", "bob-0", "carol-0")
        assert split.retain_ids == ("alice-0", "toy/00003", "alice-1", "toy/00005", "toy/00007")
        assert split.forget.boundaries.tolist() == [0, 3, 10, 15]

    @pytest.mark.parametrize(
        "where, expected",
        [
            ({"task": 1}, {"bob-0", "toy/00003", "alice-1"}),
            ({"source": "sac-expert"}, {"alice-0", "toy/00001", "alice-1", "toy/00005"}),
            ({"tag": "medium"}, {"alice-0", "bob-0", "toy/00005"}),
            ({"tag": "replay", "task": 2}, {"toy/00007"}),
            ({"task": [0, 2], "source": "sac-medium"}, {"carol-0", "toy/00007"}),
            ({"tags": ["medium", "replay"]}, {"bob-0"}),
            ({"tag": ["medium", "replay"]}, {"alice-0", "bob-0", "toy/00003", "toy/00005", "toy/00007"}),
            ({"id": ["alice-0", "alice-1"]}, {"alice-0", "alice-1"}),
        ],
    )
    def test_forget_by_selector(self, ds, where, expected):
        assert set(ds.select_ids(where)) == expected
        split = ds.forget_retain(where=where)
        self.check_partition(ds, split, expected)

    def test_callable_selector(self, ds):
        long_ones = ds.select_ids(lambda info: info.length >= 6)
        assert long_ones == ("bob-0", "alice-1")
        split = ds.forget_retain(where=lambda info: info.id.startswith("alice"))
        assert split.forget_ids == ("alice-0", "alice-1")
        with pytest.raises(DatasetError, match="must return bool"):
            ds.select_ids(lambda info: info.task)

    def test_extra_selector(self, rng):
        eps = [make_episode(rng, 2, extra={"user": u}) for u in ["u1", "u2", "u1"]]
        d = TrajectoryDataset.from_episodes("x", "E-v0", eps)
        assert d.select_ids({"extra": {"user": "u1"}}) == ("x/00000", "x/00002")

    def test_selector_errors(self, ds):
        with pytest.raises(DatasetError, match="unknown selector keys"):
            ds.select_ids({"color": "red"})
        with pytest.raises(DatasetError, match="empty selector"):
            ds.select_ids({})
        with pytest.raises(DatasetError, match="mapping or a callable"):
            ds.select_ids(3)
        assert ds.select_ids({"task": 99}) == ()
        with pytest.raises(DatasetError, match="matches no trajectory") as ei:
            ds.forget_retain(where={"task": 99})
        assert "'task': 99" in str(ei.value)
        assert not isinstance(ei.value, UnknownTrajectoryError)

    def test_exactly_one_of_ids_where(self, ds):
        with pytest.raises(DatasetError, match="exactly one"):
            ds.forget_retain()
        with pytest.raises(DatasetError, match="exactly one"):
            ds.forget_retain(ids=["bob-0"], where={"task": 1})
        with pytest.raises(DatasetError, match="names no trajectory"):
            ds.forget_retain(ids=[])

    def test_unknown_ids_listed(self, ds):
        with pytest.raises(UnknownTrajectoryError) as ei:
            ds.forget_retain(ids=["bob-0", "zed", "alice-0", "yan"])
        err = ei.value
        assert isinstance(err, KeyError) and isinstance(err, DatasetError)
        assert err.ids == ("zed", "yan")
        assert str(err) == "2 unknown trajectory IDs in dataset 'toy': 'zed', 'yan'"

    def test_many_unknown_ids_truncated(self, ds):
        unknown = [f"ghost-{k:03d}" for k in range(25)]
        with pytest.raises(UnknownTrajectoryError) as ei:
            ds.subset(unknown)
        msg = str(ei.value)
        assert ei.value.ids == tuple(unknown)
        assert "'ghost-019'" in msg and "'ghost-020'" not in msg and msg.endswith("and 5 more")
        assert msg.startswith("25 unknown")

    def test_duplicate_request(self, ds):
        with pytest.raises(DuplicateTrajectoryError) as ei:
            ds.forget_retain(ids=["bob-0", "alice-0", "bob-0", "alice-0", "carol-0"])
        assert ei.value.ids == ("bob-0", "alice-0")
        assert "'bob-0'" in str(ei.value) and "'alice-0'" in str(ei.value)

    def test_subset_and_without(self, ds):
        sub = ds.subset(["toy/00007", "alice-0"])
        assert sub.ids == ("alice-0", "toy/00007")  # dataset order
        assert sub.lengths.tolist() == [5, 4]
        rest = ds.without(["toy/00007", "alice-0"])
        assert set(rest.ids) == set(ds.ids) - {"alice-0", "toy/00007"}
        assert ds.subset("bob-0").ids == ("bob-0",)
        with pytest.raises(UnknownTrajectoryError):
            ds.without(["nope"])
        assert ds.subset(ds.ids).equals(ds)
        named = ds.subset(["bob-0"], name="bob-only")
        assert named.name == "bob-only"

    def test_transition_indices(self, ds):
        idx = ds.transition_indices(["toy/00001", "toy/00005"])
        assert idx.tolist() == [5, 6, 7, 25, 26]

    def test_forget_everything_leaves_empty_retain(self, ds):
        split = ds.forget_retain(ids=ds.ids)
        assert split.retain.num_trajectories == 0 and split.retain.num_transitions == 0
        assert split.retain.obs_dim == OBS_DIM and split.retain.boundaries.tolist() == [0]
        assert split.retain.returns() == {}


# ------------------------------------------------------------------------------------------------
# content hashes and fingerprint
# ------------------------------------------------------------------------------------------------
class TestHashes:
    def test_hash_is_sha256_of_arrays(self, ds, episodes):
        for k, traj_id in enumerate(ds.ids):
            h = ds.content_hash(traj_id)
            assert len(h) == 64 and int(h, 16) >= 0
            assert h == episodes[k].content_hash() == trajectory_content_hash(*episodes[k].arrays())
            assert h == ds.compute_content_hash(traj_id)
        assert ds.content_hashes() == {i: ds.content_hash(i) for i in ds.ids}
        assert len(set(ds.content_hashes().values())) == len(ds)

    def test_stable_across_subsets_reordering_concat(self, ds, episodes):
        hashes = ds.content_hashes()
        sub = ds.subset(["toy/00005", "bob-0"])
        assert sub.content_hashes() == {k: hashes[k] for k in ("bob-0", "toy/00005")}
        assert {k: sub.compute_content_hash(k) for k in sub.ids} == sub.content_hashes()
        rev = TrajectoryDataset.from_episodes(
            "other",
            "rff/CheetahDir-v0",
            [e.replace(id=i) for e, i in zip(episodes[::-1], ds.ids[::-1], strict=True)],
        )
        assert rev.content_hashes() == hashes
        for k in rev.ids:
            assert rev.compute_content_hash(k) == hashes[k]
        split = ds.forget_retain(where={"task": 2})
        joined = concat([split.retain, split.forget])
        assert joined.content_hashes() == hashes
        assert {k: joined.compute_content_hash(k) for k in joined.ids} == hashes

    @pytest.mark.parametrize(
        "field", ["observations", "actions", "rewards", "next_observations", "terminals", "timeouts"]
    )
    def test_one_element_edit_changes_hash(self, rng, field):
        ep = make_episode(rng, 5, end="terminal")
        arr = getattr(ep, field).copy()
        flat = arr.reshape(-1)
        if arr.dtype == np.bool_:
            flat[1] = not flat[1]
        else:
            flat[1] = np.nextafter(flat[1], np.float32(np.inf))  # the smallest possible change
        assert ep.replace(**{field: arr}).content_hash() != ep.content_hash()

    def test_dtype_and_shape_are_hashed(self, rng):
        ep = make_episode(rng, 4)
        # same bytes, different split of obs into dims: [4, 3] vs [6, 2]
        a = np.zeros((6, 2), np.float32)
        b = np.zeros((4, 3), np.float32)
        h1 = trajectory_content_hash(a, ep.actions, ep.rewards, a, ep.terminals, ep.timeouts)
        h2 = trajectory_content_hash(b, ep.actions, ep.rewards, b, ep.terminals, ep.timeouts)
        assert h1 != h2
        big_endian = ep.observations.astype(">f4")
        assert trajectory_content_hash(big_endian, *ep.arrays()[1:]) == ep.content_hash()

    def test_fingerprint(self, ds, episodes):
        fp = ds.fingerprint()
        assert len(fp) == 64
        assert ds.with_name("renamed").fingerprint() == fp  # the name is not part of it (IDs are)
        assert ds.with_metadata({"other": 1}).fingerprint() == fp
        assert TrajectoryDataset.from_episodes("toy", "Other-v0", episodes).fingerprint() != fp
        assert TrajectoryDataset.from_episodes("toy", ds.env_id, episodes[::-1]).fingerprint() != fp
        relabeled = [e.replace(id="zz") if k == 0 else e for k, e in enumerate(episodes)]
        assert TrajectoryDataset.from_episodes("toy", ds.env_id, relabeled).fingerprint() != fp
        assert ds.forget_retain(ids=["bob-0"]).retain.fingerprint() != fp

    def test_verify_detects_wrong_recorded_hash(self, ds):
        infos = list(ds.infos)
        bad = infos[2]
        infos[2] = TrajectoryInfo(bad.id, bad.task, bad.source, bad.tags, bad.extra, bad.length, "0" * 64)
        forged = TrajectoryDataset(ds.name, ds.env_id, ds.transitions(), ds.boundaries, infos, ds.metadata)
        with pytest.raises(DatasetIntegrityError, match="bob-0") as ei:
            forged.verify()
        assert ei.value.trajectory_ids == ("bob-0",)
        ds.verify()


# ------------------------------------------------------------------------------------------------
# holdout split
# ------------------------------------------------------------------------------------------------
def numbered(rng, n, tasks=None):
    eps = [make_episode(rng, 2 + k % 3, task=None if tasks is None else tasks[k]) for k in range(n)]
    return TrajectoryDataset.from_episodes("h", "E-v0", eps)


class TestHoldout:
    def test_tail_is_last_fraction(self, rng):
        d = numbered(rng, 20)
        split = d.split_holdout(0.1, strategy="tail")
        assert split.holdout.ids == ("h/00018", "h/00019")
        assert split.train.ids == d.ids[:18]
        assert split.holdout_ids == split.holdout.ids

    @pytest.mark.parametrize(
        "n, fraction, k", [(10, 0.1, 1), (25, 0.1, 3), (5, 0.01, 1), (2, 0.9, 1), (30, 0.3, 9)]
    )
    def test_counts(self, rng, n, fraction, k):
        d = numbered(rng, n)
        for strategy in ("stratified", "tail", "random"):
            split = d.split_holdout(fraction, strategy=strategy)
            assert len(split.holdout) == k and len(split.train) == n - k

    def test_disjoint_complete_ordered_reproducible(self, rng):
        d = numbered(rng, 31)
        for strategy in ("stratified", "tail", "random"):
            a = d.split_holdout(0.2, seed=7, strategy=strategy)
            b = d.split_holdout(0.2, seed=7, strategy=strategy)
            assert a.train.ids == b.train.ids and a.holdout.ids == b.holdout.ids
            assert set(a.train.ids).isdisjoint(a.holdout.ids)
            assert set(a.train.ids) | set(a.holdout.ids) == set(d.ids)
            assert a.train.num_transitions + a.holdout.num_transitions == d.num_transitions
            for part in (a.train, a.holdout):
                assert list(part.ids) == sorted(part.ids)  # generated IDs sort in dataset order
        r0 = d.split_holdout(0.2, seed=0, strategy="random").holdout.ids
        r1 = d.split_holdout(0.2, seed=1, strategy="random").holdout.ids
        assert r0 != r1
        perm = np.random.default_rng(5).permutation(31)[:7]
        assert d.split_holdout(0.2, seed=5, strategy="random").holdout.ids == tuple(
            d.ids[k] for k in sorted(perm)
        )

    def test_edge_cases(self, rng):
        d = numbered(rng, 6)
        assert len(d.split_holdout(0.0).holdout) == 0 and len(d.split_holdout(0.0).train) == 6
        one = numbered(rng, 1)
        assert len(one.split_holdout(0.5).holdout) == 0
        for bad in (-0.1, 1.0, 1.5):
            with pytest.raises(DatasetError, match="fraction"):
                d.split_holdout(bad)
        with pytest.raises(DatasetError, match="strategy"):
            d.split_holdout(0.1, strategy="middle")
        with pytest.raises(DatasetError, match="stratify_by"):
            d.split_holdout(0.1, stratify_by="source")

    def test_stratified_by_task(self, rng):
        tasks = [0, 1, 2, 0, 1, 2, 0, 1, 2, 0, 1, 2, 0, 1, 2, 0, 1, 2, 0, 1]  # 7 of task 0 and 1, 6 of task 2
        d = numbered(rng, 20, tasks)
        split = d.split_holdout(0.25, strategy="tail", stratify_by="task")
        held = split.holdout
        # tail within each task: the last ceil(0.25 * n_task) trajectories of that task
        by_task = {t: [i for i, tt in zip(d.ids, tasks, strict=True) if tt == t] for t in (0, 1, 2)}
        expected = set(by_task[0][-2:]) | set(by_task[1][-2:]) | set(by_task[2][-2:])
        assert set(held.ids) == expected
        assert {t: sum(1 for i in held.infos if i.task == t) for t in (0, 1, 2)} == {0: 2, 1: 2, 2: 2}
        rnd = d.split_holdout(0.25, seed=3, strategy="random", stratify_by="task")
        assert {t: sum(1 for i in rnd.holdout.infos if i.task == t) for t in (0, 1, 2)} == {0: 2, 1: 2, 2: 2}
        assert (
            rnd.holdout.ids
            == d.split_holdout(0.25, seed=3, strategy="random", stratify_by="task").holdout.ids
        )


# ------------------------------------------------------------------------------------------------
# concat and returns
# ------------------------------------------------------------------------------------------------
class TestConcatAndReturns:
    def test_concat(self, ds):
        split = ds.forget_retain(ids=["bob-0", "toy/00007"])
        joined = TrajectoryDataset.concat([split.forget, split.retain], name="joined")
        assert joined.ids == split.forget.ids + split.retain.ids
        assert joined.name == "joined" and joined.metadata == ds.metadata
        assert joined.num_transitions == ds.num_transitions
        for traj_id in ds.ids:
            assert all(
                np.array_equal(a, b)
                for a, b in zip(rows_of(joined, traj_id), rows_of(ds, traj_id), strict=True)
            )
        with pytest.raises(DuplicateTrajectoryError, match="bob-0"):
            concat([ds, split.forget])
        other_env = TrajectoryDataset.from_episodes("o", "Other-v0", [ds.episode("bob-0").replace(id="new")])
        with pytest.raises(DatasetError, match="env_id"):
            concat([ds, other_env])
        with pytest.raises(DatasetError, match="at least one"):
            concat([])

    def test_returns_hand_computed(self):
        def ep(rewards, task, id):
            n = len(rewards)
            return Episode(
                np.zeros((n, 1)),
                np.zeros((n, 1)),
                rewards,
                np.zeros((n, 1)),
                [0] * n,
                [0] * n,
                id=id,
                task=task,
            )

        d = TrajectoryDataset.from_episodes(
            "r",
            "E-v0",
            [ep([1.0, 2.0], 0, "a"), ep([0.5], 0, "b"), ep([-1.0, -1.0, 4.0], 1, "c"), ep([3.0], None, "d")],
        )
        assert d.return_of("a") == 3.0 and d.return_of("c") == 2.0
        assert d.returns() == {"a": 3.0, "b": 0.5, "c": 2.0, "d": 3.0}
        assert d.returns_array().tolist() == [3.0, 0.5, 2.0, 3.0]
        assert d.task_return_ranges() == {0: (0.5, 3.0), 1: (2.0, 2.0)}
        with pytest.raises(UnknownTrajectoryError):
            d.return_of("zz")
