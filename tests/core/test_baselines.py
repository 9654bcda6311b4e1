"""Method-specific behaviour of the five baselines and of their shared primitives."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.agents.training import build_agent, train
from rff_core.data import Episode, TrajectoryDataset
from rff_core.data.sampler import TransitionSampler
from rff_core.diffusion import sample_no_grad
from rff_core.unlearning import clone_agent, primitives, unlearn
from rff_core.unlearning.erasediff import bome_weight, uniform_noise_loss
from rff_core.unlearning.primitives import custom_step, frozen_copy, with_rewards
from rff_core.unlearning.random_reward import relabel_range, relabelled_rewards
from rff_core.unlearning.trajdeleter import (
    TrajDeleterConfig,
    convergence_critic_loss,
    negated_rewards,
    stage1_schedule,
)

torch.set_num_threads(1)

LENGTHS = (16, 21, 13, 18, 24, 15)
FORGET = ("ep-1", "ep-4")


def _dataset(seed: int = 3) -> TrajectoryDataset:
    rng = np.random.default_rng(seed)
    episodes = []
    for k, length in enumerate(LENGTHS):
        obs = (rng.normal(size=(length + 1, 3)) * 2 + 1).astype(np.float32)
        act = np.tanh(obs[:-1, :2] * 0.4).astype(np.float32)
        terminals = np.zeros(length, dtype=bool)
        terminals[-1] = k % 2 == 1
        rewards = (obs[:-1, 0] + 3.0 * k).astype(np.float32)  # per-episode ranges differ from D's range
        episodes.append(Episode(observations=obs[:-1], actions=act, rewards=rewards, next_observations=obs[1:],
                                terminals=terminals, timeouts=~terminals & (np.arange(length) == length - 1),
                                id=f"ep-{k}", task=k % 3))
    return TrajectoryDataset.from_episodes("baselines", "Hopper-v5", episodes)


def _agent(dataset: TrajectoryDataset, seed: int = 1, train_steps: int = 6) -> DiffusionQL:
    agent = build_agent(dataset, seed=seed, device="cpu", hidden_dim=16, batch_size=16, ema_start_step=0,
                        ema_every=1)
    sampler = TransitionSampler(dataset, 16, torch.Generator().manual_seed(seed + 100))
    for _ in range(train_steps):
        agent.update(sampler.sample())
    return agent


def _weights(agent: DiffusionQL, module: str | None = None) -> dict[str, torch.Tensor]:
    return {f"{name}.{k}": v.detach().clone() for name, m in agent.modules().items() for k, v in m.state_dict().items()
            if module is None or name == module}


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def dataset() -> TrajectoryDataset:
    return _dataset()


@pytest.fixture(scope="module")
def agent(dataset: TrajectoryDataset) -> DiffusionQL:
    return _agent(dataset)


class _Recorder:
    """Replaces ``TransitionSampler`` inside the primitives module and remembers every dataset it was given."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.datasets: list[TrajectoryDataset] = []
        recorder = self

        class Recording(TransitionSampler):
            def __init__(self, data: Any, *args: Any, **kwargs: Any) -> None:
                recorder.datasets.append(data)
                super().__init__(data, *args, **kwargs)

        monkeypatch.setattr(primitives, "TransitionSampler", Recording)


# ---------------------------------------------------------------------------------------------- primitives
def test_custom_step_with_the_standard_losses_is_diffusion_ql_update(agent, dataset) -> None:
    batch = TransitionSampler(dataset, 16, torch.Generator().manual_seed(0)).sample()
    a, b = clone_agent(agent, seed=5), clone_agent(agent, seed=5)
    # bit-equal to the plain (autograd) update; the fused update equals it to rounding (test_fused_step.py)
    a.fused_update = False
    for _ in range(2):
        a.update(batch)
        custom_step(b, batch, critic_loss=lambda x: (b.critic_loss(x)[0], {}),
                    actor_loss=lambda x: (b.actor_loss(x)[0], {}))
    assert a.step == b.step == agent.step + 2
    assert _same(_weights(a), _weights(b))
    assert not _same(_weights(a), _weights(agent))


def test_frozen_copy_takes_no_gradients_and_keeps_the_weights(agent) -> None:
    original = frozen_copy(agent, seed=0)
    assert _same(_weights(original), _weights(agent))
    assert all(not p.requires_grad for m in original.modules().values() for p in m.parameters())
    assert original.actor is not agent.actor and original.critic is not agent.critic


def test_with_rewards_replaces_only_rewards_and_rehashes(dataset) -> None:
    new = with_rewards(dataset, np.arange(dataset.num_transitions, dtype=np.float32))
    np.testing.assert_array_equal(new.transitions().rewards, np.arange(dataset.num_transitions))
    np.testing.assert_array_equal(new.transitions().observations, dataset.transitions().observations)
    assert new.ids == dataset.ids and [i.task for i in new.infos] == [i.task for i in dataset.infos]
    assert all(new.content_hash(i) != dataset.content_hash(i) for i in dataset.ids)
    new.verify()  # the recorded hashes are those of the relabelled arrays


# ---------------------------------------------------------------------------------------------- retrain
def test_retrain_ignores_the_trained_weights_and_equals_training_from_scratch(dataset, tmp_path: Path) -> None:
    config = {"steps": 5}
    one, _ = unlearn(_agent(dataset, seed=1, train_steps=6), dataset, forget_ids=FORGET, method="retrain",
                     config=config, seed=4)
    two, _ = unlearn(_agent(dataset, seed=2, train_steps=2), dataset, forget_ids=FORGET, method="retrain",
                     config=config, seed=4)
    assert _same(_weights(one), _weights(two))
    retain = dataset.without(FORGET)
    fresh = build_agent(retain, one.config, seed=4, device="cpu")
    reference, _ = train(retain, tmp_path / "run", 5, agent=fresh, progress=False)
    assert _same(_weights(one), _weights(reference))
    obs = retain.transitions().observations.astype(np.float64)
    np.testing.assert_allclose(one.normalizer.mean, obs.mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(one.normalizer.std, obs.std(axis=0) + 1e-3, rtol=1e-6)


# ---------------------------------------------------------------------------------------------- finetune
def test_finetune_changes_weights_and_samples_only_retain(agent, dataset, monkeypatch) -> None:
    recorder = _Recorder(monkeypatch)
    new, result = unlearn(agent, dataset, forget_ids=FORGET, method="finetune", config={"steps": 3})
    assert [d.ids for d in recorder.datasets] == [tuple(i for i in dataset.ids if i not in FORGET)]
    assert not _same(_weights(new, "actor"), _weights(agent, "actor"))
    assert not _same(_weights(new, "critic"), _weights(agent, "critic"))
    assert new.step == agent.step + 3 and result.gradient_steps == 3


# ---------------------------------------------------------------------------------------------- random_reward
def test_relabel_ranges_are_the_dataset_or_episode_min_and_max(dataset) -> None:
    split = dataset.forget_retain(ids=FORGET)
    rewards = dataset.transitions().rewards
    assert relabel_range(split, "dataset") == [(float(rewards.min()), float(rewards.max()))] * 2
    per_episode = [(float(rewards[dataset.slice_of(i)].min()), float(rewards[dataset.slice_of(i)].max()))
                   for i in ("ep-1", "ep-4")]
    assert relabel_range(split, "episode") == per_episode


def test_linspace_relabelling_is_exact_and_uniform_stays_in_range(dataset) -> None:
    forget = dataset.subset(FORGET)
    ranges = [(-2.0, 5.0), (1.0, 3.0)]
    lin = relabelled_rewards(forget, ranges, "linspace", np.random.default_rng(0))
    np.testing.assert_array_equal(lin[:21], np.linspace(-2.0, 5.0, 21).astype(np.float32))
    np.testing.assert_array_equal(lin[21:], np.linspace(1.0, 3.0, 24).astype(np.float32))
    uni = relabelled_rewards(forget, ranges, "uniform", np.random.default_rng(0))
    assert (uni[:21] >= -2.0).all() and (uni[:21] <= 5.0).all() and (uni[21:] >= 1.0).all() and (uni[21:] <= 3.0).all()
    assert np.unique(uni).size == uni.size  # random, not a pattern
    np.testing.assert_array_equal(uni, relabelled_rewards(forget, ranges, "uniform", np.random.default_rng(0)))


@pytest.mark.parametrize("mode", ["uniform", "linspace"])
def test_random_reward_finetunes_on_retain_plus_relabelled_forget(agent, dataset, monkeypatch, mode) -> None:
    recorder = _Recorder(monkeypatch)
    new, result = unlearn(agent, dataset, forget_ids=FORGET, method="random_reward",
                          config={"steps": 2, "relabel": mode})
    (data,) = recorder.datasets
    assert sorted(data.ids) == sorted(dataset.ids)
    lo, hi = float(dataset.transitions().rewards.min()), float(dataset.transitions().rewards.max())
    for i in dataset.ids:
        seen, orig = data.transitions().rewards[data.slice_of(i)], dataset.transitions().rewards[dataset.slice_of(i)]
        if i not in FORGET:
            np.testing.assert_array_equal(seen, orig)
        elif mode == "linspace":
            np.testing.assert_array_equal(seen, np.linspace(lo, hi, len(orig)).astype(np.float32))
        else:
            assert (seen >= lo).all() and (seen <= hi).all() and not np.array_equal(seen, orig)
    assert (result.extra["relabel_low"], result.extra["relabel_high"]) == (lo, hi)
    assert not _same(_weights(new, "actor"), _weights(agent, "actor"))


# ---------------------------------------------------------------------------------------------- trajdeleter
def test_trajdeleter_negates_forget_rewards(agent, dataset, monkeypatch) -> None:
    forget = dataset.subset(FORGET)
    neg = negated_rewards(forget)
    np.testing.assert_array_equal(neg.transitions().rewards, -forget.transitions().rewards)
    np.testing.assert_array_equal(neg.transitions().actions, forget.transitions().actions)
    recorder = _Recorder(monkeypatch)
    unlearn(agent, dataset, forget_ids=FORGET, method="trajdeleter",
            config={"stage1_steps": 2, "block_steps": 1, "stage2_steps": 1})
    retain_data, forget_data = recorder.datasets
    assert retain_data.ids == tuple(i for i in dataset.ids if i not in FORGET)
    assert forget_data.ids == FORGET
    np.testing.assert_array_equal(forget_data.transitions().rewards, -forget.transitions().rewards)


def test_trajdeleter_schedule_alternates_blocks_then_converges(agent, dataset) -> None:
    config = {"stage1_steps": 4, "block_steps": 1, "stage2_steps": 2}
    _, result = unlearn(agent, dataset, forget_ids=FORGET, method="trajdeleter", config=config)
    assert [r["phase"] for r in result.losses] == ["stage1_retain", "stage1_forget", "stage1_retain",
                                                   "stage1_forget", "stage2", "stage2"]
    assert all("td_original" in r for r in result.losses[4:])
    default = TrajDeleterConfig()
    assert default.total_gradient_steps() == 75  # the paper's Table 2 budget
    assert stage1_schedule(default) == ["retain", "forget"] * 5
    with pytest.raises(ValueError, match="multiple"):
        TrajDeleterConfig(stage1_steps=7, block_steps=2)


def test_stage2_critic_loss_uses_the_original_agents_target(agent, dataset) -> None:
    original = frozen_copy(agent, seed=0)
    working = clone_agent(agent, seed=1)
    sampler = TransitionSampler(dataset, 16, torch.Generator().manual_seed(2))
    for _ in range(3):  # move the working agent away from the original
        working.update(sampler.sample())
    batch = working._normalized(sampler.sample())
    working.train_generator.manual_seed(11)
    original.train_generator.manual_seed(12)
    loss, parts = convergence_critic_loss(working, original, batch, original_weight=0.1, own_weight=1.0)

    # independent computation: y = r + (1 − d)·γ·min_k Q̂_k(s′, a′), a′ from each agent's EMA actor
    gamma = agent.config.gamma
    with torch.no_grad():
        g_own, g_orig = torch.Generator().manual_seed(11), torch.Generator().manual_seed(12)
        s2 = batch.next_observations
        a_own = sample_no_grad(working.ema_actor, working.schedule, s2, 1.0, g_own)
        a_orig = sample_no_grad(original.ema_actor, original.schedule, s2, 1.0, g_orig)
        y_own = batch.rewards + batch.not_dones * gamma * working.critic_target(s2, a_own).min(dim=0).values
        y_orig = batch.rewards + batch.not_dones * gamma * original.critic_target(s2, a_orig).min(dim=0).values
        q = working.critic(batch.observations, batch.actions)  # [2, B, 1]
        td_own = sum(((q[k] - y_own) ** 2).mean() for k in range(2))
        td_orig = sum(((q[k] - y_orig) ** 2).mean() for k in range(2))
    assert not torch.allclose(y_own, y_orig)  # the test can tell the two targets apart
    assert parts["td_original"] == pytest.approx(float(td_orig), rel=1e-5)
    assert parts["td_own"] == pytest.approx(float(td_own), rel=1e-5)
    assert float(loss.detach()) == pytest.approx(0.1 * float(td_orig) + float(td_own), rel=1e-5)
    # the gradient flows into the working critic only
    loss.backward()
    assert all(p.grad is not None for p in working.critic.parameters())
    assert all(p.grad is None for p in original.critic.parameters())


# ---------------------------------------------------------------------------------------------- erasediff
def _vp_alphas_cumprod(n: int) -> np.ndarray:
    t = np.arange(1, n + 1)
    alphas = np.exp(-0.1 / n - 0.5 * (10.0 - 0.1) * (2 * t - 1) / n**2)
    return np.cumprod(alphas)


def test_erasediff_forget_loss_is_mse_to_uniform_noise(agent, dataset) -> None:
    batch = agent._normalized(TransitionSampler(dataset, 16, torch.Generator().manual_seed(4)).sample())
    loss = uniform_noise_loss(agent.actor, agent.schedule, batch.actions, batch.observations,
                              torch.Generator().manual_seed(21))
    g = torch.Generator().manual_seed(21)
    n = agent.config.n_diffusion_steps
    t = torch.randint(0, n, (16,), generator=g)
    u = torch.rand(batch.actions.shape, generator=g)
    assert (u >= 0).all() and (u < 1).all() and u.mean() > 0.25  # uniform noise, not Gaussian
    ac = torch.as_tensor(_vp_alphas_cumprod(n), dtype=torch.float32)[t, None]
    noisy = ac.sqrt() * batch.actions + (1 - ac).sqrt() * u
    with torch.no_grad():
        expected = ((agent.actor(noisy, t, batch.observations) - u) ** 2).mean()
    assert float(loss.detach()) == pytest.approx(float(expected), rel=1e-5)


def test_bome_weight_follows_the_cosine_rule() -> None:
    e1, e2 = torch.tensor([1.0, 0.0]), torch.tensor([0.0, 3.0])
    assert bome_weight(e1, e2, 0.1) == pytest.approx(0.1)  # orthogonal: cos 0
    assert bome_weight(e1, 2 * e1, 0.1) == 0.0  # aligned: max(0.1 − 1, 0)
    assert bome_weight(e1, -e1, 0.1) == pytest.approx(1.1)  # opposed: 0.1 + 1
    assert bome_weight(torch.tensor([1.0, 1.0]), e1, 0.9) == pytest.approx(0.9 - 1 / math.sqrt(2))  # cos 45°


@pytest.mark.parametrize("rule", ["fixed", "cosine_bome"])
def test_erasediff_edits_only_the_actor(agent, dataset, rule) -> None:
    new, result = unlearn(agent, dataset, forget_ids=FORGET, method="erasediff",
                          config={"steps": 3, "lambda_rule": rule})
    assert _same(_weights(new, "critic"), _weights(agent, "critic"))
    assert _same(_weights(new, "critic_target"), _weights(agent, "critic_target"))
    assert not _same(_weights(new, "actor"), _weights(agent, "actor"))
    assert not _same(_weights(new, "ema_actor"), _weights(agent, "ema_actor"))  # EMA rule: start 0, every step
    assert [g["lr"] for g in new.actor_optimizer.param_groups] == [1e-4]
    lams = [r["lambda"] for r in result.losses]
    if rule == "fixed":
        assert lams == [0.1] * 3
    else:
        assert all(0.0 <= v <= 1.1 for v in lams)
    for r in result.losses:
        assert r["actor_loss"] == pytest.approx(r["retain_loss"] + r["lambda"] * r["forget_loss"], rel=1e-6)


def test_erasediff_without_ema_leaves_the_ema_actor(agent, dataset) -> None:
    new, _ = unlearn(agent, dataset, forget_ids=FORGET, method="erasediff", config={"steps": 2, "update_ema": False})
    assert _same(_weights(new, "ema_actor"), _weights(agent, "ema_actor"))


def test_erasediff_fixed_step_is_adam_on_retain_plus_weighted_forget_gradient(agent, dataset) -> None:
    """One fixed-λ step, clipping off: Adam's first step is θ ← θ − lr·g/(|g| + eps), g = ∇(L_r + 0.1·L_f)."""
    lr = 1e-3
    new, result = unlearn(agent, dataset, forget_ids=FORGET, method="erasediff",
                          config={"steps": 1, "grad_clip": 0.0, "lr": lr}, seed=6)
    # the same draws, in the documented order: D_r batch, D_f batch (their own streams), then t/ε for L_r and
    # t/ε_u for L_f from the clone's training stream
    split = dataset.forget_retain(ids=FORGET)
    twin = clone_agent(agent, seed=6)
    rb = twin._normalized(primitives.make_sampler(twin, split.retain, None, seed=6, label="erasediff/retain").sample())
    fb = twin._normalized(primitives.make_sampler(twin, split.forget, None, seed=6, label="erasediff/forget").sample())
    gen = twin.train_generator
    t_r = torch.randint(0, 5, (16,), generator=gen)
    eps = torch.randn(rb.actions.shape, generator=gen)
    ac = torch.as_tensor(_vp_alphas_cumprod(5), dtype=torch.float32)
    retain_loss = ((twin.actor(ac[t_r, None].sqrt() * rb.actions + (1 - ac[t_r, None]).sqrt() * eps, t_r,
                               rb.observations) - eps) ** 2).mean()
    t_f = torch.randint(0, 5, (16,), generator=gen)
    u = torch.rand(fb.actions.shape, generator=gen)
    forget_loss = ((twin.actor(ac[t_f, None].sqrt() * fb.actions + (1 - ac[t_f, None]).sqrt() * u, t_f,
                               fb.observations) - u) ** 2).mean()
    params = list(twin.actor.parameters())
    grads = torch.autograd.grad(retain_loss + 0.1 * forget_loss, params)
    names = [f"actor.{k}" for k, _ in twin.actor.named_parameters()]
    before, after = _weights(agent, "actor"), _weights(new, "actor")
    for name, g in zip(names, grads, strict=True):
        torch.testing.assert_close(after[name] - before[name], -lr * g / (g.abs() + 1e-8), atol=2e-7, rtol=1e-3)
    assert result.losses[0]["retain_loss"] == pytest.approx(retain_loss.item(), rel=1e-5)
    assert result.losses[0]["forget_loss"] == pytest.approx(forget_loss.item(), rel=1e-5)
