"""The Celery consumer app: ``celery -A worker.app worker --pool prefork --concurrency 1 -Q rff.long``.

Built from the same :func:`service.queue.celery_config` as the API's producer (broker, visibility timeout, routes),
plus the consumer's reliability settings, each chosen on purpose (docs/userguide, "Celery reliability"):

* ``task_acks_late`` + ``worker_prefetch_multiplier=1``: a message is acknowledged after the job ran, and each
  process reserves exactly one; a crash of the whole worker leaves the message unacknowledged.
* ``task_reject_on_worker_lost=False``: a *child* killed by the OOM killer or a segfault is acknowledged, not
  requeued by the broker (which would loop on a poison job). Recovery is the database's business instead: the
  job's lease expires, and the sweeper re-enqueues it while ``attempts < max_attempts`` and fails it after.
* ``worker_cancel_long_running_tasks_on_connection_loss=True``: a late-ack task cannot ack after losing the broker
  and would be redelivered while still running; cancelling it avoids a second, parallel run (the DB lease would
  stop it from writing results anyway).
* ``task_time_limit = job_time_limit_s`` and a soft limit of 95 % of it: the soft limit raises inside the job,
  which then fails with a ``job-timeout`` problem; the hard limit kills the child (lease → sweeper).
* ``worker_proc_alive_timeout = 60``: ``worker_process_init`` imports torch, which takes longer than Celery's 4 s
  default on a loaded machine.
* ``worker_send_task_events`` (and the producer's ``task_send_sent_event``), on unless ``RFF_TASK_EVENTS=false``:
  Flower and ``celery events`` show every job without being switched on by hand.

Torch never runs in the parent (a multi-threaded op before ``fork`` makes the child hang in libgomp): this module
and :mod:`worker.tasks` import no torch; the job modules are imported inside the task, in the child, and
``worker_process_init`` sets the child's thread count. SQLAlchemy engines inherited across ``fork`` are disposed
in the child (:func:`service.db.dispose_engines`). On start the worker sends one sweep (lost messages, expired
leases) and one round of the status callbacks' dispatcher (deliveries a crashed worker left due); beat
(``--beat``) repeats them every ``sweep_interval_s`` and ``webhook_dispatch_interval_s`` on the short queue.
"""

from __future__ import annotations

import logging
import os
from typing import Any

from celery import Celery
from celery.signals import worker_process_init, worker_ready
from kombu import Exchange, Queue

from service.db import dispose_engines
from service.queue import RUN_JOB_TASK, SWEEP_TASK, WEBHOOKS_TASK, celery_config
from service.settings import Settings, get_settings

__all__ = ["app", "consumer_config", "make_app"]

log = logging.getLogger(__name__)

SOFT_LIMIT_FRACTION = 0.95
"""The soft time limit as a fraction of the hard one."""

_PROC_ALIVE_TIMEOUT_S = 60.0


def consumer_config(settings: Settings) -> dict[str, Any]:
    """The producer's configuration plus the worker-only settings (see the module docstring for each choice)."""
    config = celery_config(settings)
    config.update(
        task_acks_late=True,
        worker_prefetch_multiplier=1,
        task_reject_on_worker_lost=False,
        worker_cancel_long_running_tasks_on_connection_loss=True,
        task_time_limit=settings.job_time_limit_s,
        task_soft_time_limit=int(settings.job_time_limit_s * SOFT_LIMIT_FRACTION),
        # Each queue on its own direct exchange, exactly as the producer's send_task(queue=name) declares it; a bare
        # Queue(name) would bind both to the default exchange and key, and every message would land in both.
        task_queues=tuple(Queue(name, Exchange(name, type="direct"), routing_key=name)
                          for name in (settings.long_queue, settings.short_queue)),
        task_routes={RUN_JOB_TASK: {"queue": settings.long_queue}, SWEEP_TASK: {"queue": settings.short_queue},
                     WEBHOOKS_TASK: {"queue": settings.short_queue}},
        worker_proc_alive_timeout=_PROC_ALIVE_TIMEOUT_S,
        # Flower and `celery events` see every job (received, started, succeeded/failed) without being switched on
        # by hand: a few events per job, next to jobs that run for seconds to hours.
        worker_send_task_events=settings.task_events,
        beat_schedule={
            "rff-sweep": {"task": SWEEP_TASK, "schedule": float(settings.sweep_interval_s),
                          "options": {"queue": settings.short_queue,
                                      # a sweep that waited longer than one interval is superseded by the next
                                      "expires": float(settings.sweep_interval_s)}},
            "rff-deliver-webhooks": {"task": WEBHOOKS_TASK, "schedule": float(settings.webhook_dispatch_interval_s),
                                     "options": {"queue": settings.short_queue,
                                                 "expires": float(settings.webhook_dispatch_interval_s)}},
        },
    )
    return config


def make_app(settings: Settings) -> Celery:
    """A consumer app for ``settings`` (the module-level :data:`app` uses the process's settings)."""
    celery = Celery("rff-worker", include=["worker.tasks"], set_as_current=False)
    celery.conf.update(consumer_config(settings))
    return celery


app = make_app(get_settings())


@worker_process_init.connect
def _init_child(**_: Any) -> None:
    """In each prefork child: fresh DB engines, and torch's thread count fixed before any torch work."""
    dispose_engines()
    threads = get_settings().worker_threads
    if threads > 0:
        # OpenMP reads these at its first use; set them before torch initialises its pools.
        os.environ["OMP_NUM_THREADS"] = str(threads)
        os.environ["MKL_NUM_THREADS"] = str(threads)
        import torch

        torch.set_num_threads(threads)
        log.info("worker child %d: torch threads = %d", os.getpid(), threads)


@worker_ready.connect
def _sweep_on_start(**_: Any) -> None:
    """Recover what the previous worker left behind (lost messages, expired leases) as soon as this one is up."""
    settings = get_settings()
    try:
        app.send_task(SWEEP_TASK, queue=settings.short_queue)
        app.send_task(WEBHOOKS_TASK, queue=settings.short_queue)
    except Exception:  # the broker is reachable (the worker just connected); a failure here must not stop it
        log.exception("could not send the start-up sweep; beat's next sweep will do it")
