"""Celery task events are on, so Flower and ``celery events`` show jobs without being switched on by hand: the
configs say so, and on the real Redis a Celery event receiver sees the API's ``task-sent`` (the lean LPUSH path
publishes it itself) and a real worker's ``task-received`` / ``task-started`` / ``task-succeeded`` for one job."""

from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path
from typing import Any

import redis
from celery import Celery
from worker_harness import WorkerProcess, wait_for, worker_settings

from service.queue import celery_config, enqueue_jobs
from service.settings import Settings
from worker.app import consumer_config


def test_configs_turn_task_events_on(tmp_path: Path) -> None:
    for broker in ("redis://127.0.0.1:6379/6", None):
        settings = Settings(env="test", data_dir=tmp_path, broker_url=broker)
        assert celery_config(settings)["task_send_sent_event"] is True
        config = consumer_config(settings)
        assert config["worker_send_task_events"] is True and config["task_send_sent_event"] is True
    off = consumer_config(Settings(env="test", data_dir=tmp_path, task_events=False))
    assert off["worker_send_task_events"] is False and off["task_send_sent_event"] is False


class _Events:
    """A Celery event receiver (what Flower runs) on its own thread, recording every event."""

    def __init__(self, broker_url: str) -> None:
        self.app = Celery("events-test", broker=broker_url, set_as_current=False)
        self.seen: list[dict[str, Any]] = []
        self._receiver: Any = None
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        with self.app.connection_for_read() as conn:
            self._receiver = self.app.events.Receiver(conn, handlers={"*": self.seen.append})
            self._receiver.capture(limit=None, timeout=None, wakeup=False)

    def __enter__(self) -> _Events:
        client = redis.Redis.from_url(self.app.conf.broker_url)
        before = client.execute_command("PUBSUB", "NUMPAT")
        self._thread.start()
        wait_for(lambda: client.execute_command("PUBSUB", "NUMPAT") > before, timeout=30,
                 what="the event receiver to subscribe")
        client.close()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._receiver is not None:
            self._receiver.should_stop = True
        self._thread.join(10)

    def of(self, task_id: str) -> list[str]:
        return [e["type"] for e in list(self.seen) if e.get("uuid") == task_id]


def test_an_event_receiver_sees_the_job_sent_and_run(pg_settings: Settings, tmp_path: Path) -> None:
    settings = worker_settings(pg_settings)
    job_id = str(uuid.uuid4())  # no such job: the worker skips it, which is enough to see its events
    with _Events(settings.resolved_broker_url) as events:
        assert enqueue_jobs(settings, [job_id]) == {}
        sent = wait_for(lambda: [e for e in list(events.seen) if e["type"] == "task-sent"], timeout=30,
                        what="a task-sent event")
        assert len(sent) == 1 and sent[0]["name"] == "rff.run_job" and sent[0]["args"] == f"['{job_id}']"
        assert sent[0]["queue"] == settings.long_queue and sent[0]["hostname"] and sent[0]["clock"] >= 0
        task_id = sent[0]["uuid"]
        worker = WorkerProcess(settings, tmp_path).start()
        try:
            wait_for(lambda: "task-succeeded" in events.of(task_id), timeout=120, what="task-succeeded",
                     on_timeout=worker.log_tail)
        finally:
            worker.stop()
        types = events.of(task_id)
        assert types[:1] == ["task-sent"]
        assert {"task-received", "task-started", "task-succeeded"} <= set(types)
        assert time.time() - sent[0]["timestamp"] < 300
