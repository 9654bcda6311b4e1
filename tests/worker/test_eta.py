"""The ETA predicted from earlier jobs' phase durations: within 30 % of the remaining time at 25/50/75 % of a job.

Durations are those of a recorded deletion job (the Hopper one of the speed issue: loading 6.4 s, unlearning
6.1 s, auditing 50.9 s, evaluating 3.0 s, plus the worker's own phases), jittered per job; the clock is simulated.
"""

from __future__ import annotations

from datetime import timedelta

import numpy as np
import pytest
from worker_harness import add_unlearn_job, job_row, seed, worker_settings

from rff_core.jobs import JobProgress
from service.db import session_scope
from service.job_phases import phase_durations
from service.models import Job, JobStatus, utcnow
from worker.claim import claim_job
from worker.eta import PhaseTimings, load_phase_timings
from worker.lease import Heartbeat
from worker.progress import COMPUTE_SPAN, COMPUTE_START, ProgressRecorder

RECORDED = {"materializing": 1.0, "loading": 6.4, "unlearning": 6.1, "auditing": 50.9, "evaluating": 3.0,
            "writing": 0.6, "writing-results": 0.4}
# rff_core.jobs.unlearn_job's progress weights for these phases (what its fraction-based ETA assumes)
WEIGHTS = {"loading": 2, "unlearning": 60, "auditing": 30, "evaluating": 6, "writing": 2}


def _jittered(rng: np.random.Generator, spread: float = 0.1) -> dict[str, float]:
    return {k: v * float(rng.uniform(1 - spread, 1 + spread)) for k, v in RECORDED.items()}


def _history(durations: dict[str, float]) -> tuple[list[dict], float]:
    at, phases = 0.0, []
    for name, seconds in durations.items():
        phases.append({"phase": name, "at_s": round(at, 3), "progress": 0.0})
        at += seconds
    return phases, at


def _where(durations: dict[str, float], t: float) -> tuple[str, float, float]:
    """(phase, seconds into it, its local fraction) at time ``t`` of a job with these durations."""
    start = 0.0
    for name, seconds in durations.items():
        if t < start + seconds:
            return name, t - start, (t - start) / seconds
        start += seconds
    raise AssertionError("past the end")


def _fraction_eta(durations: dict[str, float], t: float) -> float:
    """rff_core's extrapolation: elapsed × (1 − f) / f with f from the fixed phase weights."""
    phase, _, local = _where(durations, t)
    total, done = sum(WEIGHTS.values()), 0.0
    for name, w in WEIGHTS.items():
        if name == phase:
            done += w * local
            break
        done += w
    f = COMPUTE_START + COMPUTE_SPAN * done / total
    return t * (1 - f) / f


def test_phase_durations_reads_a_recorded_history() -> None:
    phases, total = _history(RECORDED)
    assert phase_durations(phases, total) == pytest.approx(RECORDED, abs=2e-3)


@pytest.mark.parametrize("seed_", [0, 1, 2, 3])
def test_eta_is_within_30_percent_of_the_remaining_time_at_a_quarter_half_and_three_quarters(seed_: int) -> None:
    rng = np.random.default_rng(seed_)
    earlier = [(1e5 * float(rng.uniform(0.8, 1.25)), *_history(_jittered(rng))) for _ in range(6)]
    # far larger jobs of the same kind must not be the ones it learns from
    earlier += [(1e7, *_history({k: 10 * v for k, v in RECORDED.items()})) for _ in range(3)]
    timings = PhaseTimings.from_samples(earlier, 1e5)
    assert timings is not None and timings.order == tuple(RECORDED) and timings.samples == 5
    job = _jittered(rng)
    total = sum(job.values())
    fraction_eta_errors = []
    for share in (0.25, 0.5, 0.75):
        t = share * total
        phase, in_phase, _ = _where(job, t)
        remaining = total - t
        assert abs(timings.remaining(phase, in_phase) - remaining) <= 0.3 * remaining, (share, phase)
        fraction_eta_errors.append(abs(_fraction_eta(job, t) - remaining) / remaining)
    # the fraction extrapolation this replaces misses by far more (it said "5 s" for minutes)
    assert max(fraction_eta_errors) > 0.5


def test_a_phase_past_its_median_still_has_time_left_and_no_history_means_no_prediction() -> None:
    timings = PhaseTimings.from_samples([(1.0, *_history(RECORDED))], 1.0)
    assert timings is not None
    assert timings.remaining("auditing", 80.0) == pytest.approx(0.25 * 80 + 3.0 + 0.6 + 0.4)
    assert timings.remaining("no-such-phase", 2.0) == pytest.approx(0.5)
    assert PhaseTimings.from_samples([], 1.0) is None


def test_the_worker_writes_the_predicted_eta_from_earlier_jobs(pg_settings) -> None:  # type: ignore[no-untyped-def]
    settings = worker_settings(pg_settings)
    seeded = seed(settings)
    rng = np.random.default_rng(7)
    now = utcnow()
    for _ in range(3):  # earlier succeeded unlearning jobs with recorded phases
        _, done = add_unlearn_job(settings, seeded, ["traj-00"])
        phases, total = _history(_jittered(rng))
        with session_scope(settings) as s:
            row = s.get(Job, done)
            row.status, row.started_at = JobStatus.SUCCEEDED, now - timedelta(seconds=total + 5)
            row.finished_at, row.result = now - timedelta(seconds=5), {"phases": phases}
            row.dataset_version_id = seeded.dataset_version_id
    _, job_id = add_unlearn_job(settings, seeded, ["traj-01"])
    plan = claim_job(settings, job_id, "me:1:eta").plan
    assert plan is not None
    with session_scope(settings) as s:
        timings = load_phase_timings(s, kind=plan.kind, method=plan.method, size=plan.dataset_version.num_transitions)
    assert timings is not None and timings.samples == 3 and timings.order == tuple(RECORDED)
    clock = [0.0]
    recorder = ProgressRecorder(settings, plan.group, plan.owner, Heartbeat(settings, plan.group, plan.owner).lost,
                                clock=lambda: clock[0], timings=timings)
    recorder.phase("materializing", 0.0)
    clock[0] = 1.0
    recorder(JobProgress("loading", 0.0, None))
    clock[0] = 7.5
    recorder(JobProgress("unlearning", 0.1, 999.0))  # rff_core's own guess is ignored
    clock[0] = 20.0
    recorder(JobProgress("auditing", 0.7, 1.0))
    job = job_row(settings, job_id)
    expected = timings.remaining("auditing", 0.0)
    assert job.phase == "auditing" and job.eta_s == pytest.approx(expected)
    assert 50 < job.eta_s < 60  # the audit's ~51 s and what follows, not the fraction's "1 s"
