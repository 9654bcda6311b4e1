"""rff_core.jobs: the worker's entry points, on a tiny HalfCheetah-shaped dataset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rff_core.agents.checkpoint import load_agent, weights_sha256
from rff_core.data import Episode, TrajectoryDataset
from rff_core.jobs import (
    JobProgress,
    ReferenceJobSpec,
    TrainJobSpec,
    UnlearnJobSpec,
    _reusable,
    reference_set_job,
    train_job,
    unlearn_job,
)

TINY_AGENT = {"hidden_dim": 16, "batch_size": 16, "ema_start_step": 0, "ema_every": 1}
TINY_RFF = {"steps": 4, "fisher_batches": 1, "fisher_batch_size": 16, "tau_batches": 1, "td_warmup_steps": 2}
TINY_AUDIT = {"shadow_count": 1, "shadow_steps": 2}


def _dataset(n: int = 10) -> TrajectoryDataset:
    rng = np.random.default_rng(3)
    episodes = []
    for k in range(n):
        length = 20 + k
        obs = rng.normal(size=(length + 1, 17)).astype(np.float32)
        act = np.tanh(obs[:-1, :6] + 0.3 * (k % 2)).astype(np.float32)
        timeouts = np.zeros(length, dtype=bool)
        timeouts[-1] = True
        episodes.append(Episode(observations=obs[:-1], actions=act, rewards=obs[:-1, 0].astype(np.float32),
                                next_observations=obs[1:], terminals=np.zeros(length, dtype=bool), timeouts=timeouts,
                                id=f"driver-{k}"))
    return TrajectoryDataset.from_episodes("jobs", "HalfCheetah-v5", episodes)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, tuple[str, ...]]:
    root = tmp_path_factory.mktemp("jobs")
    data_dir = _dataset().save(root / "data")
    events: list[JobProgress] = []
    out = train_job(TrainJobSpec(dataset_dir=data_dir, out_dir=root / "run", steps=6, seed=0, device="cpu",
                                 holdout=0.2, holdout_strategy="tail",  # known non-members for the tests below
                                 agent_overrides=TINY_AGENT), events.append)
    assert out.gradient_steps == 6 and out.holdout_ids == ("driver-8", "driver-9")
    assert out.config["hidden_dim"] == 16
    fractions = [e.fraction for e in events]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0 and {"loading", "training"} <= {e.phase for e in
                                                                                                   events}
    return data_dir, out.checkpoint_dir, out.holdout_ids


def test_unlearn_job_writes_new_weights_retained_data_and_redacted_evidence(trained, tmp_path: Path) -> None:
    data_dir, checkpoint, holdout = trained
    events: list[JobProgress] = []
    spec = UnlearnJobSpec(checkpoint_dir=checkpoint, dataset_dir=data_dir, forget_ids=("driver-2", "driver-9"),
                          holdout_ids=holdout, method="rff", method_config=TINY_RFF, out_dir=tmp_path / "u",
                          device="cpu", audit_overrides=TINY_AUDIT, redact=lambda i: "h:" + i[::-1])
    out = unlearn_job(spec, events.append)
    retained = TrajectoryDataset.load(out.retained_dataset_dir)
    assert "driver-2" not in retained and "driver-9" not in retained and retained.num_trajectories == 8
    assert out.weights_sha256_before == weights_sha256(checkpoint)
    assert out.weights_sha256_after == weights_sha256(out.checkpoint_dir) != out.weights_sha256_before
    load_agent(out.checkpoint_dir, device="cpu")  # the new checkpoint verifies
    assert out.result["gradient_steps"] == 4
    assert out.result["forget_trained_count"] == 1 and out.result["forget_holdout_count"] == 1
    assert out.fisher_layers and all("forget" in row["stats"] for row in out.fisher_layers)
    overall = {row["layer"]: row["stats"] for row in out.fisher_layers}["all"]  # every parameter, with reliability
    assert overall["retain_samples"] == 16 and overall["retain_draws"] == 16
    assert {"spearman_retain", "spearman_weights", "min_spearman", "forget_samples"} <= set(overall)
    assert {(a["auditor"], a["subject"]) for a in out.audits} == {
        ("policy_membership", "before"), ("policy_membership", "after"), ("trajauditor", "before"),
        ("trajauditor", "after")}
    for audit in (a for a in out.audits if a["auditor"] == "trajauditor"):
        rule = audit["report"]["decision_rule"]  # 1 shadow × ⌈20/1⌉ noisy evaluations: the paper's rule
        assert rule["null_size"] == 20 and rule["paper_rule"] is True and rule["pairing"] == "original_critic"
        assert rule["critical_value"] == pytest.approx(1.471, abs=5e-4)
    blob = json.dumps({"r": out.result, "a": out.audits})
    assert "driver-2" not in blob and "h:2-revird" in blob  # every trajectory ID went through redact
    assert [e.fraction for e in events] == sorted(e.fraction for e in events) and events[-1].fraction == 1.0


def test_forgetting_only_held_out_trajectories_keeps_the_weights(trained, tmp_path: Path) -> None:
    data_dir, checkpoint, holdout = trained
    out = unlearn_job(UnlearnJobSpec(checkpoint_dir=checkpoint, dataset_dir=data_dir, forget_ids=("driver-9",),
                                     holdout_ids=holdout, method="rff", method_config=TINY_RFF,
                                     out_dir=tmp_path / "u", device="cpu"))
    assert out.result["unlearning_skipped"] is True and out.audits == []
    assert out.weights_sha256_after == out.weights_sha256_before
    assert "driver-9" not in TrajectoryDataset.load(out.retained_dataset_dir)


def test_bad_inputs_fail_before_any_work(trained, tmp_path: Path) -> None:
    data_dir, checkpoint, holdout = trained
    base = {"checkpoint_dir": checkpoint, "dataset_dir": data_dir, "holdout_ids": holdout, "method": "rff",
            "out_dir": tmp_path / "u", "device": "cpu"}
    with pytest.raises(ValueError, match="unknown rff config field"):
        unlearn_job(UnlearnJobSpec(forget_ids=("driver-1",), method_config={"nope": 1}, **base))
    assert not (tmp_path / "u").exists()
    with pytest.raises(KeyError, match="nobody"):
        unlearn_job(UnlearnJobSpec(forget_ids=("nobody",), method_config=TINY_RFF, **base))
    with pytest.raises(ValueError, match="unknown audit option"):
        unlearn_job(UnlearnJobSpec(forget_ids=("driver-1",), method_config=TINY_RFF, audit_overrides={"x": 1},
                                   **base))
    with pytest.raises(ValueError, match="pairing must be"):
        unlearn_job(UnlearnJobSpec(forget_ids=("driver-1",), method_config=TINY_RFF,
                                   audit_overrides={"trajauditor_pairing": "mine"},
                                   **{**base, "out_dir": tmp_path / "p"}))
    assert not (tmp_path / "p").exists()


def test_reference_set_job_builds_the_set_a_later_unlearn_job_only_loads(trained, tmp_path: Path) -> None:
    data_dir, checkpoint, holdout = trained
    events: list[JobProgress] = []
    built = reference_set_job(ReferenceJobSpec(checkpoint_dir=checkpoint, dataset_dir=data_dir, out_dir=tmp_path / "r",
                                               references={"count": 4, "steps": 2}, device="cpu"), events.append)
    assert built.count == 4 and built.steps == 2 and built.population_size == 10  # the whole dataset version
    assert (built.reference_dir / "referenceset.json").is_file()
    assert [e.fraction for e in events] == sorted(e.fraction for e in events) and events[-1].fraction == 1.0
    assert {"loading", "references"} == {e.phase for e in events}
    out = unlearn_job(UnlearnJobSpec(
        checkpoint_dir=checkpoint, dataset_dir=data_dir, forget_ids=("driver-2",), holdout_ids=holdout, method="rff",
        method_config=TINY_RFF, out_dir=tmp_path / "u", device="cpu",
        audit_overrides={**TINY_AUDIT, "membership": True, "reference_count": 4, "reference_steps": 2,
                         "reference_dir": str(built.reference_dir)}))
    reference_set = out.result["verdict"]["reference_set"]
    assert reference_set["built_in_this_job"] is False and reference_set["fingerprint"] == built.fingerprint
    with pytest.raises(ValueError, match="reference count must be >= 4"):
        reference_set_job(ReferenceJobSpec(checkpoint_dir=checkpoint, dataset_dir=data_dir, out_dir=tmp_path / "x",
                                           references={"count": 2, "steps": 2}, device="cpu"))


def _trajauditor_shadows(out) -> list[dict]:
    return [a["report"]["shadows"] for a in out.audits if a["auditor"] == "trajauditor"]


def test_version_shadows_are_built_with_the_reference_set_and_a_request_only_loads_them(trained,
                                                                                       tmp_path: Path) -> None:
    from rff_core.audit import ShadowSet

    data_dir, checkpoint, holdout = trained
    train_data = TrajectoryDataset.load(data_dir).without(holdout)
    built = reference_set_job(ReferenceJobSpec(
        checkpoint_dir=checkpoint, dataset_dir=data_dir, out_dir=tmp_path / "r", references={"count": 4, "steps": 2},
        device="cpu", shadows={"count": 1, "steps": 2}, holdout_ids=holdout))
    stored = ShadowSet.load(built.reference_dir, device="cpu")
    # fine-tuned on the version's training data (never on held-out trajectories), from the version's own agent
    stored.verify(load_agent(checkpoint, device="cpu")[0], train_data)
    assert (built.reference_dir / "referenceset.json").is_file() and len(stored.agents) == 1

    def request(out: str, **audit: object):
        return unlearn_job(UnlearnJobSpec(
            checkpoint_dir=checkpoint, dataset_dir=data_dir, forget_ids=("driver-2",), holdout_ids=holdout,
            method="rff", method_config=TINY_RFF, out_dir=tmp_path / out, device="cpu",
            audit_overrides={**TINY_AUDIT, "reference_dir": str(built.reference_dir), **audit}))

    loaded = _trajauditor_shadows(request("u1", trajauditor_shadow_data="version"))
    assert [s["data"] for s in loaded] == ["version", "version"] and not any(s["built_in_this_job"] for s in loaded)
    # a stored set made for another budget is not used: this job fine-tunes its own, and says why
    refused = _trajauditor_shadows(request("u2", trajauditor_shadow_data="version", shadow_steps=3))[0]
    assert refused["built_in_this_job"] is True and "shadow config" in refused["stored_set_refused"]
    # the reference protocol: shadows on this request's D_r, whatever is stored
    retain = _trajauditor_shadows(request("u3", trajauditor_shadow_data="retain"))[0]
    assert retain["data"] == "retain" and retain["built_in_this_job"] is True
    with pytest.raises(ValueError, match="trajauditor_shadow_data must be one of"):
        request("u4", trajauditor_shadow_data="everything")
    assert not (tmp_path / "u4").exists()


def test_a_train_job_adds_version_shadows_to_the_set_it_builds(tmp_path: Path) -> None:
    from rff_core.audit import ShadowSet

    data_dir = _dataset().save(tmp_path / "data")
    out = train_job(TrainJobSpec(dataset_dir=data_dir, out_dir=tmp_path / "run", steps=2, seed=0, device="cpu",
                                 holdout=0.2, holdout_strategy="tail", agent_overrides=TINY_AGENT,
                                 references={"count": 4, "steps": 1}, shadows={"count": 2, "steps": 1}))
    assert out.reference_dir is not None
    shadows = ShadowSet.load(out.reference_dir, device="cpu")
    shadows.verify(load_agent(out.checkpoint_dir, device="cpu")[0],
                   TrajectoryDataset.load(data_dir).without(out.holdout_ids))
    assert len(shadows.agents) == 2
    with pytest.raises(ValueError, match="bad shadow config"):
        train_job(TrainJobSpec(dataset_dir=data_dir, out_dir=tmp_path / "bad", steps=2, device="cpu",
                               agent_overrides=TINY_AGENT, references={"count": 4, "steps": 1},
                               shadows={"count": 2, "epochs": 1}))


def test_the_before_evaluation_reuses_an_earlier_one_of_the_same_weights_only_when_it_is_the_same(
        trained, tmp_path: Path) -> None:
    data_dir, checkpoint, holdout = trained
    common = {"dataset_dir": data_dir, "holdout_ids": holdout, "method": "rff", "method_config": TINY_RFF,
              "device": "cpu", "audit": False, "eval_episodes": 2}
    first = unlearn_job(UnlearnJobSpec(checkpoint_dir=checkpoint, forget_ids=("driver-2",), out_dir=tmp_path / "a",
                                       **common))
    after = {e["subject"]: e["metrics"] for e in first.evaluations}["after"]
    assert after["episodes"] == 2 and after["seed"] == 100 and len(after["episode_returns"]) == 2
    low, high = after["ci95_mean_return"]  # the Student-t interval of the mean over the episodes
    assert low <= after["mean_return"] <= high and low < high
    # the next job on the version the first produced: its "before" is the first job's "after", not rolled out again
    reused = unlearn_job(UnlearnJobSpec(checkpoint_dir=first.checkpoint_dir, forget_ids=("driver-3",),
                                        out_dir=tmp_path / "b", evaluation_before=after, dataset_dir=data_dir,
                                        **{k: v for k, v in common.items() if k != "dataset_dir"}))
    before = {e["subject"]: e["metrics"] for e in reused.evaluations}["before"]
    assert before == {**after, "reused": True}
    # rolled out afresh it gives the same numbers (same weights, same seeds): the reuse changes nothing but time
    fresh = unlearn_job(UnlearnJobSpec(checkpoint_dir=first.checkpoint_dir, forget_ids=("driver-3",),
                                       out_dir=tmp_path / "c", **common))
    rolled = {e["subject"]: e["metrics"] for e in fresh.evaluations}["before"]
    assert "reused" not in rolled and rolled["episode_returns"] == pytest.approx(after["episode_returns"], rel=1e-5)
    # another episode count or seed is another computation: not reused (decided before any rollout)
    dataset = TrajectoryDataset.load(data_dir)
    assert _reusable(after, dataset, 2, 100)
    for stale in ({**after, "episodes": 3}, {**after, "seed": 7}, {k: v for k, v in after.items() if k != "seed"},
                  {**after, "episode_returns": []}, None):
        assert not _reusable(stale, dataset, 2, 100)


def test_a_request_forgetting_a_whole_task_records_the_visitation_and_gets_every_evidence_plot(
        tmp_path: Path) -> None:
    from rff_core.evidence_plots import PLOT_NAMES, job_figures, render_pngs
    from rff_core.jobs import _forgotten_tasks

    rng = np.random.default_rng(5)
    episodes = []
    for k in range(12):  # Cheetah-Dir's shapes (20 / 6), tasks 0 and 1 alternating; the last two held out
        length = 12
        obs = rng.normal(size=(length + 1, 20)).astype(np.float32)
        timeouts = np.zeros(length, dtype=bool)
        timeouts[-1] = True
        episodes.append(Episode(observations=obs[:-1], actions=rng.uniform(-1, 1, (length, 6)).astype(np.float32),
                                rewards=rng.normal(k % 2, 1.0, length).astype(np.float32), next_observations=obs[1:],
                                terminals=np.zeros(length, dtype=bool), timeouts=timeouts, id=f"dir-{k}",
                                task=k % 2))
    dataset = TrajectoryDataset.from_episodes("dirs", "rff/CheetahDir-v0", episodes)
    data_dir = dataset.save(tmp_path / "data")
    trained = train_job(TrainJobSpec(dataset_dir=data_dir, out_dir=tmp_path / "run", steps=3, device="cpu",
                                     holdout=2 / 12, holdout_strategy="tail",
                                     agent_overrides={**TINY_AGENT, "eval_candidates": 2}, threads=1))
    train_ids = dataset.without(trained.holdout_ids)
    task_one = tuple(i.id for i in train_ids.infos if i.task == 1)
    assert _forgotten_tasks(train_ids, task_one) == (1,)
    assert _forgotten_tasks(train_ids, task_one[:-1]) == ()  # part of a task is not behaviour-level
    out = unlearn_job(UnlearnJobSpec(
        checkpoint_dir=trained.checkpoint_dir, dataset_dir=data_dir, forget_ids=task_one,
        holdout_ids=trained.holdout_ids, method="rff", method_config=TINY_RFF, out_dir=tmp_path / "u", device="cpu",
        audit_overrides={**TINY_AUDIT, "trajauditor": False}, eval_episodes=1))
    assert out.forget_tasks == (1,) and out.visitation is not None and set(out.visitation) == {"before", "after"}
    assert all(e.positions for r in out.visitation.values() for e in r.episodes)
    after = {e["subject"]: e["metrics"] for e in out.evaluations}["after"]
    assert after["episode_tasks"] == [0, 1] and len(after["episode_returns"]) == 2
    assert "weights_histogram" in out.result["fisher_summary"]
    pngs = render_pngs(job_figures(out))
    assert tuple(pngs) == PLOT_NAMES and all(p[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs.values())
