"""Export a SAC behaviour policy to safetensors + JSON, and read it back as a :class:`Float64Actor`.

A behaviour policy is what a dataset is regenerated from, so its file holds exactly what the action needs
and nothing SB3-specific (no pickle, no optimiser, no critic)::

    <level>.safetensors    float32 tensors named as SB3's ``actor.state_dict()``:
                           latent_pi.{0,2,…}.weight [h_out, h_in], latent_pi.{0,2,…}.bias [h_out],
                           mu.weight [act, h_L], mu.bias, log_std.weight [act, h_L], log_std.bias;
                           multi-task suites also task_parameters [n_tasks, p] (what the policy input gets
                           appended, checked against the suite's own table before every rollout)
    <level>.json           format, suite, env_id, level, policy_step, architecture (obs/act dims, net_arch,
                           the task conditioning), activation (relu), squash (tanh), log-std bounds, action
                           bounds, weights dtype and the inference scheme, source checkpoint (path, SHA-256,
                           SB3 version)

The weights are stored in float32 — SB3's own values, bit for bit — and widened to float64 by
:class:`~rff_core.collect.policy64.Float64Actor`; storing float64 would double the size and add nothing.
The safetensors header carries no metadata, so exporting the same checkpoint twice writes the same bytes.

Only this module (and the SAC training) imports torch and stable-baselines3; reading an exported policy
needs NumPy and safetensors alone.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from safetensors.numpy import load_file, save_file

from rff_core.collect.policy64 import INFERENCE, LOG_STD_MAX, LOG_STD_MIN, Float64Actor
from rff_core.collect.task_conditioning import task_parameter_table
from rff_core.data._atomic import atomic_file
from rff_core.envs import get_suite

if TYPE_CHECKING:
    from stable_baselines3 import SAC

__all__ = [
    "ACTOR_FORMAT",
    "TASK_PARAMETERS",
    "actor_from_sb3",
    "check_task_conditioning",
    "file_sha256",
    "load_actor",
    "save_actor",
]

ACTOR_FORMAT = "rff-behaviour-actor"
_ACTOR_FORMAT_VERSION = 1
TASK_PARAMETERS = "task_parameters"
"""Name of the multi-task suites' task-parameter table in the safetensors file."""


def file_sha256(path: str | Path) -> str:
    """SHA-256 hex digest of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _sb3_actor_tensors(model: SAC) -> dict[str, np.ndarray]:
    """The actor's float32 tensors, after checking it is the plain MLP actor this module can reproduce."""
    from stable_baselines3.common.torch_layers import FlattenExtractor
    from torch import nn

    actor = model.actor
    if actor.use_sde:
        raise ValueError("gSDE actors are not supported (the exported actor samples a plain squashed Gaussian)")
    if not isinstance(actor.features_extractor, FlattenExtractor):
        raise ValueError(f"unsupported features extractor {type(actor.features_extractor).__name__}")
    if not isinstance(actor.mu, nn.Linear) or not isinstance(actor.log_std, nn.Linear):
        raise ValueError("unsupported actor heads (expected nn.Linear mu and log_std)")
    layers = list(actor.latent_pi)
    for k, layer in enumerate(layers):
        want = nn.Linear if k % 2 == 0 else nn.ReLU
        if not isinstance(layer, want):
            raise ValueError(f"latent_pi[{k}] is {type(layer).__name__}; only Linear/ReLU MLP actors are exported")
    state = {k: v.detach().cpu().numpy() for k, v in actor.state_dict().items()}
    return {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in state.items()
            if k.startswith(("latent_pi.", "mu.", "log_std."))}


def actor_from_sb3(
    policy: SAC | str | Path, suite: str, *, level: str, policy_step: int | None,
    source: str | Path | None = None,
) -> Float64Actor:
    """The float64 actor of an SB3 SAC model (or the checkpoint at ``policy``), with its export metadata.

    ``source`` names the checkpoint in the metadata (defaults to ``policy`` when that is a path).
    """
    import gymnasium as gym
    import stable_baselines3
    from stable_baselines3 import SAC

    spec = get_suite(suite)
    source_info: dict[str, Any] = {"sb3_version": stable_baselines3.__version__}
    if isinstance(policy, SAC):
        model = policy
    else:
        model = SAC.load(str(policy), device="cpu")
        source = policy if source is None else source
        source_info["sha256"] = file_sha256(policy)
    if source is not None:
        source_info["path"] = str(source)
    space = model.action_space
    if not isinstance(space, gym.spaces.Box):
        raise ValueError(f"expected a Box action space, got {space}")
    tensors = _sb3_actor_tensors(model)
    obs_dim = int(np.prod(model.observation_space.shape))
    conditioning = None
    if spec.multi_task:
        table = task_parameter_table(spec.name)
        conditioning = {"tensor": TASK_PARAMETERS, "n_tasks": int(table.shape[0]), "n_params": int(table.shape[1]),
                        "inner_obs_dim": obs_dim - int(table.shape[1]),
                        "input": "the suite's observation followed by task_parameters[task] (float32)"}
    meta = {
        "format": ACTOR_FORMAT, "format_version": _ACTOR_FORMAT_VERSION,
        "suite": spec.name, "env_id": spec.gym_id, "level": level, "policy_step": policy_step,
        "architecture": {"type": "stable-baselines3 SAC MlpPolicy actor", "obs_dim": obs_dim,
                         "act_dim": int(np.prod(space.shape)), "net_arch": [],  # filled below
                         "task_conditioning": conditioning},
        "activation": "relu", "squash": "tanh", "log_std_bounds": [LOG_STD_MIN, LOG_STD_MAX],
        "action_low": [float(v) for v in space.low.reshape(-1)],
        "action_high": [float(v) for v in space.high.reshape(-1)],
        "weights": {"dtype": "float32", "inference": INFERENCE},
        "source_checkpoint": source_info,
    }
    actor = Float64Actor.from_tensors(tensors, meta)
    meta["architecture"]["net_arch"] = list(actor.net_arch)
    if conditioning is not None and conditioning["inner_obs_dim"] != spec.obs_dim:
        raise ValueError(f"policy input {obs_dim} is not {spec.obs_dim} + {conditioning['n_params']} task parameters")
    return actor


def check_task_conditioning(suite: str, stored: np.ndarray | None) -> None:
    """Refuse a multi-task policy whose stored task-parameter table differs from the suite's current one."""
    if not get_suite(suite).multi_task:
        return
    if stored is None:
        raise ValueError(f"multi-task policy of {suite!r} lacks its {TASK_PARAMETERS!r} table")
    current = task_parameter_table(suite)
    if stored.shape != current.shape or not np.array_equal(stored, current):
        raise ValueError(f"{suite!r}: the task parameters the policy was trained with differ from the suite's "
                         f"current task_parameters (was the task table changed?)")


def _json_bytes(data: Any) -> bytes:
    return (json.dumps(data, indent=2, sort_keys=True) + "\n").encode()


def save_actor(actor: Float64Actor, directory: str | Path, name: str) -> tuple[Path, Path]:
    """Write ``directory/name.safetensors`` and ``directory/name.json``; returns both paths."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    weights_path, meta_path = directory / f"{name}.safetensors", directory / f"{name}.json"
    tensors = dict(actor.tensors())
    if get_suite(actor.meta["suite"]).multi_task:
        tensors[TASK_PARAMETERS] = task_parameter_table(actor.meta["suite"])
    with atomic_file(weights_path, overwrite=True) as tmp:
        save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, str(tmp))
        tmp.chmod(0o644)  # safetensors creates the file private; it is meant to be committed and shared
    meta = dict(actor.meta)
    meta["weights"] = {**meta.get("weights", {}), "file": weights_path.name}
    with atomic_file(meta_path, overwrite=True) as tmp:
        tmp.write_bytes(_json_bytes(meta))
    return weights_path, meta_path


def load_actor(meta_path: str | Path) -> Float64Actor:
    """Read an exported policy (its JSON, and the safetensors file it names) as a :class:`Float64Actor`."""
    meta_path = Path(meta_path)
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != ACTOR_FORMAT or meta.get("format_version") != _ACTOR_FORMAT_VERSION:
        raise ValueError(f"{meta_path}: not an {ACTOR_FORMAT} v{_ACTOR_FORMAT_VERSION} description")
    if meta.get("activation") != "relu" or meta.get("squash") != "tanh" or \
            meta.get("log_std_bounds") != [LOG_STD_MIN, LOG_STD_MAX]:
        raise ValueError(f"{meta_path}: unsupported activation/squash/log-std bounds")
    if meta.get("weights", {}).get("inference") != INFERENCE:
        raise ValueError(f"{meta_path}: inference scheme {meta.get('weights', {}).get('inference')!r}, "
                         f"this code implements {INFERENCE!r}")
    tensors = load_file(str(meta_path.parent / meta["weights"]["file"]))
    actor = Float64Actor.from_tensors(tensors, meta)
    arch = meta["architecture"]
    if (actor.obs_dim, actor.act_dim, list(actor.net_arch)) != (arch["obs_dim"], arch["act_dim"], arch["net_arch"]):
        raise ValueError(f"{meta_path}: weights {actor.describe()} disagree with the description {arch}")
    check_task_conditioning(actor.meta["suite"], tensors.get(TASK_PARAMETERS))
    return actor
