"""The sweeper as a plain function on PostgreSQL + Redis db 15: lost messages re-sent (with backoff), expired
leases requeued, poison jobs failed, live work left alone, and a broker failure does not lose the recovery."""

from __future__ import annotations

import base64
import json
from datetime import timedelta

import pytest
import redis
from sqlalchemy import select
from worker_harness import add_unlearn_job, job_row, seed, worker_settings

from service.db import session_scope
from service.models import AuditEvent, Job, utcnow
from worker.sweeper import sweep


def _queued_job_ids(redis_url: str, queue: str) -> list[str]:
    """Job IDs of the ``rff.run_job`` messages waiting in ``queue`` (kombu's Redis list of JSON envelopes)."""
    client = redis.Redis.from_url(redis_url)
    try:
        out = []
        for raw in client.lrange(queue, 0, -1):
            envelope = json.loads(raw)
            assert envelope["headers"]["task"] == "rff.run_job"
            args, _kwargs, _embed = json.loads(base64.b64decode(envelope["body"]))
            out.append(args[0])
        return sorted(out)
    finally:
        client.close()


def _set(settings, job_id: str, **fields) -> None:  # type: ignore[no-untyped-def]
    with session_scope(settings) as s:
        job = s.get(Job, job_id)
        for k, v in fields.items():
            setattr(job, k, v)


def _recoveries(settings, job_id: str) -> list[dict]:  # type: ignore[no-untyped-def]
    with session_scope(settings) as s:
        return [e.payload for e in s.execute(select(AuditEvent).where(
            AuditEvent.job_id == job_id, AuditEvent.event_type == "job.recovered").order_by(AuditEvent.seq)).scalars()]


@pytest.fixture
def settings(pg_settings):  # type: ignore[no-untyped-def]
    return worker_settings(pg_settings, enqueue_grace_s=60, max_attempts=3)


def test_lost_messages_are_resent_with_backoff(settings, redis_url: str) -> None:  # type: ignore[no-untyped-def]
    seeded = seed(settings, with_model_version=False)
    now = utcnow()
    _, stale = add_unlearn_job(settings, seeded, ["traj-00"])
    _, never = add_unlearn_job(settings, seeded, ["traj-01"], enqueued=False)
    _, fresh = add_unlearn_job(settings, seeded, ["traj-02"])
    _set(settings, stale, enqueued_at=now - timedelta(seconds=120))
    _set(settings, never, created_at=now - timedelta(seconds=120))  # the API's enqueue failed after its commit

    fresh_enqueued = job_row(settings, fresh).enqueued_at
    report = sweep(settings, now=now)
    assert sorted(report.message_lost) == sorted([stale, never]) and not report.lease_expired
    assert _queued_job_ids(redis_url, settings.long_queue) == sorted([stale, never])
    assert job_row(settings, stale).enqueued_at == now and job_row(settings, never).enqueued_at == now
    assert job_row(settings, fresh).enqueued_at == fresh_enqueued  # within its grace period: untouched
    assert [p["reason"] for p in _recoveries(settings, stale)] == ["message_lost"]
    assert _recoveries(settings, fresh) == []

    # the second re-send of the same job waits twice the grace period: 1.5 × grace is not enough, 2.5 × is
    assert sweep(settings, now=now + timedelta(seconds=90)).message_lost == [fresh]
    report = sweep(settings, now=now + timedelta(seconds=150))
    assert sorted(report.message_lost) == sorted([stale, never])
    assert [p["resend"] for p in _recoveries(settings, stale)] == [1, 2]


def test_expired_leases_are_requeued_and_poison_jobs_failed(settings, redis_url: str) -> None:  # type: ignore[no-untyped-def]
    seeded = seed(settings, with_model_version=False)
    now = utcnow()
    ids = {name: add_unlearn_job(settings, seeded, [f"traj-0{i}"])[1]
           for i, name in enumerate(("crashed", "merged", "poison", "alive"))}
    common = {"status": "running", "lease_expires_at": now - timedelta(seconds=1), "phase": "unlearning"}
    _set(settings, ids["crashed"], attempts=1, lease_owner="dead:1:a", **common)
    _set(settings, ids["merged"], attempts=1, lease_owner="dead:1:a", merged_into_job_id=ids["crashed"], **common)
    _set(settings, ids["poison"], attempts=3, lease_owner="dead:2:b", **common)
    _set(settings, ids["alive"], attempts=1, lease_owner="live:3:c", status="running",
         lease_expires_at=now + timedelta(seconds=30))

    report = sweep(settings, now=now)
    assert sorted(report.lease_expired) == sorted([ids["crashed"], ids["merged"]])
    assert report.poisoned == [ids["poison"]] and report.message_lost == []
    assert report.as_dict()["counts"] == {"message_lost": 0, "lease_expired": 2, "poisoned": 1, "enqueue_failed": 0,
                                         "blobs_collected": 0}
    for name in ("crashed", "merged"):
        job = job_row(settings, ids[name])
        assert (job.status, job.phase, job.lease_owner, job.lease_expires_at, job.merged_into_job_id) == (
            "pending", "requeued", None, None, None)
        assert job.attempts == 1 and job.enqueued_at == now
        [payload] = _recoveries(settings, ids[name])
        assert payload["reason"] == "lease_expired" and payload["previous_lease_owner"] == "dead:1:a"
    assert _queued_job_ids(redis_url, settings.long_queue) == sorted([ids["crashed"], ids["merged"]])
    poison = job_row(settings, ids["poison"])
    assert poison.status == "failed" and poison.error["type"] == "/problems/job-lease-expired"
    assert poison.error["attempts"] == 3 and poison.finished_at == now
    alive = job_row(settings, ids["alive"])
    assert alive.status == "running" and alive.lease_owner == "live:3:c"


def test_a_broker_failure_keeps_the_recovery_for_the_next_sweep(settings) -> None:  # type: ignore[no-untyped-def]
    seeded = seed(settings, with_model_version=False)
    now = utcnow()
    _, job_id = add_unlearn_job(settings, seeded, ["traj-00"])
    _set(settings, job_id, status="running", attempts=1, lease_owner="dead:1:a",
         lease_expires_at=now - timedelta(seconds=1))

    def broken(_settings, _job_id: str) -> None:  # type: ignore[no-untyped-def]
        raise ConnectionError("broker down")

    report = sweep(settings, now=now, enqueue=broken)
    assert report.lease_expired == [job_id] and report.enqueue_failed == [job_id]
    job = job_row(settings, job_id)
    assert job.status == "pending" and job.enqueued_at == now  # committed: a lost message after the grace period
    resent = []
    later = sweep(settings, now=now + timedelta(seconds=settings.enqueue_grace_s + 1),
                  enqueue=lambda _s, j: resent.append(j))
    assert later.message_lost == [job_id] and resent == [job_id]
