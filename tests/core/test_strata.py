"""The stratified held-out split and forget draws: proportional per stratum, seeded, and blind to dataset order."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from rff_core.data import DatasetError, Episode, TrajectoryDataset
from rff_core.data.strata import stratified_choice, trajectory_strata
from rff_core.experiments.sampling import sample_forget_ids


def _episode(rng: np.random.Generator, traj_id: str, source: str, mean_reward: float, task: int | None) -> Episode:
    length = 4
    obs = rng.standard_normal((length + 1, 3)).astype(np.float32)
    return Episode(observations=obs[:-1], actions=rng.uniform(-1, 1, (length, 2)).astype(np.float32),
                   rewards=(mean_reward + 0.01 * rng.standard_normal(length)).astype(np.float32),
                   next_observations=obs[1:], terminals=np.zeros(length, bool), timeouts=np.arange(length) == 3,
                   id=traj_id, source=source, task=task)


def medium_then_expert(n_medium: int = 60, n_expert: int = 40, *, tasks: int = 1, order: str = "file",
                       seed: int = 0) -> TrajectoryDataset:
    """A D4RL-shaped file: all medium trajectories, then all expert ones, returns spread within each source."""
    rng = np.random.default_rng(seed)
    rows = [(f"m-{k:03d}", "sac-medium", 1.0 + k / n_medium, k % tasks) for k in range(n_medium)]
    rows += [(f"e-{k:03d}", "sac-expert", 5.0 + k / n_expert, k % tasks) for k in range(n_expert)]
    if order == "reversed":
        rows = rows[::-1]
    elif order == "by-return-descending":
        rows = sorted(rows, key=lambda r: -r[2])
    elif order == "shuffled":
        rows = [rows[i] for i in np.random.default_rng(99).permutation(len(rows))]
    episodes = [_episode(rng, i, s, r, t if tasks > 1 else None) for i, s, r, t in rows]
    return TrajectoryDataset.from_episodes("me", "HalfCheetah-v5", episodes)


def test_the_tail_split_holds_out_one_source_and_the_stratified_split_both() -> None:
    data = medium_then_expert()
    tail = data.split_holdout(0.1, strategy="tail")
    assert {data.info(i).source for i in tail.holdout_ids} == {"sac-expert"}  # the flaw this split fixes
    split = data.split_holdout(0.1)  # the default
    sources = Counter(data.info(i).source for i in split.holdout_ids)
    assert sources == {"sac-medium": 6, "sac-expert": 4}
    assert set(split.train.ids) | set(split.holdout_ids) == set(data.ids)
    assert set(split.train.ids).isdisjoint(split.holdout_ids)
    assert list(split.holdout_ids) == [i for i in data.ids if i in set(split.holdout_ids)]  # dataset order


def test_held_out_returns_cover_the_range_of_every_source() -> None:
    data = medium_then_expert(100, 100)
    held = data.split_holdout(0.1, seed=3).holdout_ids
    strata = trajectory_strata(data)
    # 10 % of 100 per source, one from each return decile of each source
    assert Counter(strata[i][1:] for i in held) == {(s, b): 1 for s in ("sac-medium", "sac-expert")
                                                                     for b in range(10)}


@pytest.mark.parametrize("order", ["reversed", "by-return-descending", "shuffled"])
def test_reordering_the_file_does_not_change_what_is_held_out_or_forgotten(order: str) -> None:
    base, moved = medium_then_expert(tasks=3), medium_then_expert(tasks=3, order=order)
    assert set(base.ids) == set(moved.ids) and base.ids != moved.ids
    for seed in (0, 1):
        assert set(base.split_holdout(0.1, seed).holdout_ids) == set(moved.split_holdout(0.1, seed).holdout_ids)
        for fraction in (0.01, 0.05, 0.25):
            assert set(sample_forget_ids(base, fraction, seed)) == set(sample_forget_ids(moved, fraction, seed))


def test_every_stratum_gets_its_share_within_one_and_the_count_is_exact() -> None:
    data = medium_then_expert(37, 23, tasks=3)
    strata = trajectory_strata(data)
    sizes = Counter(strata.values())
    for count in (1, 5, 11, 30, 59):
        chosen = stratified_choice(data, count, seed=4, salt="holdout")
        assert len(chosen) == count == len(set(chosen))
        got = Counter(strata[i] for i in chosen)
        for stratum, n_s in sizes.items():
            assert abs(got.get(stratum, 0) - count * n_s / len(data.ids)) < 1.0
        for level in (0, 1):  # each task, and each source within its task, within one of its share
            coarse = Counter(strata[i][: level + 1] for i in chosen)
            for key, n_key in Counter(s[: level + 1] for s in strata.values()).items():
                assert abs(coarse.get(key, 0) - count * n_key / len(data.ids)) < 1.0 + level


def test_seeds_and_salts_give_independent_draws() -> None:
    data = medium_then_expert(200, 200)
    a, b = data.split_holdout(0.1, 0).holdout_ids, data.split_holdout(0.1, 1).holdout_ids
    assert a != b and data.split_holdout(0.1, 0).holdout_ids == a  # seeded, reproducible
    forget = sample_forget_ids(data, 0.1, 0)
    # the forget draw is keyed apart from the held-out draw: overlap near chance (10 % of 40), not total
    assert len(set(forget) & set(a)) < 15
    assert sample_forget_ids(data, 0.05, 0) != forget[: len(sample_forget_ids(data, 0.05, 0))]


def test_multi_task_strata_hold_out_every_task() -> None:
    data = medium_then_expert(60, 60, tasks=4)
    held = data.split_holdout(0.1).holdout_ids
    assert Counter(data.info(i).task for i in held) == {0: 3, 1: 3, 2: 3, 3: 3}


def test_unknown_strategy_and_ids_are_named() -> None:
    data = medium_then_expert(5, 5)
    with pytest.raises(DatasetError, match="stratified, tail, random"):
        data.split_holdout(0.1, strategy="middle")  # type: ignore[arg-type]
    with pytest.raises(DatasetError, match="nope"):
        stratified_choice(data, 1, seed=0, salt="x", among=["nope"])
