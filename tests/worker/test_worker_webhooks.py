"""Status callbacks sent by the worker side: a real Celery worker (beat on) runs a deletion job and its dispatcher
POSTs the request's status changes to a receiver on 127.0.0.1, signed (verified with ``standardwebhooks``); a worker
SIGKILLed right after the result commit, before anything was sent, leaves the event in the outbox, and the next
worker delivers it."""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import select
from standardwebhooks import Webhook
from webhook_receiver import Received, receiver
from worker_harness import (
    WorkerProcess,
    add_unlearn_job,
    job_row,
    seed,
    unlearn_config,
    wait_for,
    worker_settings,
)

from service.db import session_scope
from service.models import DeletionRequest, WebhookDelivery, WebhookEvent
from service.notify.signing import request_secret
from service.queue import enqueue_job
from service.settings import Settings

FAST = unlearn_config({"steps": 1}, audit=False)


def _settings(pg_settings: Settings) -> Settings:
    return worker_settings(pg_settings, webhooks_development=True, webhook_dispatch_interval_s=0.5,
                           webhook_backoff_base_s=0.5, webhook_timeout_s=5.0)


def _job_with_callback(settings: Settings, url: str) -> tuple[str, str]:
    seeded = seed(settings)
    request_id, job_id = add_unlearn_job(settings, seeded, ["traj-01"], config=FAST, method="finetune")
    with session_scope(settings) as s:
        s.get(DeletionRequest, request_id).status_callback_urls = [url]
    return request_id, job_id


def _statuses(got: list[Received], secret: str) -> list[str]:
    return [Webhook(secret).verify(g.body, g.headers)["data"]["status"] for g in got]


def test_worker_sends_each_status_change_signed(pg_settings: Settings, tmp_path: Path) -> None:
    settings = _settings(pg_settings)
    with receiver() as rec:
        request_id, job_id = _job_with_callback(settings, rec.url)
        worker = WorkerProcess(settings, tmp_path, beat=True).start()
        try:
            enqueue_job(settings, job_id)
            secret = request_secret(settings, request_id)
            wait_for(lambda: "succeeded" in _statuses(rec.snapshot(), secret), what="the 'succeeded' callback",
                     on_timeout=worker.log_tail)
        finally:
            worker.stop()
        got = rec.snapshot()
    assert job_row(settings, job_id).status == "succeeded"
    assert _statuses(got, secret) == ["running", "succeeded"]
    assert len({g.headers["webhook-id"] for g in got}) == 2  # one event per change
    with session_scope(settings) as s:
        assert {d.status for d in s.execute(select(WebhookDelivery).where(
            WebhookDelivery.request_id == request_id)).scalars()} == {"delivered"}


def test_kill_between_status_commit_and_send_still_delivers_after_restart(pg_settings: Settings,
                                                                          tmp_path: Path) -> None:
    settings = _settings(pg_settings)
    marker = tmp_path / "committed"
    with receiver() as rec:
        request_id, job_id = _job_with_callback(settings, rec.url)
        secret = request_secret(settings, request_id)
        # No beat: nothing sends callbacks while the first worker lives but its start-up round.
        first = WorkerProcess(settings, tmp_path, name="doomed", env={"RFF_TEST_PAUSE_AFTER_COMMIT": str(marker)})
        first.start()
        try:
            enqueue_job(settings, job_id)
            wait_for(marker.exists, what="the result commit", on_timeout=first.log_tail)
            first.kill()  # SIGKILL right after the commit that made the request succeed
        finally:
            first.stop()
        assert job_row(settings, job_id).status == "succeeded"
        assert "succeeded" not in _statuses(rec.snapshot(), secret)
        with session_scope(settings) as s:
            event = s.execute(select(WebhookEvent).where(WebhookEvent.request_id == request_id,
                                                         WebhookEvent.status == "succeeded")).scalar_one()
            pending = s.execute(select(WebhookDelivery).where(WebhookDelivery.event_id == event.id)).scalar_one()
            assert pending.status == "pending" and pending.attempts == 0
            event_id = event.id
        second = WorkerProcess(settings, tmp_path, name="after").start()  # its start-up round sends what is due
        try:
            wait_for(lambda: "succeeded" in _statuses(rec.snapshot(), secret),
                     what="the 'succeeded' callback after the restart", on_timeout=second.log_tail)
        finally:
            second.stop()
        got = [g for g in rec.snapshot() if g.headers["webhook-id"] == event_id]
    assert len(got) == 1 and _statuses(got, secret) == ["succeeded"]
