"""Behaviour policies and D4RL-style offline dataset collection.

Public benchmark files cannot be downloaded here, so datasets are made the way D4RL made them:
train a SAC behaviour policy (stable-baselines3; one task-conditioned SAC per multi-task suite),
take its final policy as "expert" and the checkpoint at about a third of the final return as
"medium", and roll both out into a native :class:`~rff_core.data.TrajectoryDataset`.

Modules, one idea each:

- :mod:`~rff_core.collect.profiles` — named compute budgets (``tiny``, ``small``, ``bench``);
- :mod:`~rff_core.collect.task_conditioning` — the wrapper that appends task parameters;
- :mod:`~rff_core.collect.runner` — seeded, batched policy stepping (evaluation and rollouts);
- :mod:`~rff_core.collect.sac` — resumable SAC training with periodic evaluation;
- :mod:`~rff_core.collect.rollout` — rollouts labelled as medium / expert episodes;
- :mod:`~rff_core.collect.pipeline` — the cached, resumable stages ending in a saved dataset;
- :mod:`~rff_core.collect.cli` — ``rff data collect`` / ``python -m rff_core.collect``.
"""

from __future__ import annotations

from rff_core.collect.cli import add_collect_arguments, add_collect_command, main, run_collect, summarize
from rff_core.collect.pipeline import KINDS, collect_dataset, default_kind, select_medium
from rff_core.collect.profiles import PROFILES, CollectProfile, get_profile
from rff_core.collect.rollout import SOURCES, rollout_episodes, to_episode
from rff_core.collect.runner import (
    RawEpisode,
    episode_seed_sequence,
    load_policy,
    make_policy_env,
    run_episodes,
    run_policy,
)
from rff_core.collect.sac import SACRun, evaluate_policy, load_eval_history, train_sac
from rff_core.collect.task_conditioning import TaskConditionedEnv, task_parameter_table

__all__ = [
    "KINDS",
    "PROFILES",
    "SOURCES",
    "CollectProfile",
    "RawEpisode",
    "SACRun",
    "TaskConditionedEnv",
    "add_collect_arguments",
    "add_collect_command",
    "collect_dataset",
    "default_kind",
    "episode_seed_sequence",
    "evaluate_policy",
    "get_profile",
    "load_eval_history",
    "load_policy",
    "main",
    "make_policy_env",
    "rollout_episodes",
    "run_collect",
    "run_episodes",
    "run_policy",
    "select_medium",
    "summarize",
    "task_parameter_table",
    "to_episode",
    "train_sac",
]
