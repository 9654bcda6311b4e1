"""The utility gate, enforced: a run whose return falls below the share is held, and an operator decides.

Real PostgreSQL (and SQLite for the cumulative gate), the real job pipeline in this process (``run_job``: claim,
compute with the tiny fixtures, result transaction) and the real API for the decision. What is injected is only
the *returns* of the before/after evaluations (rolling HalfCheetah out is too slow for a unit test): the
computed output's ``evaluations`` are replaced by per-episode returns chosen here, so the gate itself
(``worker.gate`` → ``rff_core.audit.verdict.utility_gate``) runs for real on them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any

import pytest
from sqlalchemy import select
from worker_harness import (
    TINY_RFF,
    Seeded,
    add_unlearn_job,
    job_row,
    seed,
    store_blobs,
    unlearn_config,
    worker_settings,
)

from service.api.app import create_app
from service.auth import create_api_key
from service.db import session_scope
from service.lineage import collect_garbage, referenced_blobs
from service.models import (
    AuditEvent,
    AuditOutbox,
    Certificate,
    DatasetVersion,
    Evaluation,
    Job,
    ModelAlias,
    ModelVersion,
    Trajectory,
    TrajectoryStatus,
)
from service.settings import Settings
from service.storage import ArtifactStore
from worker import runner
from worker.claim import claim_job
from worker.runner import run_job

GOOD = [10.0, 10.2, 9.8]
LOW = [2.0, 2.1, 1.9]


def _metrics(returns: list[float]) -> dict[str, Any]:
    return {"suite": "locomotion", "episodes": len(returns), "mean_return": sum(returns) / len(returns),
            "episode_returns": list(returns), "episode_normalized": None}


class Returns:
    """Queued (before, after) per-episode returns that the next computed runs report as their evaluations."""

    def __init__(self) -> None:
        self.queue: list[tuple[list[float], list[float]]] = []

    def push(self, before: list[float], after: list[float]) -> None:
        self.queue.append((before, after))


@pytest.fixture
def returns(monkeypatch: pytest.MonkeyPatch) -> Iterator[Returns]:
    injected = Returns()
    compute = runner._compute_unlearn

    def with_returns(*args: Any, **kwargs: Any) -> Any:
        output = compute(*args, **kwargs)
        if not injected.queue:
            return output
        before, after = injected.queue.pop(0)
        return dataclasses.replace(output, evaluations=[{"subject": "before", "metrics": _metrics(before)},
                                                        {"subject": "after", "metrics": _metrics(after)}])

    monkeypatch.setattr(runner, "_compute_unlearn", with_returns)
    yield injected
    assert not injected.queue, "a queued evaluation was not used"


def _operator(settings: Settings, seeded: Seeded) -> tuple[str, str, str]:
    """(operator key, its id, a requester-only key) of the seeded tenant."""
    with session_scope(settings) as s:
        row, key = create_api_key(s, settings, tenant_id=seeded.tenant_id, name="op", scopes=["operator"],
                                  actor="test")
        _, requester = create_api_key(s, settings, tenant_id=seeded.tenant_id, name="rq", scopes=["requester"],
                                      actor="test")
        return key, row.id, requester


def _client(settings: Settings) -> tuple[Any, list[str]]:
    from fastapi.testclient import TestClient

    sent: list[str] = []
    return TestClient(create_app(settings, enqueue=lambda _s, job_id: sent.append(job_id)),
                      raise_server_exceptions=False), sent


def _auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def _aliases(settings: Settings, model_id: str) -> dict[str, str]:
    with session_scope(settings) as s:
        return {a.alias: a.model_version_id for a in s.execute(select(ModelAlias).where(
            ModelAlias.model_id == model_id)).scalars()}


def _version(settings: Settings, version_id: str) -> ModelVersion:
    with session_scope(settings) as s:
        row = s.get(ModelVersion, version_id)
        assert row is not None
        s.expunge(row)
        return row


def _certificates(settings: Settings, request_id: str) -> list[Certificate]:
    with session_scope(settings) as s:
        rows = list(s.execute(select(Certificate).where(Certificate.deletion_request_id == request_id)).scalars())
        for r in rows:
            s.expunge(r)
        return rows


def _trajectory(settings: Settings, seeded: Seeded, key_of: str) -> Trajectory:
    from service.security import trajectory_key

    with session_scope(settings) as s:
        row = s.execute(select(Trajectory).where(Trajectory.dataset_id == seeded.dataset_id, Trajectory.id_key ==
                                                 trajectory_key(settings.secret_key, seeded.dataset_id, key_of))
                        ).scalar_one()
        s.expunge(row)
        return row


def _events(settings: Settings, event_type: str) -> list[dict[str, Any]]:
    with session_scope(settings) as s:
        rows = [*s.execute(select(AuditEvent).where(AuditEvent.event_type == event_type)).scalars(),
                *s.execute(select(AuditOutbox).where(AuditOutbox.event_type == event_type)).scalars()]
        return [{"actor": r.actor, "job_id": r.job_id, "payload": r.payload} for r in rows]


@pytest.fixture(params=["postgresql", "sqlite"])
def settings(request: pytest.FixtureRequest) -> Settings:
    return worker_settings(request.getfixturevalue("pg_settings" if request.param == "postgresql"
                                                   else "sqlite_settings"))


def test_a_utility_loss_is_held_and_an_accept_makes_it_live(settings: Settings, returns: Returns) -> None:
    seeded = seed(settings)
    base_id = seeded.model_version_id
    assert base_id is not None
    operator, operator_id, requester = _operator(settings, seeded)
    client, sent = _client(settings)
    base_bundle = _version(settings, base_id).bundle

    returns.push(GOOD, LOW)
    request_id, job_id = add_unlearn_job(settings, seeded, ["traj-00"])
    outcome = run_job(settings, job_id)
    assert outcome.action == "succeeded", outcome  # the run itself completed; its result is held
    job = job_row(settings, job_id)
    assert job.status == "needs_attention" and job.finished_at is None
    attention = job.attention or {}
    assert attention["reason"] == "utility_loss"
    gate = attention["utility_gate"]
    assert gate["hold"] is True and gate["flagged_against"] == ["base"]
    assert gate["base"]["status"] == "utility_loss" and gate["base"]["share"] == pytest.approx(0.9)
    assert gate["base"]["contrast"]["high"] < 0 < gate["base"]["mean_after"] < gate["base"]["mean_before"]
    assert gate["original"] is None  # the base is the original: one comparison
    held_id = attention["held_version_id"]
    held = _version(settings, held_id)
    assert held.status == "held" and held.parent_version_id == base_id and held.dataset_version_id is None

    # Not live: the aliases stay on the base, its weights and data stay, the trajectory is not purged, no
    # certificate.
    assert _aliases(settings, seeded.model_id) == {"production": base_id}
    assert _version(settings, base_id).bundle == base_bundle
    with session_scope(settings) as s:
        assert s.get(DatasetVersion, seeded.dataset_version_id).bundle is not None  # type: ignore[union-attr]
        assert s.execute(select(DatasetVersion).where(DatasetVersion.dataset_id == seeded.dataset_id)).all() \
            .__len__() == 1
    row = _trajectory(settings, seeded, "traj-00")
    assert row.status == TrajectoryStatus.ACTIVE and row.external_id == "traj-00" and row.deleted_in_version_id is None
    assert _certificates(settings, request_id) == []

    # The API shows the numbers and what the operator can do.
    r = client.get(f"/v1/jobs/{job_id}", headers=_auth(operator))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "needs_attention" and body["links"]["decision"] == f"/v1/jobs/{job_id}/decision"
    assert {a["action"] for a in body["attention"]["actions"]} == {"accept", "retry"}
    assert body["attention"]["utility_gate"]["base"]["contrast"]["low"] < body["attention"]["utility_gate"]["base"][
        "contrast"]["high"]
    r = client.get(f"/v1/deletion-requests/{request_id}", headers=_auth(operator))
    assert r.json()["status"] == "needs_attention"
    assert r.json()["attention"][0]["utility_gate"]["base"]["status"] == "utility_loss"
    r = client.get(f"/v1/models/{seeded.model_id}", headers=_auth(operator))
    assert r.json()["latest_version"]["id"] == base_id
    r = client.put(f"/v1/models/{seeded.model_id}/aliases/production", headers=_auth(operator),
                   json={"version_id": held_id})
    assert r.status_code == 409 and r.json()["type"].endswith("/version-held")

    # A new request on the model while the decision is pending waits; it never starts from the held version.
    returns.push(LOW, [1.95, 2.05, 1.9])  # for this later request: fine against its base, not against the original
    waiting_request, waiting = add_unlearn_job(settings, seeded, ["traj-01"], config=unlearn_config(
        {**TINY_RFF, "steps": 3}))
    claim = claim_job(settings, waiting, "test:1:w")
    assert claim.action == "defer" and "held" in claim.reason
    assert job_row(settings, waiting).status == "pending" and job_row(settings, waiting).base_version_id is None

    # Bad decisions: wrong scope, a body that does not fit, a job that awaits none.
    url = f"/v1/jobs/{job_id}/decision"
    assert client.post(url, headers=_auth(requester), json={"action": "accept"}).status_code == 403
    r = client.post(url, headers=_auth(operator), json={"action": "accept", "method": "finetune"})
    assert r.status_code == 422 and r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["type"].endswith("/decision-body-mismatch")
    r = client.post(f"/v1/jobs/{waiting}/decision", headers=_auth(operator), json={"action": "accept"})
    assert r.status_code == 409 and r.json()["type"].endswith("/job-not-awaiting-decision")

    r = client.post(url, headers=_auth(operator), json={"action": "accept", "note": "utility acceptable here"})
    assert r.status_code == 202, r.text
    assert r.headers["location"] == f"/v1/jobs/{job_id}" and sent[-1] == job_id
    assert client.post(url, headers=_auth(operator), json={"action": "accept"}).status_code == 409
    r = client.delete(f"/v1/jobs/{job_id}", headers=_auth(operator))  # pending until applied, but not cancellable
    assert r.status_code == 409 and job_row(settings, job_id).phase == "accepted"
    decisions = _events(settings, "job.decision")
    assert [(e["actor"], e["payload"]["action"]) for e in decisions] == [(f"key:{operator_id}", "accept")]
    assert decisions[0]["payload"]["utility_gate"]["base"]["status"] == "utility_loss"
    assert _aliases(settings, seeded.model_id) == {"production": base_id}  # applied by the worker, not the API

    outcome = run_job(settings, job_id)
    assert outcome.action == "succeeded" and outcome.output_version_id == held_id
    job = job_row(settings, job_id)
    assert job.status == "succeeded" and job.output_version_id == held_id
    assert _aliases(settings, seeded.model_id) == {"production": held_id}
    assert _version(settings, held_id).status == "ready"
    assert _version(settings, base_id).bundle == {}  # purged as a normal success would
    row = _trajectory(settings, seeded, "traj-00")
    assert row.status == TrajectoryStatus.DELETED and row.external_id is None
    (certificate,) = _certificates(settings, request_id)
    acceptance = certificate.body["acceptance"]
    assert acceptance["accepted_by_key_id"] == operator_id and acceptance["note"] == "utility acceptable here"
    assert acceptance["utility_gate"]["base"]["status"] == "utility_loss" and acceptance["accepted_at"]
    assert certificate.body["model"]["after"]["version_id"] == held_id
    assert certificate.body["verdict"]["utility_gate"]["hold"] is True
    assert client.get(f"/v1/deletion-requests/{request_id}", headers=_auth(operator)).json()["status"] == "succeeded"

    # The waiting request runs now, from the accepted version. It is gated too: its return is fine against its
    # base, but against the original's recorded evaluation (the first run's "before") it is a loss: held again.
    _run_followups(settings)
    outcome = run_job(settings, waiting)
    assert outcome.action == "succeeded"
    later = job_row(settings, waiting)
    assert later.base_version_id == held_id and later.status == "needs_attention"
    gate = (later.attention or {})["utility_gate"]
    assert gate["base"]["status"] == "ok" and gate["original"]["status"] == "utility_loss"
    assert gate["flagged_against"] == ["original"] and gate["original"]["version_id"] == base_id
    assert _aliases(settings, seeded.model_id) == {"production": held_id}
    assert _certificates(settings, waiting_request) == []


def test_retry_discards_the_held_version_and_runs_another_config(settings: Settings, returns: Returns) -> None:
    seeded = seed(settings)
    base_id = seeded.model_version_id
    operator, _, _ = _operator(settings, seeded)
    client, sent = _client(settings)
    returns.push(GOOD, LOW)
    request_id, job_id = add_unlearn_job(settings, seeded, ["traj-02"])
    run_job(settings, job_id)
    held_id = (job_row(settings, job_id).attention or {})["held_version_id"]
    held_blobs = set(_version(settings, held_id).bundle.values())
    assert held_blobs <= store_blobs(settings)

    url = f"/v1/jobs/{job_id}/decision"
    r = client.post(url, headers=_auth(operator), json={"action": "retry", "method": "rff",
                                                         "method_config": dict(TINY_RFF)})
    assert r.status_code == 422 and r.json()["type"].endswith("/retry-unchanged")
    r = client.post(url, headers=_auth(operator), json={"action": "retry"})  # the same method and config
    assert r.status_code == 422 and r.json()["type"].endswith("/retry-unchanged")
    r = client.post(url, headers=_auth(operator), json={"action": "retry", "method_config": {**TINY_RFF, "steps": 2}})
    assert r.status_code == 202, r.text
    (new,) = r.json()["new_jobs"]
    assert r.headers["location"] == f"/v1/jobs/{new['id']}" and sent == [new["id"]]

    old = job_row(settings, job_id)
    assert old.status == "retried" and (old.result or {})["retried_as_job_id"] == new["id"]
    discarded = _version(settings, held_id)
    assert discarded.status == "discarded" and discarded.bundle == {}
    assert not held_blobs & store_blobs(settings)  # deleted right after the commit
    with session_scope(settings) as s:
        collect_garbage(s, ArtifactStore.from_settings(settings), min_age_s=0.0)
        assert store_blobs(settings) - referenced_blobs(s) == set()
    assert _aliases(settings, seeded.model_id) == {"production": base_id}
    assert client.get(f"/v1/deletion-requests/{request_id}", headers=_auth(operator)).json()["status"] == "pending"

    new_job = job_row(settings, new["id"])
    assert new_job.method == "rff" and (new_job.config or {})["method_config"]["steps"] == 2
    outcome = run_job(settings, new["id"])  # no evaluation this time: nothing to hold on
    assert outcome.action == "succeeded", outcome
    done = job_row(settings, new["id"])
    assert done.status == "succeeded" and done.base_version_id == base_id
    after_id = done.output_version_id
    assert after_id not in (None, held_id) and _aliases(settings, seeded.model_id) == {"production": after_id}
    assert _version(settings, after_id).version == 3  # 2 was the discarded held version
    r = client.get(f"/v1/deletion-requests/{request_id}", headers=_auth(operator))
    assert r.json()["status"] == "succeeded"
    (certificate,) = _certificates(settings, request_id)
    assert certificate.job_id == new["id"] and "acceptance" not in certificate.body


def _run_followups(settings: Settings) -> None:
    """Build the reference sets the versions made live so far wait for (worker.references): a later request on a
    version waits for its set, as in production, so the test runs the follow-ups first."""
    with session_scope(settings) as s:
        pending = list(s.execute(select(Job.id).where(Job.kind == "references", Job.status == "pending")
                                 .order_by(Job.created_at)).scalars())
    for job_id in pending:
        assert run_job(settings, job_id).action in ("succeeded", "completed", "skip"), job_id


def _record_original_evaluation(settings: Settings, seeded: Seeded, returns_: list[float]) -> None:
    """What a train job with eval_episodes records for the version it trains."""
    with session_scope(settings) as s:
        job = Job(tenant_id=seeded.tenant_id, kind="train", model_id=seeded.model_id, method="train",
                  status="succeeded", dataset_version_id=seeded.dataset_version_id)
        s.add(job)
        s.flush()
        s.get(ModelVersion, seeded.model_version_id).created_by_job_id = job.id  # type: ignore[union-attr]
        s.add(Evaluation(tenant_id=seeded.tenant_id, job_id=job.id, model_version_id=seeded.model_version_id,
                         subject="after", metrics=_metrics(returns_)))


def test_the_cumulative_gate_trips_when_each_step_passes(settings: Settings, returns: Returns) -> None:
    seeded = seed(settings)
    _record_original_evaluation(settings, seeded, GOOD)

    returns.push([8.0, 8.1, 7.9], [7.9, 8.0, 7.8])  # 8 → 7.9: fine against the base (the original itself)
    _, first = add_unlearn_job(settings, seeded, ["traj-03"])
    run_job(settings, first)
    done = job_row(settings, first)
    assert done.status == "succeeded"
    gate = (done.result or {})["verdict"]["utility_gate"]
    assert gate["base"]["status"] == "ok" and gate["original"] is None  # base = original: one comparison

    returns.push([7.9, 8.0, 7.8], [7.7, 7.8, 7.6])  # 7.9 → 7.7: fine against the base, 7.7 < 0.9 × 10
    _, second = add_unlearn_job(settings, seeded, ["traj-04"])
    _run_followups(settings)
    run_job(settings, second)
    held = job_row(settings, second)
    assert held.status == "needs_attention"
    gate = (held.attention or {})["utility_gate"]
    assert gate["base"]["status"] == "ok" and gate["base"]["version_id"] == done.output_version_id
    assert gate["original"]["status"] == "utility_loss" and gate["original"]["version_id"] == seeded.model_version_id
    assert gate["original"]["mean_before"] == pytest.approx(10.0)
    assert gate["original"]["evaluation_job_id"] != first  # the train job's evaluation, not the first request's
    assert _aliases(settings, seeded.model_id) == {"production": done.output_version_id}
