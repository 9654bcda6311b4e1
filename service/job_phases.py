"""A job's recorded phase history → seconds per phase (the job view's timings, the worker's ETA, metrics).

The worker records each phase's start (``at_s``, seconds since the job began) in ``Job.result["phases"]``; a
phase lasts until the next one starts, the last one until the job's end.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["phase_durations"]


def phase_durations(phases: Sequence[Mapping[str, Any]], total_s: float) -> dict[str, float]:
    """Seconds spent in each phase of a recorded history (phase starts ``at_s``; the last ends at ``total_s``)."""
    out: dict[str, float] = {}
    for k, row in enumerate(phases):
        end = float(phases[k + 1]["at_s"]) if k + 1 < len(phases) else float(total_s)
        out[str(row["phase"])] = out.get(str(row["phase"]), 0.0) + max(0.0, end - float(row["at_s"]))
    return out
