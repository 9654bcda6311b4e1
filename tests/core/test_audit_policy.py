"""Policy-only membership audit: what it reads, the loss it computes, its calibration and its report."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch import nn

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.agents.training import build_agent
from rff_core.audit import (
    POLICY_AUDIT_READS,
    PolicyAuditConfig,
    PolicyMembershipAuditor,
    policy_fingerprint,
    stream_generator,
)
from rff_core.data import Episode, TrajectoryDataset
from rff_core.data.sampler import TransitionSampler

torch.set_num_threads(1)


class Trap(nn.Module):
    """A network that must not be read in any way."""

    def forward(self, *args: object) -> torch.Tensor:
        raise AssertionError("the policy audit read a critic")

    def state_dict(self, *args: object, **kwargs: object) -> dict:  # type: ignore[override]
        raise AssertionError("the policy audit read a critic")

    def parameters(self, *args: object, **kwargs: object):  # type: ignore[override]
        raise AssertionError("the policy audit read a critic")


def _episodes(n: int, length: int, seed: int, prefix: str) -> list[Episode]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        obs = (rng.normal(size=(length + 1, 3)) * 2 + 1).astype(np.float32)
        act = np.clip(np.tanh(obs[:-1, :2]) + rng.normal(size=(length, 2)) * 0.1, -1, 1).astype(np.float32)
        done = np.zeros(length, dtype=bool)
        out.append(Episode(obs[:-1], act, obs[:-1, 0].copy(), obs[1:], done, done, id=f"{prefix}-{k}"))
    return out


@pytest.fixture(scope="module")
def setup() -> tuple[DiffusionQL, TrajectoryDataset, TrajectoryDataset, TrajectoryDataset]:
    episodes = _episodes(12, 25, 0, "t")
    ds = TrajectoryDataset.from_episodes("toy", "Toy-v0", episodes)
    holdout_split = ds.split_holdout(0.25)
    split = holdout_split.train.forget_retain(ids=["t-0", "t-1"])
    agent = build_agent(holdout_split.train, seed=0, device="cpu", hidden_dim=16, batch_size=16)
    sampler = TransitionSampler(holdout_split.train, 16, torch.Generator().manual_seed(0))
    for _ in range(5):
        agent.update(sampler.sample())
    return agent, split.forget, split.retain, holdout_split.holdout


def test_trajectory_loss_matches_a_brute_force_loop(setup) -> None:
    agent, forget, _, _ = setup
    cfg = PolicyAuditConfig(noise_draws=3, seed=11)
    episode = forget.episode("t-0")
    got = PolicyMembershipAuditor(cfg).trajectory_loss(agent, episode)

    n, k_draws, length = agent.schedule.n_steps, 3, len(episode)
    noise = torch.randn((length * n * k_draws, 2), generator=stream_generator("policy-noise", 11, "t-0"))
    alpha_bar = agent.schedule.alphas_cumprod.double()
    states = agent.normalizer.normalize(torch.from_numpy(np.array(episode.observations)))
    actions = torch.from_numpy(np.array(episode.actions)).double()
    total = 0.0
    with torch.no_grad():
        for i in range(length):
            for t in range(n):
                for k in range(k_draws):
                    eps = noise[(i * n + t) * k_draws + k].double()
                    x_t = alpha_bar[t].sqrt() * actions[i] + (1 - alpha_bar[t]).sqrt() * eps
                    pred = agent.actor(x_t.float()[None], torch.tensor([t]), states[i][None])[0].double()
                    total += float(((pred - eps) ** 2).mean())
    assert got == pytest.approx(total / (length * n * k_draws), rel=1e-5)


def test_losses_do_not_depend_on_visiting_order_or_other_trajectories(setup) -> None:
    agent, _, retain, _ = setup
    auditor = PolicyMembershipAuditor()
    forward = auditor.losses(agent, retain)
    reordered = TrajectoryDataset.from_episodes("rev", "Toy-v0", list(reversed(list(retain.episodes()))))
    backward = auditor.losses(agent, reordered)
    assert forward == backward
    assert auditor.losses(agent, retain.subset([retain.ids[2]])) == {retain.ids[2]: forward[retain.ids[2]]}


def test_audit_reads_no_critic_and_calibrates_on_the_holdout(setup) -> None:
    agent, forget, retain, holdout = setup
    saved = agent.critic, agent.critic_target
    agent.critic, agent.critic_target = Trap(), Trap()
    try:
        report = PolicyMembershipAuditor(PolicyAuditConfig(holdout_quantile=0.5)).audit(agent, forget, retain, holdout)
        fingerprint = policy_fingerprint(agent)
    finally:
        agent.critic, agent.critic_target = saved
    assert report.reads == POLICY_AUDIT_READS and not any("critic" in r for r in report.reads)
    assert report.policy_fingerprint == fingerprint
    holdout_scores = np.array([-r.loss for r in report.holdout])
    assert report.threshold == pytest.approx(float(np.median(holdout_scores)))
    for row in (*report.forget, *report.members, *report.holdout):
        assert row.score == -row.loss and row.positive == (row.score > report.threshold)
    assert report.holdout_positive_rate == pytest.approx(np.mean(holdout_scores > np.median(holdout_scores)))
    assert len(report.members) == 2  # 7 retain trajectories: 7 − ceil(0.7·7)
    f = [-r.loss for r in report.forget]
    brute = np.mean([(a > b) + 0.5 * (a == b) for a in f for b in holdout_scores])
    assert report.forget_auc == pytest.approx(brute)
    decoded = json.loads(json.dumps(report.to_dict(), allow_nan=False))
    assert decoded["config"]["holdout_quantile"] == 0.5 and len(decoded["forget"]) == 2


def test_balanced_threshold_rule(setup) -> None:
    agent, forget, retain, holdout = setup
    report = PolicyMembershipAuditor(PolicyAuditConfig(threshold_rule="balanced", member_sample_fraction=1.0)).audit(
        agent, forget, retain, holdout
    )
    members = np.array([r.score for r in report.members])
    non_members = np.array([r.score for r in report.holdout])
    candidates = sorted({-np.inf, *members.tolist(), *non_members.tolist()})
    accuracy = [(np.mean(members > c) + np.mean(non_members <= c)) / 2 for c in candidates]
    assert report.threshold == candidates[int(np.argmax(accuracy))]


def test_audit_refuses_overlapping_groups_and_bad_config(setup) -> None:
    agent, forget, retain, _ = setup
    auditor = PolicyMembershipAuditor()
    with pytest.raises(ValueError, match="share"):
        auditor.audit(agent, forget, retain, retain)
    with pytest.raises(ValueError):
        PolicyAuditConfig(holdout_quantile=1.5)
    with pytest.raises(ValueError, match="diffusion_steps"):
        PolicyMembershipAuditor(PolicyAuditConfig(diffusion_steps=(9,))).trajectory_loss(agent, forget.episode("t-0"))
