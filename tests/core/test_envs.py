"""Tests of rff_core.envs: registration, multi-task envs (rewards recomputed from MuJoCo data), scores."""

from __future__ import annotations

import importlib
import json
import math
import pickle
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import rff_core.envs as envs
from rff_core.envs import (
    ANT_DIR_GOAL_ANGLES,
    CHEETAH_VEL_GOALS,
    TaskReturnRange,
    get_suite,
    make_env,
    normalized_score,
    task_parameters,
)

MULTI_TASK_IDS = ["rff/CheetahDir-v0", "rff/CheetahVel-v0", "rff/AntDir-v0"]
DT = 5 * 0.01  # frame_skip × the xml's timestep, for both half_cheetah.xml and ant.xml


def _no_warning_check_env(env: gym.Env) -> None:
    # The ±inf Box bounds warning is issued for every gymnasium MuJoCo env; anything else is a failure.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    unexpected = [
        str(w.message)
        for w in caught
        if "infinity" not in str(w.message) and "different from" not in str(w.message)
    ]
    assert unexpected == []


# --------------------------------------------------------------------------- registration and specs


@pytest.mark.parametrize("gym_id", MULTI_TASK_IDS)
def test_check_env_passes(gym_id: str) -> None:
    env = gym.make(gym_id)
    _no_warning_check_env(env.unwrapped)
    _no_warning_check_env(env)


@pytest.mark.parametrize(
    ("gym_id", "obs_dim", "act_dim"),
    [("rff/CheetahDir-v0", 20, 6), ("rff/CheetahVel-v0", 20, 6), ("rff/AntDir-v0", 27, 8)],
)
def test_registered_spaces_and_time_limit(gym_id: str, obs_dim: int, act_dim: int) -> None:
    env = gym.make(gym_id)
    assert env.spec is not None and env.spec.max_episode_steps == 200
    assert env.observation_space.shape == (obs_dim,)
    assert env.action_space.shape == (act_dim,)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (obs_dim,)
    # A tiny constant action keeps the ant upright, so only the time limit can end the episode.
    action = np.full(act_dim, 0.05, dtype=np.float32)
    for step in range(1, 201):
        obs, _, terminated, truncated, _ = env.step(action)
        assert obs.shape == (obs_dim,)
        assert not terminated
        assert truncated == (step == 200)


def test_registration_is_idempotent() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium warns "Overriding environment ..." on re-registration
        envs.register_envs()
        envs.register_envs()
        importlib.reload(envs)
    for gym_id in MULTI_TASK_IDS:
        assert gym_id in gym.registry


def test_make_env_max_episode_steps_override() -> None:
    env = make_env("cheetah-dir", max_episode_steps=3)
    env.reset(seed=0)
    flags = [env.step(np.zeros(6))[3] for _ in range(3)]
    assert flags == [False, False, True]


# --------------------------------------------------------------------------- rewards, by hand


def _cheetah_step(gym_id: str, task: int, action: np.ndarray) -> tuple[float, float, float, dict]:
    """Set a known state, step once, return (x_before, x_after, reward, info)."""
    env = gym.make(gym_id, task=task)
    env.reset(seed=0)
    u = env.unwrapped
    qpos = np.array([0.3, 0.02, -0.1, 0.2, 0.1, -0.2, 0.15, 0.05, -0.05])
    qvel = np.array([1.5, 0.0, 0.1, 0.5, -0.5, 0.2, 0.3, -0.1, 0.0])
    u.set_state(qpos, qvel)
    x_before = float(u.data.qpos[0])
    _, reward, terminated, truncated, info = env.step(action)
    assert not terminated and not truncated
    return x_before, float(u.data.qpos[0]), float(reward), info


def test_cheetah_dir_reward_flips_with_direction() -> None:
    action = np.array([0.5, -0.5, 0.2, 0.1, -0.3, 0.4])
    ctrl = 0.05 * (0.25 + 0.25 + 0.04 + 0.01 + 0.09 + 0.16)  # 0.05·‖a‖² = 0.04
    x0, x1, r_fwd, info_fwd = _cheetah_step("rff/CheetahDir-v0", 0, action)
    _, x1_back, r_back, info_back = _cheetah_step("rff/CheetahDir-v0", 1, action)
    assert x0 == pytest.approx(0.3)
    assert x1_back == x1  # same state and action: the physics does not depend on the task
    v_x = (x1 - x0) / DT
    assert abs(v_x) > 0.5  # the test is only meaningful if the velocity term is not ~0
    assert r_fwd == pytest.approx(v_x - ctrl, rel=1e-9, abs=1e-12)
    assert r_back == pytest.approx(-v_x - ctrl, rel=1e-9, abs=1e-12)
    assert info_fwd["task"] == 0 and info_fwd["direction"] == 1.0
    assert info_back["task"] == 1 and info_back["direction"] == -1.0
    assert info_fwd["x_velocity"] == pytest.approx(v_x)
    assert info_fwd["ctrl_cost"] == pytest.approx(ctrl)
    assert info_back["task_reward"] == pytest.approx(-v_x)


def test_cheetah_vel_reward_two_goals() -> None:
    action = np.array([-1.0, 1.0, 0.0, 0.0, 0.5, -0.5])
    ctrl = 0.05 * (1.0 + 1.0 + 0.25 + 0.25)  # 0.125
    x0, x1, r_slow, info_slow = _cheetah_step("rff/CheetahVel-v0", 0, action)  # goal 0.075
    _, _, r_fast, info_fast = _cheetah_step("rff/CheetahVel-v0", 39, action)  # goal 3.0
    v_x = (x1 - x0) / DT
    assert r_slow == pytest.approx(-abs(v_x - 0.075) - ctrl, rel=1e-9, abs=1e-12)
    assert r_fast == pytest.approx(-abs(v_x - 3.0) - ctrl, rel=1e-9, abs=1e-12)
    assert r_slow != pytest.approx(r_fast)
    assert info_slow["goal_velocity"] == pytest.approx(0.075)
    assert info_fast["goal_velocity"] == pytest.approx(3.0)
    assert info_fast["task"] == 39


def test_cheetah_observation_layout() -> None:
    env = gym.make("rff/CheetahDir-v0")
    env.reset(seed=1)
    obs, *_ = env.step(np.full(6, 0.2))
    data = env.unwrapped.data
    torso = env.unwrapped.model.body("torso").id
    np.testing.assert_array_equal(obs[:8], data.qpos[1:])
    np.testing.assert_array_equal(obs[8:17], data.qvel)
    np.testing.assert_array_equal(obs[17:], data.xpos[torso])


def _ant_step(task: int, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, bool, dict]:
    """Walk into ground contact, then step once; (xy_before, xy_after, cfrc_ext, reward, terminated, info)."""
    env = gym.make("rff/AntDir-v0", task=task)
    env.reset(seed=0)
    for _ in range(30):  # ~1.5 s of pushing puts feet on the ground, so the contact term is non-zero
        env.step(np.full(8, 0.3))
    u = env.unwrapped
    torso = u.model.body("torso").id
    xy_before = u.data.xpos[torso][:2].copy()
    _, reward, terminated, _, info = env.step(action)
    return xy_before, u.data.xpos[torso][:2].copy(), u.data.cfrc_ext.copy(), float(reward), terminated, info


@pytest.mark.parametrize("task", [0, 17])
def test_ant_dir_reward_by_hand(task: int) -> None:
    action = np.array([0.5, -0.5, 0.5, -0.5, 1.0, 0.0, 0.0, -1.0])
    ctrl = 0.5 * (4 * 0.25 + 1.0 + 1.0)  # 0.5·‖a‖² = 1.5
    xy0, xy1, cfrc, reward, terminated, info = _ant_step(task, action)
    theta = ANT_DIR_GOAL_ANGLES[task]
    velocity = (xy1 - xy0) / DT
    forward = velocity[0] * math.cos(theta) + velocity[1] * math.sin(theta)
    contact = 0.5e-3 * float(np.sum(np.clip(cfrc, -1.0, 1.0) ** 2))
    assert contact > 0.0
    assert not terminated
    assert reward == pytest.approx(forward - ctrl - contact + 1.0, rel=1e-9, abs=1e-12)
    assert info["task"] == task and info["goal_angle"] == pytest.approx(theta)
    assert info["forward_velocity"] == pytest.approx(forward)
    assert info["ctrl_cost"] == pytest.approx(ctrl)
    assert info["contact_cost"] == pytest.approx(contact)
    assert info["survive_reward"] == 1.0


def test_ant_dir_direction_dot_product_depends_on_task() -> None:
    action = np.zeros(8)
    xy0, xy1, _, r_a, _, _ = _ant_step(3, action)
    _, _, _, r_b, _, _ = _ant_step(4, action)
    v = (xy1 - xy0) / DT
    ta, tb = ANT_DIR_GOAL_ANGLES[3], ANT_DIR_GOAL_ANGLES[4]
    # Same physics, so the reward difference is the difference of the projections alone.
    expected = v[0] * (math.cos(ta) - math.cos(tb)) + v[1] * (math.sin(ta) - math.sin(tb))
    assert r_a - r_b == pytest.approx(expected, rel=1e-9, abs=1e-12)
    assert abs(expected) > 1e-3


def test_ant_dir_terminates_when_torso_height_out_of_range() -> None:
    env = gym.make("rff/AntDir-v0")
    env.reset(seed=0)
    u = env.unwrapped
    qpos = u.init_qpos.copy()
    qpos[2] = 1.5  # above the healthy range [0.2, 1.0]; one 0.05 s step falls ~1 cm
    u.set_state(qpos, np.zeros(14))
    _, _, terminated, truncated, _ = env.step(np.zeros(8))
    assert terminated and not truncated
    # The ant's legs hold the torso above 0.3, so the lower bound is checked on a placed state.
    qpos[2] = 0.15
    u.set_state(qpos, np.zeros(14))
    assert not u.is_healthy
    qpos[2] = 0.6
    u.set_state(qpos, np.zeros(14))
    assert u.is_healthy
    _, _, terminated, _, _ = env.step(np.zeros(8))
    assert not terminated


def test_ant_dir_observation_layout() -> None:
    env = gym.make("rff/AntDir-v0")
    env.reset(seed=2)
    obs, *_ = env.step(np.full(8, 0.1))
    data = env.unwrapped.data
    np.testing.assert_array_equal(obs, np.concatenate([data.qpos[2:], data.qvel]))


# --------------------------------------------------------------------------- task selection


@pytest.mark.parametrize(
    ("gym_id", "task_a", "task_b"),
    [(MULTI_TASK_IDS[0], 0, 1), (MULTI_TASK_IDS[1], 0, 39), (MULTI_TASK_IDS[2], 0, 49)],
)
def test_observation_does_not_contain_task(gym_id: str, task_a: int, task_b: int) -> None:
    env_a, env_b = gym.make(gym_id, task=task_a), gym.make(gym_id, task=task_b)
    obs_a, _ = env_a.reset(seed=7)
    obs_b, _ = env_b.reset(seed=7)
    np.testing.assert_array_equal(obs_a, obs_b)
    obs_c, _ = env_a.reset(seed=7, options={"task": task_b})
    np.testing.assert_array_equal(obs_a, obs_c)
    obs_d, _ = env_a.reset(seed=8)
    assert not np.array_equal(obs_a, obs_d)  # the seed does drive the reset noise


@pytest.mark.parametrize("gym_id", MULTI_TASK_IDS)
def test_reset_option_persists_and_bad_index_raises(gym_id: str) -> None:
    env = gym.make(gym_id)
    n_tasks = get_suite(gym_id).n_tasks
    _, info = env.reset(seed=0)
    assert info["task"] == 0
    _, info = env.reset(options={"task": 1})
    assert info["task"] == 1
    _, info = env.reset()
    assert info["task"] == 1
    info = env.step(env.action_space.sample())[4]
    assert info["task"] == 1
    env.unwrapped.set_task(n_tasks - 1)
    assert env.step(env.action_space.sample())[4]["task"] == n_tasks - 1
    with pytest.raises(ValueError, match="out of range"):
        env.reset(options={"task": n_tasks})
    with pytest.raises(ValueError, match="out of range"):
        env.unwrapped.set_task(-1)
    with pytest.raises(TypeError):
        env.unwrapped.set_task(1.0)
    with pytest.raises(TypeError):
        env.unwrapped.set_task(True)
    assert env.unwrapped.task == n_tasks - 1  # failed switches leave the task unchanged
    with pytest.raises(ValueError, match="out of range"):
        gym.make(gym_id, task=n_tasks)


def test_pickled_env_keeps_current_task() -> None:
    env = envs.CheetahVelEnv(task=2)
    env.set_task(5)
    clone = pickle.loads(pickle.dumps(env))
    assert clone.task == 5 and clone.goal_velocity == pytest.approx(0.45)


def test_reward_changing_kwargs_are_rejected() -> None:
    with pytest.raises(TypeError, match="ctrl_cost_weight"):
        envs.CheetahDirEnv(ctrl_cost_weight=0.1)
    with pytest.raises(TypeError, match="include_cfrc_ext_in_observation"):
        envs.AntDirEnv(include_cfrc_ext_in_observation=True)


# --------------------------------------------------------------------------- task parameters


def test_cheetah_vel_goals_are_the_linspace() -> None:
    assert CHEETAH_VEL_GOALS.shape == (40,)
    np.testing.assert_allclose(CHEETAH_VEL_GOALS, 0.075 * np.arange(1, 41), rtol=0, atol=1e-12)
    assert not CHEETAH_VEL_GOALS.flags.writeable


def test_ant_dir_angles_fixed_across_imports() -> None:
    assert ANT_DIR_GOAL_ANGLES.shape == (50,)
    assert ANT_DIR_GOAL_ANGLES.min() >= 0.0 and ANT_DIR_GOAL_ANGLES.max() < 2 * np.pi
    assert len(np.unique(ANT_DIR_GOAL_ANGLES)) == 50
    code = "import json, rff_core.envs as e; print(json.dumps(e.ANT_DIR_GOAL_ANGLES.tolist()))"
    repo_root = Path(envs.__file__).resolve().parents[2]  # so the child imports this checkout's rff_core
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=repo_root
    ).stdout
    assert json.loads(out) == ANT_DIR_GOAL_ANGLES.tolist()  # bit-identical in a fresh interpreter


def test_task_parameters() -> None:
    np.testing.assert_array_equal(task_parameters("cheetah-dir", 0), [1.0])
    np.testing.assert_array_equal(task_parameters("cheetah-dir", 1), [-1.0])
    np.testing.assert_allclose(task_parameters("cheetah-vel", 3), [0.3])
    theta = ANT_DIR_GOAL_ANGLES[11]
    np.testing.assert_allclose(task_parameters("rff/AntDir-v0", 11), [math.cos(theta), math.sin(theta)])
    assert task_parameters("hopper").shape == (0,)
    assert task_parameters("hopper", 0).shape == (0,)
    assert get_suite("ant-dir").task_param_dim == 2 and get_suite("walker2d").task_param_dim == 0
    with pytest.raises(ValueError, match="out of range"):
        task_parameters("cheetah-dir", 2)
    with pytest.raises(ValueError, match="out of range"):
        task_parameters("hopper", 1)


# --------------------------------------------------------------------------- suite table


SUITE_TABLE = [
    ("hopper", "Hopper-v5", 1000, 1, 11, 3, "hopper"),
    ("halfcheetah", "HalfCheetah-v5", 1000, 1, 17, 6, "halfcheetah"),
    ("walker2d", "Walker2d-v5", 1000, 1, 17, 6, "walker2d"),
    ("ant", "Ant-v5", 1000, 1, 105, 8, "ant"),
    ("cheetah-dir", "rff/CheetahDir-v0", 200, 2, 20, 6, None),
    ("cheetah-vel", "rff/CheetahVel-v0", 200, 40, 20, 6, None),
    ("ant-dir", "rff/AntDir-v0", 200, 50, 27, 8, None),
]


@pytest.mark.parametrize(("name", "gym_id", "steps", "n_tasks", "obs_dim", "act_dim", "d4rl"), SUITE_TABLE)
def test_suite_table_matches_envs(
    name: str, gym_id: str, steps: int, n_tasks: int, obs_dim: int, act_dim: int, d4rl: str | None
) -> None:
    suite = get_suite(name)
    assert get_suite(gym_id) is suite
    assert (
        suite.gym_id,
        suite.max_episode_steps,
        suite.n_tasks,
        suite.obs_dim,
        suite.act_dim,
        suite.d4rl_key,
    ) == (
        gym_id,
        steps,
        n_tasks,
        obs_dim,
        act_dim,
        d4rl,
    )
    assert suite.multi_task == (n_tasks > 1)
    env = make_env(name, task=n_tasks - 1)
    assert env.spec is not None and env.spec.id == gym_id and env.spec.max_episode_steps == steps
    assert env.observation_space.shape == (obs_dim,) and env.action_space.shape == (act_dim,)


def test_make_env_single_task() -> None:
    env = make_env("halfcheetah")
    assert env.spec is not None and env.spec.id == "HalfCheetah-v5"
    obs, _ = env.reset(seed=0)
    assert obs.shape == (17,)
    with pytest.raises(ValueError, match="out of range"):
        make_env("halfcheetah", task=1)


def test_unknown_suite_lists_valid_names() -> None:
    with pytest.raises(ValueError, match="unknown task suite 'cheeta-vel'") as excinfo:
        get_suite("cheeta-vel")
    for name in ("hopper", "halfcheetah", "walker2d", "ant", "cheetah-dir", "cheetah-vel", "ant-dir"):
        assert name in str(excinfo.value)
    with pytest.raises(ValueError, match="valid names"):
        make_env("Humanoid-v5")


# --------------------------------------------------------------------------- scores


@pytest.mark.parametrize(
    ("suite", "low", "high"),
    [
        ("hopper", -20.272305, 3234.3),
        ("halfcheetah", -280.178953, 12135.0),
        ("walker2d", 1.629008, 4592.3),
        ("Ant-v5", -325.6, 3879.7),
    ],
)
def test_normalized_score_reference_points(suite: str, low: float, high: float) -> None:
    assert normalized_score(suite, low) == pytest.approx(0.0, abs=1e-9)
    assert normalized_score(suite, high) == pytest.approx(100.0)
    assert normalized_score(suite, (low + high) / 2) == pytest.approx(50.0)
    assert isinstance(normalized_score(suite, high), float)


def test_normalized_score_values_and_arrays() -> None:
    # halfcheetah: 100·(0 + 280.178953)/(12135 + 280.178953) = 28017.8953/12415.178953
    assert normalized_score("halfcheetah", 0.0) == pytest.approx(2.256745, abs=1e-6)
    # hopper: range 3254.572305, so low + range/2 = 1607.0138475 and low + 1.5·range = 4861.5861525
    scores = normalized_score("hopper", np.array([[-20.272305, 3234.3], [1607.0138475, 4861.5861525]]))
    assert isinstance(scores, np.ndarray) and scores.shape == (2, 2)
    np.testing.assert_allclose(scores, [[0.0, 100.0], [50.0, 150.0]], atol=1e-9)


def test_normalized_score_rejects_suites_without_reference() -> None:
    with pytest.raises(ValueError, match="no D4RL reference"):
        normalized_score("cheetah-vel", 100.0)
    with pytest.raises(ValueError, match="valid names"):
        normalized_score("pendulum", 1.0)


def test_task_return_range_maths_and_round_trip() -> None:
    ranges = TaskReturnRange.from_returns({3: [-5.0, 5.0, 0.0], 0: np.array([10.0, 30.0, 20.0])})
    assert ranges.tasks == (0, 3)
    assert ranges.range_of(0) == (10.0, 30.0) and ranges.range_of(3) == (-5.0, 5.0)
    assert ranges.normalize(0, 10.0) == pytest.approx(0.0)
    assert ranges.normalize(0, 25.0) == pytest.approx(75.0)  # 100·15/20
    assert ranges.normalize(3, 5.0) == pytest.approx(100.0)
    assert ranges.normalize(3, -7.5) == pytest.approx(-25.0)  # not clipped: 100·(−2.5)/10
    np.testing.assert_allclose(ranges.normalize(3, np.array([-5.0, 0.0, 15.0])), [0.0, 50.0, 200.0])
    as_json = json.loads(json.dumps(ranges.to_dict()))
    assert as_json == {"ranges": {"0": [10.0, 30.0], "3": [-5.0, 5.0]}}
    assert TaskReturnRange.from_dict(as_json) == ranges


def test_task_return_range_errors() -> None:
    degenerate = TaskReturnRange.from_returns({0: [1.0, 2.0], 1: [7.0, 7.0]})
    assert degenerate.normalize(0, 1.5) == pytest.approx(50.0)
    with pytest.raises(ValueError, match="degenerate"):
        degenerate.normalize(1, 7.0)
    with pytest.raises(ValueError, match=r"known tasks: \[0, 1\]"):
        degenerate.normalize(2, 1.0)
    with pytest.raises(ValueError, match="no episode returns"):
        TaskReturnRange.from_returns({0: []})
    with pytest.raises(ValueError, match="below min"):
        TaskReturnRange((0,), (2.0,), (1.0,))
    with pytest.raises(ValueError, match="ascending"):
        TaskReturnRange((1, 1), (0.0, 0.0), (1.0, 1.0))
    with pytest.raises(ValueError, match="not finite"):
        TaskReturnRange.from_returns({0: [1.0, float("nan")]})


def test_mujoco_warnings_go_to_logging_not_stdout_or_disk(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture, caplog: pytest.LogCaptureFixture
) -> None:
    import logging

    import mujoco

    monkeypatch.chdir(tmp_path)
    caplog.set_level(logging.DEBUG, logger="rff_core.envs.mujoco")
    env = make_env("cheetah-dir")
    env.close()
    handler = mujoco.get_mju_user_warning()  # the installed handler; other warnings are kept at WARNING level
    handler("a test warning")
    out, _ = capfd.readouterr()
    assert "WARNING" not in out
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert any(r.levelno == logging.WARNING and "a test warning" in r.getMessage() for r in caplog.records)
    assert any(r.levelno == logging.DEBUG and "settotalmass" in r.getMessage() for r in caplog.records)
