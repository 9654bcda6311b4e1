"""Resumable SAC behaviour-policy training (stable-baselines3), with periodic evaluation.

One SB3 ``SAC("MlpPolicy")`` per suite: on a single-task env it sees the plain observation; on a
multi-task suite it is one **task-conditioned** agent (:class:`TaskConditionedEnv`, a task drawn
per episode, its parameters appended to the input) instead of one agent per task.

Work directory layout (everything here is a private cache of the collection pipeline; SB3's zip
and pickle formats are used as-is because only this module reads them back — the datasets and
models the product publishes are written by ``rff_core.data`` and the agents, never pickled)::

    config.json               suite, seed and the profile's SAC fields (checked on resume)
    progress.json             {"num_timesteps", "checkpoint", "target_steps", "done", "wall_s"}
    checkpoint/step_<N>/      model.zip + replay_buffer.pkl: the resume point
    policies/step_<N>.zip     the policy evaluated at step N (dataset rollouts read these)
    evals.json                evaluation history, one record per evaluation

Resume: ``progress.json`` names the newest complete checkpoint (it is rewritten atomically after
the checkpoint files exist, so a crash mid-save leaves the previous one in force). A restart loads
the model and its replay buffer and calls ``learn(remaining, reset_num_timesteps=False)``, so SB3's
step counter, entropy coefficient and optimiser states continue; evaluations recorded after that
checkpoint are dropped and redone. The env and SB3's RNGs are reseeded with ``seed + N``: the run
is deterministic for a given (seed, sequence of interruptions), but a resumed run is not
bit-identical to an uninterrupted one (SB3 checkpoints carry no RNG state). The budget may grow
between runs (a finished 100k run resumes to 200k); every other SAC field must match.

Evaluation and checkpointing run in SB3's ``on_rollout_end`` hook, when the step's transition is
already in the buffer; every ``eval_every`` steps the deterministic policy plays fixed-seed
episodes (multi-task: ``eval_episodes_per_task`` on every task, averaged over tasks) and its
checkpoint is kept. The last step is always evaluated: that policy is the "expert".
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from tqdm.auto import tqdm

from rff_core.collect.profiles import CollectProfile
from rff_core.collect.runner import episode_seed_sequence, make_policy_env, run_episodes
from rff_core.envs import get_suite

__all__ = ["SACRun", "evaluate_policy", "load_eval_history", "train_sac"]

# Profile fields that shape the SAC run; all but sac_steps must match when resuming.
_SAC_FIELDS = (
    "sac_steps", "eval_every", "eval_episodes", "eval_episodes_per_task", "checkpoint_every",
    "max_episode_steps", "learning_starts", "batch_size", "buffer_size", "net_arch", "learning_rate",
    "gamma", "tau", "train_freq", "gradient_steps",
)


@dataclass(frozen=True)
class SACRun:
    """Outcome of :func:`train_sac`."""

    work_dir: Path
    """The SAC work directory."""
    num_timesteps: int
    """Env steps trained so far (== the budget when finished)."""
    evals: tuple[dict[str, Any], ...]
    """Evaluation history (see :func:`evaluate_policy` for the record fields), by step."""
    trained_this_call: int
    """Env steps trained by this call (0 when the cached run already met the budget)."""
    wall_s: float
    """Training wall time accumulated over all calls."""

    def policy_path(self, step: int) -> Path:
        """The checkpoint of the policy evaluated at ``step``."""
        return _policy_path(self.work_dir, step)


def _policy_path(work_dir: Path, step: int) -> Path:
    return work_dir / "policies" / f"step_{step:08d}.zip"


def _write_json(path: Path, data: Any) -> None:
    """Atomic JSON write (tmp + rename), so readers never see half a file."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def _read_json(path: Path) -> Any:
    return json.loads(path.read_text())


def load_eval_history(work_dir: str | Path) -> list[dict[str, Any]]:
    """The evaluation records written so far (empty if none)."""
    path = Path(work_dir) / "evals.json"
    return list(_read_json(path)) if path.exists() else []


def evaluate_policy(model: SAC, suite: str, profile: CollectProfile, *, seed: int) -> dict[str, Any]:
    """Deterministic evaluation on fixed episode seeds (the same at every step of a run).

    Returns ``{"mean_return", "std_return", "returns", "task_returns"}``; on a multi-task suite
    ``task_returns`` maps each task to its mean and ``mean_return`` is the mean over tasks.
    """
    spec = get_suite(suite)
    if spec.multi_task:
        tasks: list[int | None] = list(range(spec.n_tasks))
        per_task = profile.eval_episodes_per_task
    else:
        tasks, per_task = [None], profile.eval_episodes
    specs = [(k, episode_seed_sequence(seed, "eval", k, j)) for k in tasks for j in range(per_task)]
    episodes = run_episodes(model, suite, specs, stochastic=False,
                            max_episode_steps=profile.max_episode_steps, n_envs=profile.n_rollout_envs)
    returns = [ep.episode_return for ep in episodes]
    record: dict[str, Any] = {"returns": returns, "std_return": float(np.std(returns))}
    if spec.multi_task:
        by_task = {str(k): float(np.mean([ep.episode_return for ep in episodes if ep.task == k]))
                   for k in tasks}
        record["task_returns"] = by_task
        record["mean_return"] = float(np.mean(list(by_task.values())))
    else:
        record["task_returns"] = None
        record["mean_return"] = float(np.mean(returns))
    return record


class _CollectCallback(BaseCallback):
    """Evaluates, keeps policy checkpoints, writes resume checkpoints and drives the tqdm bar."""

    def __init__(self, trainer: _Trainer, bar: tqdm | None) -> None:
        super().__init__(verbose=0)
        self.trainer = trainer
        self.bar = bar

    def _on_step(self) -> bool:
        if self.bar is not None:
            self.bar.update(self.model.num_timesteps - self.bar.n)
        return True

    def _on_rollout_end(self) -> None:
        self.trainer.after_steps(self.model, self.bar)


class _Trainer:
    """State shared between :func:`train_sac` and its callback."""

    def __init__(self, suite: str, profile: CollectProfile, work_dir: Path, seed: int,
                 evals: list[dict[str, Any]], start_step: int, wall_before: float) -> None:
        self.suite, self.profile, self.work_dir, self.seed = suite, profile, work_dir, seed
        self.evals = evals
        self.next_eval = (start_step // profile.eval_every + 1) * profile.eval_every
        self.next_checkpoint = (start_step // profile.checkpoint_every + 1) * profile.checkpoint_every
        self.t0 = time.perf_counter()
        self.wall_before = wall_before

    def wall(self) -> float:
        return self.wall_before + time.perf_counter() - self.t0

    def after_steps(self, model: SAC, bar: tqdm | None) -> None:
        step = model.num_timesteps
        if step >= self.next_eval:
            self.evaluate(model, bar)
            self.next_eval = (step // self.profile.eval_every + 1) * self.profile.eval_every
        if step >= self.next_checkpoint:
            self.checkpoint(model, done=False)
            self.next_checkpoint = (step // self.profile.checkpoint_every + 1) * self.profile.checkpoint_every

    def evaluate(self, model: SAC, bar: tqdm | None) -> None:
        step = model.num_timesteps
        t = time.perf_counter()
        record = evaluate_policy(model, self.suite, self.profile, seed=self.seed)
        record.update(step=step, eval_s=time.perf_counter() - t, wall_s=self.wall())
        path = _policy_path(self.work_dir, step)
        path.parent.mkdir(parents=True, exist_ok=True)
        model.save(path.with_suffix(".tmp.zip"))
        os.replace(path.with_suffix(".tmp.zip"), path)
        self.evals.append(record)
        _write_json(self.work_dir / "evals.json", self.evals)
        if bar is not None:
            bar.set_postfix(eval_return=f"{record['mean_return']:.1f}", refresh=False)
            bar.write(f"[sac {self.suite}] step {step}: eval return {record['mean_return']:.1f} "
                      f"± {record['std_return']:.1f}")

    def checkpoint(self, model: SAC, *, done: bool) -> None:
        step = model.num_timesteps
        ckpt_root = self.work_dir / "checkpoint"
        target = ckpt_root / f"step_{step:08d}"
        tmp = ckpt_root / f".tmp_step_{step:08d}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        model.save(tmp / "model.zip")
        model.save_replay_buffer(tmp / "replay_buffer.pkl")
        shutil.rmtree(target, ignore_errors=True)
        os.replace(tmp, target)
        _write_json(self.work_dir / "progress.json", {
            "num_timesteps": step, "checkpoint": target.name, "target_steps": self.profile.sac_steps,
            "done": done, "wall_s": self.wall(),
        })
        # Only the newest checkpoint is a resume point; older ones are dead weight (a replay buffer each).
        for old in ckpt_root.iterdir():
            if old.name != target.name:
                shutil.rmtree(old, ignore_errors=True)


def _sac_config(suite: str, profile: CollectProfile, seed: int) -> dict[str, Any]:
    fields = profile.to_dict()
    return {"suite": suite, "seed": seed, "profile": {k: fields[k] for k in _SAC_FIELDS}}


def _check_resumable(saved: dict[str, Any], wanted: dict[str, Any], work_dir: Path) -> None:
    """Refuse to resume a run made with other settings (only the budget may change)."""
    diffs = []
    for key in ("suite", "seed"):
        if saved[key] != wanted[key]:
            diffs.append(f"{key}: {saved[key]!r} != {wanted[key]!r}")
    for key, value in wanted["profile"].items():
        if key != "sac_steps" and saved["profile"].get(key) != value:
            diffs.append(f"profile.{key}: {saved['profile'].get(key)!r} != {value!r}")
    if diffs:
        raise ValueError(f"cannot resume the SAC run in {work_dir}: it was made with other settings ("
                         + "; ".join(diffs) + "); use another directory or delete it")


def train_sac(
    suite: str, profile: CollectProfile, work_dir: str | Path, *, seed: int = 0, progress: bool = True,
    threads: int = 1,
) -> SACRun:
    """Train (or resume training) the behaviour SAC of ``suite`` up to ``profile.sac_steps``.

    Returns immediately when the work dir already holds a finished run with at least that many
    steps. Sets torch to ``threads`` intra-op threads. The default is one: two single-threaded
    processes beat one two-threaded process on the 2-core machines this runs on. A process that
    has the machine to itself (the demos) passes 2 (≈ 92 against 68 steps/s on HalfCheetah there).
    """
    if threads < 1:
        raise ValueError(f"threads must be at least 1, got {threads}")
    torch.set_num_threads(threads)
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    config = _sac_config(suite, profile, seed)
    config_path = work_dir / "config.json"
    if config_path.exists():
        _check_resumable(_read_json(config_path), config, work_dir)
    progress_path = work_dir / "progress.json"
    state = _read_json(progress_path) if progress_path.exists() else None
    start = state["num_timesteps"] if state else 0
    wall_before = state["wall_s"] if state else 0.0
    evals = [e for e in load_eval_history(work_dir) if e["step"] <= start]

    if state and start >= profile.sac_steps:
        return SACRun(work_dir, start, tuple(evals), 0, wall_before)
    _write_json(config_path, config)

    env = make_policy_env(suite, profile.max_episode_steps, seed=seed)
    if state:
        ckpt = work_dir / "checkpoint" / state["checkpoint"]
        model = SAC.load(str(ckpt / "model.zip"), env=env, device="cpu")
        model.load_replay_buffer(ckpt / "replay_buffer.pkl")
        model.set_random_seed(seed + start)  # also reseeds the env: a fresh stream, not a replay
        model._last_obs = None  # type: ignore[assignment]  # the saved obs belongs to the dead process's env
    else:
        model = SAC(
            "MlpPolicy", env, learning_rate=profile.learning_rate, buffer_size=profile.buffer_size,
            learning_starts=profile.learning_starts, batch_size=profile.batch_size, tau=profile.tau,
            gamma=profile.gamma, train_freq=profile.train_freq, gradient_steps=profile.gradient_steps,
            policy_kwargs={"net_arch": list(profile.net_arch)}, seed=seed, device="cpu", verbose=0,
        )
    trainer = _Trainer(suite, profile, work_dir, seed, evals, start, wall_before)
    bar = (tqdm(total=profile.sac_steps, initial=start, desc=f"sac {suite}", unit="step", mininterval=2.0,
                dynamic_ncols=True) if progress else None)
    try:
        model.learn(total_timesteps=profile.sac_steps - start, reset_num_timesteps=False,
                    callback=_CollectCallback(trainer, bar), progress_bar=False)
        if not evals or evals[-1]["step"] != model.num_timesteps:
            trainer.evaluate(model, bar)
        trainer.checkpoint(model, done=True)
    finally:
        if bar is not None:
            bar.close()
        env.close()
    return SACRun(work_dir, model.num_timesteps, tuple(evals), model.num_timesteps - start, trainer.wall())
