""""Where is this ID?": every trace of one trajectory ID across a tenant's datasets, models and requests.

The ID is found by its keyed hash (:func:`service.security.trajectory_key`, one per dataset of the tenant), never
by the raw ID column, so an ID whose rows were purged (raw ID nulled) is still found; a caller holding only a keyed
hash (from a certificate or the audit log) may ask by it. Per dataset holding it: the versions that held it
(membership rule of :mod:`service.lineage`), whether raw data remains (the row's raw ID, or a holding version's
bundle), and per model the versions trained on it (its dataset version holds it and it was not held out), whether
the newest one is, and the version that removed it (the first version whose parent was trained on it and that is
not) with the job, request, certificate and verdict behind it. Then the deletion requests naming it, with their
jobs, certificates and verdicts. Another tenant's datasets are never searched: their IDs are unknown here.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.lineage import is_member, version_numbers
from service.models import (
    Certificate,
    Dataset,
    DatasetVersion,
    DeletionRequest,
    DeletionRequestTrajectory,
    Job,
    Model,
    ModelVersion,
    Trajectory,
    TrajectoryStatus,
    VersionStatus,
)
from service.security import trajectory_key
from service.settings import Settings

__all__ = ["find_rows", "whereabouts"]


def find_rows(session: Session, settings: Settings, *, tenant_id: str, trajectory_id: str | None = None,
              id_key: str | None = None) -> list[Trajectory]:
    """The tenant's rows of the ID (one per dataset that ever held it), or of the keyed hash, in dataset order."""
    if id_key is not None:
        keys = [id_key]
    else:
        assert trajectory_id is not None
        datasets = session.execute(select(Dataset.id).where(Dataset.tenant_id == tenant_id)).scalars()
        keys = [trajectory_key(settings.secret_key, ds, trajectory_id) for ds in datasets]
    if not keys:
        return []
    rows: list[Trajectory] = []
    for start in range(0, len(keys), 1000):
        rows += session.execute(select(Trajectory).where(Trajectory.tenant_id == tenant_id,
                                                         Trajectory.id_key.in_(keys[start:start + 1000]))).scalars()
    return sorted(rows, key=lambda t: t.dataset_id)


def _certificates(session: Session, job_ids: Sequence[str]) -> dict[str, Certificate]:
    if not job_ids:
        return {}
    return {c.job_id: c for c in session.execute(select(Certificate).where(Certificate.job_id.in_(list(job_ids))))
            .scalars()}


def _verdict(job: Job | None, certificate: Certificate | None) -> dict[str, Any] | None:
    if certificate is not None and isinstance(certificate.body.get("verdict"), dict):
        return certificate.body["verdict"]
    verdict = (job.result or {}).get("verdict") if job is not None else None
    return verdict if isinstance(verdict, dict) else None


def _models(session: Session, row: Trajectory, holding: dict[str, DatasetVersion]) -> list[dict[str, Any]]:
    trained = [mv for mv in session.execute(select(ModelVersion).where(
        ModelVersion.tenant_id == row.tenant_id, ModelVersion.dataset_version_id.in_(list(holding)))).scalars()
        if row.id_key not in (mv.holdout_ids_sha or [])]
    out = []
    for model_id in dict.fromkeys(mv.model_id for mv in sorted(trained, key=lambda m: m.created_at)):
        model = session.get(Model, model_id)
        assert model is not None
        versions = list(session.execute(select(ModelVersion).where(ModelVersion.model_id == model_id)
                                        .order_by(ModelVersion.version)).scalars())
        trained_ids = {mv.id for mv in trained if mv.model_id == model_id}
        live = [v for v in versions if v.status == VersionStatus.READY]  # held / discarded versions never served
        current = live[-1] if live else versions[-1]
        removal = next((v for v in live if v.id not in trained_ids and v.parent_version_id in trained_ids), None)
        removed_in = None
        if removal is not None:
            job = session.get(Job, removal.created_by_job_id) if removal.created_by_job_id else None
            certificate = _certificates(session, [job.id]).get(job.id) if job is not None else None
            body = certificate.body if certificate is not None else {}
            removed_in = {"model_version_id": removal.id, "version": removal.version, "method": removal.method,
                          "job_id": None if job is None else job.id,
                          "deletion_request_id": None if job is None else job.deletion_request_id,
                          "certificate_id": None if certificate is None else certificate.id,
                          "verdict": _verdict(job, certificate),
                          "evidence": {k: body[k] for k in ("auditors", "evaluations") if k in body}}
        out.append({"model_id": model.id, "model_name": model.name,
                    "trained_versions": [{"id": v.id, "version": v.version, "status": v.status, "purged": not v.bundle}
                                         for v in versions if v.id in trained_ids],
                    "current_version_id": current.id, "currently_trained_on": current.id in trained_ids,
                    "removed_in": removed_in})
    return out


def _requests(session: Session, rows: Sequence[Trajectory], status_of: Callable[[Sequence[str]], str]
              ) -> list[dict[str, Any]]:
    naming = select(DeletionRequestTrajectory.request_id).where(
        DeletionRequestTrajectory.trajectory_id.in_([t.id for t in rows]))
    requests = list(session.execute(select(DeletionRequest).where(DeletionRequest.id.in_(naming))
                                    .order_by(DeletionRequest.created_at, DeletionRequest.id)).scalars())
    out = []
    for request in requests:
        jobs = list(session.execute(select(Job).where(Job.deletion_request_id == request.id)
                                    .order_by(Job.created_at, Job.id)).scalars())
        certificates = _certificates(session, [j.id for j in jobs])
        out.append({"id": request.id, "status": status_of([j.status for j in jobs]), "created_at": request.created_at,
                    "jobs": [{"id": j.id, "kind": j.kind, "status": j.status, "model_id": j.model_id,
                              "dataset_version_id": j.dataset_version_id,
                              "certificate_id": certificates[j.id].id if j.id in certificates else None,
                              "verdict": _verdict(j, certificates.get(j.id))} for j in jobs],
                    "links": {"self": f"/v1/deletion-requests/{request.id}",
                              "certificate": f"/v1/deletion-requests/{request.id}/certificate"}})
    return out


def whereabouts(session: Session, rows: Sequence[Trajectory], *, trajectory_id: str | None,
                status_of: Callable[[Sequence[str]], str]) -> dict[str, Any]:
    """The answer for ``rows`` (from :func:`find_rows`; not empty), as the API's ``TrajectoryWhereabouts``.
    ``status_of`` turns a request's job statuses into the request's status."""
    datasets = []
    for row in rows:
        dataset = session.get(Dataset, row.dataset_id)
        assert dataset is not None
        numbers = version_numbers(session, row.dataset_id)
        versions = list(session.execute(select(DatasetVersion).where(DatasetVersion.dataset_id == row.dataset_id)
                                        .order_by(DatasetVersion.version)).scalars())
        holding = {dv.id: dv for dv in versions if is_member(row, dv, numbers)}
        active = row.status == TrajectoryStatus.ACTIVE
        datasets.append({
            "dataset_id": dataset.id, "dataset_name": dataset.name, "id_key": row.id_key,
            "status": "active" if active else "deleted", "added_in_version": numbers[row.added_in_version_id],
            "deleted_in_version": numbers.get(row.deleted_in_version_id or ""), "deleted_at": row.deleted_at,
            "versions": [{"id": dv.id, "version": dv.version, "purged": dv.bundle is None} for dv in holding.values()],
            "raw_data_remains": active or row.external_id is not None
            or any(dv.bundle is not None for dv in holding.values()),
            "models": _models(session, row, holding)})
    return {"trajectory_id": trajectory_id,
            "raw_data_remains": any(d["raw_data_remains"] for d in datasets),
            "trained_weights_remain": any(not v["purged"] for d in datasets for m in d["models"]
                                          for v in m["trained_versions"]),
            "datasets": datasets, "deletion_requests": _requests(session, rows, status_of)}
