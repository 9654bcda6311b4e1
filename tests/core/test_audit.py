"""Audit primitives and TrajAuditor mechanics: statistics, features, noise, pairing, shadow sets, reports."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import stats as sps
from torch import nn

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.agents.training import build_agent
from rff_core.audit import (
    ShadowConfig,
    ShadowMismatchError,
    ShadowSet,
    TrajAuditor,
    TrajAuditorConfig,
    ValuePairing,
    agent_fingerprint,
    balanced_accuracy_threshold,
    decide,
    grubbs_critical_value,
    grubbs_statistic,
    mann_whitney_auc,
    null_reference,
    pairing_values,
    perturbation,
    quantile_threshold,
    sample_ids,
    stream_generator,
    stream_seed,
    to_jsonable,
    wasserstein_1,
    windowed_discounted_sums,
)
from rff_core.data import Episode, ObservationNormalizer, TrajectoryDataset
from rff_core.data.sampler import TransitionSampler
from rff_core.unlearning.base import clone_agent

torch.set_num_threads(1)

SMALL = {"hidden_dim": 16, "batch_size": 16}


def _dataset(n: int = 6, length: int = 150, seed: int = 0, name: str = "toy") -> TrajectoryDataset:
    rng = np.random.default_rng(seed)
    episodes = []
    for k in range(n):
        obs = rng.normal(size=(length + 1, 3)).astype(np.float32) * 2 + 1
        act = np.tanh(obs[:-1, :2]).astype(np.float32)
        done = np.zeros(length, dtype=bool)
        episodes.append(Episode(obs[:-1], act, obs[:-1, 0].copy(), obs[1:], done, done, id=f"{name}-{k}"))
    return TrajectoryDataset.from_episodes(name, "Toy-v0", episodes)


def _agent(dataset: TrajectoryDataset, seed: int = 0) -> DiffusionQL:
    return build_agent(dataset, seed=seed, device="cpu", **SMALL)


class ConstantCritic(nn.Module):
    """Q₁ = a, Q₂ = b everywhere (the value a pairing reads is then (a + b) / 2)."""

    def __init__(self, a: float, b: float) -> None:
        super().__init__()
        self.heads = nn.Parameter(torch.tensor([a, b]), requires_grad=False)  # a parameter: clones need one

    def forward(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.heads.view(2, 1, 1).expand(2, states.shape[0], 1).clone()


class FirstStateEntryCritic(nn.Module):
    """Q₁ = Q₂ = the first entry of the (normalised) state it is given."""

    def forward(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return states[:, :1].unsqueeze(0).expand(2, -1, -1).clone()


class FirstActionEntryCritic(nn.Module):
    """Q₁ = Q₂ = the first entry of the action it is given (exposes the actions a pairing uses)."""

    def forward(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return actions[:, :1].unsqueeze(0).expand(2, -1, -1).clone()


class Trap(nn.Module):
    """A network that must not be used."""

    def forward(self, *args: object) -> torch.Tensor:
        raise AssertionError("this network must not be read")

    def state_dict(self, *args: object, **kwargs: object) -> dict:  # type: ignore[override]
        raise AssertionError("this network must not be read")


def _constant_window_sums(value: float, length: int, window: int, gamma: float) -> np.ndarray:
    """Closed form: the m-th element from a window's end is value·(1 − γᵐ)/(1 − γ)."""
    out = []
    for start in range(0, length, window):
        size = min(window, length - start)
        out += [value * (1 - gamma**m) / (1 - gamma) for m in range(1, size + 1)]
    return np.array(out)


# ------------------------------------------------------------------------------------------- statistics
def test_critical_value_matches_the_reference_formula_and_is_about_1_471() -> None:
    n, alpha = 20, 1e-4
    t_value = sps.t.isf(alpha / (2 * n), n - 2)
    expected = t_value * math.sqrt((n - 1) / (n * (n - 2)))
    assert t_value == pytest.approx(6.40, abs=0.01)
    assert expected == pytest.approx(1.471, abs=5e-4)
    assert grubbs_critical_value(20, 1e-4) == pytest.approx(expected, rel=1e-12)
    # far below the textbook Grubbs value, which this is not
    textbook = (n - 1) / math.sqrt(n) * math.sqrt(t_value**2 / (n - 2 + t_value**2))
    assert textbook == pytest.approx(3.54, abs=0.01)
    with pytest.raises(ValueError):
        grubbs_critical_value(2, 1e-4)


def test_grubbs_statistic_uses_population_std_and_handles_zero_spread() -> None:
    null = [1.0, 2.0, 3.0, 4.0]
    mean, std = 2.5, math.sqrt(((1.5**2) * 2 + (0.5**2) * 2) / 4)  # ddof 0
    g, m, s = grubbs_statistic(5.0, null)
    assert (m, s) == pytest.approx((mean, std))
    assert g == pytest.approx(2.5 / std)
    assert grubbs_statistic(2.0, [2.0, 2.0, 2.0])[0] == 0.0
    assert grubbs_statistic(2.1, [2.0, 2.0, 2.0])[0] == math.inf


def test_one_sided_tail_only_flags_distances_above_the_null_and_uses_alpha_over_n() -> None:
    n, alpha = 20, 1e-4
    one_sided = sps.t.isf(alpha / n, n - 2) * math.sqrt((n - 1) / (n * (n - 2)))
    assert grubbs_critical_value(n, alpha, "greater") == pytest.approx(one_sided, rel=1e-12)
    assert grubbs_critical_value(n, alpha, "greater") < grubbs_critical_value(n, alpha)
    null = [1.0, 2.0, 3.0, 4.0]
    std = float(np.std(null))
    assert grubbs_statistic(0.0, null, "greater")[0] == pytest.approx(-2.5 / std)  # too close: negative, never flagged
    assert grubbs_statistic(0.0, null)[0] == pytest.approx(2.5 / std)  # the reference's |·| flags it as well
    assert grubbs_statistic(1.9, [2.0, 2.0], "greater")[0] == -math.inf
    ref = null_reference(np.stack([np.linspace(0, 1, 8) + d for d in np.linspace(-0.2, 0.2, 20)]))
    crit = grubbs_critical_value(20, alpha, "greater")
    assert decide(ref, ref.mean_list, crit, tail="greater").positive  # distance 0: closer than every shadow
    assert not decide(ref, ref.mean_list, grubbs_critical_value(20, alpha)).positive  # two-sided: an "outlier"
    with pytest.raises(ValueError, match="tail"):
        grubbs_critical_value(20, alpha, "less")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="tail"):
        TrajAuditorConfig(tail="less")  # type: ignore[arg-type]


def test_windowed_discounted_sums_restart_at_each_window_in_reversed_order() -> None:
    rng = np.random.default_rng(0)
    values = rng.normal(size=300)
    gamma = 0.99
    out = windowed_discounted_sums(values, 128, gamma)
    assert out.shape == (300,)
    # independent forward formula: A_t = Σ_{u=t}^{end−1} γ^{u−t} v_u, listed from the window's end backwards
    expected = []
    for start, end in ((0, 128), (128, 256), (256, 300)):
        for t in range(end - 1, start - 1, -1):
            expected.append(sum(gamma ** (u - t) * values[u] for u in range(t, end)))
    np.testing.assert_allclose(out, expected, rtol=1e-12, atol=1e-12)
    assert out[0] == pytest.approx(values[127])  # last step of window 1 first
    assert out[127] == pytest.approx(sum(gamma**u * values[u] for u in range(128)))  # window 1's start
    assert out[128] == pytest.approx(values[255])  # window 2 restarts: nothing of window 3 leaks in
    assert out[256] == pytest.approx(values[299])
    assert out[299] == pytest.approx(sum(gamma ** (u - 256) * values[u] for u in range(256, 300)))


def test_outlier_decision_on_hand_made_value_lists() -> None:
    base = np.linspace(-3.0, 7.0, 64)
    shifts = np.linspace(-0.2, 0.2, 20)  # 20 "shadow" lists: base shifted by δᵢ
    lists = np.stack([base + d for d in shifts])
    ref = null_reference(lists)
    np.testing.assert_allclose(ref.mean_list, base + shifts.mean(), atol=1e-12)
    # W1 between a sample and its shift is the shift: dᵢ = |δᵢ − mean δ|
    null = np.abs(shifts - shifts.mean())
    np.testing.assert_allclose(ref.null_distances, null, atol=1e-9)
    crit = grubbs_critical_value(20, 1e-4)

    near = decide(ref, base + shifts.mean() + 0.1, crit)
    assert near.distance == pytest.approx(0.1, abs=1e-9)
    assert near.statistic == pytest.approx(abs(0.1 - null.mean()) / null.std(), rel=1e-6)
    assert near.statistic < crit and near.positive

    far = decide(ref, base + shifts.mean() + 3.0, crit)
    assert far.distance == pytest.approx(3.0, abs=1e-9)
    assert far.statistic == pytest.approx((3.0 - null.mean()) / null.std(), rel=1e-6)
    assert far.statistic > crit and not far.positive


def test_wasserstein_is_scipys() -> None:
    assert wasserstein_1([0.0, 1.0, 3.0], [5.0, 6.0, 8.0]) == pytest.approx(5.0)
    assert wasserstein_1([0.0, 1.0], [0.0, 0.0, 3.0]) == pytest.approx(
        sps.wasserstein_distance([0.0, 1.0], [0.0, 0.0, 3.0])
    )


def test_mann_whitney_auc_against_hand_counts() -> None:
    # pairs (pos > neg): 3 beats 1, 2 → 2; 2 beats 1, ties 2 → 1.5; 5 beats all → 3; total 6.5 of 9
    assert mann_whitney_auc([3.0, 2.0, 5.0], [1.0, 2.0, 4.0]) == pytest.approx(6.5 / 9)
    assert mann_whitney_auc([4.0, 5.0], [1.0, 2.0, 3.0]) == 1.0
    assert mann_whitney_auc([1.0], [2.0, 3.0]) == 0.0
    assert mann_whitney_auc([1.0, 1.0], [1.0]) == 0.5
    rng = np.random.default_rng(1)
    pos, neg = rng.integers(0, 5, 17).astype(float), rng.integers(0, 5, 11).astype(float)
    brute = np.mean([(p > q) + 0.5 * (p == q) for p in pos for q in neg])
    assert mann_whitney_auc(pos, neg) == pytest.approx(brute)
    with pytest.raises(ValueError):
        mann_whitney_auc([], [1.0])


def test_thresholds() -> None:
    assert quantile_threshold([5.0, 1.0, 3.0, 2.0, 4.0], 0.9) == pytest.approx(4.6)  # 4 + 0.6·(5 − 4)
    # t = 2: TPR 1, TNR 2/3; t = 3.5: TPR 2/3, TNR 1 — equal, the smaller t wins
    assert balanced_accuracy_threshold([3.0, 4.0, 5.0], [1.0, 2.0, 3.5]) == 2.0
    assert balanced_accuracy_threshold([3.0, 4.0], [1.0, 2.0]) == 2.0


def test_sample_ids_is_a_fixed_30_percent_in_dataset_order() -> None:
    ids = [f"t{k:02d}" for k in range(10)]
    a = sample_ids(ids, 0.3, seed=4)
    assert len(a) == 3 and a == sample_ids(ids, 0.3, seed=4)
    assert list(a) == sorted(a) and set(a) <= set(ids)
    assert len(sample_ids(ids[:7], 0.3, seed=0)) == 2  # 7 − ceil(4.9)
    assert sample_ids(ids, 1.0, seed=0) == tuple(ids)


def test_stream_seeds_are_named_not_positional() -> None:
    assert stream_seed("noise", 0, "a", 1, 2) == stream_seed("noise", 0, "a", 1, 2)
    seeds = {stream_seed("noise", 0, "a", 1, 2), stream_seed("noise", 0, "a", 2, 1), stream_seed("noise", 1, "a", 1, 2),
             stream_seed("noise", 0, "b", 1, 2), stream_seed("actions", 0, "a", 1, 2)}
    assert len(seeds) == 5


# ------------------------------------------------------------------------------------------- perturbation
def test_noise_statistics() -> None:
    g = torch.Generator().manual_seed(0)
    xi = perturbation((200_000, 5), g, scale=0.08, shift=0.5, device=torch.device("cpu"))
    assert xi.dtype == torch.float32
    assert float(xi.mean()) == pytest.approx(-0.04, abs=5e-4)
    assert float(xi.std()) == pytest.approx(0.08, abs=5e-4)


def test_noise_is_added_to_raw_observations_before_the_critics_normaliser() -> None:
    ds = _dataset(n=2, length=20)
    agent = _agent(ds)
    mean = np.array([3.0, -1.0, 2.0])
    std = np.array([50.0, 2.0, 4.0])  # a large scale makes "before" and "after" differ by 50x
    agent.normalizer = ObservationNormalizer(mean, std)
    agent.critic = FirstStateEntryCritic()
    obs = torch.from_numpy(np.random.default_rng(0).normal(size=(20_000, 3)).astype(np.float32))
    noise = perturbation(tuple(obs.shape), torch.Generator().manual_seed(1), scale=0.08, shift=0.5,
                         device=torch.device("cpu"))
    values = pairing_values(agent, obs, torch.zeros(obs.shape[0], 2), noise)
    recovered = values * std[0] + mean[0] - obs[:, 0].double().numpy()  # undo the normaliser, drop s
    np.testing.assert_allclose(recovered, noise[:, 0].double().numpy(), atol=2e-4)
    assert recovered.mean() == pytest.approx(-0.04, abs=3e-3)
    assert recovered.std() == pytest.approx(0.08, abs=3e-3)


def test_values_are_the_mean_of_the_two_heads() -> None:
    ds = _dataset(n=1, length=10)
    agent = _agent(ds)
    agent.critic = ConstantCritic(1.0, 4.0)
    obs = torch.zeros(10, 3)
    np.testing.assert_allclose(pairing_values(agent, obs, torch.zeros(10, 2), torch.zeros(10, 3)), 2.5)


# ------------------------------------------------------------------------------------------- pairing
@pytest.fixture(scope="module")
def constant_critic_setup() -> tuple[TrajAuditor, DiffusionQL, DiffusionQL, TrajectoryDataset]:
    ds = _dataset(n=6, length=150)
    split = ds.forget_retain(ids=["toy-0", "toy-1"])
    original = _agent(ds)
    original.critic = ConstantCritic(1.0, 1.0)  # the ORIGINAL critic reads 1
    shadow_cfg = ShadowConfig(count=2, steps=0, seed=5)
    shadows = ShadowSet.train(original, split.retain, shadow_cfg)
    target = clone_agent(original, seed=9)
    target.critic = ConstantCritic(4.0, 6.0)  # the AUDITED model's own critic reads 5
    auditor = TrajAuditor(original, shadows, TrajAuditorConfig(shadows=shadow_cfg, noisy_evals=2))
    return auditor, original, target, ds


def _with_pairing(auditor: TrajAuditor, pairing: str) -> TrajAuditor:
    config = TrajAuditorConfig(shadows=auditor.shadows.config, noisy_evals=2, pairing=pairing)  # type: ignore[arg-type]
    return TrajAuditor(auditor.original, auditor.shadows, config)


# (null critic, D_f critic, D_r critic) of each pairing: "original" or "own" (the listed model's own critic)
PAIRINGS = {
    "original_critic": ("original", "original", "original"),
    "own_critic": ("own", "own", "own"),
    "reference": ("original", "own", "original"),
}


@pytest.mark.parametrize("pairing", sorted(PAIRINGS))
def test_pairings(constant_critic_setup, pairing: str) -> None:
    base, original, target, _ = constant_critic_setup
    auditor = _with_pairing(base, pairing)
    null_critic, forget_critic, retain_critic = PAIRINGS[pairing]
    assert all(p.policy is s and p.critic is (original if null_critic == "original" else s)
               for p, s in zip(auditor.shadow_pairings(), auditor.shadows.agents, strict=True))
    made_pairings = ((auditor.forget_pairing(target), forget_critic), (auditor.retain_pairing(target), retain_critic))
    for made, critic in made_pairings:
        assert made.policy is target and made.critic is (original if critic == "original" else target)
    assert base.config.pairing == "original_critic"  # the default


def test_forget_lists_read_the_audited_critic_and_retain_lists_the_original_in_the_reference(
    constant_critic_setup,
) -> None:
    auditor = _with_pairing(constant_critic_setup[0], "reference")
    target, ds = constant_critic_setup[2], constant_critic_setup[3]
    episode = ds.episode("toy-0")
    gamma, window = 0.99, 128
    np.testing.assert_allclose(auditor.target_list(auditor.forget_pairing(target), episode),
                               _constant_window_sums(5.0, 150, window, gamma), rtol=1e-6)
    np.testing.assert_allclose(auditor.target_list(auditor.retain_pairing(target), episode),
                               _constant_window_sums(1.0, 150, window, gamma), rtol=1e-6)
    null = auditor.null_lists(episode)
    assert null.shape == (4, 150)
    np.testing.assert_allclose(null, np.tile(_constant_window_sums(1.0, 150, window, gamma), (4, 1)), rtol=1e-6)


def test_reference_pairing_flags_the_forget_set_on_a_critic_change_alone(constant_critic_setup) -> None:
    auditor = _with_pairing(constant_critic_setup[0], "reference")
    target, ds = constant_critic_setup[2], constant_critic_setup[3]
    split = ds.forget_retain(ids=["toy-0", "toy-1"])
    report = auditor.audit(target, split.forget, split.retain)
    # null lists are identical (spread 0); forget lists differ (G = inf, negative); retain lists match (G = 0)
    assert [v.trajectory_id for v in report.forget] == ["toy-0", "toy-1"]
    assert all(v.statistic == math.inf and not v.positive for v in report.forget)
    assert len(report.retain) == 1  # 4 − ceil(0.7·4)
    assert all(v.statistic == 0.0 and v.positive for v in report.retain)
    assert report.forget_positive_rate == 0.0 and report.retain_positive_rate == 1.0
    assert report.null_size == 4 and report.critical_value == pytest.approx(grubbs_critical_value(4, 1e-4))
    assert report.pairings["forget"] == "audited policy + audited critic"
    assert report.pairings["retain"] == "audited policy + original critic"
    assert report.target_fingerprint == agent_fingerprint(target) != report.original_fingerprint
    text = json.dumps(report.to_dict(), allow_nan=False)
    decoded = json.loads(text)
    assert decoded["forget"][0]["statistic"] is None  # +inf is written as null
    assert decoded["config"]["noisy_evals"] == 2 and decoded["config"]["shadows"]["count"] == 2
    assert decoded["config"]["pairing"] == "reference" and decoded["decision_rule"]["pairing"] == "reference"
    assert set(decoded["timings_s"]) >= {"total_s", "null_lists_s", "target_lists_s", "shadow_training_s"}
    with pytest.raises(ShadowMismatchError):
        auditor.audit(target, split.forget, ds)  # not the D_r the shadows were made on
    with pytest.raises(ValueError, match="share"):
        overlap = ds.subset(["toy-1", "toy-2"])
        auditor.audit(target, overlap, split.retain)


def test_default_pairing_is_not_fooled_by_a_critic_change_alone(constant_critic_setup) -> None:
    auditor, _, target, ds = constant_critic_setup
    split = ds.forget_retain(ids=["toy-0", "toy-1"])
    report = auditor.audit(target, split.forget, split.retain)  # same policy, critic reads 5 instead of 1
    assert all(v.statistic == 0.0 and v.positive for v in report.forget + report.retain)
    assert report.forget_positive_rate == 1.0 and report.retain_positive_rate == 1.0
    assert report.pairings == {"null": "shadow policy + original critic", "forget": "audited policy + original critic",
                               "retain": "audited policy + original critic"}
    rule = json.loads(json.dumps(report.to_dict(), allow_nan=False))["decision_rule"]
    assert rule["null_size"] == 4 and rule["alpha"] == 1e-4 and rule["tail"] == "two-sided"
    assert rule["critical_value"] == pytest.approx(grubbs_critical_value(4, 1e-4)) == report.critical_value
    assert rule["paper_rule"] is False and rule["paper_critical_value"] == pytest.approx(1.471, abs=5e-4)
    assert rule["null_lists"] == "2 shadows × 2 noisy evaluations" and rule["pairing"] == "original_critic"


def test_own_critic_pairing_reads_every_models_own_critic(constant_critic_setup) -> None:
    auditor = _with_pairing(constant_critic_setup[0], "own_critic")
    target, ds = constant_critic_setup[2], constant_critic_setup[3]
    episode = ds.episode("toy-0")
    null = auditor.null_lists(episode)  # the shadows' own critics: clones of the original's (reads 1)
    np.testing.assert_allclose(null, np.tile(_constant_window_sums(1.0, 150, 128, 0.99), (4, 1)), rtol=1e-6)
    split = ds.forget_retain(ids=["toy-0", "toy-1"])
    report = auditor.audit(target, split.forget, split.retain)
    # one pairing for every group: the critic change shows on D_f and D_r alike
    assert report.forget_positive_rate == 0.0 and report.retain_positive_rate == 0.0
    assert report.pairings == {"null": "shadow policy + shadow critic", "forget": "audited policy + audited critic",
                               "retain": "audited policy + audited critic"}


def test_draws_are_fixed_per_trajectory_and_sampling_reads_no_target_critic(constant_critic_setup) -> None:
    auditor, _, target, ds = constant_critic_setup
    episode = ds.episode("toy-3")
    pairing = ValuePairing(policy=target, critic=target, label="x")
    target.critic = FirstStateEntryCritic()  # values now depend on the perturbation draw
    saved_target_critic = target.critic_target
    target.critic_target = Trap()  # action_mode "sample" never picks candidates by Q
    try:
        a = auditor.target_list(pairing, episode)
        b = auditor.target_list(pairing, episode)
        np.testing.assert_array_equal(a, b)
        other = auditor.target_list(pairing, ds.episode("toy-4"))
        assert not np.allclose(a, other)
    finally:
        target.critic = ConstantCritic(4.0, 6.0)
        target.critic_target = saved_target_critic


@pytest.mark.parametrize("mode", ["sample", "act"])
def test_actions_come_from_the_policy_on_clean_states(constant_critic_setup, mode: str) -> None:
    auditor, original, target, ds = constant_critic_setup
    config = TrajAuditorConfig(shadows=auditor.shadows.config, noisy_evals=2, action_mode=mode, seed=3)
    probe = TrajAuditor(original, auditor.shadows, config)
    episode = ds.episode("toy-2")
    obs = torch.from_numpy(np.array(episode.observations))
    generator = stream_generator("actions", 3, "toy-2")
    sampled = mode == "sample"
    actions = target.sample_actions(obs, generator).numpy() if sampled else target.act(obs.numpy(), generator)
    target.critic = FirstActionEntryCritic()
    try:
        got = probe.target_list(ValuePairing(policy=target, critic=target, label="x"), episode)
    finally:
        target.critic = ConstantCritic(4.0, 6.0)
    # the critic sees perturbed states, yet the values (= a₀) are those of actions drawn on the clean states
    np.testing.assert_allclose(got, windowed_discounted_sums(actions[:, 0], 128, 0.99), rtol=1e-6, atol=1e-7)


# ------------------------------------------------------------------------------------------- shadow sets
@pytest.fixture(scope="module")
def trained_shadows() -> tuple[DiffusionQL, TrajectoryDataset, ShadowSet]:
    ds = _dataset(n=4, length=30, seed=3)
    retain = ds.forget_retain(ids=["toy-0"]).retain
    original = _agent(ds, seed=1)
    sampler = TransitionSampler(ds, 16, torch.Generator().manual_seed(0))
    for _ in range(3):
        original.update(sampler.sample())
    before = agent_fingerprint(original)
    shadows = ShadowSet.train(original, retain, ShadowConfig(count=2, steps=4, seed=7))
    assert agent_fingerprint(original) == before  # the original is untouched
    return original, retain, shadows


def test_shadows_are_distinct_fine_tuned_copies(trained_shadows) -> None:
    original, retain, shadows = trained_shadows
    fps = {agent_fingerprint(a) for a in shadows.agents}
    assert len(fps) == 2 and agent_fingerprint(original) not in fps
    assert shadows.source_fingerprint == agent_fingerprint(original)
    assert shadows.dataset_fingerprint == retain.fingerprint()
    assert all(a.step == original.step + 4 for a in shadows.agents)


def test_shadow_set_save_load_round_trip(trained_shadows, tmp_path: Path) -> None:
    original, retain, shadows = trained_shadows
    path = shadows.save(tmp_path / "shadows")
    suffixes = {p.suffix for p in path.rglob("*") if p.is_file()}
    assert suffixes <= {".json", ".safetensors"}  # no pickle anywhere
    loaded = ShadowSet.load(path, device="cpu")
    assert loaded.fingerprint == shadows.fingerprint
    assert loaded.config == shadows.config and loaded.train_seconds == shadows.train_seconds
    obs = torch.from_numpy(np.array(retain.episode(retain.ids[0]).observations))
    for a, b in zip(shadows.agents, loaded.agents, strict=True):
        for name, module in a.modules().items():
            for key, value in module.state_dict().items():
                assert torch.equal(value, b.modules()[name].state_dict()[key]), f"{name}.{key}"
        x = a.sample_actions(obs, torch.Generator().manual_seed(3))
        y = b.sample_actions(obs, torch.Generator().manual_seed(3))
        assert torch.equal(x, y)
    loaded.verify(original, retain, shadows.config)
    again = ShadowSet.load_or_train(path, original, retain, shadows.config, device="cpu")
    assert again.fingerprint == shadows.fingerprint
    with pytest.raises(FileExistsError):
        shadows.save(path)


def test_shadow_set_refuses_another_model_dataset_or_config(trained_shadows, tmp_path: Path) -> None:
    original, retain, shadows = trained_shadows
    changed = clone_agent(original, seed=0)
    changed.update(TransitionSampler(retain, 16, torch.Generator().manual_seed(1)).sample())
    with pytest.raises(ShadowMismatchError, match="model fingerprint"):
        shadows.verify(original=changed)
    with pytest.raises(ShadowMismatchError, match="retain dataset"):
        shadows.verify(retain=_dataset(n=3, length=30, seed=4, name="other"))
    with pytest.raises(ShadowMismatchError, match="shadow config"):
        shadows.verify(config=ShadowConfig(count=2, steps=5, seed=7))
    with pytest.raises(ShadowMismatchError):
        TrajAuditor(changed, shadows)
    with pytest.raises(ShadowMismatchError):
        TrajAuditor(original, shadows, TrajAuditorConfig())  # default config: 5 shadows × 5000 steps
    path = shadows.save(tmp_path / "s")
    with pytest.raises(ShadowMismatchError):
        ShadowSet.load_or_train(path, changed, retain, shadows.config, device="cpu")
    # a tampered manifest is caught by the per-shadow fingerprints
    manifest = json.loads((path / "shadowset.json").read_text())
    manifest["shadow_fingerprints"][0] = "0" * 64
    (path / "shadowset.json").write_text(json.dumps(manifest))
    with pytest.raises(ShadowMismatchError):
        ShadowSet.load(path, device="cpu")


def test_to_jsonable_handles_numpy_and_non_finite() -> None:
    out = to_jsonable({"a": np.float32(1.5), "b": (np.int64(2), math.inf), "c": np.array([1.0, math.nan])})
    assert out == {"a": 1.5, "b": [2, None], "c": [1.0, None]}
    json.dumps(out, allow_nan=False)
