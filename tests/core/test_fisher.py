"""Diagonal Fisher of RFF's per-sample loss: per-sample gradients against a brute-force loop, EMA, summaries."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy import stats as sps

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.agents.training import build_agent
from rff_core.data import Episode, TrajectoryDataset
from rff_core.data.sampler import TransitionBatch, TransitionSampler
from rff_core.diffusion import denoise_from, denoise_from_noise
from rff_core.fisher import (
    ForgetLossConfig,
    LossInputs,
    draw_loss_inputs,
    ema_update,
    fisher_diagonal,
    fisher_estimate,
    fisher_from_inputs,
    fisher_summary,
    forget_gradient,
    loss_alpha,
    per_sample_grads,
    spearman,
    split_half_reliability,
)
from rff_core.unlearning import unlearn
from rff_core.unlearning.rff import RFFConfig

torch.set_num_threads(1)


def _dataset(seed: int = 0) -> TrajectoryDataset:
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(3):
        obs = (rng.normal(size=(21, 3)) * 2 + 1).astype(np.float32)
        act = np.tanh(obs[:-1, :2]).astype(np.float32)
        terminals = np.zeros(20, dtype=bool)
        episodes.append(Episode(observations=obs[:-1], actions=act, rewards=obs[:-1, 0].copy(),
                                next_observations=obs[1:], terminals=terminals, timeouts=np.arange(20) == 19))
    return TrajectoryDataset.from_episodes("fisher-toy", "HalfCheetah-v5", episodes)


@pytest.fixture(scope="module")
def agent() -> DiffusionQL:
    # max_action 0.8 so the x₀ clamps of the chain are active for some rows.
    return build_agent(_dataset(), seed=1, device="cpu", hidden_dim=16, max_action=0.8)


@pytest.fixture(scope="module")
def batch() -> TransitionBatch:
    return TransitionSampler(_dataset(), 12, torch.Generator().manual_seed(4)).sample()


def _inputs(agent: DiffusionQL, batch: TransitionBatch, samples: int = 1, seed: int = 9) -> LossInputs:
    return draw_loss_inputs(agent, batch, torch.Generator().manual_seed(seed), samples)


# ------------------------------------------------------------------ an independent implementation of ℓ
def _chain(agent: DiffusionQL, x: torch.Tensor, i: int, s: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """â⁰ by the textbook DDPM posterior from step i, one row, written out from the schedule's tensors."""
    sch, m = agent.schedule, agent.config.max_action
    for t in range(i, -1, -1):
        eps = agent.actor(x, torch.tensor([t]), s)
        x0 = (x / sch.alphas_cumprod[t].sqrt() - (1 / sch.alphas_cumprod[t] - 1).sqrt() * eps).clamp(-m, m)
        x = sch.posterior_mean_coef1[t] * x0 + sch.posterior_mean_coef2[t] * x
        if t > 0:
            x = x + sch.posterior_std[t] * z[:, t]
    return x.clamp(-m, m)


def _q(agent: DiffusionQL, s: torch.Tensor, a: torch.Tensor, head: str) -> torch.Tensor:
    q = agent.critic(s, a)
    return (q.min(dim=0).values if head == "min" else q.mean(dim=0)).squeeze(-1)


def _alpha(agent: DiffusionQL, x: LossInputs, head: str = "min") -> torch.Tensor:
    with torch.no_grad():
        qs = [_q(agent, x.states[r:r + 1], _chain(agent, x.noisy_actions[r:r + 1], int(x.steps[r]),
                                                  x.states[r:r + 1], x.chain_noise[r:r + 1]), head)
              for r in range(len(x))]
    return agent.config.eta / torch.cat(qs).abs().mean()


def _brute_force(agent: DiffusionQL, x: LossInputs, head: str = "min", reduction: str = "mean"
                 ) -> dict[str, torch.Tensor]:
    """Per-row gradients of ℓ by a Python loop of torch.autograd.grad."""
    alpha = _alpha(agent, x, head)
    names, params = zip(*agent.actor.named_parameters(), strict=True)
    rows = []
    for r in range(len(x)):
        s, a_i, i = x.states[r:r + 1], x.noisy_actions[r:r + 1], int(x.steps[r])
        err = (agent.actor(a_i, x.steps[r:r + 1], s) - x.noise[r:r + 1]).pow(2)
        denoise = err.mean() if reduction == "mean" else err.sum()
        loss = denoise - alpha * _q(agent, s, _chain(agent, a_i, i, s, x.chain_noise[r:r + 1]), head)[0]
        rows.append(torch.autograd.grad(loss, params))
    return {n: torch.stack([row[k] for row in rows]) for k, n in enumerate(names)}


# ------------------------------------------------------------------ tests
def test_alpha_is_eta_over_mean_abs_q_of_the_denoised_actions(agent: DiffusionQL, batch: TransitionBatch) -> None:
    x = _inputs(agent, batch)
    torch.testing.assert_close(loss_alpha(agent, x, ForgetLossConfig()), _alpha(agent, x), rtol=1e-5, atol=0)
    x_mean = loss_alpha(agent, x, ForgetLossConfig(q_head="mean", q_weight=2.5))
    torch.testing.assert_close(x_mean, 2.5 / agent.config.eta * _alpha(agent, x, "mean"), rtol=1e-5, atol=0)


@pytest.mark.parametrize(("head", "reduction"), [("min", "mean"), ("mean", "sum")])
def test_per_sample_grads_equal_a_brute_force_loop(agent: DiffusionQL, batch: TransitionBatch, head: str,
                                                   reduction: str) -> None:
    cfg = ForgetLossConfig(q_head=head, denoise_reduction=reduction, chunk_size=5)
    x = _inputs(agent, batch, samples=2)
    assert set(x.steps.tolist()) == set(range(agent.schedule.n_steps))  # every start step is exercised
    grads = per_sample_grads(agent, x, _alpha(agent, x, head), cfg)
    expected = _brute_force(agent, x, head, reduction)
    assert list(grads) == [n for n, _ in agent.actor.named_parameters()]  # θ only: no critic parameters
    for name, value in expected.items():
        assert grads[name].shape == (len(x), *dict(agent.actor.named_parameters())[name].shape)
        torch.testing.assert_close(grads[name], value, atol=1e-5, rtol=1e-4)


def test_fisher_is_the_mean_of_squared_brute_force_grads_and_chunking_does_not_matter(
    agent: DiffusionQL, batch: TransitionBatch
) -> None:
    x = _inputs(agent, batch, samples=3)
    expected = {k: g.pow(2).mean(dim=0) for k, g in _brute_force(agent, x).items()}
    small = fisher_from_inputs(agent, x, ForgetLossConfig(chunk_size=4))
    whole = fisher_from_inputs(agent, x, ForgetLossConfig(chunk_size=1000))
    for name, value in expected.items():
        torch.testing.assert_close(small[name], value, atol=1e-6, rtol=1e-4)
        torch.testing.assert_close(small[name], whole[name], atol=1e-7, rtol=1e-5)


def test_ema_update_on_hand_computed_values() -> None:
    values = [{"w": torch.tensor([1.0, 10.0])}, {"w": torch.tensor([2.0, 20.0])}, {"w": torch.tensor([3.0, 30.0])}]
    avg = None
    for count, v in enumerate(values):
        avg = ema_update(avg, v, 0.5, count)
    # S₃ = 0.5·(0.5·(0.5·1) + 0.5·2) + 0.5·3 = 2.125, corrected by 1 − 0.5³ = 0.875
    torch.testing.assert_close(avg["w"], torch.tensor([2.125 / 0.875, 21.25 / 0.875]))
    first = ema_update(None, values[0], 0.9, 0)
    torch.testing.assert_close(first["w"], values[0]["w"])  # no shrinkage toward zero
    assert first["w"] is not values[0]["w"]
    last = values[0]
    for count, v in enumerate(values[1:], start=1):
        last = ema_update(last, v, 0.0, count)
    torch.testing.assert_close(last["w"], values[2]["w"])  # decay 0 keeps the last estimate


def test_fisher_diagonal_ema_over_minibatches(agent: DiffusionQL) -> None:
    sampler = TransitionSampler(_dataset(), 8, torch.Generator().manual_seed(2))
    b1, b2 = sampler.sample(), sampler.sample()
    decay = 0.6
    fisher = fisher_diagonal(agent, [b1, b2], torch.Generator().manual_seed(5), ForgetLossConfig(ema_decay=decay))
    gen = torch.Generator().manual_seed(5)  # the same stream: batch 1's draws, then batch 2's
    f1 = {k: g.pow(2).mean(0) for k, g in _brute_force(agent, draw_loss_inputs(agent, b1, gen)).items()}
    f2 = {k: g.pow(2).mean(0) for k, g in _brute_force(agent, draw_loss_inputs(agent, b2, gen)).items()}
    for name in f1:  # (d·(1 − d)·F₁ + (1 − d)·F₂) / (1 − d²) = (d·F₁ + F₂) / (1 + d)
        torch.testing.assert_close(fisher[name], (decay * f1[name] + f2[name]) / (1 + decay), atol=1e-6, rtol=1e-4)


def test_fisher_diagonal_is_deterministic_under_a_seed(agent: DiffusionQL, batch: TransitionBatch) -> None:
    cfg = ForgetLossConfig(n_diffusion_samples=2)
    a = fisher_diagonal(agent, [batch], torch.Generator().manual_seed(3), cfg)
    b = fisher_diagonal(agent, [batch], torch.Generator().manual_seed(3), cfg)
    c = fisher_diagonal(agent, [batch], torch.Generator().manual_seed(4), cfg)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_forget_gradient_is_the_mean_of_per_sample_grads_over_batches(agent: DiffusionQL) -> None:
    sampler = TransitionSampler(_dataset(), 6, torch.Generator().manual_seed(8))
    b1, b2 = sampler.sample(), sampler.sample()
    g = forget_gradient(agent, [b1, b2], torch.Generator().manual_seed(1))
    gen = torch.Generator().manual_seed(1)
    p1 = _brute_force(agent, draw_loss_inputs(agent, b1, gen))
    p2 = _brute_force(agent, draw_loss_inputs(agent, b2, gen))
    assert g.batches == 2 and math.isfinite(g.loss) and g.denoise > 0
    for name in p1:
        torch.testing.assert_close(g.grads[name], (p1[name].mean(0) + p2[name].mean(0)) / 2, atol=1e-6, rtol=1e-4)


def test_draws_are_grouped_by_transition_and_use_normalised_states(agent: DiffusionQL, batch: TransitionBatch) -> None:
    x = _inputs(agent, batch, samples=3)
    assert len(x) == 3 * len(batch)
    expected_states = agent.normalize(batch.observations).repeat_interleave(3, dim=0)
    torch.testing.assert_close(x.states, expected_states)
    actions = batch.actions.repeat_interleave(3, dim=0)
    ac = agent.schedule.alphas_cumprod[x.steps][:, None]
    torch.testing.assert_close(x.noisy_actions, ac.sqrt() * actions + (1 - ac).sqrt() * x.noise)
    assert x.chain_noise.shape == (len(x), agent.schedule.n_steps, agent.config.action_dim)


def test_denoise_from_noise_equals_denoise_from_given_the_same_noise(agent: DiffusionQL) -> None:
    rows, n, a = 7, agent.schedule.n_steps, agent.config.action_dim
    gen = torch.Generator().manual_seed(0)
    states = torch.randn(rows, agent.config.state_dim, generator=gen)
    noisy = torch.randn(rows, a, generator=gen)
    steps = torch.tensor([0, 1, 2, 3, 4, 2, 3])
    chain = torch.zeros(rows, n, a)
    replay = torch.Generator().manual_seed(11)
    for t in range(int(steps.max()), 0, -1):  # denoise_from draws one [B, A] z per step t > 0, top down
        chain[:, t] = torch.randn(rows, a, generator=replay)
    with torch.no_grad():
        ref = denoise_from(agent.actor, agent.schedule, noisy, steps, states, 0.8, torch.Generator().manual_seed(11))
        got = denoise_from_noise(agent.actor, agent.schedule, noisy, steps, states, 0.8, chain)
    torch.testing.assert_close(got, ref, atol=1e-6, rtol=1e-5)


def test_fisher_summary_statistics_and_json() -> None:
    f_f = {"a": torch.tensor([1.0, 2.0, 3.0, 4.0]), "b": torch.tensor([[0.0, 5.0]])}
    f_r = {"a": torch.tensor([2.0, 2.0, 1.0, 1.0]), "b": torch.tensor([[1.0, 1.0]])}
    eps = 0.5
    out = fisher_summary(f_f, f_r, eps, top_k=3)
    json.dumps(out)  # serialisable as is
    assert out["total_parameters"] == 6 and out["eps"] == eps
    a = out["layers"]["a"]
    ratio = np.array([1, 2, 3, 4]) / (np.array([2, 2, 1, 1]) + eps)
    assert a["parameters"] == 4
    assert a["forget"]["mean"] == pytest.approx(2.5)
    assert a["ratio"]["mean"] == pytest.approx(ratio.mean())
    for q in (0.5, 0.9, 0.99):
        assert a["ratio"][f"q{q:g}"] == pytest.approx(np.quantile(ratio, q))
        assert a["retain"][f"q{q:g}"] == pytest.approx(np.quantile([2, 2, 1, 1], q))
    assert a["share_forget_gt_retain"] == pytest.approx(0.5)  # 3 > 1 and 4 > 1; 2 == 2 is not greater
    assert a["top_ratios"] == pytest.approx(sorted(ratio, reverse=True)[:3])
    all_ratio = np.concatenate([ratio, [0 / 1.5, 5 / 1.5]])
    assert out["total"]["share_forget_gt_retain"] == pytest.approx(3 / 6)
    assert out["total"]["top_ratios"] == pytest.approx(sorted(all_ratio, reverse=True)[:3])
    assert out["layers"]["b"]["top_ratios"] == pytest.approx([5 / 1.5, 0.0])  # top-k capped at the layer size
    with pytest.raises(ValueError, match="different parameters"):
        fisher_summary({"a": f_f["a"]}, f_r, eps)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="ema_decay"):
        ForgetLossConfig(ema_decay=1.0)
    with pytest.raises(ValueError, match="n_diffusion_samples"):
        ForgetLossConfig(n_diffusion_samples=0)
    with pytest.raises(ValueError, match="q_head"):
        ForgetLossConfig(q_head="max")  # type: ignore[arg-type]


# ------------------------------------------------------------------ how far to trust an estimate
def test_split_halves_deal_transitions_alternately_and_average_to_the_whole(agent: DiffusionQL,
                                                                           batch: TransitionBatch) -> None:
    cfg = ForgetLossConfig(n_diffusion_samples=3, chunk_size=5)  # chunks cut through transitions' draws
    est = fisher_estimate(agent, [batch], torch.Generator().manual_seed(9), cfg)
    x = _inputs(agent, batch, samples=3, seed=9)  # the same draws
    grads = _brute_force(agent, x)
    half = (torch.arange(len(x)) // 3) % 2  # transition r // 3, dealt A, B, A, …
    assert est.samples == 12 and est.draws == 36 and est.batches == 1 and est.halves is not None
    for h, part in enumerate(est.halves):
        for name, g in grads.items():
            torch.testing.assert_close(part[name], g[half == h].pow(2).mean(dim=0), atol=1e-6, rtol=1e-4)
    for name in grads:  # 6 transitions each: the whole is the mean of the halves
        torch.testing.assert_close(est.diagonal[name], (est.halves[0][name] + est.halves[1][name]) / 2,
                                   atol=1e-7, rtol=1e-5)
    whole = fisher_diagonal(agent, [batch], torch.Generator().manual_seed(9), cfg)
    assert all(torch.equal(whole[k], est.diagonal[k]) for k in whole)
    one = TransitionBatch(batch.observations[:1], batch.actions[:1], batch.rewards[:1], batch.next_observations[:1],
                          batch.not_dones[:1])
    single = fisher_estimate(agent, [one], torch.Generator().manual_seed(1))
    assert single.halves is None and split_half_reliability(single, single, 1e-3)["min_spearman"] is None


def test_spearman_is_scipys_with_ties() -> None:
    rng = np.random.default_rng(0)
    x = rng.integers(0, 5, size=200).astype(np.float64)  # many ties
    y = x + rng.normal(size=200)
    got = spearman(torch.from_numpy(x), torch.from_numpy(y))
    assert got == pytest.approx(float(sps.spearmanr(x, y).statistic), abs=1e-12)
    assert spearman(torch.ones(5), torch.arange(5.0)) is None
    assert spearman(torch.arange(5.0), -torch.arange(5.0)) == pytest.approx(-1.0)


def _distinct_split() -> tuple[DiffusionQL, TrajectoryDataset, TrajectoryDataset]:
    """D_f in its own region with its own actions, so F^f / F^r has something to rank."""
    rng = np.random.default_rng(0)

    def episode(k: int, forget: bool) -> Episode:
        obs = (rng.normal(size=(41, 3)) * 2 + 1 + (4 if forget else 0)).astype(np.float32)
        act = (np.tile([-0.7, 0.7], (40, 1)) if forget else np.tanh(obs[:-1, :2])).astype(np.float32)
        return Episode(obs[:-1], act, obs[:-1, 0].copy(), obs[1:], np.zeros(40, dtype=bool), np.arange(40) == 39,
                       id=f"{'f' if forget else 'r'}{k}")

    episodes = [episode(k, False) for k in range(20)] + [episode(k, True) for k in range(5)]
    data = TrajectoryDataset.from_episodes("t", "HalfCheetah-v5", episodes)
    trained = build_agent(data, seed=1, device="cpu", hidden_dim=16)
    sampler = TransitionSampler(data, 64, torch.Generator().manual_seed(0))
    for _ in range(50):
        trained.update(sampler.sample())
    split = data.forget_retain(ids=[f"f{k}" for k in range(5)])
    return trained, split.forget, split.retain


def _reliability(trained: DiffusionQL, forget: TrajectoryDataset, retain: TrajectoryDataset, batches: int,
                 size: int, draws: int) -> dict:
    gen = torch.Generator().manual_seed(0)

    def take(data: TrajectoryDataset):
        for k, b in enumerate(TransitionSampler(data, size, gen).iter_batches(shuffle=True)):
            if k >= batches:
                return
            yield b

    cfg = ForgetLossConfig(n_diffusion_samples=draws)
    est_f, est_r = fisher_estimate(trained, take(forget), gen, cfg), fisher_estimate(trained, take(retain), gen, cfg)
    eps = 1e-3 * float(torch.cat([v.flatten() for v in est_r.diagonal.values()]).mean())
    return split_half_reliability(est_f, est_r, eps)


def test_split_half_reliability_is_near_one_for_a_large_budget_and_lower_for_a_tiny_one() -> None:
    trained, forget, retain = _distinct_split()
    large = _reliability(trained, forget, retain, batches=2, size=64, draws=4)
    tiny = _reliability(trained, forget, retain, batches=1, size=2, draws=1)
    assert large["retain_samples"] == large["forget_samples"] == 128 and large["retain_draws"] == 512
    assert tiny["retain_samples"] == 2 and tiny["forget_draws"] == 2
    assert large["spearman_retain"] >= 0.99 and large["spearman_weights"] >= 0.95
    assert large["min_spearman"] == min(large["spearman_retain"], large["spearman_weights"])
    assert large["reliable"] is True and tiny["reliable"] is False and large["threshold"] == 0.9
    assert tiny["spearman_retain"] <= large["spearman_retain"] - 0.1
    assert tiny["spearman_weights"] <= large["spearman_weights"] - 0.3
    rho = large["spearman_weights"]
    assert large["spearman_weights_full"] == pytest.approx(2 * rho / (1 + rho))
    json.dumps(large, allow_nan=False)


def test_rff_result_records_the_reliability_of_its_fisher_estimate() -> None:
    trained, forget, retain = _distinct_split()
    data = TrajectoryDataset.from_episodes("t", "HalfCheetah-v5", [*retain.episodes(), *forget.episodes()])
    config = RFFConfig(steps=1, fisher_batches=2, fisher_batch_size=32, fisher_diffusion_samples=2, tau_batches=1,
                       td_warmup_steps=1)
    _, result = unlearn(trained, data, forget_ids=forget.ids, method="rff", config=config, seed=0)
    reliability = result.fisher_summary["reliability"]
    assert reliability["retain_samples"] == reliability["forget_samples"] == 64
    assert reliability["retain_draws"] == reliability["forget_draws"] == 128 and reliability["retain_batches"] == 2
    for key in ("spearman_retain", "spearman_weights", "spearman_forget", "min_spearman"):
        assert -1.0 <= reliability[key] <= 1.0
    assert json.loads(json.dumps(result.to_dict()))["fisher_summary"]["reliability"] == reliability
