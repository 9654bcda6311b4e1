"""Config-driven, resumable entry points that regenerate the paper's tables and figures (``rff experiment``).

Modules, one idea each:

- :mod:`~rff_core.experiments.profiles` — budgets: ``tiny`` (tests), ``small`` (this machine), ``paper`` (GPU);
- :mod:`~rff_core.experiments.stages` — the content-addressed, atomic, resumable stage runner;
- :mod:`~rff_core.experiments.context` — the stages themselves (data, base agent, unlearning, shadows, audits,
  evaluations) over one suite and profile;
- :mod:`~rff_core.experiments.sampling` — seeded forget sets (random trajectories, one random task);
- :mod:`~rff_core.experiments.trajectory`, :mod:`~rff_core.experiments.behaviour_level` — the two experiment
  designs of the paper (trajectory-level, behaviour-level);
- :mod:`~rff_core.experiments.report` — the one table writer (Markdown + JSON, "ours (paper)" cells);
- :mod:`~rff_core.experiments.paper` — the paper's Table 1–4 numbers;
- :mod:`~rff_core.experiments.table1`, ``table2``, ``table3``, ``table4``, ``behaviour``, ``figures`` — one
  module per table / figure;
- :mod:`~rff_core.experiments.cli` — ``rff experiment …``.
"""

from __future__ import annotations

from rff_core.lazy_exports import lazy_exports

# Imported on first use (see rff_core.lazy_exports): the experiments load torch and scipy.
__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    "rff_core.experiments.behaviour": ("run_behaviour",),
    "rff_core.experiments.behaviour_level": ("BehaviourRuns", "behaviour_runs"),
    "rff_core.experiments.cli": ("EXPERIMENTS", "add_experiment_command", "run_experiment"),
    "rff_core.experiments.context": ("ExperimentContext", "Variant"),
    "rff_core.experiments.figures": ("run_figures",),
    "rff_core.experiments.profiles": ("PROFILES", "ExperimentProfile", "get_profile"),
    "rff_core.experiments.report": ("Report",),
    "rff_core.experiments.sampling": ("choose_forget_task", "forget_count", "sample_forget_ids"),
    "rff_core.experiments.stages": ("StageRecord", "StageRunner"),
    "rff_core.experiments.table1": ("ALL_METHODS", "run_table1"),
    "rff_core.experiments.table2": ("run_table2", "table2_from_payload"),
    "rff_core.experiments.table3": ("ABLATIONS", "run_table3"),
    "rff_core.experiments.table4": ("TABLE4_METHODS", "run_table4"),
    "rff_core.experiments.trajectory": ("trajectory_runs",),
})
