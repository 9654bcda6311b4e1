"""D4RL-style offline dataset collection: SAC → medium checkpoint → rollouts → dataset.

Stages, each cached under ``out_dir`` and skipped when its output exists, so an interrupted run
picks up where it stopped when called again with the same arguments:

a. ``sac/`` — train the behaviour SAC (:func:`rff_core.collect.sac.train_sac`, itself resumable
   from its last checkpoint).
b. ``selection.json`` — the **medium** checkpoint (:func:`select_medium`): the evaluated step whose
   return is closest to ``medium_return_fraction`` of the way from the first evaluation's return
   to the final one (D4RL: "medium" is a policy at about a third of the expert's return). The
   **expert** is the final policy.
c. ``rollouts/sac-medium``, ``rollouts/sac-expert`` — the episodes of each level, stored in the
   native dataset format (no pickle). The checkpoint is exported in memory to the float64 actor of
   :mod:`rff_core.collect.policy64` and rolled out with it (:func:`rollout_part`), exactly as
   ``rff data regenerate`` does from the committed export, so both give the same bits on any CPU.
d. ``dataset/`` — the :class:`~rff_core.data.TrajectoryDataset` named ``f"{suite}-{kind}"``
   (generated IDs ``f"{name}/{index:05d}"``; medium episodes first), with the metadata recorded
   in :func:`collect_dataset`.

``kind`` follows D4RL: ``"medium"``, ``"expert"`` or ``"medium-expert"`` (both, concatenated).
Without one, single-task suites default to ``"medium-expert"`` and multi-task suites to
``"expert"`` (Prompt-DT's default ``dataset_mode``). ``collect.json`` records the run's arguments;
resuming a directory with other arguments is refused instead of mixing two runs' data (only the SAC
budget may grow, see :mod:`rff_core.collect.sac`).

Committed policies instead of training: when ``out_dir`` has no ``sac/`` stage yet and ``reproduction/``
holds the policies exported from a collection with exactly these arguments (suite, seed, kind and every
profile field; :func:`~rff_core.collect.reproduction.find_reproduction`), the dataset is regenerated from
them (``rff data regenerate``, verified against the manifest's hashes) and SAC is not trained. Pass
``use_reproduction=False`` (``rff data collect --train``) to train anyway. Both paths share
:func:`rollout_part` and :func:`assemble_dataset`, so they cannot drift apart.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rff_core.collect.kinds import KINDS, default_kind
from rff_core.collect.policy64 import INFERENCE, Float64Actor
from rff_core.collect.profiles import CollectProfile, get_profile
from rff_core.collect.rollout import SOURCES, rollout_episodes
from rff_core.data import TrajectoryDataset
from rff_core.envs import get_suite

__all__ = ["assemble_dataset", "collect_dataset", "episode_count", "eval_summary", "rollout_part", "select_medium"]


def select_medium(evals: Sequence[dict[str, Any]], fraction: float) -> dict[str, Any]:
    """Choose the medium checkpoint from an evaluation history (records with ``step``, ``mean_return``).

    The target is ``r_first + fraction · (r_final − r_first)``: ``fraction`` of the way from the
    first evaluation (the policy before or at the start of learning) to the final one (the expert).
    The record with the smallest ``|return − target|`` wins, the earliest step on ties.

    Measuring from the first evaluation rather than from zero is our choice: on HalfCheetah the
    untrained policy scores ≈ 0, so the target is ≈ ``fraction × final`` as in D4RL, while on suites
    whose returns are all negative (Cheetah-Vel: r = −|v − v_goal| − cost) "a third of the final
    return" would lie above the expert and select it.
    """
    if not evals:
        raise ValueError("cannot choose a medium checkpoint from an empty evaluation history")
    ordered = sorted(evals, key=lambda e: e["step"])
    first, final = float(ordered[0]["mean_return"]), float(ordered[-1]["mean_return"])
    target = first + fraction * (final - first)
    best = min(ordered, key=lambda e: (abs(float(e["mean_return"]) - target), e["step"]))
    return {
        "step": int(best["step"]), "return": float(best["mean_return"]), "target_return": target,
        "fraction": fraction, "first_step": int(ordered[0]["step"]), "first_return": first,
        "final_step": int(ordered[-1]["step"]), "final_return": final,
    }


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def episode_count(profile: CollectProfile, suite: str, level: str) -> int:
    """Episodes of ``level`` the profile asks for (per task on a multi-task suite)."""
    if get_suite(suite).multi_task:
        return profile.episodes_per_task
    return profile.medium_episodes if level == "medium" else profile.expert_episodes


def eval_summary(evals: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The SAC evaluation history as recorded in the dataset metadata (step, mean and std of the return)."""
    return [{"step": int(e["step"]), "mean_return": float(e["mean_return"]),
             "std_return": float(e["std_return"])} for e in evals]


def rollout_part(actor: Float64Actor, suite: str, level: str, profile: CollectProfile, *, seed: int,
                 step: int) -> TrajectoryDataset:
    """The episodes of one policy level as a dataset ``f"{suite}-{source}"`` (collection stage c)."""
    spec = get_suite(suite)
    episodes = rollout_episodes(
        actor, spec.name, level=level, n_episodes=episode_count(profile, spec.name, level), seed=seed,
        stochastic=profile.stochastic_rollouts, max_episode_steps=profile.max_episode_steps,
        n_envs=profile.n_rollout_envs, policy_step=step,
    )
    return TrajectoryDataset.from_episodes(f"{spec.name}-{SOURCES[level][0]}", spec.gym_id, episodes,
                                           metadata={"policy_step": step, "level": level})


def assemble_dataset(
    suite: str, kind: str, profile: CollectProfile, *, seed: int, parts: Sequence[TrajectoryDataset],
    sac_steps: int, sac_evals: Sequence[dict[str, Any]], selection: dict[str, Any], wall_s: dict[str, float],
) -> TrajectoryDataset:
    """The dataset ``f"{suite}-{kind}"`` from its rollout parts (collection stage d).

    Everything in its metadata except ``wall_s`` is a function of the arguments, so a dataset assembled
    from regenerated parts equals the collected one but for the wall times.
    """
    spec = get_suite(suite)
    name = f"{spec.name}-{kind}"
    episodes = [ep.replace(id=None) for part in parts for ep in part.episodes()]
    by_source: dict[str, list[float]] = {}
    for ep in episodes:
        by_source.setdefault(ep.source, []).append(ep.episode_return)
    metadata = {
        "suite": spec.name, "kind": kind, "seed": seed, "profile": profile.to_dict(),
        "behaviour_policy": "stable-baselines3 SAC (MlpPolicy)"
                            + (", task-conditioned on task_parameters" if spec.multi_task else ""),
        "rollout_inference": INFERENCE,
        "budgets": {
            "sac_steps": int(sac_steps),
            "episodes": {SOURCES[lv][0]: episode_count(profile, suite, lv) for lv in KINDS[kind]},
            "episodes_are_per_task": spec.multi_task,
            "transitions": int(sum(len(ep) for ep in episodes)),
        },
        "sac_evals": list(sac_evals),
        "medium_checkpoint": selection["medium"],
        "expert_checkpoint": selection["expert"],
        "source_returns": {s: {"mean": float(np.mean(r)), "std": float(np.std(r)), "episodes": len(r)}
                           for s, r in by_source.items()},
        "stochastic_rollouts": profile.stochastic_rollouts,
        "wall_s": dict(wall_s),
    }
    return TrajectoryDataset.from_episodes(name, spec.gym_id, episodes, metadata=metadata)


def collect_dataset(
    suite: str,
    profile: CollectProfile | str,
    *,
    out_dir: str | Path,
    seed: int = 0,
    kind: str | None = None,
    progress: bool = True,
    threads: int = 1,
    use_reproduction: bool = True,
    reproduction_root: str | Path | None = None,
) -> TrajectoryDataset:
    """Run (or resume) the collection pipeline and return the dataset saved in ``out_dir/"dataset"``.

    ``kind=None`` means :func:`default_kind`. See the module docstring for the stages. ``threads``: torch
    intra-op threads of the SAC training (see :func:`~rff_core.collect.sac.train_sac`). ``use_reproduction``:
    regenerate from matching committed policies (in ``reproduction_root``, default the source tree's
    ``reproduction/``) instead of training, when this directory has not started training.
    """
    spec = get_suite(suite)
    profile = get_profile(profile)
    kind = default_kind(suite) if kind is None else kind
    if kind not in KINDS:
        raise ValueError(f"unknown dataset kind {kind!r}; expected one of {', '.join(KINDS)}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    run_args = {"suite": spec.name, "seed": seed, "kind": kind, "profile": profile.to_dict()}
    args_path = out_dir / "collect.json"
    if args_path.exists():
        saved = json.loads(args_path.read_text())
        if saved != run_args:
            raise ValueError(f"{out_dir} holds a collection made with other arguments ({saved}); "
                             f"requested {run_args}; use another --out directory")
    else:
        _write_json(args_path, run_args)

    dataset_path = out_dir / "dataset"
    if dataset_path.exists():
        return TrajectoryDataset.load(dataset_path)

    if use_reproduction and not (out_dir / "sac").exists():
        from rff_core.collect.reproduction import find_reproduction, regenerate_dataset

        if find_reproduction(run_args, reproduction_root) is not None:
            return regenerate_dataset(spec.name, profile.name, out_dir, root=reproduction_root)

    stages_path = out_dir / "stages.json"
    stages: dict[str, float] = json.loads(stages_path.read_text()) if stages_path.exists() else {}

    # (a) behaviour SAC (torch and stable-baselines3 are imported only here)
    from rff_core.collect.export import actor_from_sb3
    from rff_core.collect.sac import train_sac

    run = train_sac(spec.name, profile, out_dir / "sac", seed=seed, progress=progress, threads=threads)
    stages["sac"] = run.wall_s
    _write_json(stages_path, stages)

    # (b) medium checkpoint
    selection_path = out_dir / "selection.json"
    if selection_path.exists():
        selection = json.loads(selection_path.read_text())
    else:
        t = time.perf_counter()
        selection = {"medium": select_medium(run.evals, profile.medium_return_fraction)}
        final = run.evals[-1]
        selection["expert"] = {"step": int(final["step"]), "return": float(final["mean_return"])}
        _write_json(selection_path, selection)
        stages["select"] = time.perf_counter() - t
        _write_json(stages_path, stages)

    # (c) rollouts per level, by the float64 export of each checkpoint
    parts: list[TrajectoryDataset] = []
    for level in KINDS[kind]:
        part_path = out_dir / "rollouts" / SOURCES[level][0]
        if not part_path.exists():
            t = time.perf_counter()
            step = int(selection[level]["step"])
            checkpoint = run.policy_path(step)
            actor = actor_from_sb3(checkpoint, spec.name, level=level, policy_step=step,
                                   source=checkpoint.relative_to(out_dir))
            part = rollout_part(actor, spec.name, level, profile, seed=seed, step=step)
            part_path.parent.mkdir(parents=True, exist_ok=True)
            part.save(part_path)
            stages[f"rollout-{level}"] = time.perf_counter() - t
            _write_json(stages_path, stages)
        parts.append(TrajectoryDataset.load(part_path))

    # (d) the dataset; its own wall time is the assembly's (saving is not included)
    t = time.perf_counter()
    dataset = assemble_dataset(spec.name, kind, profile, seed=seed, parts=parts, sac_steps=run.num_timesteps,
                               sac_evals=eval_summary(run.evals), selection=selection, wall_s={})
    stages["dataset"] = time.perf_counter() - t
    dataset = dataset.with_metadata({**dataset.metadata, "wall_s": dict(stages)})
    dataset.save(dataset_path)
    _write_json(stages_path, stages)
    return dataset
