"""An honest ETA: a job's remaining time predicted from how long each phase took in earlier jobs like it.

rff_core reports an ETA that extrapolates the job's progress fraction (``elapsed × (1 − f) / f``). The fraction
comes from fixed phase weights, so when one phase is far slower than its weight says (an audit that trains
shadows: 50 of 66 s on a 30 % weight) the ETA reads "5 s" for minutes. This module predicts from measured
durations instead:

    ETA(p, e) = max(d̂_p − e, ρ·e) + Σ_{q after p} d̂_q

where ``p`` is the current phase, ``e`` the seconds spent in it so far, ``d̂_q`` the median duration of phase ``q``
over the ``k`` earlier successful jobs nearest in size, and ``ρ·e`` (``overrun_share``) the guess once ``p``
has run past its median: a phase that overran is assumed to need a little longer, never zero.

Which jobs are "like it" (documented choices):

* the same kind (``train`` / ``unlearn``) and method, succeeded, with a recorded phase history
  (``result["phases"]``: each phase's start in seconds since the job began; the last phase ends at
  ``finished_at − started_at``);
* nearest in *size* — the transitions of the dataset version the job read — by ``|log(size / size_i)|``, the
  ``k = 5`` nearest (``neighbours``); no scaling by size, since the phases scale differently (materialising
  grows with the data, a fixed-step unlearning run does not);
* phases are taken in the order the earlier jobs ran them; a phase none of them had counts 0.

Without any earlier job the recorder keeps rff_core's extrapolation. ``PhaseTimings`` is pure (the clock is the
caller's), so tests drive it with recorded durations and a simulated clock.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.job_phases import phase_durations
from service.models import DatasetVersion, Job, JobStatus

__all__ = ["PhaseTimings", "load_phase_timings"]


@dataclass(frozen=True)
class PhaseTimings:
    """Expected duration of each phase, in the order jobs run them."""

    order: tuple[str, ...]
    expected_s: Mapping[str, float]
    samples: int
    overrun_share: float = 0.25

    @classmethod
    def from_samples(cls, samples: Sequence[tuple[float, Sequence[Mapping[str, Any]], float]], size: float, *,
                     neighbours: int = 5) -> PhaseTimings | None:
        """``samples``: ``(size, phase history, wall seconds)`` of earlier jobs; None when there are none."""
        usable = [s for s in samples if s[1] and s[2] > 0]
        if not usable:
            return None
        log_size = math.log(max(size, 1.0))
        nearest = sorted(usable, key=lambda s: abs(math.log(max(s[0], 1.0)) - log_size))[:neighbours]
        order: list[str] = []
        per_phase: dict[str, list[float]] = {}
        for _, phases, total in nearest:
            for name, seconds in phase_durations(phases, total).items():
                if name not in order:
                    order.append(name)
                per_phase.setdefault(name, []).append(seconds)
        expected = {name: statistics.median(v + [0.0] * (len(nearest) - len(v))) for name, v in per_phase.items()}
        return cls(order=tuple(order), expected_s=expected, samples=len(nearest))

    def remaining(self, phase: str, in_phase_s: float) -> float:
        """Predicted seconds left when the job has spent ``in_phase_s`` in ``phase``."""
        current = max(self.expected_s.get(phase, 0.0) - in_phase_s, self.overrun_share * in_phase_s)
        later = self.order[self.order.index(phase) + 1:] if phase in self.order else ()
        return current + sum(self.expected_s[q] for q in later)


def load_phase_timings(session: Session, *, kind: str, method: str, size: float, limit: int = 50,
                       neighbours: int = 5) -> PhaseTimings | None:
    """Timings from the ``limit`` most recent successful jobs of ``kind``/``method`` (any tenant: durations carry no
    personal data), sized by the transitions of the dataset version each read."""
    rows = session.execute(
        select(Job.result, Job.started_at, Job.finished_at, DatasetVersion.num_transitions)
        .join(DatasetVersion, DatasetVersion.id == Job.dataset_version_id)
        .where(Job.kind == kind, Job.method == method, Job.status == JobStatus.SUCCEEDED,
               Job.merged_into_job_id.is_(None))
        .order_by(Job.finished_at.desc()).limit(limit)).all()
    samples = []
    for result, started, finished, transitions in rows:
        phases = (result or {}).get("phases") or []
        if phases and started is not None and finished is not None:
            samples.append((float(transitions or 1), phases, (finished - started).total_seconds()))
    return PhaseTimings.from_samples(samples, size, neighbours=neighbours)
