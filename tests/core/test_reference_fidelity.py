"""Hopper / Walker2d against the Diffusion-QL reference: per-task settings, terminal masking, falling episodes.

Written for issue 17's question of why a Hopper agent trained below its data: each test pins one thing the
reference does (anchors §1.3–1.7) on the path ``rff train`` and the library take.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from rff_core.agents.training import RUN_FILE, build_agent, train
from rff_core.commands import config_for_dataset
from rff_core.data import Episode, TrajectoryDataset
from rff_core.data.sampler import TransitionSampler
from rff_core.diffusion import sample_no_grad
from rff_core.envs import make_env
from rff_core.evaluation import evaluate_policy

torch.set_num_threads(1)


def _dataset(env_id: str, obs_dim: int, act_dim: int, kind: str | None, length: int = 12) -> TrajectoryDataset:
    """Two episodes: the first falls (terminal), the second is cut by the time limit (timeout)."""
    rng = np.random.default_rng(0)
    episodes = []
    for k in range(2):
        obs = rng.normal(size=(length + 1, obs_dim)).astype(np.float32)
        terminals = np.zeros(length, dtype=bool)
        timeouts = np.zeros(length, dtype=bool)
        (terminals if k == 0 else timeouts)[-1] = True
        episodes.append(Episode(
            observations=obs[:-1], actions=np.tanh(rng.normal(size=(length, act_dim))).astype(np.float32),
            rewards=(1.0 + rng.random(length)).astype(np.float32), next_observations=obs[1:],
            terminals=terminals, timeouts=timeouts,
        ))
    metadata = {} if kind is None else {"kind": kind}
    return TrajectoryDataset.from_episodes("fidelity", env_id, episodes, metadata=metadata)


@pytest.mark.parametrize(
    ("env_id", "obs_dim", "act_dim", "kind", "grad_norm"),
    [
        ("Hopper-v5", 11, 3, "medium-expert", 5.0),
        ("Hopper-v5", 11, 3, None, 5.0),
        ("Hopper-v5", 11, 3, "medium", 9.0),
        ("Walker2d-v5", 17, 6, "medium-expert", 5.0),
        ("Walker2d-v5", 17, 6, "medium", 1.0),
    ],
)
def test_rff_train_config_has_the_reference_per_task_values(
    env_id: str, obs_dim: int, act_dim: int, kind: str | None, grad_norm: float
) -> None:
    config = config_for_dataset(_dataset(env_id, obs_dim, act_dim, kind))
    assert config.grad_norm == grad_norm
    # The rest of the reference's locomotion row: lr 3e-4 (critic hard-coded 3e-4), η 1, no max-Q backup.
    assert (config.actor_lr, config.critic_lr, config.eta, config.max_q_backup) == (3e-4, 3e-4, 1.0, False)
    assert (config.gamma, config.tau, config.batch_size) == (0.99, 0.005, 256)
    assert (config.n_diffusion_steps, config.beta_schedule, config.eval_candidates) == (5, "vp", 50)
    assert (config.ema_decay, config.ema_start_step, config.ema_every) == (0.995, 1000, 5)
    assert config.lr_decay is False


def test_library_training_without_a_config_uses_the_task_clip(tmp_path: Path) -> None:
    """``build_agent`` / ``train`` without an explicit config clip a Hopper agent at 5, not HalfCheetah's 7."""
    data = _dataset("Hopper-v5", 11, 3, "medium-expert")
    assert build_agent(data, device="cpu").config.grad_norm == 5.0
    assert build_agent(data, device="cpu", grad_norm=2.0).config.grad_norm == 2.0  # an override still wins
    train(data, tmp_path / "run", 1, device="cpu", progress=False, checkpoint_every=1)
    assert json.loads((tmp_path / "run" / RUN_FILE).read_text())["config"]["grad_norm"] == 5.0
    # Data of an env that is not one of our suites keeps the class default.
    assert build_agent(_dataset("Toy-v0", 4, 2, None), device="cpu").config.grad_norm == 7.0


def test_td_target_bootstraps_through_a_timeout_but_not_a_terminal() -> None:
    data = _dataset("Hopper-v5", 11, 3, "medium-expert")
    agent = build_agent(data, device="cpu", hidden_dim=16, normalize_observations=False)
    sampler = TransitionSampler(data, 8, torch.Generator().manual_seed(0))
    rows = torch.arange(len(sampler))
    batch = sampler.gather(rows)
    terminal_row, timeout_row = 11, 23  # last steps of the falling and of the time-limited episode
    assert batch.not_dones[terminal_row, 0] == 0.0 and batch.not_dones[timeout_row, 0] == 1.0
    assert int((batch.not_dones == 0).sum()) == 1

    state = agent.train_generator.get_state()
    _, _, target = agent.critic_loss(batch)
    agent.train_generator.set_state(state)
    next_actions = sample_no_grad(agent.ema_actor, agent.schedule, batch.next_observations, 1.0,
                                  agent.train_generator)
    bootstrap = agent.critic_target(batch.next_observations, next_actions).min(dim=0).values
    assert target[terminal_row, 0] == batch.rewards[terminal_row, 0]  # a fall ends the return
    assert bootstrap[timeout_row, 0].abs() > 1e-4
    expected = batch.rewards + 0.99 * bootstrap
    torch.testing.assert_close(target[rows != terminal_row], expected[rows != terminal_row])


def test_evaluation_ends_a_hopper_episode_when_it_falls() -> None:
    """A falling Hopper episode ends at the env's ``terminated``, with the return up to that step."""
    action = np.array([1.0, -1.0, 1.0], dtype=np.float32)
    env = make_env("hopper")
    env.reset(seed=100)
    manual_return, manual_length, terminated = 0.0, 0, False
    while not terminated:
        _, reward, terminated, truncated, _ = env.step(action)
        manual_return += float(reward)
        manual_length += 1
        assert not truncated
    env.close()
    assert manual_length < 1000

    result = evaluate_policy(lambda obs: np.tile(action, (len(obs), 1)), "hopper", episodes=2, seed=100)
    first = result.episodes[0]
    assert first.length == manual_length
    assert first.episode_return == pytest.approx(manual_return, rel=1e-12)
    assert all(e.length < 1000 for e in result.episodes)
