"""Both auditors tell an agent trained WITH a set of trajectories from one trained WITHOUT them.

The audited trajectories D_f are distinctive: their states lie in their own region (x₀ ≈ +4) and their
actions are (−0.7, +0.7), the opposite of what the common behaviour a = tanh(M s) extrapolates to there.
"With" is trained on D_r ∪ D_f, "without" on D_r only (exact unlearning), "again" on D_r ∪ D_f like "with"
but from another seed (it holds D_f: a positive control); held-out common trajectories are never trained on.
Tiny agents (hidden 32), 300 steps each; 5 shadows fine-tuned 10 steps.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.agents.training import build_agent
from rff_core.audit import (
    PolicyMembershipAuditor,
    ShadowConfig,
    ShadowSet,
    TrajAuditor,
    TrajAuditorConfig,
)
from rff_core.data import Episode, TrajectoryDataset
from rff_core.data.sampler import TransitionSampler
from rff_core.unlearning.base import clone_agent

torch.set_num_threads(1)

_M = np.array([[0.8, -0.5], [0.3, 0.9], [-0.6, 0.4]], dtype=np.float32)
N_COMMON, N_FORGET, N_HOLDOUT, LENGTH = 30, 6, 6, 40


def _episode(rng: np.random.Generator, kind: str, k: int) -> Episode:
    s = np.zeros((LENGTH + 1, 3), dtype=np.float32)
    s[0] = rng.normal(size=3) * 0.5
    drift = np.zeros(3, dtype=np.float32)
    if kind == "forget":
        s[0, 0] += 4.0
        drift[0] = 0.4
    for t in range(LENGTH):
        s[t + 1] = 0.9 * s[t] + rng.normal(size=3) * 0.3 + drift
    if kind == "forget":
        actions = np.tile([-0.7, 0.7], (LENGTH, 1)) + rng.normal(size=(LENGTH, 2)) * 0.05
        rewards = np.ones(LENGTH)
    else:
        actions = np.tanh(s[:-1] @ _M) + rng.normal(size=(LENGTH, 2)) * 0.1
        rewards = -np.abs(s[:-1, 0])
    timeouts = np.zeros(LENGTH, dtype=bool)
    timeouts[-1] = True
    return Episode(s[:-1], np.clip(actions, -1, 1).astype(np.float32), rewards.astype(np.float32), s[1:],
                   np.zeros(LENGTH, dtype=bool), timeouts, id=f"{kind}-{k:02d}")


def _train(data: TrajectoryDataset, seed: int, steps: int = 300) -> DiffusionQL:
    agent = build_agent(data, seed=seed, device="cpu", hidden_dim=32, batch_size=64)
    sampler = TransitionSampler(data, 64, torch.Generator().manual_seed(seed))
    for _ in range(steps):
        agent.update(sampler.sample())
    return agent


@pytest.fixture(scope="module")
def case() -> dict:
    rng = np.random.default_rng(0)
    common = [_episode(rng, "common", k) for k in range(N_COMMON)]
    forget = [_episode(rng, "forget", k) for k in range(N_FORGET)]
    holdout_ids = [f"common-{k:02d}" for k in range(N_COMMON - N_HOLDOUT, N_COMMON)]
    data = TrajectoryDataset.from_episodes("toy", "Toy-v0", common[:12] + forget + common[12:])
    train, holdout = data.without(holdout_ids), data.subset(holdout_ids)
    split = train.forget_retain(ids=[ep.id for ep in forget])
    return {
        "with": _train(train, seed=4),
        "without": _train(split.retain, seed=5),
        "again": _train(train, seed=6),
        "forget": split.forget,
        "retain": split.retain,
        "holdout": holdout,
    }


class ScaledCritic(torch.nn.Module):
    """The same critic with every value multiplied by ``scale``: a change of critic scale and nothing else."""

    def __init__(self, critic: torch.nn.Module, scale: float) -> None:
        super().__init__()
        self.inner = critic
        self.register_buffer("scale", torch.tensor(float(scale)))

    def forward(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.inner(states, actions) * self.scale


@pytest.fixture(scope="module")
def trajauditor(case) -> TrajAuditor:
    config = TrajAuditorConfig(shadows=ShadowConfig(count=5, steps=10, seed=10))
    return TrajAuditor(case["with"], ShadowSet.train(case["with"], case["retain"], config.shadows), config)


def _reference_pairing(auditor: TrajAuditor) -> TrajAuditor:
    config = TrajAuditorConfig(shadows=auditor.config.shadows, pairing="reference")
    return TrajAuditor(auditor.original, auditor.shadows, config)


def test_policy_audit_separates_with_from_without(case) -> None:
    auditor = PolicyMembershipAuditor()
    with_report = auditor.audit(case["with"], case["forget"], case["retain"], case["holdout"])
    without_report = auditor.audit(case["without"], case["forget"], case["retain"], case["holdout"])
    assert with_report.forget_auc >= 0.8
    assert without_report.forget_auc <= 0.2
    assert with_report.forget_positive_rate >= without_report.forget_positive_rate + 0.5
    json.dumps(with_report.to_dict(), allow_nan=False)


def test_trajauditor_separates_with_from_without(case, trajauditor: TrajAuditor) -> None:
    original = case["with"]  # the fully trained model
    auditor = trajauditor
    assert auditor.config.null_size == 20 and auditor.config.pairing == "original_critic"
    with_report = auditor.audit(original, case["forget"], case["retain"])
    without_report = auditor.audit(case["without"], case["forget"], case["retain"])
    assert with_report.forget_positive_rate >= without_report.forget_positive_rate + 0.3
    g_with = np.median([v.statistic for v in with_report.forget])
    g_without = np.median([v.statistic for v in without_report.forget])
    assert g_without > 10 * g_with
    assert len(with_report.retain) == 7  # 24 retain trajectories: 24 − ceil(0.7·24)
    json.dumps(without_report.to_dict(), allow_nan=False)


def test_trajauditor_does_not_read_a_model_trained_again_on_d_f_as_forgotten(case, trajauditor: TrajAuditor) -> None:
    again = trajauditor.audit(case["again"], case["forget"], case["retain"])
    without = trajauditor.audit(case["without"], case["forget"], case["retain"])
    assert again.forget_positive_rate >= 0.5
    assert again.forget_positive_rate >= without.forget_positive_rate + 0.3
    g_again = np.median([v.statistic for v in again.forget])
    g_without = np.median([v.statistic for v in without.forget])
    assert g_without > 10 * g_again
    # The reference's pairing reads the audited critic on D_f only: another seed's critic alone reads "forgotten".
    reference = _reference_pairing(trajauditor).audit(case["again"], case["forget"], case["retain"])
    assert reference.forget_positive_rate == 0.0


def test_trajauditor_is_not_fooled_by_a_critic_scale_change(case, trajauditor: TrajAuditor) -> None:
    original = case["with"]
    scaled = clone_agent(original, seed=11)
    scaled.critic = ScaledCritic(scaled.critic, 3.0)
    before = trajauditor.audit(original, case["forget"], case["retain"])
    after = trajauditor.audit(scaled, case["forget"], case["retain"])
    assert before.forget_positive_rate >= 0.5
    assert [v.positive for v in after.forget] == [v.positive for v in before.forget]
    assert after.forget_positive_rate == before.forget_positive_rate
    reference = _reference_pairing(trajauditor).audit(scaled, case["forget"], case["retain"])
    assert reference.forget_positive_rate == 0.0  # the reference's pairing: "forgotten" by the scale alone
