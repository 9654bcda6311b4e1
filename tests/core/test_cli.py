"""The ``rff`` command line: train (with hold-out and resume), eval, data info, and error reporting."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from rff_core.cli import main
from rff_core.data import Episode, TrajectoryDataset

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(10):
        obs = rng.normal(size=(31, 17)).astype(np.float32)
        episodes.append(Episode(
            observations=obs[:-1], actions=np.tanh(rng.normal(size=(30, 6))).astype(np.float32),
            rewards=rng.normal(size=30).astype(np.float32), next_observations=obs[1:],
            terminals=np.zeros(30, bool), timeouts=np.arange(30) == 29, source="sac-expert",
        ))
    ds = TrajectoryDataset.from_episodes("hc", "HalfCheetah-v5", episodes, metadata={"kind": "medium-expert"})
    path = tmp_path_factory.mktemp("data") / "dataset"
    ds.save(path)
    return path


def test_train_holds_out_a_stratified_draw_and_resumes(dataset_dir: Path, tmp_path: Path) -> None:
    tail_run = tmp_path / "tail"
    assert main(["train", "--data", str(dataset_dir), "--out", str(tail_run), "--no-progress", "--steps", "1",
                 "--holdout-strategy", "tail", "--set", "hidden_dim=16", "--set", "batch_size=16"]) == 0
    assert json.loads((tail_run / "run.json").read_text())["holdout_ids"] == ["hc/00009"]  # the last one
    run = tmp_path / "run"
    common = ["train", "--data", str(dataset_dir), "--out", str(run), "--no-progress", "--threads", "1",
              "--checkpoint-every", "10", "--log-every", "5", "--set", "hidden_dim=32", "--set", "batch_size=32"]
    assert main([*common, "--steps", "10"]) == 0
    info = json.loads((run / "run.json").read_text())
    # the default: 10 % of 10 trajectories drawn by the seeded stratified rule, recorded with the run
    assert info["holdout_strategy"] == "stratified" and info["holdout_seed"] == 0
    assert info["holdout_ids"] == list(TrajectoryDataset.load(dataset_dir).split_holdout(0.1, 0).holdout_ids)
    assert len(info["holdout_ids"]) == 1
    assert main([*common, "--steps", "15", "--holdout-seed", "3"]) == 2  # another held-out draw is refused
    assert info["train_transitions"] == 270
    assert info["config"]["grad_norm"] == 7.0 and info["config"]["hidden_dim"] == 32
    assert main([*common, "--steps", "15", "--set", "eta=0.5"]) == 2  # resuming with another config is refused
    assert main([*common, "--steps", "15", "--eval-every", "15", "--eval-episodes", "1"]) == 0
    (row,) = [json.loads(line) for line in (run / "evals.jsonl").read_text().splitlines()]
    assert row["step"] == 15 and row["mean_normalized"] == pytest.approx(
        (row["mean_return"] + 280.178953) / (12135.0 + 280.178953) * 100)
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["resumed_from"] == 10 and summary["steps"] == 15
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == [5, 10, 15]


def test_eval_reports_d4rl_normalised_scores(dataset_dir: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    assert main(["train", "--data", str(dataset_dir), "--out", str(run), "--steps", "2", "--no-progress",
                 "--set", "hidden_dim=16", "--set", "batch_size=16", "--set", "eval_candidates=4"]) == 0
    out = tmp_path / "eval.json"
    assert main(["eval", "--run", str(run), "--episodes", "1", "--threads", "1", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    (episode,) = result["episodes"]
    assert episode["length"] == 1000 and episode["seed"] == 100
    expected = (episode["episode_return"] + 280.178953) / (12135.0 + 280.178953) * 100
    assert episode["normalized_score"] == pytest.approx(expected)
    assert result["mean_normalized"] == pytest.approx(expected)


def test_data_info_and_errors_are_reported(dataset_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["data", "info", str(dataset_dir)]) == 0
    out = capsys.readouterr().out
    assert "10 trajectories, 300 transitions" in out and "behaviour:sac-expert" in out
    code = main(["train", "--data", str(dataset_dir), "--out", str(tmp_path / "r"), "--steps", "1",
                 "--set", "learning_rate=0.1"])
    assert code == 2
    assert "learning_rate" in capsys.readouterr().err


def test_every_command_renders_its_help(capsys: pytest.CaptureFixture) -> None:
    commands = [["data", "collect"], ["data", "info"], ["train"], ["eval"], ["demo"]]
    commands += [["experiment", name] for name in ("table1", "table2", "table3", "table4", "behaviour", "figures")]
    for argv in commands:
        with pytest.raises(SystemExit) as exit_info:
            main([*argv, "--help"])
        assert exit_info.value.code == 0
        out = capsys.readouterr().out
        assert out.startswith(f"usage: rff {' '.join(argv)}") and "%%" not in out


def test_building_the_parser_loads_no_heavy_stack() -> None:
    # In a fresh interpreter: this test module itself imports torch.
    import subprocess
    import sys

    code = ("import sys; from rff_core.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('torch', 'scipy', 'stable_baselines3') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_the_lazy_packages_still_export_every_name() -> None:
    import rff_core.collect as collect
    import rff_core.experiments as experiments

    for package in (collect, experiments):
        assert package.__all__ and set(package.__all__) <= set(dir(package))
        for name in package.__all__:
            assert getattr(package, name) is not None
    assert collect.collect_dataset.__module__ == "rff_core.collect.pipeline"
    assert collect.KINDS["medium-expert"] == ("medium", "expert")
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        collect.nope  # noqa: B018
