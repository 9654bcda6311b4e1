"""RFF's mechanisms on a tiny two-task problem: critic suppression, selective actor ascent, ablations, budget."""

from __future__ import annotations

import itertools
import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.agents.training import build_agent
from rff_core.data import Episode, TrajectoryDataset
from rff_core.data.dataset import ForgetRetainSplit
from rff_core.data.sampler import TransitionSampler
from rff_core.diffusion import noise_actions
from rff_core.fisher import fisher_diagonal, forget_gradient
from rff_core.unlearning import UnlearningResult, clone_agent, get_method, unlearn
from rff_core.unlearning.primitives import make_sampler
from rff_core.unlearning.rff import RFFConfig, fisher_weights, rff_generator

torch.set_num_threads(1)

FORGET = {"task": 1}


def _dataset(seed: int = 0) -> TrajectoryDataset:
    """Task 0 (8 episodes, retained) and task 1 (2 episodes, forgotten): separate state regions, opposite
    action maps, and a higher reward on task 1 so its Q values start above the retain quantile τ."""
    rng = np.random.default_rng(seed)
    episodes = []
    for k in range(10):
        task = int(k >= 8)
        center = -1.5 if task else 1.5
        obs = np.zeros((51, 4), np.float32)
        obs[0] = center + rng.normal(size=4)
        for t in range(50):
            obs[t + 1] = center + 0.8 * (obs[t] - center) + 0.5 * rng.normal(size=4)
        sign = -1.0 if task else 1.0
        actions = (sign * np.tanh(0.8 * obs[:-1, :2]) + 0.1 * rng.normal(size=(50, 2))).clip(-1, 1)
        rewards = 1.0 + 0.3 * obs[:-1, 2] + task
        episodes.append(Episode(
            observations=obs[:-1], actions=actions.astype(np.float32), rewards=rewards.astype(np.float32),
            next_observations=obs[1:], terminals=np.zeros(50, bool), timeouts=np.arange(50) == 49,
            task=task, id=f"traj-{k:02d}",
        ))
    return TrajectoryDataset.from_episodes("rff-toy", "HalfCheetah-v5", episodes)


@pytest.fixture(scope="module")
def data() -> TrajectoryDataset:
    return _dataset()


@pytest.fixture(scope="module")
def split(data: TrajectoryDataset) -> ForgetRetainSplit:
    return data.forget_retain(where=FORGET)


@pytest.fixture(scope="module")
def trained(data: TrajectoryDataset) -> DiffusionQL:
    # γ = 0.5 and a fast target (τ = 0.05) let the critic reach its Bellman fixed point in 300 steps, as a
    # fully trained agent's has: the TD error is then a meaningful yardstick, before and after.
    agent = build_agent(data, seed=3, device="cpu", hidden_dim=32, batch_size=64, actor_lr=1e-3, critic_lr=1e-3,
                        ema_start_step=0, ema_every=1, gamma=0.5, tau=0.05)
    sampler = TransitionSampler(data, 64, torch.Generator().manual_seed(3))
    for _ in range(300):
        agent.update(sampler.sample())
    return agent


@pytest.fixture(scope="module")
def default_run(trained: DiffusionQL, data: TrajectoryDataset) -> tuple[DiffusionQL, UnlearningResult]:
    return unlearn(trained, data, where=FORGET, method="rff", seed=0)


def _run(agent: DiffusionQL, data: TrajectoryDataset, seed: int = 0, **config: object
         ) -> tuple[DiffusionQL, UnlearningResult]:
    return unlearn(agent, data, where=FORGET, method="rff", config=config, seed=seed)


def _states(agent: DiffusionQL) -> dict[str, dict[str, torch.Tensor]]:
    return {name: {k: v.clone() for k, v in m.state_dict().items()} for name, m in agent.modules().items()}


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _denoising_error(agent: DiffusionQL, dataset: TrajectoryDataset, seed: int = 5) -> float:
    """E‖ε − ε_θ(aⁱ, s, i)‖² over every transition of ``dataset``, with noise fixed by ``seed``."""
    arrays = dataset.transitions()
    states = agent.normalize(torch.tensor(arrays.observations))
    actions = torch.tensor(arrays.actions)
    gen = torch.Generator().manual_seed(seed)
    reps = 8
    states, actions = states.repeat(reps, 1), actions.repeat(reps, 1)
    steps = torch.randint(0, agent.schedule.n_steps, (len(actions),), generator=gen)
    eps = torch.randn(actions.shape, generator=gen)
    noisy = noise_actions(agent.schedule, actions, steps, eps)
    with torch.no_grad():
        return float((agent.actor(noisy, steps, states) - eps).pow(2).mean())


def _mean_q(agent: DiffusionQL, dataset: TrajectoryDataset) -> float:
    arrays = dataset.transitions()
    states = agent.normalize(torch.tensor(arrays.observations))
    with torch.no_grad():
        return float(agent.critic(states, torch.tensor(arrays.actions)).mean())


def _td_error(agent: DiffusionQL, dataset: TrajectoryDataset) -> float:
    """Diffusion-QL's TD loss on every transition of ``dataset`` (on a clone: no generator is disturbed)."""
    probe = clone_agent(agent, seed=123)
    batch = TransitionSampler(dataset, dataset.num_transitions, torch.Generator()).gather(
        torch.arange(dataset.num_transitions))
    with torch.no_grad():
        return float(probe.critic_loss(probe._normalized(batch))[0])


# ------------------------------------------------------------------ mechanisms
def test_critic_pushes_forget_values_below_tau_and_keeps_retain_td_bounded(
    trained: DiffusionQL, split: ForgetRetainSplit, default_run: tuple[DiffusionQL, UnlearningResult]
) -> None:
    new, result = default_run
    tau = result.extra["tau"]
    assert _mean_q(trained, split.forget) > tau  # the case is not trivial: D_f starts above the floor
    assert _mean_q(new, split.forget) < tau
    assert _td_error(new, split.retain) < 2 * _td_error(trained, split.retain)
    # τ is the q-quantile of retain TD targets: about a 10th of them lie below it (q = 0.1)
    targets = clone_agent(trained, seed=1).critic_loss(trained._normalized(
        TransitionSampler(split.retain, 1024, torch.Generator().manual_seed(0)).sample()))[2]
    assert 0.03 < float((targets < tau).float().mean()) < 0.25


def test_forget_denoising_error_rises_more_than_retain(
    trained: DiffusionQL, split: ForgetRetainSplit, default_run: tuple[DiffusionQL, UnlearningResult]
) -> None:
    new, _ = default_run
    f0, f1 = _denoising_error(trained, split.forget), _denoising_error(new, split.forget)
    r0, r1 = _denoising_error(trained, split.retain), _denoising_error(new, split.retain)
    assert f1 - f0 > 5 * abs(r1 - r0)
    assert f1 / f0 > 3 * (r1 / r0)


def test_actor_off_leaves_the_actor_bit_identical(trained: DiffusionQL, data: TrajectoryDataset) -> None:
    new, result = _run(trained, data, actor=False, steps=12)
    before, after = _states(trained), _states(new)
    assert _same(before["actor"], after["actor"]) and _same(before["ema_actor"], after["ema_actor"])
    assert not _same(before["critic"], after["critic"])
    assert result.fisher_summary is None and {h["phase"] for h in result.losses} == {"critic"}


def test_critic_off_leaves_the_critic_bit_identical(trained: DiffusionQL, data: TrajectoryDataset) -> None:
    new, result = _run(trained, data, critic=False, steps=12)
    before, after = _states(trained), _states(new)
    assert _same(before["critic"], after["critic"]) and _same(before["critic_target"], after["critic_target"])
    assert not _same(before["actor"], after["actor"])
    assert _same(after["actor"], after["ema_actor"])  # the EMA actor follows the unlearned actor
    assert {h["phase"] for h in result.losses} == {"actor"}


def test_stabilise_off_has_no_adjustments_no_retain_term_no_clip(trained: DiffusionQL, data: TrajectoryDataset) -> None:
    # Tolerances of 0 force the monitor to act whenever it runs (see the next test): here it must not run.
    _, result = _run(trained, data, stabilise=False, steps=12, eta=1e-3, divergence_tolerance=0.0, dq_tolerance=0.0)
    assert result.adjustments == []
    actor_steps = [h for h in result.losses if h["phase"] == "actor"]
    assert actor_steps and all(h["retain_reg"] == 0.0 for h in actor_steps)
    assert all(h["update_norm"] == pytest.approx(1e-3 * h["direction_norm"]) for h in actor_steps)
    assert max(h["direction_norm"] for h in actor_steps) > 1.0  # so a clip at 1.0 would have acted
    assert result.extra["stabilisers"] == {"alternating": False, "update_clip": None, "retain_reg": 0.0,
                                           "monitoring": False}


def test_retain_anchor_pulls_the_actor_toward_its_pre_unlearning_predictions(
    trained: DiffusionQL, data: TrajectoryDataset
) -> None:
    common = {"critic": False, "steps": 20, "monitor": False}
    _, free = _run(trained, data, retain_reg=0.0, **common)
    _, anchored = _run(trained, data, retain_reg=300.0, **common)
    assert all(h["retain_reg"] == 0.0 for h in free.losses)
    assert anchored.losses[-1]["retain_divergence"] < 0.5 * free.losses[-1]["retain_divergence"]


def test_monitoring_records_every_adjustment_when_forced(trained: DiffusionQL, data: TrajectoryDataset) -> None:
    cfg = {"steps": 30, "divergence_tolerance": 0.0, "dq_tolerance": 0.0, "monitor_window": 3}
    _, result = _run(trained, data, **cfg)
    whats = [a["what"] for a in result.adjustments]
    assert "eta" in whats and "suppression_weight" in whats
    eta = RFFConfig().eta
    omega = RFFConfig().suppression_weight
    for adj in result.adjustments:
        assert set(adj) >= {"step", "what", "old", "new", "why"} and adj["why"]
        if adj["what"] == "eta":
            assert adj["old"] == pytest.approx(eta) and adj["new"] == pytest.approx(eta * 0.5)
            eta = adj["new"]
        else:
            assert adj["old"] == pytest.approx(omega) and adj["new"] == pytest.approx(omega * 0.5)
            omega = adj["new"]
    # the live values reported after the first η adjustment are the adjusted ones
    first = next(a for a in result.adjustments if a["what"] == "eta")
    later = [h for h in result.losses if h["phase"] == "actor" and h["step"] > first["step"]]
    assert later[0]["eta"] == pytest.approx(first["new"])
    assert result.extra["final_eta"] == pytest.approx(eta)
    assert result.extra["final_suppression_weight"] == pytest.approx(omega)
    assert [a["step"] for a in result.adjustments] == sorted(a["step"] for a in result.adjustments)
    json.dumps(result.to_dict())


def _expected_forget_gradient(agent: DiffusionQL, split: ForgetRetainSplit, config: RFFConfig, seed: int
                              ) -> dict[str, torch.Tensor]:
    """g_f of RFF's first actor update, from its documented streams: the first D_f batch of ``rff/forget``
    and the ``actor`` generator."""
    sampler = make_sampler(agent, split.forget, config.batch_size, seed=seed, label="rff/forget")
    return forget_gradient(agent, [sampler.sample()], rff_generator(agent, seed, "actor"),
                           config.loss_config(1)).grads


def _delta(before: DiffusionQL, after: DiffusionQL) -> dict[str, torch.Tensor]:
    old = dict(before.actor.named_parameters())
    return {k: (v - old[k]).detach() for k, v in after.actor.named_parameters()}


def test_fisher_weighting_none_is_plain_gradient_ascent(trained: DiffusionQL, data: TrajectoryDataset,
                                                        split: ForgetRetainSplit) -> None:
    fields = {"steps": 1, "critic": False, "stabilise": False, "fisher_weighting": "none", "eta": 0.02,
              "batch_size": 64}
    config = RFFConfig(**fields)  # type: ignore[arg-type]
    new, result = _run(trained, data, **fields)
    g_f = _expected_forget_gradient(trained, split, config, seed=0)
    for name, delta in _delta(trained, new).items():
        torch.testing.assert_close(delta, 0.02 * g_f[name], atol=2e-7, rtol=1e-4)
    assert result.fisher_summary is None


@pytest.mark.parametrize("weighting", ["relative", "retain_only", "forget_only"])
def test_update_uses_the_fisher_weights(trained: DiffusionQL, data: TrajectoryDataset, split: ForgetRetainSplit,
                                        weighting: str) -> None:
    eps, eta = 1e-4, 1e-3
    fields = {"steps": 1, "critic": False, "stabilise": False, "fisher_weighting": weighting, "eta": eta,
              "batch_size": 64, "fisher_batches": 2, "fisher_batch_size": 48, "fisher_eps": eps,
              "fisher_eps_mode": "absolute", "weight_normalisation": "none", "weight_clip": None}
    config = RFFConfig(**fields)  # type: ignore[arg-type]
    new, result = _run(trained, data, **fields)
    # F^f then F^r from the "fisher" stream: one shuffled pass over each set, at most fisher_batches batches.
    gen = rff_generator(trained, 0, "fisher")
    loss = config.loss_config(config.fisher_diffusion_samples)
    passes = [itertools.islice(TransitionSampler(part, 48, gen).iter_batches(shuffle=True), 2)
              for part in (split.forget, split.retain)]
    f_f = fisher_diagonal(trained, passes[0], gen, loss)
    f_r = fisher_diagonal(trained, passes[1], gen, loss)
    g_f = _expected_forget_gradient(trained, split, config, seed=0)
    for name, delta in _delta(trained, new).items():
        w = {"relative": f_f[name] / (f_r[name] + eps), "retain_only": 1.0 / (f_r[name] + eps),
             "forget_only": f_f[name]}[weighting]
        expected = eta * w * g_f[name]
        torch.testing.assert_close(delta, expected, atol=2e-7 + 1e-4 * float(expected.abs().max()), rtol=1e-3)
    assert result.fisher_summary is not None and result.fisher_summary["eps"] == eps


def test_fisher_weights_normalisation_and_clip_on_hand_values() -> None:
    f_f = {"a": torch.tensor([1.0, 4.0]), "b": torch.tensor([9.0])}
    f_r = {"a": torch.tensor([1.0, 1.0]), "b": torch.tensor([2.0])}
    base = RFFConfig(fisher_eps=1.0, fisher_eps_mode="absolute", weight_normalisation="none", weight_clip=None)
    w, eps = fisher_weights(f_f, f_r, base)
    assert eps == 1.0
    torch.testing.assert_close(w["a"], torch.tensor([0.5, 2.0]))
    torch.testing.assert_close(w["b"], torch.tensor([3.0]))
    w, _ = fisher_weights(f_f, f_r, replace(base, weight_normalisation="mean"))  # mean of (0.5, 2, 3) = 11/6
    torch.testing.assert_close(torch.cat([w["a"], w["b"]]), torch.tensor([0.5, 2.0, 3.0]) * 6 / 11)
    w, _ = fisher_weights(f_f, f_r, replace(base, weight_clip=1.0))
    torch.testing.assert_close(torch.cat([w["a"], w["b"]]), torch.tensor([0.5, 1.0, 1.0]))
    w, eps = fisher_weights(f_f, f_r, replace(base, fisher_eps=0.5, fisher_eps_mode="relative"))
    assert eps == pytest.approx(0.5 * 4 / 3)  # ε′ = 0.5 · mean F^r
    torch.testing.assert_close(w["b"], torch.tensor([9.0 / (2.0 + 2 / 3)]))
    w, _ = fisher_weights(f_f, f_r, replace(base, fisher_weighting="retain_only"))
    torch.testing.assert_close(w["a"], torch.tensor([0.5, 0.5]))
    w, _ = fisher_weights(f_f, f_r, replace(base, fisher_weighting="forget_only"))
    torch.testing.assert_close(w["b"], torch.tensor([9.0]))
    assert fisher_weights(f_f, f_r, replace(base, fisher_weighting="none")) == (None, 0.0)


# ------------------------------------------------------------------ budget, reporting, reproducibility
def test_gradient_steps_phases_and_fisher_summary(trained: DiffusionQL,
                                                  default_run: tuple[DiffusionQL, UnlearningResult]) -> None:
    _, result = default_run
    assert RFFConfig().total_gradient_steps() == 75 == result.gradient_steps
    phases = [h["phase"] for h in result.losses]
    assert phases.count("actor") == 75 and phases.count("critic") == 75
    assert phases[:4] == ["actor", "critic", "actor", "critic"]
    # each actor+critic iteration is one gradient step; both of its records carry that step's number
    assert [h["step"] for h in result.losses] == [k // 2 + 1 for k in range(150)]
    assert {"fisher", "actor", "critic"} <= set(result.phase_seconds)
    actor = next(h for h in result.losses if h["phase"] == "actor")
    critic = next(h for h in result.losses if h["phase"] == "critic")
    assert {"forget_loss", "forget_denoise", "retain_divergence", "eta"} <= set(actor)
    assert {"td_loss", "hinge", "q_forget", "tau", "lambda"} <= set(critic)
    lambdas = [h["lambda"] for h in result.losses if h["phase"] == "critic"]
    assert lambdas[:3] == pytest.approx([0.1, 0.2, 0.3]) and lambdas[-1] == 1.0  # linear warm-up over 10
    summary = result.fisher_summary
    assert summary is not None
    assert summary["total_parameters"] == sum(p.numel() for p in trained.actor.parameters())
    assert set(summary["layers"]) == {n for n, _ in trained.actor.named_parameters()}
    json.dumps(result.to_dict())
    assert get_method("rff").uses_forget_data


def test_one_component_gets_the_whole_budget_and_simultaneous_mode_counts_the_same(
    trained: DiffusionQL, data: TrajectoryDataset
) -> None:
    _, only_critic = _run(trained, data, actor=False, steps=7)
    assert [h["phase"] for h in only_critic.losses] == ["critic"] * 7
    _, simultaneous = _run(trained, data, alternate=False, steps=7)
    assert [h["phase"] for h in simultaneous.losses] == ["actor", "critic"] * 7
    assert simultaneous.gradient_steps == 7
    assert simultaneous.extra["stabilisers"]["alternating"] is False


def test_fisher_refresh_interval(trained: DiffusionQL, data: TrajectoryDataset) -> None:
    _, result = _run(trained, data, critic=False, steps=25, fisher_refresh_every=10)
    summary = result.fisher_summary
    assert summary is not None and summary["at_actor_update"] == 0
    assert [r["at_actor_update"] for r in summary["refreshes"]] == [10, 20]


def test_deterministic_under_a_seed_and_the_original_agent_is_untouched(
    trained: DiffusionQL, data: TrajectoryDataset
) -> None:
    before = _states(trained)
    generators = {k: g.get_state().clone() for k, g in trained.generators().items()}
    a, ra = _run(trained, data, steps=9)
    b, rb = _run(trained, data, steps=9)
    c, _ = _run(trained, data, seed=1, steps=9)
    assert all(_same(x, y) for x, y in zip(_states(a).values(), _states(b).values(), strict=True))
    assert ra.losses == rb.losses and ra.adjustments == rb.adjustments
    assert not _same(_states(a)["actor"], _states(c)["actor"])
    assert all(_same(x, y) for x, y in zip(before.values(), _states(trained).values(), strict=True))
    assert all(torch.equal(g.get_state(), generators[k]) for k, g in trained.generators().items())
    assert a.actor is not trained.actor


def test_divergence_is_an_error_not_nan_weights(trained: DiffusionQL, data: TrajectoryDataset) -> None:
    with pytest.raises(FloatingPointError, match="RFF diverged at gradient step"):
        _run(trained, data, stabilise=False, critic=False, eta=50.0, steps=40)


def test_targets_are_synced_to_the_unlearned_networks(default_run: tuple[DiffusionQL, UnlearningResult]) -> None:
    new, _ = default_run
    states = _states(new)
    assert _same(states["actor"], states["ema_actor"]) and _same(states["critic"], states["critic_target"])


def test_forgetting_everything_is_refused_with_a_reason(trained: DiffusionQL, data: TrajectoryDataset) -> None:
    with pytest.raises(ValueError, match="RFF needs retained data"):
        unlearn(trained, data, forget_ids=data.ids, method="rff", seed=0)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="at least one of actor / critic"):
        RFFConfig(actor=False, critic=False)
    with pytest.raises(ValueError, match="fisher_weighting"):
        RFFConfig(fisher_weighting="inverse")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="monitor_window"):
        RFFConfig(monitor_window=2)
    with pytest.raises(ValueError, match="unknown rff config field"):
        unlearn(None, _dataset(), where=FORGET, method="rff", config={"lr": 1.0})  # type: ignore[arg-type]
