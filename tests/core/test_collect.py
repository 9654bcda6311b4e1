"""Behaviour of rff_core.collect: profiles, medium choice, task conditioning, rollouts, resume, pipeline."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3 import SAC

from rff_core.collect import (
    TaskConditionedEnv,
    add_collect_command,
    collect_dataset,
    get_profile,
    load_eval_history,
    main,
    make_policy_env,
    rollout_episodes,
    run_collect,
    run_policy,
    select_medium,
    train_sac,
)
from rff_core.data import TrajectoryDataset
from rff_core.envs import get_suite, make_env, task_parameters

TINY = get_profile("tiny")


def _untrained_sac(suite: str, seed: int = 0) -> SAC:
    """A freshly initialised policy: enough to exercise rollouts without training."""
    env = make_policy_env(suite, 50)
    return SAC("MlpPolicy", env, policy_kwargs={"net_arch": [16, 16]}, seed=seed, device="cpu",
               buffer_size=10, verbose=0)


@pytest.fixture(scope="module")
def halfcheetah_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny halfcheetah collection shared by the pipeline tests."""
    out = tmp_path_factory.mktemp("collect") / "halfcheetah"
    collect_dataset("halfcheetah", "tiny", out_dir=out, seed=0, progress=False)
    return out


# --- profiles ---------------------------------------------------------------------------------------------

def test_unknown_profile_lists_known_ones() -> None:
    with pytest.raises(ValueError, match=r"unknown collection profile 'huge'.*bench, small, tiny"):
        get_profile("huge")


def test_profile_rejects_bad_fraction_and_sizes() -> None:
    with pytest.raises(ValueError, match="medium_return_fraction"):
        TINY.replace(medium_return_fraction=1.5)
    with pytest.raises(ValueError, match="sac_steps"):
        TINY.replace(sac_steps=0)


def test_bench_profile_budget_matches_the_documented_scale() -> None:
    bench = get_profile("bench")
    assert bench.sac_steps == 200_000
    assert (bench.medium_episodes, bench.expert_episodes) == (500, 500)  # ≥ 1000 trajectories, as D4RL's files
    assert bench.max_episode_steps is None  # the env's own 1000-step limit → up to 1M transitions
    assert bench.medium_return_fraction == pytest.approx(1 / 3)


# --- medium selection -------------------------------------------------------------------------------------

def _history(returns: list[float]) -> list[dict[str, float]]:
    return [{"step": 100 * (i + 1), "mean_return": r} for i, r in enumerate(returns)]


def test_select_medium_picks_return_closest_to_a_third_of_the_way_to_final() -> None:
    # first 0, final 3000 → target 1000; 1100 (step 300) is 100 away, 800 (step 200) is 200 away.
    chosen = select_medium(_history([0.0, 800.0, 1100.0, 2500.0, 3000.0]), 1 / 3)
    assert chosen["step"] == 300
    assert chosen["target_return"] == pytest.approx(1000.0)
    assert (chosen["final_step"], chosen["final_return"]) == (500, 3000.0)


def test_select_medium_measures_from_the_first_evaluation() -> None:
    # All returns negative (Cheetah-Vel-like): first −300, final −30 → target −210, not −10.
    chosen = select_medium(_history([-300.0, -220.0, -150.0, -60.0, -30.0]), 1 / 3)
    assert chosen["target_return"] == pytest.approx(-210.0)
    assert chosen["step"] == 200
    # Positive start: first 600, final 1500 → target 900 (the first eval does not count as zero).
    assert select_medium(_history([600.0, 700.0, 880.0, 1200.0, 1500.0]), 1 / 3)["step"] == 300


def test_select_medium_ties_go_to_the_earliest_step_and_order_does_not_matter() -> None:
    history = _history([0.0, 90.0, 110.0, 300.0])  # target 100: steps 200 and 300 are both 10 away
    assert select_medium(history, 1 / 3)["step"] == 200
    assert select_medium(history[::-1], 1 / 3)["step"] == 200


def test_select_medium_needs_history() -> None:
    with pytest.raises(ValueError, match="empty"):
        select_medium([], 1 / 3)


# --- task conditioning ------------------------------------------------------------------------------------

def test_task_conditioned_obs_is_inner_obs_plus_exactly_the_task_parameters() -> None:
    wrapped = TaskConditionedEnv(make_env("cheetah-vel"), "cheetah-vel", seed=0)
    inner = make_env("cheetah-vel")
    obs, info = wrapped.reset(seed=7, options={"task": 5})
    ref, _ = inner.reset(seed=7, options={"task": 5})
    n = get_suite("cheetah-vel").obs_dim
    assert obs.shape == (n + task_parameters("cheetah-vel", 5).size,)
    np.testing.assert_array_equal(obs[:n], ref.astype(np.float32))
    np.testing.assert_array_equal(obs[n:], task_parameters("cheetah-vel", 5).astype(np.float32))
    assert info["task"] == 5
    action = np.full(6, 0.3, dtype=np.float32)
    obs2, r, *_ = wrapped.step(action)
    ref2, r_ref, *_ = inner.step(action)
    np.testing.assert_array_equal(obs2[:n], ref2.astype(np.float32))
    np.testing.assert_array_equal(obs2[n:], task_parameters("cheetah-vel", 5).astype(np.float32))
    assert r == r_ref  # same task → same reward: the wrapper really switched the inner env's task


def test_task_sampler_is_uniform_over_tasks_and_reproducible_under_a_seed() -> None:
    env = TaskConditionedEnv(make_env("cheetah-dir"), "cheetah-dir")

    def tasks(seed: int) -> list[int]:
        seq = [env.reset(seed=seed)[1]["task"]]
        seq += [env.reset()[1]["task"] for _ in range(59)]
        return seq

    first = tasks(3)
    assert first == tasks(3)
    assert first != tasks(4)
    assert 15 < first.count(0) < 45  # both tasks drawn (binomial(60, 1/2) lies here w.p. > 0.9999)
    for seq_task in first[:5]:
        assert task_parameters("cheetah-dir", seq_task)[0] in (1.0, -1.0)


# --- rollouts ---------------------------------------------------------------------------------------------

def test_multi_task_rollouts_log_the_inner_observation_and_tag_the_task() -> None:
    model = _untrained_sac("ant-dir")
    assert model.observation_space.shape == (27 + 2,)  # the policy does get the task
    episodes = rollout_episodes(model, "ant-dir", level="expert", n_episodes=1, seed=0, tasks=[3, 8],
                                max_episode_steps=20, n_envs=2)
    assert [ep.task for ep in episodes] == [3, 8]
    for ep in episodes:
        assert ep.observations.shape[1] == get_suite("ant-dir").obs_dim
        assert (ep.source, ep.tags) == ("sac-expert", ("expert",))
        # The first logged observation is what the plain env gives for that seed and task.
        ref, _ = make_env("ant-dir").reset(seed=ep.extra["env_seed"], options={"task": ep.task})
        np.testing.assert_array_equal(ep.observations[0], ref.astype(np.float32))


def test_rollouts_from_the_same_policy_and_seed_are_bit_identical() -> None:
    model = _untrained_sac("halfcheetah")
    kwargs = {"n_episodes": 3, "source": "sac-medium", "max_episode_steps": 30, "n_envs": 2}
    a = run_policy(model, "halfcheetah", seed=11, stochastic=True, **kwargs)
    b = run_policy(model, "halfcheetah", seed=11, stochastic=True, **kwargs)
    c = run_policy(model, "halfcheetah", seed=12, stochastic=True, **kwargs)
    d = run_policy(model, "halfcheetah", seed=11, stochastic=False, **kwargs)
    for x, y in zip(a, b, strict=True):
        for field in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
            np.testing.assert_array_equal(getattr(x, field), getattr(y, field))
    assert not np.array_equal(a[0].observations, c[0].observations)  # other seed, other start state
    assert not np.array_equal(a[0].actions, d[0].actions)  # sampling differs from the mean action
    assert len({ep.env_seed for ep in a}) == 3  # each episode has its own seed


def test_time_limit_is_a_timeout_and_a_fall_is_a_terminal() -> None:
    # HalfCheetah never terminates: every episode is cut by the time limit.
    for ep in run_policy(_untrained_sac("halfcheetah"), "halfcheetah", n_episodes=2, seed=0, source="x",
                         max_episode_steps=25):
        assert len(ep.rewards) == 25
        assert not ep.terminals.any()
        assert ep.timeouts[-1] and not ep.timeouts[:-1].any()
        np.testing.assert_array_equal(ep.next_observations[:-1], ep.observations[1:])
    # An untrained Hopper falls: a terminal on the last step, never a timeout there as well.
    episodes = run_policy(_untrained_sac("hopper"), "hopper", n_episodes=4, seed=0, source="x",
                          max_episode_steps=400)
    fell = [ep for ep in episodes if ep.terminals.any()]
    assert fell, "expected at least one untrained Hopper episode to terminate"
    for ep in episodes:
        assert not ep.terminals[:-1].any() and not ep.timeouts[:-1].any()
        assert ep.terminals[-1] != ep.timeouts[-1]  # exactly one reason to end
        assert ep.timeouts[-1] == (len(ep.rewards) == 400)


# --- SAC training and resume ------------------------------------------------------------------------------

def test_sac_resumes_to_a_bigger_budget_and_keeps_earlier_checkpoints(tmp_path: Path) -> None:
    work = tmp_path / "sac"
    first = train_sac("halfcheetah", TINY.replace(sac_steps=200), work, seed=0, progress=False)
    assert (first.num_timesteps, first.trained_this_call) == (200, 200)
    assert [e["step"] for e in first.evals] == [100, 200]
    kept = first.policy_path(100).read_bytes()
    again = train_sac("halfcheetah", TINY.replace(sac_steps=200), work, seed=0, progress=False)
    assert again.trained_this_call == 0  # finished run: nothing recomputed

    resumed = train_sac("halfcheetah", TINY, work, seed=0, progress=False)
    assert (resumed.num_timesteps, resumed.trained_this_call) == (300, 100)
    assert [e["step"] for e in load_eval_history(work)] == [100, 200, 300]
    assert resumed.policy_path(100).read_bytes() == kept
    assert json.loads((work / "progress.json").read_text())["done"] is True
    assert SAC.load(str(resumed.policy_path(300)), device="cpu").num_timesteps == 300

    with pytest.raises(ValueError, match="learning_rate"):
        train_sac("halfcheetah", TINY.replace(learning_rate=1e-3), work, seed=0, progress=False)


def test_sac_training_uses_the_thread_count_asked_for(tmp_path: Path) -> None:
    import torch

    before = torch.get_num_threads()
    try:
        train_sac("halfcheetah", TINY.replace(sac_steps=100, eval_every=100), tmp_path / "two", seed=0,
                  progress=False, threads=2)
        assert torch.get_num_threads() == 2
        train_sac("halfcheetah", TINY.replace(sac_steps=100, eval_every=100), tmp_path / "one", seed=0,
                  progress=False)
        assert torch.get_num_threads() == 1  # the default leaves a core to a second process
        with pytest.raises(ValueError, match="threads must be at least 1"):
            train_sac("halfcheetah", TINY, tmp_path / "none", seed=0, progress=False, threads=0)
    finally:
        torch.set_num_threads(before)


def test_sac_training_is_deterministic_under_a_seed(tmp_path: Path) -> None:
    prof = TINY.replace(sac_steps=150, eval_every=150)
    a = train_sac("cheetah-dir", prof, tmp_path / "a", seed=1, progress=False)
    b = train_sac("cheetah-dir", prof, tmp_path / "b", seed=1, progress=False)
    assert [e["returns"] for e in a.evals] == [e["returns"] for e in b.evals]
    assert set(a.evals[0]["task_returns"]) == {"0", "1"}  # evaluation covers every task


# --- pipeline ---------------------------------------------------------------------------------------------

def test_pipeline_builds_the_promised_medium_expert_dataset(halfcheetah_run: Path) -> None:
    ds = TrajectoryDataset.load(halfcheetah_run / "dataset")
    assert ds.name == "halfcheetah-medium-expert"
    assert ds.env_id == "HalfCheetah-v5"
    assert list(ds.ids) == [f"halfcheetah-medium-expert/{i:05d}" for i in range(4)]
    assert [i.source for i in ds.infos] == ["sac-medium"] * 2 + ["sac-expert"] * 2
    assert [i.tags for i in ds.infos] == [("medium",)] * 2 + [("expert",)] * 2
    assert ds.num_transitions == 4 * TINY.max_episode_steps

    evals = load_eval_history(halfcheetah_run / "sac")
    assert [e["step"] for e in evals] == [100, 200, 300]
    medium = ds.metadata["medium_checkpoint"]
    assert medium == select_medium(evals, TINY.medium_return_fraction)
    assert ds.metadata["expert_checkpoint"]["step"] == 300
    assert [i.extra["policy_step"] for i in ds.infos] == [medium["step"]] * 2 + [300] * 2
    assert set(ds.metadata["wall_s"]) >= {"sac", "rollout-medium", "rollout-expert", "dataset"}


def test_pipeline_resumes_from_cache_without_recomputing(halfcheetah_run: Path) -> None:
    stamp = {p: p.stat().st_mtime_ns for p in (halfcheetah_run / "sac" / "evals.json",
                                               halfcheetah_run / "rollouts" / "sac-expert")}
    ds = collect_dataset("halfcheetah", "tiny", out_dir=halfcheetah_run, seed=0, progress=False)
    assert ds.num_trajectories == 4
    assert {p: p.stat().st_mtime_ns for p in stamp} == stamp
    with pytest.raises(ValueError, match="other arguments"):
        collect_dataset("halfcheetah", "tiny", out_dir=halfcheetah_run, seed=1, progress=False)


def test_rollout_stage_is_recomputed_bit_identically_from_the_same_checkpoint(
    halfcheetah_run: Path, tmp_path: Path
) -> None:
    # Reuse the SAC stage, drop every later stage: the rollouts must come out the same.
    copy = tmp_path / "copy"
    shutil.copytree(halfcheetah_run, copy)
    shutil.rmtree(copy / "rollouts")
    shutil.rmtree(copy / "dataset")
    again = collect_dataset("halfcheetah", "tiny", out_dir=copy, seed=0, progress=False)
    original = TrajectoryDataset.load(halfcheetah_run / "dataset")
    for a, b in zip(original.episodes(), again.episodes(), strict=True):
        assert a.equals(b)


def test_multi_task_pipeline_defaults_to_expert_data_on_every_task(tmp_path: Path) -> None:
    ds = collect_dataset("cheetah-dir", TINY.replace(sac_steps=100), out_dir=tmp_path / "cd", progress=False)
    assert ds.name == "cheetah-dir-expert"
    assert [i.task for i in ds.infos] == [0, 1]  # episodes_per_task = 1
    assert {i.source for i in ds.infos} == {"sac-expert"}
    assert ds.obs_dim == get_suite("cheetah-dir").obs_dim  # task parameters not logged


def test_cli_prints_a_table_and_writes_a_summary(
    halfcheetah_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["--suite", "halfcheetah", "--profile", "tiny", "--kind", "medium-expert",
                 "--out", str(halfcheetah_run), "--seed", "0", "--no-progress"])
    assert code == 0
    out = capsys.readouterr().out
    assert "sac-medium" in out and "sac-expert" in out and "medium checkpoint: step" in out
    summary = json.loads((halfcheetah_run / "summary.json").read_text())
    assert summary["transitions"] == 200 and summary["episodes"] == 4
    assert summary["sources"]["sac-expert"]["episodes"] == 2


def test_collect_command_registers_under_rff_data() -> None:
    parser = argparse.ArgumentParser(prog="rff")
    data = parser.add_subparsers(dest="command").add_parser("data").add_subparsers(dest="data_command")
    add_collect_command(data)
    args = parser.parse_args(["data", "collect", "--suite", "halfcheetah", "--profile", "bench",
                              "--kind", "medium-expert", "--out", "d", "--seed", "3", "--no-progress"])
    assert args.func is run_collect
    assert (args.suite, args.profile, args.kind, args.seed, args.no_progress) == (
        "halfcheetah", "bench", "medium-expert", 3, True)
    assert args.out == Path("d")
    with pytest.raises(SystemExit):
        parser.parse_args(["data", "collect", "--suite", "pong", "--out", "d"])
