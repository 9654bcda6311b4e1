"""The paper's reported numbers (Tables 1–4 of ``rff-paper.txt``, §4), printed beside ours in every table.

Transcribed by hand from the paper's text. Method keys are our registry names (``retrain``, ``finetune``,
``random_reward``, ``trajdeleter``, ``erasediff``, ``rff``); percentages are stored as percentages.

* Table 1 — TrajAuditor positive predictions (%) per task on D_r and on D_f at 1 % and 5 %; the paper gives one
  D_r row per task (the retain data of which split is not said), so we print it beside both of ours.
* Table 2 — Ant-Dir runtime (minutes) and gradient steps. The text says RFF is "almost 107× faster than
  retraining"; the table's own times give 364 / 29 ≈ 12.6× and its steps 100k / 75 ≈ 1333×. We print the
  table's numbers and leave the ratio to the reader.
* Table 3 — Ant-Dir ablations: ΔR_r (lower is better) and ΔR_f (higher is better) in raw return. The
  extracted text labels the second column "ΔR_c"; the caption and §4.4 call it the forget-set drop ΔR_f.
* Table 4 — Hopper at 25 % and 50 % D_f: normalised return R̂ (a fraction: D4RL score / 100) and TrajAuditor
  positives on D_f (%).

Figures 5 and 6 (normalised returns after trajectory- and behaviour-level unlearning) are bar charts without
printed values, so there is nothing to transcribe for them.
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Any

__all__ = [
    "METHOD_NAMES",
    "PAPER_TABLE1",
    "PAPER_TABLE2",
    "PAPER_TABLE3",
    "PAPER_TABLE4",
    "fraction_key",
    "paper_numbers",
]

METHOD_NAMES = MappingProxyType({
    "original": "Original",
    "retrain": "Retrain",
    "finetune": "Fine-tuning",
    "random_reward": "Random-reward",
    "trajdeleter": "TrajDeleter",
    "erasediff": "EraseDiff",
    "rff": "RFF (Ours)",
})
"""Display names, as the paper's column heads (``original``: the base agent before unlearning; not in the paper)."""

_T1_ORDER = ("retrain", "finetune", "random_reward", "trajdeleter", "erasediff", "rff")


def _row(values: tuple[float, ...]) -> dict[str, float]:
    return dict(zip(_T1_ORDER, values, strict=True))


PAPER_TABLE1: dict[str, dict[str, dict[str, float]]] = {
    "hopper": {
        "retain": _row((85.0, 84.2, 86.1, 85.4, 83.0, 85.1)),
        "0.01": _row((85.1, 27.6, 28.7, 12.1, 14.9, 10.1)),
        "0.05": _row((84.8, 24.7, 28.8, 13.0, 14.7, 11.0)),
    },
    "halfcheetah": {
        "retain": _row((93.4, 93.3, 92.3, 93.4, 93.3, 92.6)),
        "0.01": _row((92.4, 58.3, 69.4, 6.2, 6.0, 4.3)),
        "0.05": _row((93.1, 32.3, 56.4, 5.7, 5.4, 3.3)),
    },
    "walker2d": {
        "retain": _row((95.5, 94.7, 94.8, 93.6, 96.2, 94.8)),
        "0.01": _row((95.3, 57.3, 61.7, 12.6, 10.8, 8.8)),
        "0.05": _row((95.5, 45.3, 58.4, 9.4, 13.7, 8.7)),
    },
}
"""suite → row (``"retain"`` or the D_f fraction as a string) → method → TrajAuditor positives (%)."""

PAPER_TABLE2: dict[str, dict[str, dict[str, float]]] = {
    "ant-dir": {
        "retrain": {"minutes": 364.0, "gradient_steps": 100_000},
        "finetune": {"minutes": 26.0, "gradient_steps": 200},
        "random_reward": {"minutes": 26.0, "gradient_steps": 200},
        "trajdeleter": {"minutes": 30.0, "gradient_steps": 75},
        "erasediff": {"minutes": 26.0, "gradient_steps": 75},
        "rff": {"minutes": 29.0, "gradient_steps": 75},
    },
}
"""suite → method → runtime (minutes) and gradient steps."""

PAPER_TABLE3: dict[str, dict[str, dict[str, float]]] = {
    "ant-dir": {
        "rff_actor_only": {"delta_retain": 0.5, "delta_forget": 52.5},
        "rff_critic_only": {"delta_retain": 69.3, "delta_forget": 86.1},
        "rff_unstabilised": {"delta_retain": 58.7, "delta_forget": 508.3},
        "rff": {"delta_retain": 44.9, "delta_forget": 514.2},
    },
}
"""suite → ablation variant label → ΔR_r, ΔR_f (raw return)."""

PAPER_TABLE4: dict[str, dict[str, dict[str, dict[str, float]]]] = {
    "hopper": {
        "0.25": {
            "retrain": {"normalized_return": 0.84, "forget_positive": 48.4},
            "trajdeleter": {"normalized_return": 0.84, "forget_positive": 7.1},
            "erasediff": {"normalized_return": 0.87, "forget_positive": 11.4},
            "rff": {"normalized_return": 0.86, "forget_positive": 6.7},
        },
        "0.5": {
            "retrain": {"normalized_return": 0.80, "forget_positive": 5.2},
            "trajdeleter": {"normalized_return": 0.84, "forget_positive": 3.9},
            "erasediff": {"normalized_return": 0.86, "forget_positive": 12.5},
            "rff": {"normalized_return": 0.86, "forget_positive": 3.8},
        },
    },
}
"""suite → D_f fraction → method → R̂ (fraction) and TrajAuditor positives on D_f (%)."""


def paper_numbers(table: str, suite: str) -> Any:
    """The paper's numbers of ``table`` (``"table1"`` … ``"table4"``) for ``suite``, or None if it reports none."""
    tables = {"table1": PAPER_TABLE1, "table2": PAPER_TABLE2, "table3": PAPER_TABLE3, "table4": PAPER_TABLE4}
    return tables[table].get(suite)


def fraction_key(fraction: float) -> str:
    """The string key of a forget fraction in the tables above (``0.01`` → ``"0.01"``, ``0.5`` → ``"0.5"``)."""
    return repr(float(fraction))
