"""The Diffusion-QL agent: updates, acting, the batched critic, checkpoints and bit-exact resume."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from rff_core.agents.checkpoint import CheckpointError, load_agent, save_agent, weights_sha256
from rff_core.agents.diffusion_ql import DiffusionQL, DiffusionQLConfig, grad_norm_for
from rff_core.agents.training import build_agent, train
from rff_core.critic import TwinQ
from rff_core.data import Episode, TrajectoryDataset
from rff_core.data.sampler import TransitionBatch, TransitionSampler

torch.set_num_threads(1)

SMALL = {"hidden_dim": 32, "batch_size": 64}


def _dataset(n_episodes: int = 6, length: int = 40, seed: int = 0) -> TrajectoryDataset:
    rng = np.random.default_rng(seed)
    episodes = []
    for k in range(n_episodes):
        obs = rng.normal(size=(length + 1, 5)).astype(np.float32) * 3 + 1
        act = np.tanh(obs[:-1, :2] * 0.3).astype(np.float32)
        terminals = np.zeros(length, dtype=bool)
        terminals[-1] = k % 2 == 0
        episodes.append(Episode(
            observations=obs[:-1], actions=act, rewards=obs[:-1, 0].astype(np.float32),
            next_observations=obs[1:], terminals=terminals, timeouts=~terminals & (np.arange(length) == length - 1),
        ))
    return TrajectoryDataset.from_episodes("toy", "HalfCheetah-v5", episodes)


def _batch(dataset: TrajectoryDataset, seed: int = 0, size: int = 64) -> TransitionBatch:
    return TransitionSampler(dataset, size, torch.Generator().manual_seed(seed)).sample()


def _agent(dataset: TrajectoryDataset, **overrides: object) -> DiffusionQL:
    return build_agent(dataset, seed=3, device="cpu", **{**SMALL, **overrides})


def test_one_update_changes_every_parameter_and_target() -> None:
    ds = _dataset()
    agent = _agent(ds, ema_start_step=0, ema_every=1)
    before = {name: {k: v.clone() for k, v in m.state_dict().items()} for name, m in agent.modules().items()}
    metrics = agent.update(_batch(ds))
    assert metrics.step == 0 and agent.step == 1
    for name, module in agent.modules().items():
        for key, value in module.state_dict().items():
            assert not torch.equal(value, before[name][key]), f"{name}.{key} did not change"
    assert np.isfinite([metrics.critic_loss, metrics.actor_loss, metrics.bc_loss, metrics.q_loss]).all()
    assert metrics.actor_loss == pytest.approx(metrics.bc_loss + agent.config.eta * metrics.q_loss, rel=1e-5)


def test_update_lowers_both_losses_on_the_same_batch() -> None:
    ds = _dataset()
    agent = _agent(ds, actor_lr=1e-3, critic_lr=1e-3)
    batch = agent._normalized(_batch(ds))

    def losses() -> tuple[float, float]:
        state = agent.train_generator.get_state()
        agent.train_generator.manual_seed(123)
        critic, _, _ = agent.critic_loss(batch)
        agent.train_generator.manual_seed(456)
        _, bc, _ = agent.actor_loss(batch)
        agent.train_generator.set_state(state)
        return critic.item(), bc.item()

    c0, b0 = losses()
    agent.train_generator.manual_seed(123)
    agent.critic_optimizer.zero_grad()
    agent.critic_loss(batch)[0].backward()
    agent.critic_optimizer.step()
    agent.train_generator.manual_seed(456)
    agent.actor_optimizer.zero_grad()
    agent.actor_loss(batch)[1].backward()
    agent.actor_optimizer.step()
    c1, b1 = losses()
    assert c1 < c0 and b1 < b0


def test_training_reduces_bc_loss() -> None:
    ds = _dataset()
    agent = _agent(ds)
    sampler = TransitionSampler(ds, 64, torch.Generator().manual_seed(0))
    history = [agent.update(sampler.sample()) for _ in range(200)]
    first = np.mean([m.bc_loss for m in history[:20]])
    last = np.mean([m.bc_loss for m in history[-20:]])
    assert last < 0.8 * first


def test_ema_quirk_and_sync_option() -> None:
    ds = _dataset()
    quirk = _agent(ds, ema_start_step=1000)
    init = {k: v.clone() for k, v in quirk.ema_actor.state_dict().items()}
    for _ in range(6):
        quirk.update(_batch(ds))
    assert all(torch.equal(v, init[k]) for k, v in quirk.ema_actor.state_dict().items())
    synced = _agent(ds, ema_start_step=1000, ema_sync_before_start=True, ema_every=5)
    for _ in range(6):
        synced.update(_batch(ds))
    # synced at step 5 from the actor after its 6th update (step index 5)
    assert not all(torch.equal(v, init[k]) for k, v in synced.ema_actor.state_dict().items())


def test_batched_twin_critic_equals_two_separate_mlps() -> None:
    torch.manual_seed(0)
    critic = TwinQ(5, 2, hidden_dim=16)
    s, a = torch.randn(9, 5), torch.randn(9, 2)
    q = critic(s, a)
    for head in range(2):
        h = torch.cat([s, a], 1)
        for layer in (critic.layer1, critic.layer2, critic.layer3):
            h = F.mish(h @ layer.weight[head] + layer.bias[head])
        expect = h @ critic.final.weight[head] + critic.final.bias[head]
        torch.testing.assert_close(q[head], expect)
    torch.testing.assert_close(critic.q_min(s, a), torch.minimum(q[0], q[1]))
    # state-feature path used for candidate scoring gives the same values
    rep = torch.randn(9 * 4, 2)
    via_features = critic.forward_from_state_features(critic.state_features(s), rep, repeats=4)
    torch.testing.assert_close(via_features, critic(s.repeat_interleave(4, 0), rep), rtol=1e-5, atol=1e-5)


def test_critic_heads_initialised_like_nn_linear() -> None:
    critic = TwinQ(17, 6, hidden_dim=256)
    bound = 1 / np.sqrt(23)
    w = critic.layer1.weight.detach()
    assert float(w.abs().max()) <= bound and float(w.abs().max()) > 0.95 * bound
    assert not torch.equal(w[0], w[1])  # independent heads


def test_act_picks_by_softmax_over_target_q() -> None:
    ds = _dataset()
    agent = _agent(ds, eval_candidates=32)

    class PreferNearTarget(torch.nn.Module):
        """Q = −1000·‖a − c‖²: the softmax puts ~all mass on the candidate nearest to c."""

        def state_features(self, states: torch.Tensor) -> torch.Tensor:
            return states

        def forward_from_state_features(self, sf: torch.Tensor, actions: torch.Tensor, repeats: int) -> torch.Tensor:
            q = -1000.0 * (actions - target).pow(2).sum(1, keepdim=True)
            return torch.stack([q, q + 1.0])

    target = torch.tensor([0.1, -0.2])
    agent.critic_target = PreferNearTarget()  # type: ignore[assignment]
    obs = ds.transitions().observations[:3]
    chosen = agent.act(obs, generator=torch.Generator().manual_seed(5))
    gen = torch.Generator().manual_seed(5)
    states = agent.normalize(torch.tensor(obs)).repeat_interleave(32, 0)
    from rff_core.diffusion import sample_no_grad

    candidates = sample_no_grad(agent.actor, agent.schedule, states, 1.0, gen).view(3, 32, -1)
    best = candidates[torch.arange(3), (candidates - target).pow(2).sum(2).argmin(1)]
    np.testing.assert_allclose(chosen, best.numpy(), rtol=1e-6)
    single = agent.act(obs[0])
    assert single.shape == (2,) and np.all(np.abs(single) <= 1.0)


def test_grad_norm_presets_follow_reference_table() -> None:
    assert grad_norm_for("halfcheetah", "medium-expert") == 7.0
    assert grad_norm_for("hopper", "medium-expert") == 5.0
    assert grad_norm_for("walker2d", "medium") == 1.0
    assert grad_norm_for("cheetah-vel", "expert") == 5.0


def test_config_rejects_unknown_fields() -> None:
    with pytest.raises(ValueError, match="bogus"):
        DiffusionQLConfig.from_dict({"state_dim": 3, "action_dim": 1, "bogus": 1})


def _all_state(agent: DiffusionQL) -> dict[str, torch.Tensor]:
    out = {f"{n}.{k}": v for n, m in agent.modules().items() for k, v in m.state_dict().items()}
    for name, opt in agent.optimizers().items():
        for idx, st in opt.state_dict()["state"].items():
            for k, v in st.items():
                out[f"{name}.{idx}.{k}"] = torch.as_tensor(v)
    for name, gen in agent.generators().items():
        out[f"rng.{name}"] = gen.get_state()
    return out


def test_resume_is_bit_exact(tmp_path: Path) -> None:
    ds = _dataset()
    cfg = {"ema_start_step": 3, "ema_every": 2, "lr_decay": True, "lr_decay_steps": 20}
    straight, _ = train(ds, tmp_path / "a", 14, agent=_agent(ds, **cfg), device="cpu",
                        checkpoint_every=100, log_every=7, progress=False)
    _, first = train(ds, tmp_path / "b", 14, agent=_agent(ds, **cfg), device="cpu",
                     checkpoint_every=100, log_every=7, progress=False, stop_after=7)
    assert first.steps == 7
    resumed, second = train(ds, tmp_path / "b", 14, device="cpu", checkpoint_every=100, log_every=7,
                            progress=False)
    assert second.resumed_from == 7 and resumed.step == 14
    a, b = _all_state(straight), _all_state(resumed)
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    lines_a = (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()
    lines_b = (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x) for x in lines_a] == [json.loads(x) for x in lines_b]
    assert resumed.actor_scheduler is not None
    assert resumed.actor_optimizer.param_groups[0]["lr"] == straight.actor_optimizer.param_groups[0]["lr"]


def test_checkpoint_round_trip_and_integrity(tmp_path: Path) -> None:
    ds = _dataset()
    agent = _agent(ds)
    agent.update(_batch(ds))
    path = save_agent(agent, tmp_path / "ckpt", extra={"note": "x"})
    loaded, extra, _ = load_agent(path, device="cpu")
    assert extra == {"note": "x"} and loaded.step == 1 and loaded.config == agent.config
    obs = ds.transitions().observations[:4]
    np.testing.assert_array_equal(
        loaded.act(obs, generator=torch.Generator().manual_seed(0)),
        agent.act(obs, generator=torch.Generator().manual_seed(0)),
    )
    assert loaded.normalizer is not None
    np.testing.assert_array_equal(loaded.normalizer.mean, agent.normalizer.mean)
    assert len(weights_sha256(path)) == 64
    assert not any(p.suffix in (".pt", ".pkl", ".pickle") for p in path.iterdir())
    data = bytearray((path / "weights.safetensors").read_bytes())
    data[-1] ^= 0xFF
    (path / "weights.safetensors").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="SHA-256 mismatch"):
        load_agent(path, device="cpu")


def test_crash_during_save_keeps_previous_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ds = _dataset()
    agent = _agent(ds)
    path = save_agent(agent, tmp_path / "ckpt")
    digest = weights_sha256(path)
    agent.update(_batch(ds))
    import rff_core.agents.checkpoint as ckpt

    def boom(*args: object, **kwargs: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(ckpt.json, "dump", boom)
    with pytest.raises(OSError, match="disk full"):
        save_agent(agent, path)
    assert weights_sha256(path) == digest
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt"]
    loaded, _, _ = load_agent(path, device="cpu")
    assert loaded.step == 0


def test_bimodal_toy_keeps_both_modes() -> None:
    """Pure diffusion BC (η = 0) on a 2-D action distribution with two modes keeps both of them."""
    rng = np.random.default_rng(0)
    n = 2048
    modes = rng.integers(0, 2, n)
    actions = np.where(modes[:, None] == 1, 0.7, -0.7) + rng.normal(scale=0.05, size=(n, 2))
    obs = np.zeros((n, 1), dtype=np.float32)
    ep = Episode(observations=obs, actions=actions.astype(np.float32), rewards=np.zeros(n, np.float32),
                 next_observations=obs, terminals=np.zeros(n, bool), timeouts=np.zeros(n, bool))
    ds = TrajectoryDataset.from_episodes("bimodal", "HalfCheetah-v5", [ep])
    agent = build_agent(ds, seed=0, device="cpu", hidden_dim=64, batch_size=256, eta=0.0, actor_lr=3e-3,
                        normalize_observations=False)
    sampler = TransitionSampler(ds, 256, torch.Generator().manual_seed(0))
    for _ in range(1000):
        agent.update(sampler.sample())
    samples = agent.sample_actions(torch.zeros(1000, 1), generator=torch.Generator().manual_seed(1)).numpy()
    side = samples.sum(axis=1)
    positive, negative = (side > 0.7).mean(), (side < -0.7).mean()
    # A unimodal Gaussian fitted to these data (a₁ + a₂ ~ N(0, 1.4²)) puts 38 % of its mass at |a₁ + a₂| < 0.7.
    between = (np.abs(side) < 0.7).mean()
    assert positive > 0.3 and negative > 0.3, (positive, negative)
    assert between < 0.2, between
    # each mode is centred where the data put it
    np.testing.assert_allclose(samples[side > 0.7].mean(0), [0.7, 0.7], atol=0.12)
    np.testing.assert_allclose(samples[side < -0.7].mean(0), [-0.7, -0.7], atol=0.12)


def test_build_agent_rejects_mismatched_config() -> None:
    ds = _dataset()
    config = DiffusionQLConfig(state_dim=4, action_dim=2)
    with pytest.raises(ValueError, match="state/action dims"):
        build_agent(ds, config)
    ok = build_agent(ds, replace(config, state_dim=5), device="cpu")
    assert ok.config.state_dim == 5


def test_clone_without_lr_schedule_round_trips(tmp_path: Path) -> None:
    from rff_core.unlearning import clone_agent

    ds = _dataset()
    agent = _agent(ds, lr_decay=True, lr_decay_steps=10)
    clone = clone_agent(agent, seed=1)
    assert clone.schedulers() == {}
    loaded, _, _ = load_agent(save_agent(clone, tmp_path / "c"), device="cpu")
    assert loaded.schedulers() == {}
    lr = loaded.actor_optimizer.param_groups[0]["lr"]
    loaded.update(_batch(ds))
    assert loaded.actor_optimizer.param_groups[0]["lr"] == lr
