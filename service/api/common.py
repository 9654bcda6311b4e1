"""Helpers shared by the routers: tenant-scoped lookups (another tenant's row is a 404, like a missing one),
OpenAPI error-response declarations, links, the ORM → response-model conversions, and enqueue-after-commit."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from datetime import datetime
from typing import Any, Protocol, TypeVar

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from service.api.deps import AppState
from service.api.schemas import (
    DatasetOut,
    DatasetVersionOut,
    JobOut,
    JobRef,
    ModelOut,
    ModelVersionOut,
    ProblemDetails,
)
from service.db import session_scope
from service.evidence import plot_links
from service.job_phases import phase_durations
from service.lineage import newest_model_version
from service.models import (
    Dataset,
    DatasetVersion,
    DeletionRequest,
    DeletionRequestTrajectory,
    Job,
    JobStatus,
    Model,
    ModelAlias,
    ModelVersion,
    Trajectory,
    utcnow,
)
from service.problems import ProblemError

__all__ = [
    "ERROR_DESCRIPTIONS",
    "POLL_AFTER_S",
    "JobRow",
    "dataset_out",
    "dataset_version_out",
    "deletion_provenance",
    "enqueue_committed",
    "get_owned",
    "job_out",
    "job_ref",
    "model_out",
    "model_version_out",
    "problems",
    "unknown_reference",
]

log = logging.getLogger(__name__)
Row = TypeVar("Row")

ERROR_DESCRIPTIONS = {
    400: "Malformed request (bad JSON, bad header or page token)",
    401: "Missing, malformed, unknown or revoked API key",
    403: "The API key lacks the required scope",
    404: "No such resource for this tenant",
    409: "Conflicts with the resource's state",
    410: "The resource was deleted",
    413: "Request body too large",
    422: "Validation failed (the problem lists each field)",
    429: "The API key exceeded its rate limit (Retry-After says when to retry)",
    503: "A dependency is unavailable (the database, the broker, or the artifact store for writes)",
}

POLL_AFTER_S = "5"
"""``Retry-After`` of a job or deletion request that has not finished (its 200 and its 304): how soon another poll
is worth it. A poll with ``If-None-Match`` costs little either way (service.api.conditional)."""


def problems(*codes: int) -> dict[int | str, dict[str, Any]]:
    """``responses=`` entries documenting problem+json answers (the media type is fixed up in app.openapi)."""
    return {code: {"model": ProblemDetails, "description": ERROR_DESCRIPTIONS.get(code, "Error")} for code in codes}


def get_owned(session: Session, model: type[Row], row_id: str, tenant_id: str, what: str) -> Row:
    """The tenant's row with this ID, else a 404 problem (also when it belongs to another tenant)."""
    row = session.execute(select(model).where(model.id == row_id,  # type: ignore[attr-defined]
                                              model.tenant_id == tenant_id)).scalar_one_or_none()  # type: ignore[attr-defined]
    if row is None:
        raise ProblemError(404, "not-found", f"No {what} with ID {row_id!r} exists.", resource=what, id=row_id)
    return row


def unknown_reference(field: str, what: str, value: str) -> ProblemError:
    """A body field naming a resource the tenant does not have (422, with the field's location)."""
    message = f"no {what} with ID {value!r} exists"
    return ProblemError(422, "validation-error", f"1 field is invalid — {field}: {message}.",
                        errors=[{"location": ["body", field], "field": field, "pointer": f"#/{field}",
                                 "message": message, "type": "unknown_reference"}])


def dataset_version_out(dv: DatasetVersion) -> DatasetVersionOut:
    return DatasetVersionOut(id=dv.id, version=dv.version, parent_version_id=dv.parent_version_id,
                             source_format=dv.source_format, fingerprint=dv.fingerprint, env_id=dv.env_id,
                             num_trajectories=dv.num_trajectories, num_transitions=dv.num_transitions,
                             purged=dv.bundle is None, purged_at=dv.purged_at, created_by_job_id=dv.created_by_job_id,
                             created_at=dv.created_at)


def dataset_out(ds: Dataset, latest: DatasetVersion | None) -> DatasetOut:
    return DatasetOut(id=ds.id, name=ds.name, created_at=ds.created_at,
                      latest_version=None if latest is None else dataset_version_out(latest),
                      links={"self": f"/v1/datasets/{ds.id}", "trajectories": f"/v1/datasets/{ds.id}/trajectories"})


def model_version_out(mv: ModelVersion) -> ModelVersionOut:
    links = {"self": f"/v1/model-versions/{mv.id}", "model": f"/v1/models/{mv.model_id}"}
    if mv.created_by_job_id:
        links["job"] = f"/v1/jobs/{mv.created_by_job_id}"
    if mv.parent_version_id:
        links["parent"] = f"/v1/model-versions/{mv.parent_version_id}"
    return ModelVersionOut(id=mv.id, model_id=mv.model_id, version=mv.version, parent_version_id=mv.parent_version_id,
                           dataset_version_id=mv.dataset_version_id, method=mv.method, config=mv.config or {},
                           weights_sha256=mv.weights_sha256, holdout_count=len(mv.holdout_ids_sha or []),
                           purged=not mv.bundle, status=mv.status or "ready", created_by_job_id=mv.created_by_job_id,
                           created_at=mv.created_at, links=links)


def model_out(session: Session, model: Model) -> ModelOut:
    latest = newest_model_version(session, model.id)  # the current one: a held version is not live
    aliases = {a.alias: a.model_version_id for a in session.execute(
        select(ModelAlias).where(ModelAlias.model_id == model.id).order_by(ModelAlias.alias)).scalars()}
    return ModelOut(id=model.id, name=model.name, created_at=model.created_at,
                    latest_version=None if latest is None else model_version_out(latest), aliases=aliases,
                    links={"self": f"/v1/models/{model.id}", "versions": f"/v1/models/{model.id}/versions",
                           "aliases": f"/v1/models/{model.id}/aliases", "train": f"/v1/models/{model.id}/train"})


class JobRow(Protocol):
    """What :func:`job_ref` and :func:`enqueue_committed` read of a job: an ORM ``Job``, or the plain values the
    deletion-request intake writes (:class:`service.api.intake.NewJob`)."""

    @property
    def id(self) -> str: ...
    @property
    def kind(self) -> str: ...
    @property
    def status(self) -> str: ...
    @property
    def model_id(self) -> str | None: ...
    @property
    def base_version_id(self) -> str | None: ...
    @property
    def dataset_version_id(self) -> str | None: ...
    @property
    def enqueued_at(self) -> datetime | None: ...


def job_ref(job: JobRow) -> JobRef:
    return JobRef(id=job.id, kind=job.kind, status=job.status, model_id=job.model_id,
                  base_version_id=job.base_version_id, dataset_version_id=job.dataset_version_id,
                  links={"self": f"/v1/jobs/{job.id}"})


def _seconds(a: Any, b: Any) -> float | None:
    return None if a is None or b is None else round((b - a).total_seconds(), 3)


def _phase_seconds(job: Job) -> dict[str, float] | None:
    """Seconds per phase of a finished job (from the phase history its result records)."""
    phases = (job.result or {}).get("phases")
    total = _seconds(job.started_at, job.finished_at)
    if not phases or total is None:
        return None
    return {name: round(s, 3) for name, s in phase_durations(phases, total).items()}


def job_out(job: Job, *, has_certificate: bool = False) -> JobOut:
    links = {"self": f"/v1/jobs/{job.id}"}
    if job.deletion_request_id:
        links["deletion_request"] = f"/v1/deletion-requests/{job.deletion_request_id}"
        if has_certificate:
            links["certificate"] = f"/v1/deletion-requests/{job.deletion_request_id}/certificate"
    if job.model_id:
        links["model"] = f"/v1/models/{job.model_id}"
    if job.base_version_id:
        links["base_version"] = f"/v1/model-versions/{job.base_version_id}"
    if job.output_version_id:
        links["output_version"] = f"/v1/model-versions/{job.output_version_id}"
    if job.merged_into_job_id:
        links["merged_into"] = f"/v1/jobs/{job.merged_into_job_id}"
    if job.status == JobStatus.NEEDS_ATTENTION:
        links["decision"] = f"/v1/jobs/{job.id}/decision"
    retried_as = (job.result or {}).get("retried_as_job_id") if job.status == JobStatus.RETRIED else None
    if retried_as:
        links["retried_as"] = f"/v1/jobs/{retried_as}"
    end = job.finished_at
    timings: dict[str, Any] = {
        "created_at": job.created_at, "enqueued_at": job.enqueued_at, "started_at": job.started_at,
        "finished_at": end, "queued_s": _seconds(job.created_at, job.started_at),
        # Finished jobs only: a running job's elapsed time is the clock's (now − started_at), and a representation
        # that changed with the clock would have a new ETag on every poll (service.api.conditional).
        "run_s": _seconds(job.started_at, end),
        "phases_s": _phase_seconds(job),
    }
    progress = float(job.progress or 0.0)
    return JobOut(id=job.id, kind=job.kind, status=job.status, phase=job.phase, progress=progress,
                  progress_percent=round(100.0 * progress, 1), eta_s=job.eta_s, attempts=job.attempts,
                  method=job.method, config=job.config or {}, deletion_request_id=job.deletion_request_id,
                  model_id=job.model_id, base_version_id=job.base_version_id,
                  dataset_version_id=job.dataset_version_id, output_version_id=job.output_version_id,
                  merged_into_job_id=job.merged_into_job_id, timings=timings, error=job.error, result=job.result,
                  attention=job.attention or None, links=links, plots=plot_links(job))


def enqueue_committed(state: AppState, jobs: Sequence[JobRow]) -> list[str]:
    """Send the committed jobs to the broker (one batch), then stamp ``enqueued_at`` on those that were sent.

    A failed send is logged and counted, not raised: the job row is committed and pending, and the sweeper
    re-sends jobs whose ``enqueued_at`` is missing or old. Returns the IDs sent.
    """
    try:
        failed = state.enqueue(state.settings, [job.id for job in jobs])
    except Exception as exc:  # nothing sent: the DB rows stay the truth, the sweeper retries
        failed = {job.id: exc for job in jobs}
    sent = []
    for job in jobs:
        if job.id in failed:
            log.error("could not enqueue job %s: %s", job.id, failed[job.id])
            state.metrics.enqueue_failures.labels(job.kind).inc()
        else:
            state.metrics.enqueued.labels(job.kind).inc()
            sent.append(job.id)
    if any(job.id in sent and job.enqueued_at is None for job in jobs):
        # Only this column: the worker may already be updating the row's other columns.
        with session_scope(state.settings) as session:
            session.execute(update(Job).where(Job.id.in_(sent), Job.enqueued_at.is_(None))
                            .values(enqueued_at=utcnow()))
    return sent


def deletion_provenance(session: Session, rows: Sequence[Trajectory]) -> dict[str, tuple[str | None, int | None]]:
    """For deleted trajectory rows: ``{row id: (ID of the deletion request that erased it, dataset version
    number it was removed in)}``.

    The request is found through the dataset version the row was removed in (created by the request's job);
    rows deleted otherwise fall back to the newest request that named them.
    """
    out: dict[str, tuple[str | None, int | None]] = {}
    version_ids = {r.deleted_in_version_id for r in rows if r.deleted_in_version_id}
    versions = {dv.id: dv for dv in session.execute(select(DatasetVersion).where(
        DatasetVersion.id.in_(version_ids))).scalars()} if version_ids else {}
    job_ids = {dv.created_by_job_id for dv in versions.values() if dv.created_by_job_id}
    job_request = dict(session.execute(select(Job.id, Job.deletion_request_id).where(
        Job.id.in_(job_ids))).tuples().all()) if job_ids else {}
    for row in rows:
        dv = versions.get(row.deleted_in_version_id or "")
        request_id = job_request.get(dv.created_by_job_id) if dv is not None and dv.created_by_job_id else None
        if request_id is None:
            request_id = session.execute(
                select(DeletionRequest.id).join(DeletionRequestTrajectory,
                                                DeletionRequestTrajectory.request_id == DeletionRequest.id)
                .where(DeletionRequestTrajectory.trajectory_id == row.id)
                .order_by(DeletionRequest.created_at.desc()).limit(1)).scalar_one_or_none()
        out[row.id] = (request_id, None if dv is None else dv.version)
    return out
