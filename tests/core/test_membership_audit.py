"""The calibrated membership audit on data built to be separable per trajectory, with its controls and the verdict.

Every trajectory has its own region of a 16-d state space (a random code plus a small drift), its own constant
action and its own constant reward, so a model that trained on a trajectory fits it and one that did not can
only interpolate. D_f, the held-out set H and D_r are 30 trajectories each, drawn at random (exchangeable).
"with" and "with2" train on D_r ∪ D_f (seeds 1, 2); "without" on D_r only (exact unlearning, Retrain). The
K = 8 references are trained from scratch on random halves of D_r ∪ D_f ∪ H at about half the budget.
Tiny agents (hidden 64, 150 steps; references 80 steps). The equivalence margin is 0.25: with 30 vs 30
trajectories the rule's documented power at exchangeability is then ≈ 0.9 (``equivalence_power``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.agents.training import build_agent
from rff_core.audit.membership import (
    MembershipAuditConfig,
    MembershipAuditor,
    ReferenceConfig,
    ReferenceMismatchError,
    ReferenceSet,
    ScoreConfig,
    raw_scores,
)
from rff_core.audit.policy_membership import PolicyAuditConfig, PolicyMembershipAuditor
from rff_core.audit.verdict import (
    VerdictConfig,
    equivalence_power,
    negative_control,
    positive_control,
    verdict_from_reports,
)
from rff_core.data import Episode, TrajectoryDataset
from rff_core.data.sampler import TransitionSampler
from rff_core.jobs import TrainJobSpec, UnlearnJobSpec, train_job, unlearn_job

torch.set_num_threads(1)

N, LENGTH, DIM = 30, 8, 16
AGENT = {"hidden_dim": 64, "batch_size": 64, "actor_lr": 5e-3, "critic_lr": 5e-3}
STEPS, REFERENCE_STEPS = 150, 80
VERDICT = VerdictConfig(margin=0.25, alpha=0.05)


def _episode(rng: np.random.Generator, k: int) -> Episode:
    states = rng.normal(size=DIM) + np.cumsum(rng.normal(size=(LENGTH + 1, DIM)) * 0.05, axis=0)
    actions = np.clip(rng.uniform(-0.8, 0.8, 2) + rng.normal(size=(LENGTH, 2)) * 0.01, -1, 1)
    rewards = np.full(LENGTH, rng.uniform(-1, 1))
    timeouts = np.zeros(LENGTH, dtype=bool)
    timeouts[-1] = True
    return Episode(states[:-1].astype(np.float32), actions.astype(np.float32), rewards.astype(np.float32),
                   states[1:].astype(np.float32), np.zeros(LENGTH, dtype=bool), timeouts, id=f"traj-{k:03d}")


def _train(data: TrajectoryDataset, seed: int) -> DiffusionQL:
    agent = build_agent(data, seed=seed, device="cpu", **AGENT)
    sampler = TransitionSampler(data, AGENT["batch_size"], torch.Generator().manual_seed(seed))
    for _ in range(STEPS):
        agent.update(sampler.sample())
    return agent


@pytest.fixture(scope="module")
def case() -> dict:
    rng = np.random.default_rng(0)
    population = TrajectoryDataset.from_episodes("separable", "Toy-v0", [_episode(rng, k) for k in range(3 * N)])
    order = np.random.default_rng(1).permutation(3 * N)
    ids = [population.ids[i] for i in order]
    forget, holdout, retain = (population.subset(ids[a:a + N]) for a in (0, N, 2 * N))
    trained_on = population.subset(forget.ids + retain.ids)
    with_df = _train(trained_on, seed=1)
    references = ReferenceSet.build(with_df, population, ReferenceConfig(count=8, steps=REFERENCE_STEPS, seed=3))
    auditor = MembershipAuditor(references, MembershipAuditConfig(member_sample_fraction=1.0, n_boot=500))
    sets = {"forget": forget, "members": retain}
    models = {"with": with_df, "with2": _train(trained_on, seed=2), "without": _train(retain, seed=5)}
    reports = {name: auditor.audit(agent, sets, holdout) for name, agent in models.items()}
    return {"population": population, "forget": forget, "holdout": holdout, "retain": retain, "models": models,
            "references": references, "auditor": auditor, "reports": reports}


def _auc(case: dict, model: str, group: str, kind: str = "lira") -> float:
    return case["reports"][model].metrics(group, kind).auc


def test_a_second_model_trained_with_df_is_judged_to_hold_it(case) -> None:
    control = positive_control(case["reports"]["with2"], VERDICT)
    assert control.passed and control.observed == "not_forgotten", control.to_dict()
    assert control.test.low > 0.5 and _auc(case, "with2", "forget") > 0.75
    assert positive_control(case["reports"]["with"], VERDICT).passed


def test_retrain_without_df_is_judged_never_seen(case) -> None:
    control = negative_control(case["reports"]["without"], VERDICT)
    assert control.passed and control.observed == "forgotten", control.to_dict()
    assert control.test.low > 0.25 and control.test.high < 0.75
    assert control.test.expected_power == pytest.approx(equivalence_power(N, N, 0.25, 0.05))
    # the same data is still recognised as members of the models that did train on it
    assert _auc(case, "without", "members") > 0.65  # 0.68 standardised (0.74 raw); its 30 trajectories are all it saw


def test_the_original_has_power_and_the_calibration_beats_the_population_baseline(case) -> None:
    members = case["reports"]["with"].metrics("members")
    assert members.auc_ci[0] > 0.5 and members.n == N and members.n_holdout == N
    for group in ("forget", "members"):
        assert _auc(case, "with", group) > _auc(case, "with", group, "population_actor") + 0.1


def test_verdicts_from_before_and_after_reports(case) -> None:
    reports = case["reports"]
    exact = verdict_from_reports(reports["with"], reports["without"], VERDICT)
    assert exact.verdict == "forgotten" and exact.power.passed and "never seen" in exact.label
    nothing_done = verdict_from_reports(reports["with"], reports["with2"], VERDICT)
    assert nothing_done.verdict == "not_forgotten"
    # a model that learnt nothing has no audit power: the verdict cannot say forgotten
    untrained = build_agent(case["population"].subset(case["retain"].ids), seed=9, device="cpu", **AGENT)
    blind = case["auditor"].audit(untrained, {"members": case["retain"]}, case["holdout"])
    assert blind.metrics("members").auc_ci[0] <= 0.5
    no_power = verdict_from_reports(blind, reports["without"], VERDICT)
    assert no_power.verdict == "inconclusive" and no_power.label == "inconclusive (no audit power)"
    assert no_power.test.decision == "forgotten"  # what the rule alone would have said
    json.dumps(no_power.to_dict(), allow_nan=False)


def test_report_numbers_and_json(case) -> None:
    report = case["reports"]["with"]
    decoded = json.loads(json.dumps(report.to_dict(), allow_nan=False))
    assert set(decoded["sets"]) == {"forget", "members"}
    assert set(decoded["sets"]["forget"]) == {"lira", "lira_actor", "lira_critic", "population_actor"}
    metrics = report.metrics("forget")
    assert metrics.auc_ci[0] <= metrics.auc <= metrics.auc_ci[1]
    assert set(metrics.tpr) == {"0.01", "0.05"} and all(0.0 <= v <= 1.0 for v in metrics.tpr.values())
    assert metrics.min_resolvable_fpr == pytest.approx(1 / N)
    assert len(report.rows) == 3 * N
    for row in report.rows:
        assert row.lira == pytest.approx(row.lira_actor + row.lira_critic)


def test_reference_design_is_balanced_and_each_reference_trained_on_its_half(case) -> None:
    references = case["references"]
    population = case["population"]
    assert set(references.population_ids) == set(population.ids)
    assert all(sum(flags) == 4 for flags in references.membership.values())
    per_reference = np.array(list(references.membership.values())).sum(axis=0)
    assert per_reference.min() > 0.3 * population.num_trajectories
    for k, agent in enumerate(references.agents):  # each normaliser was fitted on its IN half only
        ids = [i for i, flags in references.membership.items() if flags[k]]
        obs = population.subset(ids).transitions().observations
        assert np.allclose(agent.normalizer.mean, obs.mean(axis=0), atol=1e-4)
    # the design depends on the trajectory ID only (not on order or on the rest of the population)
    small = ReferenceSet.build(case["models"]["with"].config, population.subset(population.ids[:12]),
                               ReferenceConfig(count=8, steps=1, seed=3), device="cpu")
    assert all(small.membership[i] == references.membership[i] for i in small.population_ids)


def test_raw_scores_are_the_low_noise_denoising_error_and_fixed_per_trajectory(case) -> None:
    agent, forget = case["models"]["with"], case["forget"]
    config = ScoreConfig()
    scores = raw_scores(agent, forget, config)
    policy = PolicyMembershipAuditor(PolicyAuditConfig(noise_draws=config.noise_draws, diffusion_steps=(0, 1)))
    first = forget.ids[0]
    assert scores[first][0] == pytest.approx(-policy.trajectory_loss(agent, forget.episode(first)))
    reordered = TrajectoryDataset.from_episodes("rev", "Toy-v0", list(reversed(list(forget.episodes()))))
    assert raw_scores(agent, reordered, config) == scores


def test_likelihood_ratio_matches_the_gaussian_fits(case) -> None:
    references = case["references"]
    report = case["reports"]["with"]
    row = report.rows[0]
    # the fits are made on every model's scores standardised over the held-out set
    scored = [r.trajectory_id for r in report.rows if r.group == "holdout"]
    transform = references.standardizers(scored)
    raw = np.array([r.actor for r in report.rows if r.group == "holdout"])
    assert row.actor_std == pytest.approx((row.actor - raw.mean()) / raw.std())
    sd_act, sd_val = references.global_sd(transform)
    fit_act, fit_val = references.gaussians(row.trajectory_id, transform=transform)
    assert (fit_act.sd_in, fit_act.sd_out, fit_val.sd_in) == (sd_act, sd_act, sd_val)  # 4 per side < 8: global
    flags = np.array(references.membership[row.trajectory_id])
    table = np.array([references.scores[i][0] for i in scored])
    actor = (np.array(references.scores[row.trajectory_id][0]) - table.mean(axis=0)) / table.std(axis=0)
    assert fit_act.mu_in == pytest.approx(actor[flags].mean()) and fit_act.mu_out == pytest.approx(actor[~flags].mean())
    expected = ((row.actor_std - fit_act.mu_out) ** 2 - (row.actor_std - fit_act.mu_in) ** 2) / (2 * sd_act**2)
    assert row.lira_actor == pytest.approx(expected)
    # with enough references per side each trajectory gets its own SDs
    per_trajectory = ReferenceSet(**{**references.__dict__, "config": ReferenceConfig(count=8, variance_min_count=4)})
    fit = per_trajectory.gaussians(row.trajectory_id, transform=transform)[0]
    assert fit.sd_in == pytest.approx(actor[flags].std(ddof=1))
    assert fit.sd_out == pytest.approx(actor[~flags].std(ddof=1))
    assert not math.isclose(fit.sd_in, sd_act)


def test_a_model_wide_shift_of_the_scores_does_not_move_the_standardised_audit(case, monkeypatch) -> None:
    """A model trained longer than the references scores every trajectory better by about the same amount: the
    standardised Λ must not change, where the unstandardised Λ is dominated by the references' constants."""
    import rff_core.audit.membership as membership

    references, agent = case["references"], case["models"]["with"]
    sets = {"forget": case["forget"]}
    plain = MembershipAuditor(references, case["auditor"].config).audit(agent, sets, case["holdout"])
    original = membership.raw_scores

    def shifted(*args, **kwargs):  # type: ignore[no-untyped-def]
        return {i: (3.0 * a + 5.0, 2.0 * c - 7.0) for i, (a, c) in original(*args, **kwargs).items()}

    monkeypatch.setattr(membership, "raw_scores", shifted)
    moved = MembershipAuditor(references, case["auditor"].config).audit(agent, sets, case["holdout"])
    assert moved.scores("forget").tolist() == pytest.approx(plain.scores("forget").tolist())
    assert moved.scores("holdout").tolist() == pytest.approx(plain.scores("holdout").tolist())
    raw = MembershipAuditConfig(**{**case["auditor"].config.to_dict(), "fprs": tuple(case["auditor"].config.fprs),
                                   "standardize": False})
    unstandardised = MembershipAuditor(references, raw).audit(agent, sets, case["holdout"])
    assert unstandardised.scores("forget").tolist() != pytest.approx(moved.scores("forget").tolist())


def test_reference_set_round_trip_and_refusals(case, tmp_path: Path) -> None:
    references, agent = case["references"], case["models"]["with"]
    path = references.save(tmp_path / "refs")
    light = ReferenceSet.load(path, agents=False)
    assert light.fingerprint == references.fingerprint and light.agents == ()
    again = MembershipAuditor(light, case["auditor"].config).audit(agent, {"forget": case["forget"]}, case["holdout"])
    assert again.scores("forget").tolist() == case["reports"]["with"].scores("forget").tolist()
    full = ReferenceSet.load(path, device="cpu")
    assert len(full.agents) == 8
    config = references.config
    assert ReferenceSet.load_or_build(path, agent, case["population"], config).fingerprint == references.fingerprint
    with pytest.raises(ReferenceMismatchError, match="reference config"):
        ReferenceSet.load_or_build(path, agent, case["population"], ReferenceConfig(count=8, steps=3))
    stranger = TrajectoryDataset.from_episodes("other", "Toy-v0", [_episode(np.random.default_rng(5), 999)])
    with pytest.raises(ReferenceMismatchError, match="not in its population"):
        references.require(stranger)
    with pytest.raises(FileExistsError):
        references.save(path)


def _job_dataset() -> TrajectoryDataset:
    """HalfCheetah-shaped (17-d states, 6-d actions), as the service's train jobs need a known suite."""
    rng = np.random.default_rng(4)
    episodes = []
    for k in range(12):
        obs = rng.normal(size=(LENGTH + 1, 17)).astype(np.float32)
        timeouts = np.zeros(LENGTH, dtype=bool)
        timeouts[-1] = True
        episodes.append(Episode(obs[:-1], np.tanh(obs[:-1, :6]), obs[:-1, 0].copy(), obs[1:],
                                np.zeros(LENGTH, dtype=bool), timeouts, id=f"traj-{k:03d}"))
    return TrajectoryDataset.from_episodes("jobs", "HalfCheetah-v5", episodes)


def test_unlearn_job_reports_membership_audits_and_a_verdict(tmp_path: Path) -> None:
    data_dir = _job_dataset().save(tmp_path / "data")
    trained = train_job(TrainJobSpec(dataset_dir=data_dir, out_dir=tmp_path / "run", steps=4, device="cpu",
                                     holdout=0.25, agent_overrides={"hidden_dim": 16, "batch_size": 16},
                                     references={"count": 4, "steps": 3}))
    assert trained.reference_dir is not None and trained.reference_seconds > 0
    assert set(ReferenceSet.load(trained.reference_dir, agents=False).population_ids) == set(
        TrajectoryDataset.load(data_dir).ids)  # training and held-out trajectories
    forget = tuple(i for i in TrajectoryDataset.load(data_dir).ids if i not in trained.holdout_ids)[:2]
    outputs = []
    for attempt, reference_dir in enumerate((trained.reference_dir, tmp_path / "refs")):
        options = {"policy_audit": False, "trajauditor": False, "membership": True, "reference_count": 4,
                   "reference_steps": 3, "reference_dir": str(reference_dir)}
        spec = UnlearnJobSpec(checkpoint_dir=trained.checkpoint_dir, dataset_dir=data_dir, forget_ids=forget,
                              holdout_ids=trained.holdout_ids, method="finetune", method_config={"steps": 2},
                              out_dir=tmp_path / f"u{attempt}", device="cpu", audit_overrides=options,
                              redact=lambda i: "h:" + i)
        outputs.append(unlearn_job(spec))
    out = outputs[0]
    assert {(a["auditor"], a["subject"]) for a in out.audits} == {("membership", "before"), ("membership", "after")}
    verdict = out.result["verdict"]
    assert verdict["membership"]["verdict"] == "inconclusive"  # 3 held-out trajectories: no audit power
    assert verdict["membership"]["label"] == "inconclusive (no audit power)"
    assert verdict["membership"]["power"]["passed"] is False
    assert verdict["reference_set"]["built_in_this_job"] is False and verdict["reference_set"]["count"] == 4
    built = outputs[1].result["verdict"]["reference_set"]
    assert built["built_in_this_job"] is True and (tmp_path / "refs").is_dir()
    assert built["fingerprint"] == verdict["reference_set"]["fingerprint"]  # the same set, made at training time
    blob = json.dumps({"r": out.result, "a": out.audits}, allow_nan=False)
    assert forget[0] not in blob.replace("h:" + forget[0], "")
    with pytest.raises(ValueError, match="margin"):
        unlearn_job(UnlearnJobSpec(checkpoint_dir=trained.checkpoint_dir, dataset_dir=data_dir, forget_ids=forget,
                                   holdout_ids=trained.holdout_ids, method="finetune", method_config={"steps": 2},
                                   out_dir=tmp_path / "bad", device="cpu",
                                   audit_overrides={"membership": True, "verdict_margin": 0.7}))
    assert not (tmp_path / "bad").exists()
