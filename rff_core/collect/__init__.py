"""Behaviour policies and D4RL-style offline dataset collection.

Public benchmark files cannot be downloaded here, so datasets are made the way D4RL made them:
train a SAC behaviour policy (stable-baselines3; one task-conditioned SAC per multi-task suite),
take its final policy as "expert" and the checkpoint at about a third of the final return as
"medium", and roll both out into a native :class:`~rff_core.data.TrajectoryDataset`.

Modules, one idea each:

- :mod:`~rff_core.collect.profiles` — named compute budgets (``tiny``, ``small``, ``bench``);
- :mod:`~rff_core.collect.kinds` — the dataset kinds (medium, expert, medium-expert) and each suite's default;
- :mod:`~rff_core.collect.task_conditioning` — the wrapper that appends task parameters;
- :mod:`~rff_core.collect.policy64` — the actor in float64 with a fixed operation order (CPU-independent bits);
- :mod:`~rff_core.collect.export` — SB3 SAC actor → safetensors + JSON, and back as a float64 actor;
- :mod:`~rff_core.collect.runner` — seeded, batched policy stepping (evaluation and rollouts);
- :mod:`~rff_core.collect.sac` — resumable SAC training with periodic evaluation;
- :mod:`~rff_core.collect.rollout` — rollouts labelled as medium / expert episodes;
- :mod:`~rff_core.collect.pipeline` — the cached, resumable stages ending in a saved dataset;
- :mod:`~rff_core.collect.reproduction` — the committed ``reproduction/`` folder: export, manifest, regenerate;
- :mod:`~rff_core.collect.cli` — ``rff data collect`` / ``python -m rff_core.collect``.

The package re-exports the public names of these modules, each imported on first use.
"""

from __future__ import annotations

from rff_core.lazy_exports import lazy_exports

# Imported on first use (see rff_core.lazy_exports): the SAC modules load torch and stable-baselines3.
__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    "rff_core.collect.cli": ("add_collect_arguments", "add_collect_command", "add_export_command",
                             "add_regenerate_command", "main", "run_collect", "summarize"),
    "rff_core.collect.export": ("actor_from_sb3", "file_sha256", "load_actor", "save_actor"),
    "rff_core.collect.policy64": ("INFERENCE", "Float64Actor", "affine64", "rescale"),
    "rff_core.collect.kinds": ("KINDS", "default_kind"),
    "rff_core.collect.pipeline": ("collect_dataset", "select_medium"),
    "rff_core.collect.profiles": ("PROFILES", "CollectProfile", "get_profile"),
    "rff_core.collect.reproduction": ("ReproductionError", "dataset_content_hash", "default_reproduction_dir",
                                      "export_policies", "load_manifest", "regenerate_dataset"),
    "rff_core.collect.rollout": ("SOURCES", "check_action_bounds", "rollout_episodes", "to_episode"),
    "rff_core.collect.runner": ("BatchActor", "RawEpisode", "as_batch_actor", "episode_seed_sequence", "load_policy",
                                "make_policy_env", "run_episodes", "run_policy"),
    "rff_core.collect.sac": ("SACRun", "evaluate_policy", "load_eval_history", "train_sac"),
    "rff_core.collect.task_conditioning": ("TaskConditionedEnv", "task_parameter_table"),
})
