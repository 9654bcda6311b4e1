"""The intake of deletion ("right to be forgotten") requests, in batches: what ``POST /v1/deletion-requests`` runs.

A request is accepted, or refused with a problem *before* anything is written:

* 422 ``unknown-trajectories`` when some IDs are in none of the tenant's datasets (another tenant's IDs are
  unknown too), listing them (capped) with their count;
* 409 ``already-deleted`` when some were already erased, naming the requests that erased them;
* with ``model_id``, 422 ``no-model-holds-trajectories`` unless that model's newest version holds every one of
  them (such a request is about that model only: other copies are left alone).

Without ``model_id`` the request covers **every copy** of the IDs in the tenant's datasets (or in ``dataset_id``):
one unlearning job per current model version (each model's newest version) whose dataset version holds any of
them ("forget me everywhere"), and one ``purge`` job per dataset holding a copy that no current model version is
trained on (:mod:`service.erasure.purge`: the raw data is purged directly, there is nothing to unlearn). Those
copies are listed in the answer (``trajectories_not_held``). The request is complete when all its jobs are.

**Batches.** Each API process hands requests to a :class:`service.batching.BatchRunner`, whose threads take
every request waiting and run :func:`accept_batch` on them: one idempotency claim for all (committed on its own),
then the lookups made once for the batch (the tenant's datasets, the keyed hashes of every named ID, the current
model versions holding any of them), then per request the checks and its rows (request, trajectory rows, jobs,
and the audit events to the outbox, keyed hashes only; the free-text reason logged as its SHA-256, since the log
is append-only and the reason may carry personal data) and the stored answers of keyed requests — all written by
**one statement** for the whole batch (:func:`service.bulk.insert_tables`: the inserts as CTEs of the answers'
UPDATE). That statement alone makes the batch atomic, so on PostgreSQL the batch runs without a transaction
(:func:`service.db.single_write_session`: no BEGIN and COMMIT round trips; its lookups see what a READ COMMITTED
transaction's would). The caller answers, then enqueues the jobs of :func:`newly_accepted` by name. Under load,
round trips are paid once per batch instead of once per request; a lone request is a batch of one. A request's
problem is its own: it is stored (for a keyed request) and answered, and the others of its batch go on. If the
batch fails unexpectedly, each request is retried alone, so one bad request cannot fail the others; one that
fails alone too releases its claim (a retry with the same key runs again).

Idempotency follows :mod:`service.idempotency`: a key claimed by an earlier request (or twice in one batch) is
replayed (completed), refused with 422 (another body) or 409 (still in flight).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service import idempotency, lineage
from service.api.common import deletion_provenance, job_ref, unknown_reference
from service.api.schemas import DeletionRequestAccepted, DeletionRequestCreate
from service.audit_log import append_event, take_deferred
from service.auth import Principal
from service.bulk import insert_tables
from service.db import dialect_of, single_write_session
from service.erasure.deadlines import due_at, request_windows, window_duration
from service.erasure.purge import PURGE
from service.models import (
    AuditOutbox,
    Dataset,
    DatasetVersion,
    DeletionRequest,
    DeletionRequestTrajectory,
    Job,
    JobStatus,
    Model,
    ModelVersion,
    Trajectory,
    TrajectoryStatus,
    new_id,
    utcnow,
)
from service.problems import ProblemError
from service.security import trajectory_key
from service.settings import Settings

__all__ = ["LIST_CAP", "ROUTE", "Accepted", "Intake", "NewJob", "accept_batch", "newly_accepted", "too_many"]

ROUTE = "POST /v1/deletion-requests"
"""The route name idempotency keys are scoped to."""

LIST_CAP = 100
"""At most this many IDs are listed in a problem or an answer; the count is always given in full."""


def _quote_ids(ids: Sequence[str], limit: int = 10) -> str:
    shown = ", ".join(repr(i) for i in ids[:limit])
    return shown + (f" and {len(ids) - limit} more" if len(ids) > limit else "")


def too_many(count: int, limit: int, what: str) -> ProblemError:
    message = f"at most {limit} trajectories per request; {what} {count}"
    return ProblemError(422, "validation-error", f"1 field is invalid — trajectory_ids: {message}.",
                        max_trajectory_ids=limit, count=count,
                        errors=[{"location": ["body", "trajectory_ids"], "field": "trajectory_ids",
                                 "pointer": "#/trajectory_ids", "message": message, "type": "too_long"}])


def _already_deleted(session: Session, settings: Settings, deleted: Sequence[Trajectory],
                     deleted_ids: Sequence[str], total: int) -> ProblemError:
    datasets = {t.dataset_id for t in deleted}
    key_to_id = {trajectory_key(settings.secret_key, ds, i): i for ds in datasets for i in deleted_ids}
    provenance = deletion_provenance(session, deleted)
    entries = []
    for t in deleted:
        request_id, version = provenance[t.id]
        entries.append({"trajectory_id": key_to_id.get(t.id_key), "dataset_id": t.dataset_id, "id_key": t.id_key,
                        "deleted_by_request_id": request_id, "deleted_in_version": version})
    described = []
    for e in entries[:10]:
        by = f"request {e['deleted_by_request_id']}" if e["deleted_by_request_id"] else "an earlier request"
        where = f" in dataset version {e['deleted_in_version']}" if e["deleted_in_version"] is not None else ""
        described.append(f"{e['trajectory_id']!r} (by {by}{where})")
    more = f" and {len(entries) - 10} more" if len(entries) > 10 else ""
    all_gone = len(deleted_ids) == total
    lead = (f"All {total} named trajectories were already deleted" if all_gone
            else f"{len(deleted_ids)} of {total} named trajectories were already deleted")
    return ProblemError(409, "already-deleted", f"{lead}: {', '.join(described)}{more}. Nothing was submitted"
                        + ("." if all_gone else "; resubmit without them."), all_deleted=all_gone,
                        deleted=entries[:LIST_CAP], deleted_count=len(deleted_ids))


def _resolve(session: Session, settings: Settings, principal: Principal, body: DeletionRequestCreate,
             res: lineage.Resolution | None) -> list[Trajectory]:
    """The live trajectory rows the request names (looked up in ``res``) or its selector matches; problems for
    unknown/deleted."""
    tenant = principal.tenant_id
    if body.trajectory_ids is not None:
        assert res is not None  # prefetched for every request naming IDs
        ids = list(dict.fromkeys(body.trajectory_ids))
        if res.unknown:
            where = "the dataset" if body.dataset_id else "any of the tenant's datasets"
            raise ProblemError(422, "unknown-trajectories",
                               f"{len(res.unknown)} of {len(ids)} trajectory IDs are not in {where}: "
                               f"{_quote_ids(res.unknown)}.", unknown_ids=res.unknown[:LIST_CAP],
                               unknown_count=len(res.unknown))
        if res.deleted_ids:
            raise _already_deleted(session, settings, res.deleted, res.deleted_ids, len(ids))
        return res.found
    assert body.selector is not None  # the schema requires exactly one of the two
    tasks = body.selector.tasks()
    stmt = select(Trajectory).where(Trajectory.tenant_id == tenant, Trajectory.task.in_(tasks))
    if body.dataset_id is not None:
        stmt = stmt.where(Trajectory.dataset_id == body.dataset_id)
    rows = list(session.execute(stmt.order_by(Trajectory.dataset_id, Trajectory.position)).scalars())
    live = [t for t in rows if t.status == TrajectoryStatus.ACTIVE]
    if not live and rows:
        raise ProblemError(409, "already-deleted", f"All {len(rows)} trajectories matching the selector (task "
                           f"{', '.join(map(str, tasks))}) were already deleted. Nothing was submitted.",
                           all_deleted=True, deleted=[], deleted_count=len(rows))
    if not live:
        raise ProblemError(422, "unknown-trajectories", f"The selector (task {', '.join(map(str, tasks))}) matches "
                           "no trajectory in " + ("the dataset." if body.dataset_id else "the tenant's datasets."),
                           unknown_ids=[], unknown_count=0)
    if len(live) > settings.max_trajectory_ids:
        raise too_many(len(live), settings.max_trajectory_ids, "the selector matches")
    return live


def _versions(session: Session, body: DeletionRequestCreate, found: Sequence[Trajectory],
              rows: Sequence[tuple[ModelVersion, list[Trajectory]]]
              ) -> tuple[list[ModelVersion], list[Trajectory], list[Trajectory]]:
    """The model versions to unlearn, the trajectory rows the request covers, and the rows none of the versions
    holds (copies of a named ID in data no current model version is trained on). ``rows``: the current versions
    holding any of ``found``, each with the rows of ``found`` it holds (prefetched for the batch)."""
    versions = [v for v, _ in rows]
    held = {t.id for _, ts in rows for t in ts}
    if body.model_id is None:  # the copies no model holds are purged directly (see the module docstring)
        return versions, list(found), [t for t in found if t.id not in held]
    model = session.get(Model, body.model_id)
    assert model is not None  # checked by the caller
    newest = lineage.newest_model_version(session, model.id)
    if newest is None:
        raise ProblemError(422, "no-model-holds-trajectories", f"Model {model.name!r} has no version yet, so "
                           "there is nothing to unlearn.", model_id=model.id)
    # Per ID: a named ID the model's data holds is covered even if another dataset has a copy of it too.
    held_ids = {t.external_id for t in found if t.id in held}
    missing = [i for i in dict.fromkeys(t.external_id for t in found) if i not in held_ids and i is not None]
    if missing:
        count = "any" if not held_ids else f"{len(missing)} of {len(held_ids) + len(missing)}"
        raise ProblemError(422, "no-model-holds-trajectories",
                           f"The newest version (v{newest.version}) of model {model.name!r} is not trained on "
                           f"{count} of the named trajectories: {_quote_ids(missing)}. Name only trajectories in "
                           f"its dataset version {newest.dataset_version_id}, or omit model_id to forget them "
                           "wherever they are.", model_id=model.id, model_version_id=newest.id,
                           not_held_ids=missing[:LIST_CAP], not_held_count=len(missing))
    return versions, [t for t in found if t.id in held], []


def _check_references(session: Session, principal: Principal, body: DeletionRequestCreate) -> None:
    if body.model_id is not None:
        model = session.execute(select(Model).where(Model.id == body.model_id,
                                                    Model.tenant_id == principal.tenant_id)).scalar_one_or_none()
        if model is None:
            raise unknown_reference("model_id", "model", body.model_id)
    if body.dataset_id is not None:
        dataset = session.execute(select(Dataset).where(Dataset.id == body.dataset_id,
                                                        Dataset.tenant_id == principal.tenant_id)
                                  ).scalar_one_or_none()
        if dataset is None:
            raise unknown_reference("dataset_id", "dataset", body.dataset_id)


@dataclass(frozen=True)
class NewJob:
    """A job row this batch inserts, as plain values: the answer, the audit events and the enqueue read it (an
    ORM ``Job`` per request cost more to build than the rest of its row work)."""

    id: str
    tenant_id: str
    deletion_request_id: str
    model_id: str | None
    base_version_id: str | None
    dataset_version_id: str
    method: str
    config: dict[str, Any]
    enqueued_at: datetime
    kind: str = "unlearn"
    status: str = JobStatus.PENDING
    phase: str = "queued"

    def row(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in _JOB_COLUMNS}


_JOB_COLUMNS = tuple(f.name for f in fields(NewJob))


@dataclass
class _Rows:
    """The rows a batch writes, inserted with one statement for all the tables (:func:`service.bulk.insert_tables`;
    the ORM's unit of work cost more than all the batch's lookups together)."""

    requests: list[dict[str, Any]] = field(default_factory=list)
    named: list[dict[str, Any]] = field(default_factory=list)
    jobs: list[dict[str, Any]] = field(default_factory=list)

    def write(self, session: Session, answers: Sequence[tuple[str, str, idempotency.StoredResponse]]) -> None:
        """These rows, the audit events deferred on ``session`` and the keyed requests' ``answers``, in one
        statement (on PostgreSQL; the batch's session is a :func:`service.db.single_write_session`)."""
        # In foreign-key order; column defaults (created_at, attempts, ...) are filled in per row.
        insert_tables(session, [(DeletionRequest.__table__, self.requests),
                                (DeletionRequestTrajectory.__table__, self.named), (Job.__table__, self.jobs),
                                (AuditOutbox.__table__, take_deferred(session))],
                      then=idempotency.record_many_statement(dialect_of(session), answers))


def _line_heads(session: Session, dataset_ids: set[str]) -> dict[str, str]:
    """``{dataset id: ID of its newest version}`` (one query for the batch; only for datasets with copies to
    purge)."""
    heads: dict[str, tuple[int, str]] = {}
    if dataset_ids:
        for dv_id, ds_id, number in session.execute(select(DatasetVersion.id, DatasetVersion.dataset_id,
                                                           DatasetVersion.version)
                                                    .where(DatasetVersion.dataset_id.in_(sorted(dataset_ids)))):
            if ds_id not in heads or number > heads[ds_id][0]:
                heads[ds_id] = (number, dv_id)
    return {ds: dv for ds, (_, dv) in heads.items()}


def _write(session: Session, rows: _Rows, principal: Principal, body: DeletionRequestCreate,
           versions: Sequence[ModelVersion], found: Sequence[Trajectory], not_held: Sequence[Trajectory],
           heads: dict[str, str], window_days: int | None) -> tuple[idempotency.StoredResponse, list[NewJob]]:
    """Queue the request's rows (request, named trajectories, jobs) on ``rows`` and its audit events on the
    session; the 202 answer and the jobs (transient: for the answer and the enqueue). ``heads``: the newest
    version of each dataset of ``not_held`` (each gets a purge job); ``window_days``: the tenant's regulation
    window, kept on the request with the deadline it gives (:mod:`service.erasure.deadlines`)."""
    # Stamped in this transaction (saves a second commit per request): if the send after the commit fails, the
    # sweeper re-sends the job once enqueue_grace_s has passed, exactly as for a message lost later.
    now = utcnow()
    request_id = new_id()
    method_config = dict(body.method_config or {})
    selector = None if body.selector is None else body.selector.model_dump(mode="json")
    rows.requests.append({"id": request_id, "tenant_id": principal.tenant_id, "api_key_id": principal.key_id,
                          "reason": body.reason, "selector": selector, "model_id": body.model_id,
                          "method": body.method, "method_config": method_config, "num_trajectories": len(found)})
    rows.requests[-1]["status_callback_urls"] = list(body.status_callback_urls)  # checked by the route
    rows.requests[-1].update(external_id=body.external_id, created_at=now, received_at=now,
                             due_at=due_at(now, window_days), window_days=window_days)
    rows.named += [{"request_id": request_id, "trajectory_id": t.id} for t in found]
    jobs = [NewJob(id=new_id(), tenant_id=principal.tenant_id, deletion_request_id=request_id, model_id=v.model_id,
                   base_version_id=v.id, dataset_version_id=v.dataset_version_id, method=body.method,
                   config=dict(method_config), enqueued_at=now)
            for v in versions]
    jobs += [NewJob(id=new_id(), tenant_id=principal.tenant_id, deletion_request_id=request_id, model_id=None,
                    base_version_id=None, dataset_version_id=heads[ds], method=PURGE, config={}, enqueued_at=now,
                    kind=PURGE)
             for ds in dict.fromkeys(t.dataset_id for t in not_held)]
    rows.jobs += [job.row() for job in jobs]
    append_event(session, tenant_id=principal.tenant_id, event_type="deletion_request.received",
                 actor=principal.actor, request_id=request_id, model_id=body.model_id,
                 trajectory_keys=[t.id_key for t in found], defer=True,
                 payload={"method": body.method, "method_config": method_config,
                          "selector": selector, "dataset_id": body.dataset_id,
                          "num_trajectories": len(found), "not_held_count": len(not_held),
                          "job_ids": [j.id for j in jobs], "model_version_ids": [v.id for v in versions],
                          "purged_dataset_ids": sorted({t.dataset_id for t in not_held}),
                          "due_at": rows.requests[-1]["due_at"].isoformat(),
                          "window": window_duration(window_days),
                          "reason_sha256": hashlib.sha256(body.reason.encode()).hexdigest()})
    for job in jobs:
        append_event(session, tenant_id=principal.tenant_id, event_type="job.created", actor=principal.actor,
                     request_id=request_id, job_id=job.id, model_id=job.model_id,
                     model_version_id=job.base_version_id, defer=True,
                     payload={"kind": job.kind, "method": job.method, "dataset_version_id": job.dataset_version_id})
    not_held_ids = list(dict.fromkeys(t.external_id or t.id_key for t in not_held))
    accepted = DeletionRequestAccepted(
        request_id=request_id, status="accepted", num_trajectories=len(found), jobs=[job_ref(j) for j in jobs],
        trajectories_not_held=not_held_ids[:LIST_CAP], trajectories_not_held_count=len(not_held_ids),
        links={"self": f"/v1/deletion-requests/{request_id}",
               "certificate": f"/v1/deletion-requests/{request_id}/certificate",
               "jobs": f"/v1/jobs?deletion_request_id={request_id}"})
    stored = idempotency.StoredResponse(202, accepted.model_dump(mode="json"), {"Location": f"/v1/jobs/{jobs[0].id}"})
    return stored, jobs


@dataclass(frozen=True)
class Intake:
    """One deletion request to accept: who asks, what, under which ``Idempotency-Key``."""

    principal: Principal
    body: DeletionRequestCreate
    key: str | None
    instance: str
    """The request path, for the ``instance`` of a stored problem."""
    fingerprint: str = ""
    """:func:`service.idempotency.fingerprint` of the route and body (keyed requests)."""


@dataclass
class Accepted:
    """The answer to give (202, or a replayed stored answer) and the jobs this call created (none on a replay)."""

    response: idempotency.StoredResponse
    replayed: bool = False
    jobs: list[NewJob] = field(default_factory=list)
    trajectories: int = 0


Outcome = Accepted | BaseException


def _claim(settings: Settings, items: Sequence[Intake], outcomes: list[Outcome | None]) -> list[int]:
    """Claim the keys of keyed requests; returns the indices of the requests to run (their outcome still None)."""
    keyed = [i for i, it in enumerate(items) if it.key is not None]
    claimed = idempotency.claim_many(settings, [(items[i].principal.tenant_id, items[i].key, ROUTE,
                                                 items[i].fingerprint) for i in keyed])  # type: ignore[misc]
    run = [i for i, it in enumerate(items) if it.key is None]
    for i in keyed:
        it = items[i]
        if (it.principal.tenant_id, it.key) in claimed:
            claimed.discard((it.principal.tenant_id, it.key))  # a second use in this batch goes the long way
            run.append(i)
            continue
        try:
            stored = idempotency.claim(settings, tenant_id=it.principal.tenant_id, key=it.key,  # type: ignore[arg-type]
                                       route=ROUTE, fp=it.fingerprint)
        except ProblemError as exc:
            outcomes[i] = exc
            continue
        if stored is None:  # an abandoned claim taken over
            run.append(i)
        else:
            outcomes[i] = Accepted(stored, replayed=True)
    return sorted(run)


def _grouped(indices: Sequence[int], key: Callable[[int], Any]) -> dict[Any, list[int]]:
    groups: dict[Any, list[int]] = {}
    for i in indices:
        groups.setdefault(key(i), []).append(i)
    return groups


def _accept_in(session: Session, settings: Settings, items: Sequence[Intake], run: Sequence[int],
               outcomes: list[Outcome | None]) -> None:
    """Everything for the requests ``run`` in the caller's transaction: outcomes set, rows and answers added."""
    problems: dict[int, ProblemError] = {}
    live = list(run)

    def refuse(i: int, exc: ProblemError) -> None:
        problems[i] = exc
        live.remove(i)

    for i in list(live):
        try:
            _check_references(session, items[i].principal, items[i].body)
        except ProblemError as exc:
            refuse(i, exc)
    # The lookups, once per (tenant, dataset filter) and (tenant, model filter) for the whole batch.
    resolutions: dict[int, lineage.Resolution] = {}
    named = [i for i in live if items[i].body.trajectory_ids is not None]
    for (tenant, dataset_id), group in _grouped(named, lambda i: (items[i].principal.tenant_id,
                                                                 items[i].body.dataset_id)).items():
        id_lists = [items[i].body.trajectory_ids or [] for i in group]
        for i, res in zip(group, lineage.resolve_trajectories_many(session, settings, tenant_id=tenant,
                                                                   id_lists=id_lists, dataset_id=dataset_id),
                          strict=True):
            resolutions[i] = res
    found: dict[int, list[Trajectory]] = {}
    for i in list(live):
        try:
            rows = _resolve(session, settings, items[i].principal, items[i].body, resolutions.get(i))
            found[i] = list({t.id: t for t in rows}.values())
        except ProblemError as exc:
            refuse(i, exc)
    holding: dict[int, list[tuple[ModelVersion, list[Trajectory]]]] = {}
    for (tenant, model_id), group in _grouped(live, lambda i: (items[i].principal.tenant_id,
                                                              items[i].body.model_id)).items():
        lists = lineage.current_versions_holding_rows_many(session, tenant_id=tenant,
                                                           trajectory_lists=[found[i] for i in group],
                                                           model_id=model_id)
        holding.update(zip(group, lists, strict=True))
    records: list[tuple[str, str, idempotency.StoredResponse]] = []
    rows = _Rows()
    decided: dict[int, tuple[list[ModelVersion], list[Trajectory], list[Trajectory]]] = {}
    with session.no_autoflush:  # the lookups above loaded rows only; nothing to flush while checking
        for i in list(live):
            try:
                decided[i] = _versions(session, items[i].body, found[i], holding[i])
            except ProblemError as exc:
                refuse(i, exc)
        heads = _line_heads(session, {t.dataset_id for i in live for t in decided[i][2]})
        windows = request_windows(session, (items[i].principal.tenant_id for i in live),
                                  settings.request_window_days)
        for i in live:
            it = items[i]
            versions, covered, not_held = decided[i]
            response, jobs = _write(session, rows, it.principal, it.body, versions, covered, not_held, heads,
                                    windows[it.principal.tenant_id])
            outcomes[i] = Accepted(response, jobs=jobs, trajectories=len(covered))
            if it.key is not None:
                records.append((it.principal.tenant_id, it.key, response))
    for i, exc in problems.items():
        outcomes[i] = exc
        it = items[i]
        if it.key is not None:  # domain problems are stored and replayed like answers
            records.append((it.principal.tenant_id, it.key, idempotency.StoredResponse.of_problem(exc, it.instance)))
    rows.write(session, records)


def newly_accepted(outcomes: Sequence[Outcome]) -> list[Accepted]:
    """The outcomes of :func:`accept_batch` that committed new work (accepted, not replayed): their jobs are to be
    enqueued."""
    return [o for o in outcomes if isinstance(o, Accepted) and not o.replayed]


def accept_batch(settings: Settings, items: Sequence[Intake]) -> list[Outcome]:
    """Accept (or refuse) ``items`` as described in the module docstring; one outcome per item, in order. What it
    accepted is committed when it returns; the caller enqueues the jobs of :func:`newly_accepted`."""
    outcomes: list[Outcome | None] = [None] * len(items)
    run = _claim(settings, items, outcomes)
    if run:
        try:
            with single_write_session(settings) as session:
                _accept_in(session, settings, items, run, outcomes)
        except Exception:
            if len(run) == 1:
                _release(settings, items[run[0]])
                raise
            for i in run:  # isolate the request that broke the batch: each alone, with its own write
                outcomes[i] = None
                try:
                    with single_write_session(settings) as session:
                        _accept_in(session, settings, items, [i], outcomes)
                except Exception as exc:
                    _release(settings, items[i])
                    outcomes[i] = exc
    assert all(o is not None for o in outcomes)
    return outcomes  # type: ignore[return-value]


def _release(settings: Settings, item: Intake) -> None:
    if item.key is not None:
        idempotency.release(settings, tenant_id=item.principal.tenant_id, key=item.key)
