"""The two Celery tasks, thin on purpose: each takes IDs only and hands over to a plain function.

* ``rff.run_job(job_id)`` → :func:`worker.runner.run_job`; a job deferred because its model is busy (or handed
  back to rebase) is re-sent here with a countdown — the job row, not the message, carries the state; the jobs a
  run asks to send (``Outcome.send``: a follow-up it created, jobs waiting for it) are sent at once.
* ``rff.sweep()`` → :func:`worker.sweeper.sweep`.
* ``rff.deliver_webhooks()`` → :func:`service.notify.dispatch.dispatch_due` (the status callbacks that are due).

The job modules are imported inside the task bodies: importing them pulls in torch, which must happen in the
prefork child, never in the parent (see :mod:`worker.app`).
"""

from __future__ import annotations

import logging
from typing import Any

from celery import Task

from service.queue import RUN_JOB_TASK, SWEEP_TASK, WEBHOOKS_TASK
from service.settings import get_settings
from worker.app import app

__all__ = ["deliver_webhooks", "run_job", "sweep"]

log = logging.getLogger(__name__)


@app.task(name=RUN_JOB_TASK, bind=True, acks_late=True, ignore_result=True)
def run_job(self: Task, job_id: str) -> dict[str, Any]:
    from worker.runner import run_job as run

    settings = get_settings()
    outcome = run(settings, str(job_id), task_id=self.request.id)
    if outcome.action in ("defer", "requeued"):
        for job in (outcome.job_id, *(outcome.merged if outcome.action == "requeued" else ())):
            self.apply_async(args=[job], countdown=outcome.retry_in_s or 0.0, queue=settings.long_queue)
    for job in outcome.send:
        try:
            self.apply_async(args=[job], queue=settings.long_queue)
        except Exception:  # committed and pending: the sweeper re-sends it after enqueue_grace_s
            log.exception("could not send job %s; the sweeper will", job)
    return outcome.as_dict()


@app.task(name=SWEEP_TASK, ignore_result=True)
def sweep() -> dict[str, Any]:
    from worker.sweeper import sweep as run_sweep

    return run_sweep(get_settings()).as_dict()


@app.task(name=WEBHOOKS_TASK, ignore_result=True)
def deliver_webhooks() -> dict[str, Any]:
    from service.notify.dispatch import dispatch_due

    return dispatch_due(get_settings()).as_dict()
