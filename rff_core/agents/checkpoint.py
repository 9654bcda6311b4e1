"""Agent checkpoints: safetensors for every tensor, JSON for everything else — never pickle.

A checkpoint is a directory::

    weights.safetensors    actor.*, ema_actor.*, critic.*, critic_target.*
    training.safetensors   optimiser moments (<optimizer>.<param index>.<key>) and RNG states (rng.<name>)
    state.json             format version, config, seed, step, optimiser hyperparameters and scalar state,
                           LR-scheduler state, normaliser, caller's extra JSON, SHA-256 of both tensor files

It is written to a sibling temporary directory and renamed into place, so a crash mid-save leaves the
previous checkpoint (or nothing), never a half-written one. Loading verifies both file hashes. The weights
file alone (plus ``state.json``'s config and normaliser) is what a deployment needs; :func:`weights_sha256`
is the identity recorded in model lineage.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from rff_core.agents.diffusion_ql import DiffusionQL, DiffusionQLConfig
from rff_core.data.normalizer import ObservationNormalizer

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "checkpoint_config",
    "checkpoint_step",
    "load_agent",
    "load_agent_set",
    "read_extra",
    "save_agent",
    "save_agent_set",
    "weights_sha256",
]

CHECKPOINT_FORMAT = "rff-diffusion-ql/1"
_WEIGHTS = "weights.safetensors"
_TRAINING = "training.safetensors"
_STATE = "state.json"


class CheckpointError(RuntimeError):
    """A checkpoint directory is missing, of another format, or fails its integrity check."""


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def weights_sha256(path: str | Path) -> str:
    """SHA-256 of a checkpoint's weights file."""
    return _sha256(Path(path) / _WEIGHTS)


def _optimizer_to_parts(name: str, optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    state = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for index, entry in state["state"].items():
        for key, value in entry.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{name}.{index}.{key}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(index), {})[key] = value
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def _optimizer_from_parts(
    name: str, optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict
) -> None:
    state: dict[int, dict[str, Any]] = {}
    prefix = f"{name}."
    for key, value in tensors.items():
        if not key.startswith(prefix):
            continue
        index, field = key[len(prefix) :].split(".", 1)
        state.setdefault(int(index), {})[field] = value
    for index, values in meta["scalars"].items():
        state.setdefault(int(index), {}).update(values)
    groups = [{**g, "betas": tuple(g["betas"])} if "betas" in g else g for g in meta["param_groups"]]
    optimizer.load_state_dict({"state": state, "param_groups": groups})


def save_agent(agent: DiffusionQL, path: str | Path, extra: dict[str, Any] | None = None,
               extra_tensors: dict[str, torch.Tensor] | None = None) -> Path:
    """Write ``agent`` (and optional caller state, e.g. a sampler's RNG) atomically to directory ``path``."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    weights = {
        f"{module_name}.{key}": value.detach().cpu().contiguous()
        for module_name, module in agent.modules().items()
        for key, value in module.state_dict().items()
    }
    training: dict[str, torch.Tensor] = {}
    optim_meta: dict[str, Any] = {}
    for name, optimizer in agent.optimizers().items():
        tensors, meta = _optimizer_to_parts(name, optimizer)
        training.update(tensors)
        optim_meta[name] = meta
    for name, generator in agent.generators().items():
        training[f"rng.{name}"] = generator.get_state().cpu()
    for name, tensor in (extra_tensors or {}).items():
        training[f"extra.{name}"] = tensor.detach().cpu().contiguous()

    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        save_file(weights, str(tmp / _WEIGHTS), metadata={"format": CHECKPOINT_FORMAT})
        save_file(training, str(tmp / _TRAINING), metadata={"format": CHECKPOINT_FORMAT})
        state = {
            "format": CHECKPOINT_FORMAT,
            "config": agent.config.to_dict(),
            "seed": agent.seed,
            "step": agent.step,
            "optimizers": optim_meta,
            "schedulers": {name: s.state_dict() for name, s in agent.schedulers().items()},
            "normalizer": None if agent.normalizer is None else agent.normalizer.to_dict(),
            "extra": extra or {},
            "sha256": {_WEIGHTS: _sha256(tmp / _WEIGHTS), _TRAINING: _sha256(tmp / _TRAINING)},
        }
        with (tmp / _STATE).open("w") as fh:
            json.dump(state, fh, indent=2, sort_keys=True)
            fh.flush()
            os.fsync(fh.fileno())
        backup = None
        if target.exists():
            backup = target.with_name(f".{target.name}.old")
            if backup.exists():
                shutil.rmtree(backup)
            target.rename(backup)
        tmp.rename(target)
        if backup is not None:
            shutil.rmtree(backup)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


def _read_state(path: Path) -> dict[str, Any]:
    state_file = path / _STATE
    if not state_file.is_file():
        raise CheckpointError(f"{path} is not a checkpoint: {_STATE} is missing")
    with state_file.open() as fh:
        state = json.load(fh)
    if state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: unsupported checkpoint format {state.get('format')!r}")
    return state


def checkpoint_step(path: str | Path) -> int:
    """The gradient step a checkpoint was saved at."""
    return int(_read_state(Path(path))["step"])


def checkpoint_config(path: str | Path) -> DiffusionQLConfig:
    """The resolved config a checkpoint was trained with."""
    return DiffusionQLConfig.from_dict(_read_state(Path(path))["config"])


def read_extra(path: str | Path) -> dict[str, Any]:
    """The caller-supplied JSON stored with a checkpoint."""
    return _read_state(Path(path))["extra"]


def load_agent(
    path: str | Path, *, device: str | torch.device | None = "auto", verify: bool = True
) -> tuple[DiffusionQL, dict[str, Any], dict[str, torch.Tensor]]:
    """Rebuild the agent exactly as saved; returns (agent, extra JSON, extra tensors)."""
    root = Path(path)
    state = _read_state(root)
    if verify:
        for name, expected in state["sha256"].items():
            actual = _sha256(root / name)
            if actual != expected:
                raise CheckpointError(f"{root / name}: SHA-256 mismatch (expected {expected}, found {actual})")
    normalizer = None
    if state["normalizer"] is not None:
        normalizer = ObservationNormalizer.from_dict(state["normalizer"])
    agent = DiffusionQL(
        DiffusionQLConfig.from_dict(state["config"]), seed=state["seed"], device=device, normalizer=normalizer
    )
    weights = load_file(str(root / _WEIGHTS), device=str(agent.device))
    for module_name, module in agent.modules().items():
        prefix = f"{module_name}."
        module.load_state_dict({k[len(prefix) :]: v for k, v in weights.items() if k.startswith(prefix)})
    training = load_file(str(root / _TRAINING), device=str(agent.device))
    for name, optimizer in agent.optimizers().items():
        _optimizer_from_parts(name, optimizer, training, state["optimizers"][name])
    saved_schedulers = state["schedulers"]
    if not saved_schedulers:
        # saved without LR schedules (e.g. an unlearning clone, which runs at a constant rate): keep it so
        agent.actor_scheduler = agent.critic_scheduler = None
    for name, scheduler in agent.schedulers().items():
        scheduler.load_state_dict(saved_schedulers[name])
    for name, generator in agent.generators().items():
        generator.set_state(training[f"rng.{name}"].cpu())
    agent.step = state["step"]
    extra_tensors = {k[len("extra.") :]: v for k, v in training.items() if k.startswith("extra.")}
    return agent, state["extra"], extra_tensors


def save_agent_set(path: str | Path, agents: Sequence[DiffusionQL], names: Sequence[str], manifest_name: str,
                   manifest_text: str, *, overwrite: bool = False, extra: dict[str, Any] | None = None) -> Path:
    """Write several agents (one checkpoint directory each, under ``names``) and a manifest to directory ``path``
    atomically: a temporary sibling renamed into place, so a crash leaves the old set or none, never half of one.
    Shared by TrajAuditor's shadow sets and the membership audit's reference sets."""
    target = Path(path)
    if target.exists() and not overwrite:
        raise FileExistsError(f"{target} exists; pass overwrite=True to replace it")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        for name, agent in zip(names, agents, strict=True):
            save_agent(agent, tmp / name, extra=extra)
        (tmp / manifest_name).write_text(manifest_text)
        if target.exists():
            shutil.rmtree(target)
        tmp.rename(target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


def load_agent_set(
    path: str | Path, manifest_name: str, expected_format: str, *, names_key: str, fingerprints_key: str,
    fingerprint: Callable[[DiffusionQL], str], error: type[Exception], what: str, agents: bool = True,
    device: str | torch.device | None = "auto",
) -> tuple[dict[str, Any], list[DiffusionQL]]:
    """Read a set written by :func:`save_agent_set`: its manifest and (``agents=True``) every agent, each checked
    against the fingerprint the manifest recorded for it. ``error`` (the set's own mismatch error) is raised on a
    foreign format or a fingerprint mismatch; ``what`` names the set in messages ("reference set")."""
    root = Path(path)
    manifest_path = root / manifest_name
    if not manifest_path.is_file():
        raise FileNotFoundError(f"{root} is not a {what}: {manifest_name} is missing")
    manifest = json.loads(manifest_path.read_text())
    if manifest.get("format") != expected_format:
        raise error(f"{root}: unsupported {what} format {manifest.get('format')!r}")
    loaded: list[DiffusionQL] = []
    if agents:
        for name, expected in zip(manifest[names_key], manifest[fingerprints_key], strict=True):
            agent, _, _ = load_agent(root / name, device=device)
            if fingerprint(agent) != expected:
                raise error(f"{root / name}: weights differ from the {what}'s recorded fingerprint")
            loaded.append(agent)
    return manifest, loaded
