"""The Celery producer side: enqueue jobs **by task name**, with the job ID as the only payload, after commit.

The API never imports ``worker``: it sends the message ``rff.run_job([job_id])`` to ``settings.long_queue`` and
the worker (which builds its consumer app from the same :func:`celery_config`) resolves the name. The database
row is the system of record; the message only says "look at job X". A message that is lost (broker down at
enqueue time, worker killed) is re-sent by the sweeper, which finds pending jobs whose ``enqueued_at`` is old
or missing.

Both sides must agree on the broker options, above all Redis's ``visibility_timeout``: an unacknowledged
late-ack message older than it is redelivered to another worker, so it must exceed the longest job
(``job_time_limit_s``) by a margin. The serverless ``sqla+sqlite`` broker is different: kombu's SQLAlchemy
transport passes every transport option to ``create_engine``, so its polling interval is set on the transport
class instead (kombu's default of 1 s would add a second to every job).
"""

from __future__ import annotations

import base64
import json
import logging
import os
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from typing import Any

from celery import Celery

from service.settings import Settings

__all__ = [
    "RUN_JOB_TASK",
    "SWEEP_TASK",
    "VISIBILITY_MARGIN_S",
    "WEBHOOKS_TASK",
    "BrokerUnavailable",
    "Enqueue",
    "EnqueueMany",
    "celery_config",
    "enqueue_job",
    "enqueue_jobs",
    "one_by_one",
    "producer",
    "redis_message",
    "redis_task_sent_event",
    "warm_up",
]

RUN_JOB_TASK = "rff.run_job"
"""Task name of a training or unlearning job; args ``[job_id]``."""

SWEEP_TASK = "rff.sweep"
"""Task name of the sweeper (re-enqueues jobs whose message was lost, fails poison jobs); no args."""

WEBHOOKS_TASK = "rff.deliver_webhooks"
"""Task name of the status callbacks' dispatcher (service.notify.dispatch); no args."""

VISIBILITY_MARGIN_S = 600
"""How much longer than the hard job time limit a Redis message stays invisible before redelivery."""

Enqueue = Callable[[Settings, str], None]
"""Sends one job: ``enqueue(settings, job_id)``; raises when it could not."""

EnqueueMany = Callable[[Settings, Sequence[str]], dict[str, Exception]]
"""What the API calls after a commit: ``enqueue_many(settings, job_ids)`` → the jobs it could not send, with why."""

log = logging.getLogger(__name__)

_producers: dict[tuple[int, str], Celery] = {}
_lock = threading.Lock()


def _is_redis(url: str) -> bool:
    return url.startswith(("redis://", "rediss://", "redis+socket://"))


def _configure_sqla_transport(settings: Settings) -> None:
    # Class attribute on purpose: the SQLAlchemy transport forwards transport options to create_engine, which
    # would reject ``polling_interval`` (DESIGN.md, "Facts measured").
    from kombu.transport.sqlalchemy import Transport

    Transport.polling_interval = settings.broker_poll_interval_s


def celery_config(settings: Settings) -> dict[str, Any]:
    """The Celery configuration both the producer (API) and the consumer (worker) are built from.

    For the ``sqla+`` broker this also sets kombu's SQLAlchemy transport polling interval (a process-wide class
    attribute), since that transport cannot take it as an option.
    """
    url = settings.resolved_broker_url
    visibility = settings.job_time_limit_s + VISIBILITY_MARGIN_S
    config: dict[str, Any] = {
        "broker_url": url,
        "broker_connection_retry_on_startup": True,
        "task_serializer": "json",
        "accept_content": ["json"],
        "result_serializer": "json",
        # Job state lives in SQL; Celery results would only duplicate it (and PENDING also means "unknown").
        "result_backend": None,
        "task_ignore_result": True,
        "task_default_queue": settings.long_queue,
        "task_routes": {RUN_JOB_TASK: {"queue": settings.long_queue}, SWEEP_TASK: {"queue": settings.short_queue},
                        WEBHOOKS_TASK: {"queue": settings.short_queue}},
        # At-least-once delivery with one reserved message per process: tasks are idempotent on the job row.
        "task_acks_late": True,
        "worker_prefetch_multiplier": 1,
        # A killed child (OOM, segfault) is acked, not redelivered in a loop; the sweeper's lease/attempt
        # counter re-runs or fails the job instead.
        "task_reject_on_worker_lost": False,
        "worker_cancel_long_running_tasks_on_connection_loss": True,
        "task_time_limit": settings.job_time_limit_s,
        "task_soft_time_limit": int(settings.job_time_limit_s * 0.95),
        "enable_utc": True,
        "timezone": "UTC",
        # Flower / `celery events`: a "task-sent" event per job (the lean Redis path sends it itself).
        "task_send_sent_event": settings.task_events,
    }
    if _is_redis(url):
        # Celery's Redis docs: set all three, or the shortest one wins.
        config["broker_transport_options"] = {"visibility_timeout": visibility}
        config["result_backend_transport_options"] = {"visibility_timeout": visibility}
        config["visibility_timeout"] = visibility
    elif url.startswith("sqla+"):
        config["broker_transport_options"] = {}
        _configure_sqla_transport(settings)
    return config


def producer(settings: Settings) -> Celery:
    """This process's producer app for the settings' broker (one per process and broker URL; rebuilt after fork)."""
    key = (os.getpid(), settings.resolved_broker_url)
    app = _producers.get(key)
    if app is None:
        with _lock:
            app = _producers.get(key)
            if app is None:
                if settings.embedded_broker:
                    settings.data_dir.mkdir(parents=True, exist_ok=True)
                app = Celery("rff-producer", set_as_current=False)
                app.conf.update(celery_config(settings))
                _producers[key] = app
    return app


def warm_up(settings: Settings) -> None:
    """Build the producer and load its broker transport now (no connection is made), so that the first request
    does not pay for the imports."""
    with producer(settings).connection_for_write() as conn:
        conn.transport  # noqa: B018 — resolving the transport imports it


_RETRY_POLICY = {"max_retries": 2, "interval_start": 0.0, "interval_step": 0.2, "interval_max": 0.5}


def enqueue_job(settings: Settings, job_id: str) -> None:
    """Send ``rff.run_job([job_id])`` to the long queue. Call only after the job row is committed.

    Retries the broker connection briefly, then raises: the caller logs it and leaves ``enqueued_at`` unset,
    which the sweeper treats as a lost message.
    """
    failed = enqueue_jobs(settings, [job_id])
    if failed:
        raise failed[job_id]


class BrokerUnavailable(Exception):
    """A send was not tried: the broker failed moments ago (see :func:`enqueue_jobs`)."""


_down_until: dict[str, float] = {}
"""Broker URL → ``time.monotonic()`` before which this process does not try it again."""


def enqueue_jobs(settings: Settings, job_ids: Sequence[str]) -> dict[str, Exception]:
    """Send ``rff.run_job([job_id])`` for each of ``job_ids``, in order, to the long queue; returns the jobs not
    sent, with the error. Call only after their rows are committed.

    Each message is Celery's (protocol 2, built by ``app.amqp.as_task_v2``), published the way Celery's
    ``send_task`` publishes to a direct queue (the anonymous exchange, routing key = queue name), without
    ``send_task``'s per-call option merging and ``saferepr`` of the arguments. On a ``redis://`` or
    ``rediss://`` broker all the jobs go in one ``LPUSH`` of the messages as kombu's Redis transport stores them
    (:func:`redis_message`), one round trip: through kombu's publish a batch of 16 cost 1.8 ms of CPU and a single
    job 0.52 ms, this way 0.9 and 0.25 ms (``as_task_v2`` and the JSON are most of what is left). Other brokers
    get one kombu publish batch, the queue declared with the first message.

    If that fails, the jobs are sent again one by one through kombu under the retry policy (a message may then
    arrive twice; the worker runs a job once whatever its messages, as after a sweeper re-send). The first job
    that still cannot be sent marks the broker down for ``settings.enqueue_backoff_s``: the rest, and every send
    of this process until then, fail at once with :class:`BrokerUnavailable` instead of each waiting out the
    client's reconnect back-off (seconds), which would stall the intake. Nothing is lost: the rows are committed
    and the sweeper re-sends every job not started in time.
    """
    if not job_ids:
        return {}
    url = settings.resolved_broker_url
    if time.monotonic() < _down_until.get(url, 0.0):
        skipped = BrokerUnavailable(f"the broker failed less than {settings.enqueue_backoff_s:g} s ago; not tried "
                                    "(the sweeper re-sends these jobs)")
        return dict.fromkeys(job_ids, skipped)
    app = producer(settings)
    queue = app.amqp.queues[settings.long_queue]
    lean = url.startswith(("redis://", "rediss://"))  # what redis-py's from_url takes
    if lean:
        try:
            messages = [_task_message(app, job_id) for job_id in job_ids]
            pipe = _redis_client(url).pipeline(transaction=False)
            pipe.lpush(queue.name, *(_redis_envelope(m, queue.name) for m in messages))
            if app.conf.task_send_sent_event:
                for message in messages:
                    pipe.publish(*redis_task_sent_event(app, url, queue.name, message))
            pipe.execute()
            log.info("enqueued %d job(s) on %s", len(job_ids), queue.name)
            return {}
        except Exception as exc:
            log.warning("enqueue of %d job(s) failed (%s); sending them one by one", len(job_ids), exc)
    with app.producer_or_acquire() as prod:
        if len(job_ids) > 1 and not lean:  # after a failed LPUSH, straight to the patient sends
            try:
                with prod.batch():
                    for i, job_id in enumerate(job_ids):
                        _publish(app, prod, queue, job_id, declare=i == 0, retry=False)
                log.info("enqueued %d jobs on %s", len(job_ids), settings.long_queue)
                return {}
            except Exception as exc:
                log.warning("batch enqueue of %d jobs failed (%s); sending them one by one", len(job_ids), exc)
        failed: dict[str, Exception] = {}
        for i, job_id in enumerate(job_ids):
            try:
                _publish(app, prod, queue, job_id, declare=True, retry=True)
            except Exception as exc:
                _down_until[url] = time.monotonic() + settings.enqueue_backoff_s
                failed.update(dict.fromkeys(job_ids[i:], exc))
                log.error("could not enqueue %d job(s) from %s on: %s; not trying the broker for %g s",
                          len(job_ids) - i, job_id, exc, settings.enqueue_backoff_s)
                break
            log.info("enqueued job %s on %s", job_id, settings.long_queue)
    return failed


def _task_message(app: Celery, job_id: str) -> Any:
    return app.amqp.as_task_v2(str(uuid.uuid4()), RUN_JOB_TASK, args=[job_id], argsrepr=f"['{job_id}']",
                               kwargsrepr="{}", create_sent_event=bool(app.conf.task_send_sent_event))


def redis_message(app: Celery, queue_name: str, job_id: str) -> str:
    """The list element kombu's Redis transport stores when ``rff.run_job([job_id])`` is published to
    ``queue_name`` through the anonymous exchange (``Producer.publish`` → ``Channel.prepare_message`` →
    ``basic_publish`` → ``_put``): the JSON body base64-encoded, the task's headers, its properties with the
    delivery info, priority 0 (the queue's own key) and a fresh delivery tag."""
    return _redis_envelope(_task_message(app, job_id), queue_name)


def _redis_envelope(message: Any, queue_name: str) -> str:
    properties = {**message.properties, "delivery_mode": 2,
                  "delivery_info": {"exchange": "", "routing_key": queue_name}, "priority": 0,
                  "body_encoding": "base64", "delivery_tag": str(uuid.uuid4())}
    body = base64.b64encode(json.dumps(message.body).encode()).decode()
    return json.dumps({"body": body, "content-encoding": "utf-8", "content-type": "application/json",
                       "headers": message.headers, "properties": properties})


_EVENT_EXCHANGE = "celeryev"


def redis_task_sent_event(app: Celery, url: str, queue_name: str, message: Any) -> tuple[str, str]:
    """``(channel, payload)`` of the PUBLISH by which Celery's event dispatcher announces ``message`` (a task
    message of :func:`_task_message`) on a Redis broker: the event exchange is a fanout there, published to the
    topic ``/<db>.celeryev/task.sent`` (kombu's ``fanout_prefix`` and ``fanout_patterns``, both on by default),
    as a transient message with the dispatcher's ``hostname`` header and fields (``hostname``, ``utcoffset``,
    ``pid``, Lamport ``clock``, ``timestamp``, ``type``) and ``send_task``'s (``queue``, ``exchange``,
    ``routing_key``)."""
    from celery.events.event import Event
    from celery.utils.nodenames import anon_nodename
    from celery.utils.time import utcoffset

    hostname = anon_nodename()
    fields = {**message.sent_event, "queue": queue_name, "exchange": "", "routing_key": queue_name}
    event = Event("task-sent", hostname=hostname, utcoffset=utcoffset(), pid=os.getpid(),
                  clock=app.clock.forward(), **fields)
    body = base64.b64encode(json.dumps(event).encode()).decode()
    payload = json.dumps({"body": body, "content-encoding": "utf-8", "content-type": "application/json",
                          "headers": {"hostname": hostname},
                          "properties": {"delivery_mode": 1, "delivery_info": {"exchange": _EVENT_EXCHANGE,
                                                                               "routing_key": "task.sent"},
                                         "priority": 0, "body_encoding": "base64",
                                         "delivery_tag": str(uuid.uuid4())}})
    return f"/{_redis_db(url)}.{_EVENT_EXCHANGE}/task.sent", payload


def _redis_db(url: str) -> int:
    import redis

    return int(redis.connection.parse_url(url).get("db", 0))


_SEND_TIMEOUT_S = 5.0
"""Connect and socket timeout of the Redis client that sends job messages (a hung broker must not hold the
intake longer)."""

_redis_clients: dict[tuple[int, str], Any] = {}


def _redis_client(url: str) -> Any:
    """This process's client for ``url`` (redis-py keeps a connection pool per client; rebuilt after fork)."""
    key = (os.getpid(), url)
    client = _redis_clients.get(key)
    if client is None:
        import redis

        with _lock:
            client = _redis_clients.setdefault(key, redis.Redis.from_url(
                url, socket_connect_timeout=_SEND_TIMEOUT_S, socket_timeout=_SEND_TIMEOUT_S))
    return client


def _publish(app: Celery, prod: Any, queue: Any, job_id: str, *, declare: bool, retry: bool) -> None:
    message = _task_message(app, job_id)
    prod.publish(message.body, exchange="", routing_key=queue.name, serializer="json", headers=message.headers,
                 declare=[queue] if declare else [], delivery_mode=2, retry=retry, retry_policy=_RETRY_POLICY,
                 **message.properties)


def one_by_one(enqueue: Enqueue) -> EnqueueMany:
    """An :data:`EnqueueMany` calling ``enqueue`` for each job (what a test's single-job recorder becomes)."""

    def many(settings: Settings, job_ids: Sequence[str]) -> dict[str, Exception]:
        failed: dict[str, Exception] = {}
        for job_id in job_ids:
            try:
                enqueue(settings, job_id)
            except Exception as exc:
                failed[job_id] = exc
        return failed

    return many
