"""Purging raw data that no model is trained on: a dataset's copies of some trajectories, or a whole dataset.

A deletion request covers every copy of the IDs in the tenant's datasets. A copy that a current model version is
trained on is unlearned by that model's job (:mod:`worker.results`, whose purge empties the older versions); a
copy that no model is trained on has nothing to unlearn, so it is purged here, by the same rules
(:func:`service.lineage.purge_trajectories`): the rows leave the dataset's line at a new version (the line's newest
version without them, :func:`purge_rows`), the older versions' bundles that no consumer needs are emptied, the
rows' raw IDs are nulled (the keyed hash stays), and the blobs to delete are returned so the caller records them
(``blob_deletions``) and deletes them only after its transaction commits; the sweeper finishes what a crash left.
Three callers, each in one transaction: the worker's ``purge`` job of a deletion request (:mod:`worker.purge`),
``DELETE /v1/datasets/{id}/trajectories/{trajectory_id}`` and ``DELETE /v1/datasets/{id}`` (:func:`purge_dataset`:
every version's bundle and every row at once, no new version).

**What blocks a purge** (:func:`blockers`): an unfinished job (pending or running) on any version of the dataset,
other than purge jobs — it may read the data, or train a model on it — and a model version trained on the data:
for rows, the newest version of a model whose dataset version holds any of them (that model must unlearn them:
a deletion request does it); for a whole dataset, any model version trained on any of its versions that still
has weights. The API answers 409 for either; the purge job waits for jobs and fails for models (a model trained
after the request was accepted: a new request unlearns it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from rff_core.data import TrajectoryDataset
from service.audit_log import append_event
from service.lineage import (
    is_member,
    materialize_dataset_version,
    newest_dataset_version,
    purge_trajectories,
    referenced_blobs,
    register_dataset_version,
    version_numbers,
)
from service.models import (
    Dataset,
    DatasetVersion,
    Job,
    JobStatus,
    ModelVersion,
    Trajectory,
    TrajectoryStatus,
    VersionStatus,
    utcnow,
)
from service.settings import Settings
from service.storage import ArtifactStore

__all__ = ["PURGE", "Blockers", "Purged", "blockers", "purge_dataset", "purge_rows"]

PURGE = "purge"
"""The job kind (and method) of a deletion request's direct purge of one dataset's copies."""


@dataclass(frozen=True)
class Blockers:
    """What still needs the data: unfinished jobs on the dataset and model versions trained on it."""

    jobs: list[Job] = field(default_factory=list)
    models: list[ModelVersion] = field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.jobs or self.models)


@dataclass(frozen=True)
class Purged:
    """What a purge did (all IDs; keyed hashes only)."""

    dataset_version_before: DatasetVersion
    dataset_version_after: DatasetVersion | None
    """The line's version without the rows (None: the whole dataset was purged)."""
    erased_keys: list[str]
    """Keyed hashes of the rows this purge erased (raw ID nulled)."""
    purged_dataset_version_ids: list[str]
    retained_dataset_version_ids: list[str]
    """Older versions a consumer (a model version, an unfinished job) still needs: they keep their bundle."""
    doomed_blobs: list[str]
    """Digests to delete from the store after the commit (already recorded by the caller's scheduling)."""


def _unfinished_jobs(session: Session, dataset_id: str, exclude: Sequence[str]) -> list[Job]:
    versions = select(DatasetVersion.id).where(DatasetVersion.dataset_id == dataset_id)
    stmt = select(Job).where(Job.status.in_((JobStatus.PENDING, JobStatus.RUNNING)), Job.kind != PURGE,
                             Job.dataset_version_id.in_(versions))
    if exclude:
        stmt = stmt.where(Job.id.not_in(list(exclude)))
    return list(session.execute(stmt.order_by(Job.created_at, Job.id)).scalars())


def _current_versions_on(session: Session, dataset_id: str) -> list[ModelVersion]:
    """The newest ready version of every model whose newest ready version is trained on a version of
    ``dataset_id``."""
    newest = (select(ModelVersion.model_id, func.max(ModelVersion.version).label("v"))
              .where(ModelVersion.status == VersionStatus.READY)  # a version held for a decision is not live
              .group_by(ModelVersion.model_id).subquery())
    versions = select(DatasetVersion.id).where(DatasetVersion.dataset_id == dataset_id)
    return list(session.execute(select(ModelVersion).join(
        newest, (ModelVersion.model_id == newest.c.model_id) & (ModelVersion.version == newest.c.v))
        .where(ModelVersion.dataset_version_id.in_(versions)).order_by(ModelVersion.created_at)).scalars())


def _weighted_versions_on(session: Session, dataset_id: str) -> list[ModelVersion]:
    versions = select(DatasetVersion.id).where(DatasetVersion.dataset_id == dataset_id)
    rows = session.execute(select(ModelVersion).where(ModelVersion.dataset_version_id.in_(versions))
                           .order_by(ModelVersion.created_at)).scalars()
    return [mv for mv in rows if mv.bundle]


def blockers(session: Session, dataset: Dataset, rows: Sequence[Trajectory] | None, *,
             exclude_jobs: Sequence[str] = ()) -> Blockers:
    """What blocks purging ``rows`` of ``dataset`` (None: the whole dataset); see the module docstring."""
    jobs = _unfinished_jobs(session, dataset.id, exclude_jobs)
    if rows is None:
        return Blockers(jobs, _weighted_versions_on(session, dataset.id))
    numbers = version_numbers(session, dataset.id)
    holding = []
    for mv in _current_versions_on(session, dataset.id):
        dv = session.get(DatasetVersion, mv.dataset_version_id)
        if dv is not None and any(is_member(t, dv, numbers) for t in rows):
            holding.append(mv)
    return Blockers(jobs, holding)


def purge_rows(session: Session, store: ArtifactStore, settings: Settings, *, tenant_id: str, dataset: Dataset,
               rows: Sequence[Trajectory], request_id: str | None, job_id: str | None, actor: str,
               written: set[str] | None = None) -> Purged:
    """Take the live ``rows`` of ``dataset`` out of its line and purge what no consumer needs (the module
    docstring), under the dataset row's lock. The caller checked :func:`blockers`; it schedules the returned blobs
    (:func:`service.lineage.schedule_blob_deletions`) in its transaction. Rows that are the line's last live ones
    purge the whole dataset (:func:`purge_dataset`)."""
    newest = newest_dataset_version(session, dataset.id, lock=True)
    if newest is None or newest.bundle is None:
        raise ValueError(f"dataset {dataset.id} has no live version to purge from")
    numbers = version_numbers(session, dataset.id)
    drop = {t.external_id for t in rows if is_member(t, newest, numbers) and t.external_id is not None}
    new_version = newest
    if drop:
        with materialize_dataset_version(store, newest) as directory:
            current = TrajectoryDataset.load(directory)
            kept = [i for i in current.ids if i not in drop]
            if not kept:
                # no live row would remain: nothing is left of the dataset (no model is on it: blockers)
                return purge_dataset(session, tenant_id=tenant_id, dataset=dataset, request_id=request_id,
                                     job_id=job_id, actor=actor)
            new_version = register_dataset_version(
                session, store, settings, tenant_id=tenant_id, dataset=dataset,
                data=current.without(sorted(drop)), source_format="native", parent=newest, job_id=job_id,
                actor=actor, written=written)
    older = list(session.execute(select(DatasetVersion).where(
        DatasetVersion.dataset_id == dataset.id, DatasetVersion.version < new_version.version,
        DatasetVersion.bundle.is_not(None)).order_by(DatasetVersion.version)).scalars())
    live = [t for t in rows if t.status == TrajectoryStatus.ACTIVE]
    doomed = purge_trajectories(session, store, settings, tenant_id=tenant_id, dataset=dataset,
                                trajectories=live, new_version=new_version, request_id=request_id, job_id=job_id,
                                actor=actor)
    return Purged(dataset_version_before=newest, dataset_version_after=new_version,
                  erased_keys=sorted(t.id_key for t in live if t.status == TrajectoryStatus.DELETED),
                  purged_dataset_version_ids=[dv.id for dv in older if dv.bundle is None],
                  retained_dataset_version_ids=[dv.id for dv in older if dv.bundle is not None],
                  doomed_blobs=doomed)


def purge_dataset(session: Session, *, tenant_id: str, dataset: Dataset, request_id: str | None, job_id: str | None,
                  actor: str) -> Purged:
    """Purge every version of ``dataset`` and erase every live row (raw ID nulled; ``deleted_in`` stays unset:
    no version lacks them, every version is gone); one ``dataset.purged`` audit event. The dataset row stays, as
    the tombstone its history and the lookups point at. The caller checked :func:`blockers` and schedules the
    returned blobs."""
    now = utcnow()
    newest = newest_dataset_version(session, dataset.id, lock=True)
    assert newest is not None  # every dataset is created with its version 1
    versions = list(session.execute(select(DatasetVersion).where(DatasetVersion.dataset_id == dataset.id)
                                    .order_by(DatasetVersion.version)).scalars())
    candidates: set[str] = set()
    purged_versions = []
    for dv in versions:
        if dv.bundle is not None:
            candidates.update(dv.bundle.values())
            dv.bundle, dv.purged_at = None, now
            purged_versions.append(dv.id)
    live = list(session.execute(select(Trajectory).where(
        Trajectory.dataset_id == dataset.id, Trajectory.status == TrajectoryStatus.ACTIVE)).scalars())
    for t in live:
        t.status, t.external_id = TrajectoryStatus.DELETED, None
        t.deleted_at = t.deleted_at or now
    session.flush()
    doomed = sorted(candidates - referenced_blobs(session))
    erased = sorted(t.id_key for t in live)
    append_event(session, tenant_id=tenant_id, event_type="dataset.purged", actor=actor, job_id=job_id,
                 request_id=request_id, trajectory_keys=erased,
                 payload={"dataset_id": dataset.id, "purged_dataset_versions": purged_versions,
                          "erased_count": len(erased),
                          "blobs_deleted": len(doomed)})
    return Purged(dataset_version_before=newest, dataset_version_after=None, erased_keys=erased,
                  purged_dataset_version_ids=purged_versions, retained_dataset_version_ids=[],
                  doomed_blobs=doomed)
