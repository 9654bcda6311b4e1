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

from rff_core.experiments.behaviour import run_behaviour
from rff_core.experiments.behaviour_level import BehaviourRuns, behaviour_runs
from rff_core.experiments.cli import EXPERIMENTS, add_experiment_command, run_experiment
from rff_core.experiments.context import ExperimentContext, Variant
from rff_core.experiments.figures import run_figures
from rff_core.experiments.profiles import PROFILES, ExperimentProfile, get_profile
from rff_core.experiments.report import Report
from rff_core.experiments.sampling import choose_forget_task, forget_count, sample_forget_ids
from rff_core.experiments.stages import StageRecord, StageRunner
from rff_core.experiments.table1 import ALL_METHODS, run_table1
from rff_core.experiments.table2 import run_table2, table2_from_payload
from rff_core.experiments.table3 import ABLATIONS, run_table3
from rff_core.experiments.table4 import TABLE4_METHODS, run_table4
from rff_core.experiments.trajectory import trajectory_runs

__all__ = [
    "ABLATIONS",
    "ALL_METHODS",
    "EXPERIMENTS",
    "PROFILES",
    "TABLE4_METHODS",
    "BehaviourRuns",
    "ExperimentContext",
    "ExperimentProfile",
    "Report",
    "StageRecord",
    "StageRunner",
    "Variant",
    "add_experiment_command",
    "behaviour_runs",
    "choose_forget_task",
    "forget_count",
    "get_profile",
    "run_behaviour",
    "run_experiment",
    "run_figures",
    "run_table1",
    "run_table2",
    "run_table3",
    "run_table4",
    "sample_forget_ids",
    "table2_from_payload",
    "trajectory_runs",
]
