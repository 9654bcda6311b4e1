"""Deletion requests taken in batches (service.api.intake) on real PostgreSQL: one batch mixes accepted,
refused, replayed and conflicting requests and each gets its own answer; the lookups are made once per batch;
a request that breaks the batch's transaction fails alone and releases its key; over HTTP, concurrent POSTs
share batches and every one is answered."""

from __future__ import annotations

import threading
import uuid

import pytest
from sqlalchemy import event, func, select
from test_api_support import add_model, make_client, make_tenant, module_database, upload_npz

from service import idempotency
from service.api import intake
from service.api.intake import ROUTE, Accepted, Intake, accept_batch, newly_accepted
from service.api.schemas import DeletionRequestCreate
from service.audit_log import on_queued
from service.auth import authenticate
from service.db import get_engine, session_scope
from service.models import DeletionRequest, IdempotencyKey, Job
from service.problems import ProblemError

IDS = [f"u{i}/ep0" for i in range(12)]


@pytest.fixture(scope="module")
def db(pg_template, tmp_path_factory):  # type: ignore[no-untyped-def]
    with module_database(pg_template, tmp_path_factory.mktemp("intake")) as settings:
        yield settings


@pytest.fixture
def env(db, tmp_path):  # type: ignore[no-untyped-def]
    client, recorder = make_client(db)
    tenant = make_tenant(db)
    ds = upload_npz(client, tenant, tmp_path, "ds", IDS)
    model_id, version_id = add_model(db, tenant, "m1", ds["latest_version"]["id"], tmp_path)
    with get_engine(db).connect() as conn:
        principal = authenticate(conn, db, tenant.keys["requester"])
    return {"settings": db, "client": client, "recorder": recorder, "tenant": tenant, "principal": principal,
            "model_id": model_id, "version_id": version_id}


def _item(env, ids: list[str], key: str | None = None, reason: str = "erase") -> Intake:  # type: ignore[no-untyped-def]
    body = DeletionRequestCreate(trajectory_ids=ids, reason=reason)
    fp = "" if key is None else idempotency.fingerprint(ROUTE, body.model_dump(mode="json", exclude_unset=True))
    return Intake(principal=env["principal"], body=body, key=key, instance="/v1/deletion-requests", fingerprint=fp)


def _requests(env) -> int:  # type: ignore[no-untyped-def]
    with session_scope(env["settings"]) as s:
        return int(s.execute(select(func.count()).select_from(DeletionRequest).where(
            DeletionRequest.tenant_id == env["tenant"].id)).scalar_one())


def test_one_batch_gives_each_request_its_own_answer(env) -> None:  # type: ignore[no-untyped-def]
    settings = env["settings"]
    earlier = accept_batch(settings, [_item(env, [IDS[0]], key="k-earlier")])[0]
    assert isinstance(earlier, Accepted) and not earlier.replayed
    before = _requests(env)
    items = [
        _item(env, [IDS[1], IDS[2]]),                    # accepted
        _item(env, ["nobody/ep9"], key="k-unknown"),     # refused: unknown ID (stored under its key)
        _item(env, [IDS[3]], key="k-dup"),               # accepted
        _item(env, [IDS[3]], key="k-dup"),               # the same again in the same batch, first in flight: 409
        _item(env, [IDS[0]], key="k-earlier"),           # replay of the earlier answer
        _item(env, [IDS[5]], key="k-earlier", reason="another body"),  # same key, other body: 422
    ]
    outcomes = accept_batch(settings, items)
    assert isinstance(outcomes[0], Accepted) and outcomes[0].response.status == 202
    assert isinstance(outcomes[1], ProblemError) and outcomes[1].slug == "unknown-trajectories"
    assert isinstance(outcomes[2], Accepted) and outcomes[2].response.status == 202
    assert isinstance(outcomes[3], ProblemError) and outcomes[3].status == 409
    assert isinstance(outcomes[4], Accepted) and outcomes[4].replayed
    assert outcomes[4].response.body == earlier.response.body and outcomes[4].jobs == []
    assert isinstance(outcomes[5], ProblemError) and outcomes[5].status == 422
    assert _requests(env) == before + 2  # only the two accepted ones were written
    # Only they have jobs to enqueue; the replay enqueues nothing.
    assert [[j.id for j in a.jobs] for a in newly_accepted(outcomes)] == [[j.id for j in o.jobs]
                                                                          for o in (outcomes[0], outcomes[2])]
    with session_scope(settings) as s:
        stored = {r.key: r for r in s.execute(select(IdempotencyKey).where(
            IdempotencyKey.tenant_id == env["tenant"].id)).scalars()}
    assert stored["k-unknown"].completed and stored["k-unknown"].response_status == 422
    assert stored["k-dup"].completed and stored["k-dup"].response_body == outcomes[2].response.body
    # The stored problem replays identically.
    again = accept_batch(settings, [_item(env, ["nobody/ep9"], key="k-unknown")])[0]
    assert isinstance(again, Accepted) and again.replayed and again.response.status == 422


def _statements(settings, items) -> list[str]:  # type: ignore[no-untyped-def]
    sent: list[str] = []

    def on_execute(_conn, _cursor, statement, *_args) -> None:  # type: ignore[no-untyped-def]
        sent.append(statement)

    engine = get_engine(settings)
    event.listen(engine, "before_cursor_execute", on_execute)
    try:
        outcomes = accept_batch(settings, items)
    finally:
        event.remove(engine, "before_cursor_execute", on_execute)
    assert all(isinstance(o, Accepted) for o in outcomes)
    return sent


def test_the_lookups_and_writes_are_made_once_per_batch(env) -> None:  # type: ignore[no-untyped-def]
    one = _statements(env["settings"], [_item(env, [IDS[6]], key=uuid.uuid4().hex)])
    ten = _statements(env["settings"], [_item(env, [i], key=uuid.uuid4().hex) for i in IDS[7:12] + IDS[7:12]])
    assert ten == one  # the same statements whatever the batch size
    # The batch's rows, its audit events (to the outbox) and the keyed requests' answers go in one statement:
    # the batch runs without a transaction, so that statement alone makes it atomic.
    (writes,) = [sql for sql in ten if "INSERT INTO deletion_requests " in sql]
    assert all(f"INSERT INTO {table} " in writes for table in ("deletion_request_trajectories", "jobs", "audit_outbox"))
    assert "UPDATE idempotency_keys SET completed" in writes
    writing = [sql for sql in ten if sql.lstrip().upper().startswith(("INSERT", "UPDATE", "DELETE", "WITH"))]
    assert writing == [ten[0], writes] and ten[0].startswith("INSERT INTO idempotency_keys ")  # the claim, first


def test_the_chainer_is_woken_once_the_batch_and_its_events_are_committed(env) -> None:  # type: ignore[no-untyped-def]
    woken: list[int] = []
    stop = on_queued(lambda: woken.append(_requests(env)))  # what a woken chainer would see committed
    try:
        before = _requests(env)
        outcomes = accept_batch(env["settings"], [_item(env, [IDS[6]]), _item(env, [IDS[7]])])
    finally:
        stop()
    assert all(isinstance(o, Accepted) for o in outcomes)
    assert woken == [before + 2]


def test_a_request_that_breaks_the_transaction_fails_alone_and_releases_its_key(env, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    write = intake._write

    def flaky(session, rows, principal, body, *args):  # type: ignore[no-untyped-def]
        if body.reason == "poison":
            raise RuntimeError("disk on fire")
        return write(session, rows, principal, body, *args)

    monkeypatch.setattr(intake, "_write", flaky)
    before = _requests(env)
    outcomes = accept_batch(env["settings"], [_item(env, [IDS[8]], key="k-ok"),
                                              _item(env, [IDS[9]], key="k-poison", reason="poison")])
    assert isinstance(outcomes[0], Accepted)
    assert isinstance(outcomes[1], RuntimeError)
    assert _requests(env) == before + 1
    with session_scope(env["settings"]) as s:
        keys = set(s.execute(select(IdempotencyKey.key).where(IdempotencyKey.tenant_id == env["tenant"].id))
                   .scalars())
    assert "k-ok" in keys and "k-poison" not in keys  # released: a retry with the same key runs again


def test_concurrent_posts_share_batches_and_are_all_answered(env) -> None:  # type: ignore[no-untyped-def]
    client, headers = env["client"], env["tenant"].headers("requester")
    answers: list[int] = []

    def post(i: int) -> None:
        r = client.post("/v1/deletion-requests", json={"trajectory_ids": [IDS[i % len(IDS)]], "reason": "r"},
                        headers={**headers, "Idempotency-Key": f"c-{i}"})
        answers.append(r.status_code)

    threads = [threading.Thread(target=post, args=(i,)) for i in range(24)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert answers == [202] * 24
    runner = client.app.state.rff.intake
    assert runner.items == 24
    with session_scope(env["settings"]) as s:
        jobs = s.execute(select(func.count()).select_from(Job).where(Job.tenant_id == env["tenant"].id)).scalar_one()
    sent = env["recorder"].sent
    assert jobs == 24 and len(sent) == 24 and len(set(sent)) == 24  # each job sent once


def test_claim_many_claims_each_key_once_on_sqlite_too(sqlite_settings) -> None:  # type: ignore[no-untyped-def]
    from service.models import Tenant
    from service.serve import migrate

    migrate(sqlite_settings)
    with session_scope(sqlite_settings) as s:
        tenant = Tenant(name="solo")
        s.add(tenant)
        s.flush()
        tid = tenant.id
    first = idempotency.claim_many(sqlite_settings, [(tid, "a", ROUTE, "f"), (tid, "b", ROUTE, "f"),
                                                     (tid, "a", ROUTE, "f")])
    assert first == {(tid, "a"), (tid, "b")}  # the repeat in the same call is not claimed twice
    assert idempotency.claim_many(sqlite_settings, [(tid, "a", ROUTE, "f"), (tid, "c", ROUTE, "f")]) == {(tid, "c")}
