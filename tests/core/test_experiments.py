"""The paper-table experiments end to end on the ``tiny`` profile, their resumability and their forget sets."""

from __future__ import annotations

import argparse
import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import rff_core.experiments.context as context_module
from rff_core.audit import ShadowSet
from rff_core.data import Episode, TrajectoryDataset
from rff_core.experiments import (
    ALL_METHODS,
    ExperimentContext,
    StageRunner,
    add_experiment_command,
    forget_count,
    get_profile,
    run_behaviour,
    run_figures,
    run_table1,
    sample_forget_ids,
)
from rff_core.experiments.paper import PAPER_TABLE1
from rff_core.experiments.stages import StageError

torch.set_num_threads(1)

TINY = get_profile("tiny")


def _ctx(out: Path, suite: str, profile: Any = TINY) -> ExperimentContext:
    return ExperimentContext(out, profile, suite, device="cpu", progress=False)


def _forbid_compute(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make every expensive building block raise, so a run that reuses all stages is the only way to pass."""

    def boom(*_: Any, **__: Any) -> Any:
        raise AssertionError("a finished stage was recomputed")

    monkeypatch.setattr(context_module, "unlearn", boom)
    monkeypatch.setattr(context_module, "train", boom)
    monkeypatch.setattr(context_module, "collect_dataset", boom)
    monkeypatch.setattr(context_module, "evaluate_policy", boom)
    monkeypatch.setattr(ShadowSet, "train", classmethod(boom))


@pytest.fixture(scope="module")
def table1_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("table1")
    run_table1(_ctx(out, "halfcheetah"))
    return out


@pytest.fixture(scope="module")
def behaviour_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("behaviour")
    run_behaviour(_ctx(out, "cheetah-dir"), task=1)
    return out


# ---------------------------------------------------------------------------------------------- table 1
def test_table1_reports_every_method_and_setting_with_finite_numbers(table1_dir: Path) -> None:
    doc = json.loads((table1_dir / "table1-halfcheetah.json").read_text())
    markdown = (table1_dir / "table1-halfcheetah.md").read_text()
    controls = [r for r in doc["runs"] if r["method"] == "control_positive"]
    runs = [r for r in doc["runs"] if r["method"] != "control_positive"]
    assert {(r["setting"], r["method"]) for r in runs} == {
        (s, m) for s in ("0.01", "0.05") for m in ("original", *ALL_METHODS)
    }
    # the calibrated audit on every model, a verdict on each, and both controls with their outcome
    verdicts = {"forgotten", "over_forgotten", "not_forgotten", "inconclusive"}
    for r in [*runs, *controls]:
        assert 0.0 <= r["membership_forget_auc"] <= 1.0 and r["verdict"] in verdicts
        low, high = r["membership_forget_auc_ci"]
        assert low <= r["membership_forget_auc"] <= high
        # a verdict never claims more than the power control on the original allows
        power = r["verdict_detail"]["power"]
        assert power["passed"] or r["verdict"] == "inconclusive"
    assert {r["setting"] for r in controls} == {"0.01", "0.05"}
    assert all(r["control"]["name"] == "positive" and r["control"]["expected"] == "not_forgotten" for r in controls)
    negative = [r["control"] for r in runs if r["method"] == "retrain"]
    assert len(negative) == 2 and all(c["name"] == "negative" and c["expected"] == "forgotten" for c in negative)
    for r in runs:
        assert 0.0 <= r["trajauditor_forget_rate"] <= 1.0
        assert 0.0 <= r["policy_forget_rate"] <= 1.0
        assert 0.0 <= r["policy_forget_auc"] <= 1.0
        assert math.isfinite(r["normalized_return"])
        assert r["forget_trajectories"] == 1  # 1 % and 5 % of 9 training trajectories, at least one
        if r["method"] != "original":
            assert r["gradient_steps"] >= 1 and r["wall_time_s"] > 0
    steps = {r["method"]: r["gradient_steps"] for r in runs if r["setting"] == "0.01"}
    assert steps["retrain"] == TINY.train_steps  # Retrain at the base agent's budget
    assert steps["trajdeleter"] == 4 + 2 and steps["rff"] == 4
    for name in ("Retrain", "Fine-tuning", "Random-reward", "TrajDeleter", "EraseDiff", "RFF (Ours)", "Original"):
        assert name in markdown
    assert "D_f,1%" in markdown and "D_f,5%" in markdown
    assert "Calibrated membership audit and verdict" in markdown and "positive control" in markdown
    # the paper's numbers, beside ours: RFF on HalfCheetah 1 % (4.3 %) and Retrain 5 % (93.1 %)
    assert PAPER_TABLE1["halfcheetah"]["0.01"]["rff"] == 4.3
    assert "(paper 4.3%)" in markdown and "(paper 93.1%)" in markdown
    assert "profile **tiny**" in markdown and f"{TINY.train_steps} Diffusion-QL gradient steps" in markdown


def test_a_second_call_recomputes_nothing(table1_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    before = (table1_dir / "table1-halfcheetah.md").read_text()
    _forbid_compute(monkeypatch)
    ctx = _ctx(table1_dir, "halfcheetah")
    run_table1(ctx)
    assert ctx.runner.computed == []
    assert len(ctx.runner.reused) > 20
    assert (table1_dir / "table1-halfcheetah.md").read_text() == before


def test_a_deleted_stage_is_recomputed_alone(table1_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    audits = sorted((table1_dir / "stages" / "trajaudit").glob("*rff-*-f0.05-*"))
    assert len(audits) == 1
    doc = json.loads((audits[0] / "stage.json").read_text())
    shutil.rmtree(audits[0])
    monkeypatch.setattr(context_module, "unlearn", lambda *a, **k: (_ for _ in ()).throw(AssertionError("unlearn")))
    ctx = _ctx(table1_dir, "halfcheetah")
    run_table1(ctx)
    assert ctx.runner.computed == [f"trajaudit/{audits[0].name}"]
    again = json.loads((audits[0] / "stage.json").read_text())
    assert again["key"] == doc["key"]
    assert again["result"]["forget_positive_rate"] == doc["result"]["forget_positive_rate"]  # seeded audit


def test_a_changed_method_config_recomputes_only_that_method(table1_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "copy"
    shutil.copytree(table1_dir, out)
    overrides = {**TINY.method_overrides, "erasediff": {"steps": 3}}
    ctx = _ctx(out, "halfcheetah", TINY.replace(method_overrides=overrides))
    report = run_table1(ctx, methods=("erasediff", "finetune"))
    kinds = sorted(name.split("/")[0] for name in ctx.runner.computed)
    # one new erasediff run per setting, each audited three times and evaluated; nothing else
    assert kinds == sorted(["unlearn", "trajaudit", "policyaudit", "membership", "eval"] * 2)
    assert all("erasediff" in name for name in ctx.runner.computed)
    assert {r["gradient_steps"] for r in report.payload["runs"] if r["method"] == "erasediff"} == {3}


# ---------------------------------------------------------------------------------------------- behaviour
def test_behaviour_reports_every_method_and_the_return_drops(behaviour_dir: Path) -> None:
    doc = json.loads((behaviour_dir / "behaviour-cheetah-dir.json").read_text())
    markdown = (behaviour_dir / "behaviour-cheetah-dir.md").read_text()
    rows = {r["method"]: r for r in doc["runs"]}
    assert set(rows) == {"original", *ALL_METHODS}
    before = rows["original"]["per_task"]
    for method, r in rows.items():
        assert r["forget_task"] == 1 and r["forget_trajectories"] == 2
        assert set(r["per_task"]) == {"0", "1"}
        # ΔR_f = R_1(before) − R_1(after), ΔR_r = R_0(before) − R_0(after), from the stored per-task returns
        assert r["delta_forget"] == pytest.approx(before["1"] - r["per_task"]["1"])
        assert r["delta_retain"] == pytest.approx(before["0"] - r["per_task"]["0"])
        assert math.isfinite(r["retain_normalized"]) and math.isfinite(r["forget_normalized"])
        assert r["verdict"] in {"suppressed", "not_suppressed", "collateral_damage"}
        drop = r["verdict_detail"]["forget_drop"]
        if r["verdict"] == "suppressed":  # a drop the interval supports
            assert drop["low"] > 0
        if method == "original":
            assert r["delta_forget"] == 0.0 and r["delta_retain"] == 0.0
            assert r["verdict"] == "not_suppressed"  # the model against itself: nothing suppressed
    for name in ("Retrain", "Fine-tuning", "Random-reward", "TrajDeleter", "EraseDiff", "RFF (Ours)"):
        assert name in markdown
    assert "(forgotten)" in markdown and "task 1" in markdown


def test_behaviour_resumes_and_figures_reuse_its_stages(behaviour_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _forbid_compute(monkeypatch)
    ctx = _ctx(behaviour_dir, "cheetah-dir")
    report = run_figures(ctx, ("rff",), task=1)
    assert ctx.runner.computed == []
    # the visitation densities, and beside them the service's evidence figures of the run: returns, RFF's weights
    assert [p.name for p in report.extra_paths] == ["cheetah-dir-s0-all.png", "cheetah-dir-s0-rff.png",
                                                    "cheetah-dir-s0-rff-returns.png", "cheetah-dir-s0-rff-fisher.png"]
    for path in report.extra_paths:
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_table2_cli_reads_the_stored_runs(behaviour_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    parser = argparse.ArgumentParser(prog="rff")
    add_experiment_command(parser.add_subparsers(dest="command", required=True))
    source = behaviour_dir / "behaviour-cheetah-dir.json"
    args = parser.parse_args(["experiment", "table2", "--source", str(source), "--out", str(tmp_path)])
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "Table 2" in printed and "table2-cheetah-dir.json" in printed
    doc = json.loads((tmp_path / "table2-cheetah-dir.json").read_text())
    assert {r["method"] for r in doc["runs"]} == set(ALL_METHODS)
    md = (tmp_path / "table2-cheetah-dir.md").read_text()
    retrain_row = next(line for line in md.splitlines() if line.startswith("| forget one task | Retrain"))
    assert "1.0×" in retrain_row and "364" in retrain_row  # Retrain vs itself; the paper's 364 min beside it


# ---------------------------------------------------------------------------------------------- forget sets
def _dataset(n: int) -> TrajectoryDataset:
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(n):
        obs = rng.normal(size=(4, 3)).astype(np.float32)
        episodes.append(Episode(observations=obs[:-1], actions=obs[:-1, :2], rewards=obs[:-1, 0],
                                next_observations=obs[1:], terminals=np.zeros(3, bool),
                                timeouts=np.array([False, False, True])))
    return TrajectoryDataset.from_episodes("toy", "HalfCheetah-v5", episodes)


def test_forget_sets_are_seeded_random_samples_of_the_right_size() -> None:
    data = _dataset(300)
    one = sample_forget_ids(data, 0.01, seed=0)
    five = sample_forget_ids(data, 0.05, seed=0)
    assert len(one) == 3 and len(five) == 15
    assert sample_forget_ids(data, 0.05, seed=0) == five  # reproducible
    assert sample_forget_ids(data, 0.05, seed=1) != five  # the seed matters
    assert set(five) <= set(data.ids) and len(set(five)) == 15
    assert list(five) == sorted(five, key=data.ids.index)  # dataset order
    positions = [data.ids.index(i) for i in five]
    assert positions != list(range(positions[0], positions[0] + 15))  # not a contiguous block
    assert forget_count(9, 0.01) == 1 and forget_count(10, 0.5) == 5 and forget_count(2, 0.9) == 1
    with pytest.raises(ValueError):
        forget_count(1, 0.5)


# ---------------------------------------------------------------------------------------------- stage runner
def test_stage_runner_keys_partial_work_and_mismatches(tmp_path: Path) -> None:
    runner = StageRunner(tmp_path)
    calls: list[Path] = []

    def compute(work: Path) -> dict[str, Any]:
        calls.append(work)
        assert work.name.endswith(".partial")
        (work / "artefact.txt").write_text("x")
        return {"value": 1.5}

    first = runner.run("kind", "label", {"a": 1}, compute)
    assert first.result == {"value": 1.5} and not first.reused and (first.path / "artefact.txt").exists()
    assert runner.run("kind", "label", {"a": 1}, compute).reused and len(calls) == 1
    other = runner.run("kind", "label", {"a": 2}, compute)
    assert other.path != first.path and len(calls) == 2  # a changed key never reuses a stale stage
    # an interrupted stage leaves no finished directory but keeps its work directory, and resumes in it
    def interrupted(work: Path) -> dict[str, Any]:
        (work / "checkpoint").write_text("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        runner.run("kind", "resume", {"b": 1}, interrupted)
    location = runner.location("kind", "resume", {"b": 1})
    assert not location.exists()
    resumed = runner.run("kind", "resume", {"b": 1}, lambda work: {"found": (work / "checkpoint").read_text()})
    assert resumed.result == {"found": "half"} and resumed.path == location
    assert not location.with_name(location.name + ".partial").exists()
    # a directory whose record names another key is refused, never reused
    stage_file = first.path / "stage.json"
    doc = json.loads(stage_file.read_text())
    doc["key"] = {"a": 3}
    stage_file.write_text(json.dumps(doc))
    with pytest.raises(StageError):
        runner.run("kind", "label", {"a": 1}, compute)


def test_unknown_profile_and_bad_fields_are_refused() -> None:
    with pytest.raises(ValueError, match="known profiles: paper, small, tiny"):
        get_profile("huge")
    with pytest.raises(ValueError, match="forget fractions"):
        TINY.replace(trajectory_fractions=(0.0,))
    small, paper = get_profile("small"), get_profile("paper")
    assert paper.effective_retrain_steps == 100_000 and paper.shadow_count * paper.shadow_steps == 25_000
    assert small.effective_retrain_steps == small.train_steps
    assert small.method_config("retrain") == {"steps": small.train_steps}
