"""Reproducible behaviour data: the float64 actor, its export from SB3, and regeneration from reproduction/."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file, save_file
from stable_baselines3 import SAC

from rff_core.cli import main as rff_main
from rff_core.collect import collect_dataset, get_profile, make_policy_env, policy64
from rff_core.collect.export import actor_from_sb3, file_sha256, load_actor, save_actor
from rff_core.collect.native64 import native_affine64
from rff_core.collect.policy64 import INFERENCE, Float64Actor, affine64, affine64_numpy
from rff_core.collect.reproduction import (
    ReproductionError,
    dataset_content_hash,
    export_policies,
    find_reproduction,
    load_manifest,
    regenerate_dataset,
)
from rff_core.collect.rollout import rollout_episodes
from rff_core.data import TrajectoryDataset

FIXTURES = Path(__file__).parent / "fixtures" / "behaviour"

# Committed expected hashes of the fixed-weight fixtures below, computed on an AMD EPYC (Zen 3, AVX2) with
# mujoco 4.2.0 and gymnasium 1.4.0. A machine whose CPU makes the float64 actor, NumPy's generator, MuJoCo or
# the env round differently fails these tests; so does an upgrade of mujoco/gymnasium that changes the physics
# (then the datasets in reproduction/MANIFEST.json no longer regenerate either, and must be re-exported).
HOPPER_FIXTURE_INFERENCE_SHA256 = "477d30699253143deaa3e00ff562cf17787d0c94abf303b4cdadb605273965a6"
HOPPER_FIXTURE_ROLLOUT_FINGERPRINT = "3634bc1fbaa2299e1dcb6e19fe8aeb32a3c55f55b5f8ae53d1d7cbc3319b0a23"
ANT_DIR_FIXTURE_ROLLOUT_FINGERPRINT = "41d91b38ce4a4d821393c939177f80ef1897081fbdfa8d6a5ba43e8bc0a0762d"


def _sac(suite: str, net_arch: list[int], seed: int = 0) -> SAC:
    env = make_policy_env(suite, 50)
    model = SAC("MlpPolicy", env, policy_kwargs={"net_arch": net_arch}, seed=seed, device="cpu", buffer_size=10,
                verbose=0)
    with torch.no_grad():  # larger-than-init weights, so that every unit and the log-std clamp are exercised
        for p in model.actor.parameters():
            p.mul_(3.0)
    return model


def _obs(n: int, dim: int, seed: int = 0) -> np.ndarray:
    return (2.0 * np.random.default_rng(seed).standard_normal((n, dim))).astype(np.float32)


def _without_wall(ds: TrajectoryDataset) -> dict[str, Any]:
    return {k: v for k, v in ds.metadata.items() if k != "wall_s"}


# --- the float64 actor --------------------------------------------------------------------------------------------

def test_affine64_sums_bias_first_then_inputs_in_ascending_order() -> None:
    rng = np.random.default_rng(3)
    n_in = 200
    x, wt, b = rng.standard_normal((3, n_in)), rng.standard_normal((n_in, 4)), rng.standard_normal(4)

    def python_sum(order: range) -> np.ndarray:
        out = np.empty((3, 4))
        for r in range(3):
            for j in range(4):
                y = float(b[j])  # Python floats are IEEE doubles: one rounding per operation, in this order
                for i in order:
                    y = y + float(x[r, i]) * float(wt[i, j])
                out[r, j] = y
        return out

    np.testing.assert_array_equal(affine64_numpy(x, wt, b), python_sum(range(n_in)))
    np.testing.assert_array_equal(affine64(x, wt, b), python_sum(range(n_in)))
    # The order is what fixes the bits: the same sum taken backwards rounds differently somewhere.
    assert not np.array_equal(affine64_numpy(x, wt, b), python_sum(range(n_in - 1, -1, -1)))


@pytest.mark.parametrize("shape", [(50, 256, 256), (7, 29, 64), (3, 64, 16), (1, 1, 1)])
def test_the_c_loop_gives_the_numpy_loops_bits(shape: tuple[int, int, int]) -> None:
    rows, n_in, n_out = shape
    rng = np.random.default_rng(n_in)
    x = rng.standard_normal((rows, n_in)) * np.exp(rng.uniform(-30, 30, (rows, n_in)))  # wide exponent range
    x[:, ::3] = 0.0  # ReLU zeros, as hidden activations have
    x[:, 1::7] = -0.0
    wt = rng.standard_normal((n_in, n_out)).astype(np.float32).astype(np.float64)
    b = rng.standard_normal(n_out)
    native = native_affine64(x, wt, b)
    if native is None:
        pytest.skip("no C compiler here: the NumPy loop is the only path")
    reference = affine64_numpy(x, wt, b)
    assert native.tobytes() == reference.tobytes()  # bit for bit, signs of zeros included


def test_each_row_is_computed_on_its_own() -> None:
    actor = load_actor(FIXTURES / "hopper-fixed.json")
    obs, noise = _obs(9, 11), np.random.default_rng(1).standard_normal((9, 3))
    batch = actor.squashed_actions(obs, noise)
    for k in range(9):  # bit-equal whatever batch an observation is in: rollouts do not depend on n_envs
        np.testing.assert_array_equal(actor.squashed_actions(obs[k:k + 1], noise[k:k + 1])[0], batch[k])


@pytest.mark.parametrize("suite,net_arch", [("hopper", [64, 64]), ("ant-dir", [32, 48, 32])])
def test_export_matches_the_sb3_torch_actor(suite: str, net_arch: list[int], tmp_path: Path) -> None:
    model = _sac(suite, net_arch)
    actor = load_actor(save_actor(actor_from_sb3(model, suite, level="expert", policy_step=0), tmp_path, "p")[1])
    obs = _obs(64, actor.obs_dim)
    with torch.no_grad():
        mean, log_std, _ = model.actor.get_action_dist_params(torch.as_tensor(obs))
    got_mean, got_log_std = actor.mean_and_log_std(obs)
    np.testing.assert_allclose(got_mean, mean.numpy(), atol=1e-5, rtol=0)
    np.testing.assert_allclose(got_log_std, log_std.numpy(), atol=1e-5, rtol=0)
    # The deterministic action is SB3's predict(deterministic=True): tanh(μ) rescaled to the bounds ([-1, 1]).
    sb3_action, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(actor.squashed_actions(obs), sb3_action, atol=1e-5, rtol=0)
    # And the stochastic one is μ + exp(ℓ)·ε squashed, as runner.py's torch path computes it.
    eps = np.random.default_rng(2).standard_normal((64, actor.act_dim))
    with torch.no_grad():
        torch_sample = torch.tanh(mean + log_std.exp() * torch.as_tensor(eps, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(actor.squashed_actions(obs, eps), torch_sample, atol=1e-5, rtol=0)


def test_export_files_are_exact_and_deterministic(tmp_path: Path) -> None:
    model = _sac("ant-dir", [16, 16])
    actor = actor_from_sb3(model, "ant-dir", level="medium", policy_step=7)
    weights, meta = save_actor(actor, tmp_path / "a", "medium")
    save_actor(actor_from_sb3(model, "ant-dir", level="medium", policy_step=7), tmp_path / "b", "medium")
    assert file_sha256(weights) == file_sha256(tmp_path / "b" / "medium.safetensors")  # same checkpoint, same bytes
    stored = load_file(str(weights))
    for key, value in model.actor.state_dict().items():
        if key.startswith(("latent_pi.", "mu.", "log_std.")):
            np.testing.assert_array_equal(stored[key], value.numpy())  # SB3's float32 weights, bit for bit
    assert stored["task_parameters"].shape == (50, 2)
    doc = json.loads(meta.read_text())
    assert (doc["suite"], doc["level"], doc["policy_step"], doc["activation"]) == ("ant-dir", "medium", 7, "relu")
    assert doc["architecture"]["net_arch"] == [16, 16] and doc["architecture"]["task_conditioning"]["n_tasks"] == 50
    assert doc["weights"] == {"dtype": "float32", "file": "medium.safetensors", "inference": INFERENCE}


def test_load_refuses_a_policy_trained_with_another_task_table(tmp_path: Path) -> None:
    weights, meta = save_actor(actor_from_sb3(_sac("ant-dir", [16]), "ant-dir", level="expert", policy_step=1),
                               tmp_path, "expert")
    tensors = load_file(str(weights))
    tensors["task_parameters"] = tensors["task_parameters"][::-1].copy()
    save_file(tensors, str(weights))
    with pytest.raises(ValueError, match="task parameters"):
        load_actor(meta)


def test_actor_rejects_inconsistent_tensors() -> None:
    tensors = load_file(str(FIXTURES / "hopper-fixed.safetensors"))
    del tensors["log_std.bias"]
    with pytest.raises(ValueError, match="not an SB3 MLP actor"):
        Float64Actor.from_tensors(tensors)
    tensors = load_file(str(FIXTURES / "hopper-fixed.safetensors"))
    tensors["mu.weight"] = tensors["mu.weight"].astype(np.float64)
    with pytest.raises(ValueError, match="float32"):
        Float64Actor.from_tensors(tensors)


# --- the cross-CPU check -------------------------------------------------------------------------------------------

@pytest.fixture(params=["native", "numpy"])
def affine_path(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Run a test with the C loop (when it builds) and again with the NumPy loop alone."""
    if request.param == "numpy":
        monkeypatch.setattr(policy64, "native_affine64", lambda *args: None)
    return str(request.param)


def test_fixed_weight_hopper_policy_reproduces_its_committed_hashes(affine_path: str) -> None:
    """The float64 actions and a short Hopper rollout of a committed fixed-weight policy against committed SHA-256s.

    Bit-identical run to run (twice here, and with 1 and 3 envs in lockstep). The committed hashes are what catches a
    CPU-dependent difference on the next machine: the actor's arithmetic, NumPy's generator, MuJoCo and the env's
    reward must all give the same bits on an Intel AVX-512 and an AMD AVX2 machine, or this test fails there.
    """
    actor = load_actor(FIXTURES / "hopper-fixed.json")
    obs = np.random.default_rng(7).standard_normal((64, 11)).astype(np.float32)
    noise = np.random.default_rng(8).standard_normal((64, 3))
    raw = actor.squashed_actions(obs).tobytes() + actor.squashed_actions(obs, noise).tobytes()
    assert hashlib.sha256(raw).hexdigest() == HOPPER_FIXTURE_INFERENCE_SHA256

    fingerprints = []
    for n_envs in (1, 3, 3):
        episodes = rollout_episodes(actor, "hopper", level="expert", n_episodes=4, seed=5, max_episode_steps=200,
                                    n_envs=n_envs)
        fingerprints.append(TrajectoryDataset.from_episodes("fixture", "Hopper-v5", episodes).fingerprint())
    assert fingerprints == [HOPPER_FIXTURE_ROLLOUT_FINGERPRINT] * 3


def test_fixed_weight_ant_dir_policy_reproduces_its_committed_hash(affine_path: str) -> None:
    """A task-conditioned (Ant-Dir) fixed-weight policy on three tasks against a committed fingerprint.

    Covers the task-parameter input and Ant-Dir's direction reward (cos/sin of the goal angle): the committed hash
    catches a CPU-dependent difference there on the next machine.
    """
    actor = load_actor(FIXTURES / "ant-dir-fixed.json")
    episodes = rollout_episodes(actor, "ant-dir", level="expert", n_episodes=1, seed=5, tasks=[0, 17, 42],
                                max_episode_steps=100, n_envs=3)
    assert [ep.task for ep in episodes] == [0, 17, 42]
    assert TrajectoryDataset.from_episodes("fixture", "rff/AntDir-v0", episodes).fingerprint() == \
        ANT_DIR_FIXTURE_ROLLOUT_FINGERPRINT


# --- export and regeneration ----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, Any]]:
    """A tiny halfcheetah collection and its export into a reproduction folder: (collect dir, root, entry)."""
    base = tmp_path_factory.mktemp("repro")
    collect = base / "collect"
    collect_dataset("halfcheetah", "tiny", out_dir=collect, seed=0, progress=False)
    root = base / "reproduction"
    entry = export_policies(collect, root / "policies" / "halfcheetah-tiny")
    return collect, root, entry


def _copy_root(root: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "reproduction"
    shutil.copytree(root, copy)
    return copy


def test_export_records_every_file_and_checks_the_collected_dataset(exported: tuple[Path, Path, dict]) -> None:
    collect, root, entry = exported
    assert entry["collected"] == "equal"  # the pipeline's own rollouts were regenerated bit for bit
    manifest = load_manifest(root)
    folder = "policies/halfcheetah-tiny"
    assert set(manifest["files"]) == {f"{folder}/{n}" for n in (
        "collection.json", "medium.json", "medium.safetensors", "expert.json", "expert.safetensors")}
    for key, rec in manifest["files"].items():
        assert rec == {"sha256": file_sha256(root / key), "size": (root / key).stat().st_size}
        assert rec["size"] < 5_000_000
    collected = TrajectoryDataset.load(collect / "dataset")
    assert manifest["datasets"]["halfcheetah-tiny"]["fingerprint"] == collected.fingerprint()
    assert manifest["datasets"]["halfcheetah-tiny"]["content_sha256"] == dataset_content_hash(collected)[
        "content_sha256"]
    assert collected.metadata["rollout_inference"] == INFERENCE
    expert = json.loads((root / folder / "expert.json").read_text())
    assert expert["policy_step"] == collected.metadata["expert_checkpoint"]["step"]
    assert expert["source_checkpoint"]["path"] == f"sac/policies/step_{expert['policy_step']:08d}.zip"


def test_regenerated_dataset_equals_what_the_pipeline_wrote(exported: tuple[Path, Path, dict], tmp_path: Path) -> None:
    collect, root, _ = exported
    regenerated = regenerate_dataset("halfcheetah", "tiny", tmp_path / "out", root=root)
    collected = TrajectoryDataset.load(collect / "dataset")
    assert regenerated.with_metadata(_without_wall(regenerated)).equals(
        collected.with_metadata(_without_wall(collected)))
    assert TrajectoryDataset.load(tmp_path / "out" / "dataset").fingerprint() == collected.fingerprint()
    # A second call finds the verified dataset and returns it.
    again = regenerate_dataset("halfcheetah", "tiny", tmp_path / "out", root=root)
    assert again.metadata["wall_s"] == regenerated.metadata["wall_s"]


def test_regenerate_refuses_a_policy_file_whose_sha256_differs(
    exported: tuple[Path, Path, dict], tmp_path: Path
) -> None:
    root = _copy_root(exported[1], tmp_path)
    weights = root / "policies" / "halfcheetah-tiny" / "medium.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0x01  # one bit of one weight
    weights.write_bytes(bytes(data))
    with pytest.raises(ReproductionError, match=r"medium.safetensors: SHA-256 .* differs from the manifest"):
        regenerate_dataset("halfcheetah", "tiny", tmp_path / "out", root=root)
    assert not (tmp_path / "out" / "dataset").exists()

    manifest = json.loads((root / "MANIFEST.json").read_text())
    del manifest["files"]["policies/halfcheetah-tiny/expert.json"]
    (root / "MANIFEST.json").write_text(json.dumps(manifest))
    shutil.copy(exported[1] / "policies" / "halfcheetah-tiny" / "medium.safetensors", weights)
    with pytest.raises(ReproductionError, match=r"expert\.json is not listed"):
        regenerate_dataset("halfcheetah", "tiny", tmp_path / "out", root=root)


def test_regenerate_refuses_a_dataset_whose_content_hash_differs(
    exported: tuple[Path, Path, dict], tmp_path: Path
) -> None:
    root = _copy_root(exported[1], tmp_path)
    manifest = json.loads((root / "MANIFEST.json").read_text())
    manifest["datasets"]["halfcheetah-tiny"]["fingerprint"] = "0" * 64
    (root / "MANIFEST.json").write_text(json.dumps(manifest))
    with pytest.raises(ReproductionError, match="arrays differ from the committed ones"):
        regenerate_dataset("halfcheetah", "tiny", tmp_path / "out", root=root)
    assert not (tmp_path / "out" / "dataset").exists()
    assert TrajectoryDataset.load(tmp_path / "out" / "dataset.rejected").num_trajectories == 4

    manifest = load_manifest(exported[1])
    manifest["datasets"]["halfcheetah-tiny"]["content_sha256"] = "f" * 64
    (root / "MANIFEST.json").write_text(json.dumps(manifest))
    with pytest.raises(ReproductionError, match="labels or metadata differ"):
        regenerate_dataset("halfcheetah", "tiny", tmp_path / "out2", root=root)
    with pytest.raises(ReproductionError, match="records no dataset 'hopper-tiny'"):
        regenerate_dataset("hopper", "tiny", tmp_path / "out3", root=root)


def test_rff_data_regenerate_command(
    exported: tuple[Path, Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = exported[1]
    out = tmp_path / "cli"
    assert rff_main(["data", "regenerate", "--suite", "halfcheetah", "--profile", "tiny", "--out", str(out),
                     "--reproduction", str(root)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["verified"] is True and summary["episodes"] == 4
    assert summary["content_sha256"] == exported[2]["content_sha256"]
    assert "verified against the manifest" in capsys.readouterr().out

    tampered = _copy_root(root, tmp_path)
    (tampered / "policies" / "halfcheetah-tiny" / "collection.json").write_text("{}")
    assert rff_main(["data", "regenerate", "--suite", "halfcheetah", "--profile", "tiny", "--out",
                     str(tmp_path / "cli2"), "--reproduction", str(tampered)]) == 2
    assert "differs from the manifest" in capsys.readouterr().err


def test_multi_task_collection_exports_and_regenerates(tmp_path: Path) -> None:
    collect = tmp_path / "collect"
    collected = collect_dataset("cheetah-dir", get_profile("tiny").replace(sac_steps=100), out_dir=collect,
                                progress=False)
    root = tmp_path / "reproduction"
    entry = export_policies(collect, root / "policies" / "cheetah-dir-tiny")
    assert entry["collected"] == "equal" and entry["kind"] == "expert"
    assert entry["files"] == ["policies/cheetah-dir-tiny/collection.json", "policies/cheetah-dir-tiny/expert.json",
                              "policies/cheetah-dir-tiny/expert.safetensors"]
    regenerated = regenerate_dataset("cheetah-dir", "tiny", tmp_path / "out", root=root)
    assert [i.task for i in regenerated.infos] == [0, 1]
    assert regenerated.fingerprint() == collected.fingerprint()


def test_export_refuses_an_unfinished_collection_or_a_misnamed_folder(
    exported: tuple[Path, Path, dict], tmp_path: Path
) -> None:
    collect = tmp_path / "collect"
    shutil.copytree(exported[0], collect)
    with pytest.raises(ReproductionError, match="folder named 'halfcheetah-tiny'"):
        export_policies(collect, tmp_path / "reproduction" / "policies" / "halfcheetah-small")
    (collect / "selection.json").unlink()
    with pytest.raises(ReproductionError, match="has not finished"):
        export_policies(collect, tmp_path / "reproduction" / "policies" / "halfcheetah-tiny")


def test_collect_regenerates_from_matching_committed_policies_instead_of_training(
    exported: tuple[Path, Path, dict], tmp_path: Path
) -> None:
    collect, root, entry = exported
    out = tmp_path / "fresh"
    ds = collect_dataset("halfcheetah", "tiny", out_dir=out, seed=0, progress=False, reproduction_root=root)
    assert not (out / "sac").exists()  # no SAC training
    assert dataset_content_hash(ds) == {k: entry[k] for k in ("fingerprint", "content_sha256")}
    assert TrajectoryDataset.load(out / "dataset").fingerprint() == entry["fingerprint"]

    run_args = json.loads((collect / "collect.json").read_text())
    assert find_reproduction(run_args, root) == "halfcheetah-tiny"
    assert find_reproduction({**run_args, "seed": 1}, root) is None
    changed = {**run_args, "profile": {**run_args["profile"], "expert_episodes": 3}}
    assert find_reproduction(changed, root) is None  # a profile changed since the export is not the committed one
    assert find_reproduction(run_args, tmp_path / "nowhere") is None
