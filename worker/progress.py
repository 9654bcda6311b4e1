"""The progress callback handed to ``rff_core.jobs``: phase, progress and ETA onto the job row, throttled.

A write happens on every phase change and otherwise at most every ``min_interval_s`` (0.5 s): a job reports
hundreds of steps per second on tiny data, and each write is a database round trip. Every write also renews
the lease, and a write that finds the lease gone raises :class:`~worker.lease.LeaseLost` *inside* the
computation, so a worker that lost its job stops computing instead of finishing work nobody will keep.

The job's progress spans the whole lifecycle: materialising inputs takes the first 2 %, the computation the
next 95 % (its own ``fraction`` scaled), writing results the rest; 1.0 is only ever written with the results.
The recorder keeps the phase history (phase, seconds since start, progress) that ends up in the job's result.
With ``timings`` (earlier jobs' measured phase durations, :mod:`worker.eta`) the ETA it writes is predicted from
those; without, it is rff_core's extrapolation of the progress fraction.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from service.settings import Settings
from worker.eta import PhaseTimings
from worker.lease import LeaseLost, renew

__all__ = ["COMPUTE_SPAN", "ProgressRecorder"]

log = logging.getLogger(__name__)

COMPUTE_START = 0.02
COMPUTE_SPAN = 0.95
"""Share of the job's progress bar that the rff_core computation fills."""


class ProgressRecorder:
    """Callable ``(JobProgress) -> None`` for ``rff_core.jobs``; also :meth:`phase` for the worker's own phases."""

    def __init__(self, settings: Settings, job_ids: Sequence[str], owner: str, lost: threading.Event, *,
                 min_interval_s: float = 0.5, clock: Callable[[], float] = time.monotonic,
                 timings: PhaseTimings | None = None) -> None:
        self.settings = settings
        self.job_ids = tuple(job_ids)
        self.owner = owner
        self.lost = lost
        self.min_interval_s = min_interval_s
        self.clock = clock
        self.timings = timings
        self.t0 = clock()
        self.history: list[dict[str, Any]] = []
        self._last_write = float("-inf")
        self._progress = 0.0

    @property
    def current_phase(self) -> str | None:
        return self.history[-1]["phase"] if self.history else None

    def phase(self, name: str, progress: float | None = None) -> None:
        """Enter a worker-side phase (``materializing``, ``writing-results``) and write it at once."""
        self._update(name, self._progress if progress is None else progress, None, force=True)

    def __call__(self, report: Any) -> None:
        """One ``rff_core.jobs.JobProgress`` (phase, fraction of the computation, ETA)."""
        fraction = min(max(float(report.fraction), 0.0), 1.0)
        self._update(str(report.phase), COMPUTE_START + COMPUTE_SPAN * fraction, report.eta_s, force=False)

    def _update(self, phase: str, progress: float, eta_s: float | None, *, force: bool) -> None:
        if self.lost.is_set():
            raise LeaseLost(f"job {self.job_ids[0]}: the lease was lost during {phase!r}")
        now = self.clock()
        progress = max(self._progress, min(progress, 0.99))  # monotone; 1.0 belongs to the result transaction
        changed = phase != self.current_phase
        if changed:
            self.history.append({"phase": phase, "at_s": round(now - self.t0, 3), "progress": round(progress, 4)})
        self._progress = progress
        if self.timings is not None:
            eta_s = self.timings.remaining(phase, now - self.t0 - self.history[-1]["at_s"])
        if not (force or changed or now - self._last_write >= self.min_interval_s):
            return
        self._last_write = now
        fields: dict[str, Any] = {"phase": phase[:40], "progress": progress, "eta_s": eta_s}
        if not renew(self.settings, self.job_ids, self.owner, **fields):
            self.lost.set()
            raise LeaseLost(f"job {self.job_ids[0]}: the lease was lost during {phase!r}")
