"""Datasets: upload (multipart; native, Minari, D4RL-style HDF5 or NPZ), list, versions, trajectories, export.

An upload is streamed to a staging file with a server-generated name, parsed by :mod:`service.lineage` (in the
threadpool: these are sync routes, so a multi-second parse never blocks the event loop), registered as
version 1 with one row per trajectory, and the staging file removed. Two limits guard the parse: the upload's
size (``max_upload_bytes``) and what its arrays decode to (``max_decoded_bytes``, read from the file's headers
before any array is, so a compressed bomb costs no memory). The environment the data will be trained on is
settled at upload, from the file or the ``env_id`` form field, so a file naming none (every D4RL file) is refused
here rather than failing its training job later. Trajectory lookups go by keyed hash, so
a deleted trajectory (whose raw ID is gone) still answers precisely: 410 Gone, naming the request that erased it.

**Exporting** (operator scope): ``GET /v1/datasets/{id}/export`` streams the dataset's *current* content — the
newest version of its line, so every trajectory a purge or an unlearning job took out of the line is absent — as one
NPZ (:func:`rff_core.data.formats.to_npz`: the flat arrays, ``boundaries`` and the JSON manifest with every
trajectory's ID, task, source and content hash), which ``POST /v1/datasets`` with ``format=npz`` takes back as it
is. Personal data leaves the system, so each export is the audit event ``dataset.exported`` naming the version and
the keyed hashes of the trajectories it held, committed before the first byte is sent. A dataset purged entirely
answers 410 ``dataset-deleted``. The archive's bytes differ from one export to the next (zip timestamps), so its
``ETag`` is weak, of the version's content; ``If-None-Match`` naming it answers 304 before any work (and no event:
nothing left).

**Deleting** (operator scope; :mod:`service.erasure.purge`, one transaction, blobs deleted after the commit, the
sweeper finishing what a crash left): ``DELETE /v1/datasets/{id}/trajectories/{trajectory_id}`` takes one
trajectory out of the dataset's line (a new version without it) and purges every older version no consumer needs;
``DELETE /v1/datasets/{id}`` purges every version and erases every row (the dataset stays as a tombstone: its
history and lookups point at it; a second DELETE is 410). Both answer 409 ``data-in-use`` while a job is pending or
running on the dataset, or while a model version is trained on the data — for a trajectory, the newest version of
a model whose data holds it (a deletion request unlearns it from the model, then purges); for a dataset, any model
version trained on it whose weights still exist. A dataset with a trained model is therefore never deleted from
under it: its trajectories are erased with deletion requests, which unlearn them.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path as FilePath
from typing import Annotated, Literal
from urllib.parse import quote

from fastapi import APIRouter, File, Form, Path, Query, Request, Response, UploadFile
from fastapi.responses import FileResponse
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from starlette.background import BackgroundTask

from rff_core.data import TrajectoryDataset
from service import lineage
from service.api.common import dataset_out, dataset_version_out, deletion_provenance, get_owned, problems
from service.api.conditional import CACHE_CONTROL, matches
from service.api.deps import Operator, PageDep, Reader, SessionDep, StateDep
from service.api.pagination import paginate
from service.api.schemas import DatasetCreated, DatasetDetail, DatasetOut, PageOf, PurgeOut, TrajectoryOut
from service.api.uploads import staged_upload
from service.audit_log import append_event
from service.erasure.purge import Blockers, Purged, blockers, purge_dataset, purge_rows
from service.models import Dataset, DatasetVersion, Trajectory, TrajectoryStatus
from service.problems import ProblemError
from service.security import trajectory_key
from service.storage import ArtifactError, ArtifactStore

__all__ = ["EXPORT_MEDIA_TYPE", "UNPACK_FACTOR", "router"]

TrajectoryIdPath = Annotated[str, Path(min_length=1, max_length=500,
                                       description="The trajectory's ID (may hold slashes).")]
"""A trajectory ID as the last path segments of a dataset's trajectory routes."""

router = APIRouter(prefix="/v1/datasets", tags=["datasets"])

UNPACK_FACTOR = 8
"""An archive upload (native, Minari) may unpack to at most this many times the upload cap (zip bombs)."""

EXPORT_MEDIA_TYPE = "application/octet-stream"
"""The export's media type (an NPZ is a zip of .npy files; there is no registered type for it)."""
_EXPORT_ATTEMPTS = 3

DatasetFormat = Literal["native", "minari", "hdf5", "npz"]
assert set(DatasetFormat.__args__) == set(lineage.DATASET_FORMATS)  # type: ignore[attr-defined]


def _versions(session: Session, dataset_ids: list[str]) -> dict[str, list[DatasetVersion]]:
    out: dict[str, list[DatasetVersion]] = {i: [] for i in dataset_ids}
    if dataset_ids:
        for dv in session.execute(select(DatasetVersion).where(DatasetVersion.dataset_id.in_(dataset_ids))
                                  .order_by(DatasetVersion.version)).scalars():
            out[dv.dataset_id].append(dv)
    return out


def _detail(session: Session, ds: Dataset) -> DatasetDetail:
    versions = _versions(session, [ds.id])[ds.id]
    base = dataset_out(ds, versions[-1] if versions else None)
    return DatasetDetail(**base.model_dump(), versions=[dataset_version_out(v) for v in versions])


_UPLOAD_DESCRIPTION = """\
The file becomes version 1 of a new dataset, one trajectory row per episode.

**Environment.** Training needs to know which task suite the data comes from. A native, Minari or rff-written file
names it; a plain NPZ or D4RL HDF5 file does not, and then the form field `env_id` must name it (a suite's short
name such as `halfcheetah`, or its gym id such as `HalfCheetah-v5`). An unknown `env_id`, a file naming none without
`env_id`, or a file and an `env_id` naming different suites are refused with 422 (`valid_values` lists the accepted
names).

**Limits.** The upload itself may be at most `RFF_MAX_UPLOAD_BYTES`; its arrays may decode to at most
`RFF_MAX_DECODED_BYTES`, checked from the file's headers before any array is read (413 `decoded-too-large` with
`limit_bytes` and `decoded_bytes`). HDF5 files may use the gzip, shuffle and fletcher32 filters only, and no external
links, external storage or virtual datasets.
"""


def _env_id_enum(schema: dict) -> None:
    """The accepted values in the OpenAPI document, computed when the document is (the registry imports
    gymnasium, which the API does not load at start-up)."""
    schema["enum"] = list(lineage.known_env_ids())


def _env_id_problem(exc: lineage.UploadEnvError, env_id: str | None) -> ProblemError:
    extra: dict[str, object] = {"valid_values": exc.valid}
    if exc.file_env_id is not None:
        extra["file_env_id"] = exc.file_env_id
    if env_id is not None or exc.slug == "environment-required":  # the form field is what to fix
        extra["errors"] = [{"location": ["body", "env_id"], "field": "env_id", "message": str(exc),
                            "type": exc.slug.replace("-", "_")}]
    return ProblemError(422, exc.slug, str(exc), **extra)


@router.post("", status_code=201, response_model=DatasetCreated, operation_id="uploadDataset",
             summary="Upload a dataset (becomes version 1)", description=_UPLOAD_DESCRIPTION,
             responses=problems(401, 403, 409, 413, 422))
def upload_dataset(
    principal: Operator, session: SessionDep, state: StateDep, response: Response,
    file: Annotated[UploadFile, File(description="The dataset: .npz, .hdf5, or a .zip/.tar of a native or Minari "
                                                 "dataset directory.")],
    format: Annotated[DatasetFormat, Form(description="How to read the file.")],
    name: Annotated[str, Form(min_length=1, max_length=200, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$",
                              description="Dataset name, unique per tenant; prefixes generated trajectory IDs.")],
    env_id: Annotated[str | None, Form(min_length=1, max_length=100, json_schema_extra=_env_id_enum,
                                       description="The task suite the data comes from: a short name (hopper, "
                                                   "halfcheetah, walker2d, ant, cheetah-dir, cheetah-vel, ant-dir) "
                                                   "or its gym id (e.g. HalfCheetah-v5). Required when the file "
                                                   "names no environment (plain NPZ, D4RL HDF5); must agree with "
                                                   "the file's when it names one.")] = None,
) -> DatasetCreated:
    settings = state.settings
    if env_id is not None and env_id not in lineage.known_env_ids():  # refused before the upload is read
        valid = lineage.known_env_ids()
        raise _env_id_problem(lineage.UploadEnvError(
            f"env_id {env_id!r} is not a known environment; valid values: {', '.join(valid)}.",
            slug="unknown-environment", file_env_id=None, valid=valid), env_id)
    existing = session.execute(select(Dataset.id).where(Dataset.tenant_id == principal.tenant_id,
                                                        Dataset.name == name)).scalar_one_or_none()
    if existing is not None:
        raise ProblemError(409, "conflict", f"A dataset named {name!r} already exists (ID {existing}).",
                           existing_id=existing)
    session.rollback()  # parsing may take seconds: hold no transaction (on SQLite, the write lock) meanwhile
    with staged_upload(file, state.store, settings.max_upload_bytes) as (path, size):
        try:
            data = lineage.import_dataset_file(path, format, name, max_bytes=settings.max_upload_bytes * UNPACK_FACTOR,
                                               max_decoded_bytes=settings.max_decoded_bytes, env_id=env_id)
        except lineage.DecodedTooLargeError as exc:
            amount = f"{exc.decoded_bytes} bytes" if exc.complete else f"at least {exc.decoded_bytes} bytes"
            raise ProblemError(
                413, "decoded-too-large",
                f"The uploaded {format} file decodes to {amount} ({exc.largest[0]!r} alone to {exc.largest[1]} "
                f"bytes), over the limit of {exc.limit_bytes} bytes on decoded data (RFF_MAX_DECODED_BYTES).",
                limit_bytes=exc.limit_bytes, decoded_bytes=exc.decoded_bytes, format=format) from exc
        except lineage.UploadEnvError as exc:
            raise _env_id_problem(exc, env_id) from exc
        except lineage.DatasetImportError as exc:
            raise ProblemError(422, "invalid-upload", f"The file cannot be read as {format}: {exc}",
                               format=format) from exc
    dataset = Dataset(tenant_id=principal.tenant_id, name=name)
    session.add(dataset)
    session.flush()
    append_event(session, tenant_id=principal.tenant_id, event_type="dataset.created", actor=principal.actor,
                 payload={"dataset_id": dataset.id, "name": name, "source_format": format, "upload_bytes": size})
    try:
        lineage.register_dataset_version(session, state.store, settings, tenant_id=principal.tenant_id,
                                         dataset=dataset, data=data, source_format=format, parent=None, job_id=None,
                                         actor=principal.actor)
        session.commit()
    except lineage.LineageError as exc:
        session.rollback()
        raise ProblemError(422, "invalid-upload", f"The dataset cannot be registered: {exc}") from exc
    except IntegrityError as exc:  # a concurrent upload took the name between our check and our commit
        session.rollback()
        raise ProblemError(409, "conflict", f"A dataset named {name!r} already exists.") from exc
    response.headers["Location"] = f"/v1/datasets/{dataset.id}"
    return DatasetCreated(**_detail(session, dataset).model_dump())


@router.get("", response_model=PageOf[DatasetOut], operation_id="listDatasets", summary="List datasets",
            responses=problems(400, 401, 403))
def list_datasets(principal: Reader, session: SessionDep, state: StateDep, page: PageDep) -> PageOf[DatasetOut]:
    result = paginate(session, select(Dataset).where(Dataset.tenant_id == principal.tenant_id),
                      columns=[Dataset.created_at, Dataset.id], scope=["datasets", principal.tenant_id],
                      codec=state.codec, page_size=page.size, page_token=page.token)
    versions = _versions(session, [d.id for d in result.items])
    items = [dataset_out(d, versions[d.id][-1] if versions[d.id] else None) for d in result.items]
    return PageOf[DatasetOut](items=items, next_page_token=result.next_page_token)


@router.get("/{dataset_id}", response_model=DatasetDetail, operation_id="getDataset",
            summary="A dataset with its versions", responses=problems(401, 403, 404))
def get_dataset(dataset_id: str, principal: Reader, session: SessionDep) -> DatasetDetail:
    return _detail(session, get_owned(session, Dataset, dataset_id, principal.tenant_id, "dataset"))


def _gone(ds_name: str, dataset_id: str) -> ProblemError:
    return ProblemError(410, "dataset-deleted", f"Dataset {ds_name!r} was deleted: every version was purged and its "
                        "trajectories erased, so there is nothing to export.", dataset_id=dataset_id)


def _export_etag(version: DatasetVersion) -> str:
    # Weak (RFC 9110 §8.8.1): the same content, not the same bytes. A version's content never changes.
    return f'W/"{version.id}-{version.fingerprint[:16]}"'


_EXPORT_HEADERS = {
    "X-RFF-Dataset-Version-Id": {"description": "The exported dataset version's ID", "schema": {"type": "string"}},
    "X-RFF-Dataset-Version": {"description": "Its number on the dataset's line", "schema": {"type": "integer"}},
    "X-RFF-Trajectories": {"description": "How many trajectories it holds", "schema": {"type": "integer"}},
}


def _write_export(store: ArtifactStore, version: DatasetVersion, path: FilePath) -> TrajectoryDataset | None:
    """``version`` written to ``path`` as NPZ (its blobs verified on the way); None when its blobs are gone (a
    purge committed meanwhile)."""
    try:
        with lineage.materialize_dataset_version(store, version) as directory:
            data = TrajectoryDataset.load(directory)
    except (ArtifactError, FileNotFoundError):
        return None
    from rff_core.data.formats import to_npz

    to_npz(data, path)
    return data


@router.get("/{dataset_id}/export", response_class=FileResponse, operation_id="exportDataset",
            summary="Download the dataset's current content as one NPZ (operator scope; audited)",
            description="The newest version of the dataset's line — without any trajectory a purge or an unlearning "
                        "job removed — as one NPZ with every trajectory's ID in its manifest "
                        "(rff_core.data.formats.to_npz); `POST /v1/datasets` with `format=npz` takes it back. "
                        "Audited as `dataset.exported`. A dataset purged entirely is 410 `dataset-deleted`. The "
                        "ETag is weak (the archive's bytes differ between exports, its content does not).",
            responses={200: {"content": {EXPORT_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}}},
                             "description": "The NPZ (Content-Disposition names it <dataset>-v<version>.npz).",
                             "headers": _EXPORT_HEADERS},
                       **problems(401, 403, 404, 409, 410)})
def export_dataset(dataset_id: str, principal: Operator, session: SessionDep, state: StateDep,
                   request: Request) -> Response:
    ds = get_owned(session, Dataset, dataset_id, principal.tenant_id, "dataset")
    name = ds.name
    conditions = [v.encode("latin-1") for v in request.headers.getlist("if-none-match")]
    for _ in range(_EXPORT_ATTEMPTS):
        newest = lineage.newest_dataset_version(session, dataset_id)
        if newest is None or newest.bundle is None:
            raise _gone(name, dataset_id)
        etag = _export_etag(newest)
        if conditions and matches(conditions, etag.removeprefix("W/").encode()):  # weak comparison
            return Response(status_code=304, headers={"ETag": etag, "Cache-Control": CACHE_CONTROL.decode()})
        version_id, number = newest.id, newest.version
        keys = [t.id_key for t in lineage.dataset_version_members(session, newest)]
        session.expunge(newest)  # kept readable after the rollback
        session.rollback()  # the archive may take seconds: hold no transaction (on SQLite, the write lock) meanwhile
        workdir = FilePath(tempfile.mkdtemp(dir=state.store.scratch, prefix="export-"))
        path = workdir / f"{name}-v{number}.npz"
        sent = False
        try:
            data = _write_export(state.store, newest, path)
            current = lineage.newest_dataset_version(session, dataset_id, lock=True)
            if data is None or current is None or current.id != version_id or current.bundle is None:
                continue  # purged or moved on while the archive was written: export the line's new head
            append_event(session, tenant_id=principal.tenant_id, event_type="dataset.exported", actor=principal.actor,
                         trajectory_keys=keys,
                         payload={"dataset_id": dataset_id, "dataset_version_id": version_id, "version": number,
                                  "fingerprint": data.fingerprint(), "num_trajectories": data.num_trajectories,
                                  "num_transitions": data.num_transitions, "format": "npz",
                                  "bytes": path.stat().st_size})
            session.commit()
            sent = True
            return FileResponse(path, media_type=EXPORT_MEDIA_TYPE, filename=path.name,
                                background=BackgroundTask(shutil.rmtree, workdir, ignore_errors=True),
                                headers={"ETag": etag, "Cache-Control": CACHE_CONTROL.decode(),
                                         "X-RFF-Dataset-Version-Id": version_id, "X-RFF-Dataset-Version": str(number),
                                         "X-RFF-Trajectories": str(data.num_trajectories)})
        finally:
            if not sent:
                session.rollback()
                shutil.rmtree(workdir, ignore_errors=True)
    raise ProblemError(409, "conflict", f"Dataset {name!r} changed {_EXPORT_ATTEMPTS} times while it was being "
                       "exported (trajectories purged meanwhile); retry.", dataset_id=dataset_id)


def _trajectory_out(t: Trajectory, numbers: dict[str, int]) -> TrajectoryOut:
    deleted = t.status == TrajectoryStatus.DELETED
    links = {"dataset": f"/v1/datasets/{t.dataset_id}"}
    if not deleted and t.external_id is not None:
        links["self"] = f"/v1/datasets/{t.dataset_id}/trajectories/{quote(t.external_id, safe='/')}"
    # A deleted trajectory shows only its keyed hash and when it went: no ID, content hash, task or length.
    return TrajectoryOut(trajectory_id=None if deleted else t.external_id, id_key=t.id_key,
                         status="deleted" if deleted else "active",
                         content_sha256=None if deleted else t.content_sha256, task=None if deleted else t.task,
                         length=None if deleted else t.length, added_in_version=numbers[t.added_in_version_id],
                         deleted_in_version=numbers.get(t.deleted_in_version_id or ""), deleted_at=t.deleted_at,
                         links=links)


def _numbers(session: Session, dataset_id: str) -> dict[str, int]:
    return dict(session.execute(select(DatasetVersion.id, DatasetVersion.version).where(
        DatasetVersion.dataset_id == dataset_id)).tuples().all())


@router.get("/{dataset_id}/trajectories", response_model=PageOf[TrajectoryOut], operation_id="listTrajectories",
            summary="The dataset's trajectories in dataset order", responses=problems(400, 401, 403, 404))
def list_trajectories(
    dataset_id: str, principal: Reader, session: SessionDep, state: StateDep, page: PageDep,
    status: Annotated[Literal["active", "deleted"] | None, Query(description="Only this status.")] = None,
) -> PageOf[TrajectoryOut]:
    ds = get_owned(session, Dataset, dataset_id, principal.tenant_id, "dataset")
    stmt = select(Trajectory).where(Trajectory.dataset_id == ds.id, Trajectory.tenant_id == principal.tenant_id)
    if status is not None:
        stmt = stmt.where(Trajectory.status == status)
    result = paginate(session, stmt, columns=[Trajectory.position],
                      scope=["trajectories", principal.tenant_id, ds.id, status], codec=state.codec,
                      page_size=page.size, page_token=page.token)
    numbers = _numbers(session, ds.id)
    return PageOf[TrajectoryOut](items=[_trajectory_out(t, numbers) for t in result.items],
                                 next_page_token=result.next_page_token)


def _row_by_id(session: Session, state: StateDep, ds: Dataset, trajectory_id: str) -> Trajectory:
    """The dataset's row of ``trajectory_id``, found by keyed hash (so a deleted one is found too), else 404."""
    key = trajectory_key(state.settings.secret_key, ds.id, trajectory_id)
    row = session.execute(select(Trajectory).where(Trajectory.dataset_id == ds.id, Trajectory.id_key == key,
                                                   Trajectory.tenant_id == ds.tenant_id)).scalar_one_or_none()
    if row is None:
        raise ProblemError(404, "not-found", f"Dataset {ds.name!r} holds no trajectory {trajectory_id!r}.",
                           resource="trajectory", id=trajectory_id)
    return row


@router.get("/{dataset_id}/trajectories/{trajectory_id:path}", response_model=TrajectoryOut,
            operation_id="getTrajectory", summary="Look a trajectory up by its ID",
            responses=problems(401, 403, 404, 410))
def get_trajectory(
    dataset_id: str, principal: Reader, session: SessionDep, state: StateDep,
    trajectory_id: TrajectoryIdPath,
) -> TrajectoryOut:
    ds = get_owned(session, Dataset, dataset_id, principal.tenant_id, "dataset")
    row = _row_by_id(session, state, ds, trajectory_id)
    if row.status == TrajectoryStatus.DELETED:
        request_id, version = deletion_provenance(session, [row])[row.id]
        by = f"by request {request_id}" if request_id else "by a deletion request"
        where = f" in dataset version {version}" if version is not None else ""
        raise ProblemError(410, "trajectory-deleted", f"Trajectory {trajectory_id!r} was deleted {by}{where}.",
                           id_key=row.id_key, deleted_by_request_id=request_id, deleted_in_version=version,
                           deleted_at=row.deleted_at.isoformat() if row.deleted_at else None)
    return _trajectory_out(row, _numbers(session, ds.id))


_LIST_CAP = 100


def _in_use(what: str, found: Blockers) -> ProblemError:
    parts = []
    if found.jobs:
        parts.append(f"{len(found.jobs)} unfinished job(s) on the dataset ("
                     + ", ".join(f"{j.kind} job {j.id} ({j.status})" for j in found.jobs[:5]) + ")")
    if found.models:
        parts.append(f"{len(found.models)} model version(s) trained on it ("
                     + ", ".join(f"{mv.id} (model {mv.model_id} v{mv.version})" for mv in found.models[:5]) + ")")
    hint = (" Erase its trajectories with POST /v1/deletion-requests instead: that unlearns them from the models "
            "and purges the data." if found.models else " Retry once the jobs are finished.")
    return ProblemError(409, "data-in-use", f"{what} is still in use: {'; '.join(parts)}; nothing was deleted."
                        + hint, jobs=[{"id": j.id, "kind": j.kind, "status": j.status} for j in found.jobs],
                        model_versions=[{"id": mv.id, "model_id": mv.model_id, "version": mv.version}
                                        for mv in found.models])


def _purge_out(ds: Dataset, purged: Purged, event_type: str) -> PurgeOut:
    after = purged.dataset_version_after
    return PurgeOut(dataset_id=ds.id, dataset_deleted=after is None,
                    new_dataset_version_id=None if after is None else after.id,
                    erased_count=len(purged.erased_keys), erased_trajectory_keys=purged.erased_keys[:_LIST_CAP],
                    purged_dataset_version_ids=purged.purged_dataset_version_ids,
                    retained_dataset_version_ids=purged.retained_dataset_version_ids,
                    blobs_deleted=len(purged.doomed_blobs), audit_event_type=event_type,
                    links={"dataset": f"/v1/datasets/{ds.id}",
                           "audit_events": "/v1/audit-events?event_type=" + event_type})


def _commit_purge(session: Session, state: StateDep, purged: Purged) -> None:
    """Record the doomed blobs, commit, then delete them (a crash in between: the sweeper does)."""
    lineage.schedule_blob_deletions(session, purged.doomed_blobs, job_id=None)
    session.commit()
    if purged.doomed_blobs:
        try:
            lineage.drain_blob_deletions(session, state.store)
            session.commit()
        except Exception:  # committed: the purge stands; the sweeper's next sweep deletes the blobs
            session.rollback()


@router.delete("/{dataset_id}", response_model=PurgeOut, operation_id="deleteDataset",
               summary="Delete a dataset: purge every version and erase every trajectory (operator scope)",
               responses=problems(401, 403, 404, 409, 410))
def delete_dataset(dataset_id: str, principal: Operator, session: SessionDep, state: StateDep) -> PurgeOut:
    ds = get_owned(session, Dataset, dataset_id, principal.tenant_id, "dataset")
    newest = lineage.newest_dataset_version(session, ds.id, lock=True)
    if newest is None or newest.bundle is None:
        raise ProblemError(410, "dataset-deleted", f"Dataset {ds.name!r} was already deleted.", dataset_id=ds.id)
    found = blockers(session, ds, None)
    if found:
        raise _in_use(f"Dataset {ds.name!r}", found)
    purged = purge_dataset(session, tenant_id=principal.tenant_id, dataset=ds, request_id=None, job_id=None,
                           actor=principal.actor)
    append_event(session, tenant_id=principal.tenant_id, event_type="dataset.deleted", actor=principal.actor,
                 trajectory_keys=purged.erased_keys,
                 payload={"dataset_id": ds.id, "erased_count": len(purged.erased_keys),
                          "purged_dataset_versions": purged.purged_dataset_version_ids,
                          "blobs_deleted": len(purged.doomed_blobs)})
    _commit_purge(session, state, purged)
    return _purge_out(ds, purged, "dataset.deleted")


@router.delete("/{dataset_id}/trajectories/{trajectory_id:path}", response_model=PurgeOut,
               operation_id="deleteTrajectory",
               summary="Delete one trajectory: a new dataset version without it, older data purged (operator scope)",
               responses=problems(401, 403, 404, 409, 410))
def delete_trajectory(
    dataset_id: str, principal: Operator, session: SessionDep, state: StateDep,
    trajectory_id: TrajectoryIdPath,
) -> PurgeOut:
    ds = get_owned(session, Dataset, dataset_id, principal.tenant_id, "dataset")
    lineage.newest_dataset_version(session, ds.id, lock=True)  # one purge or derivation of the line at a time
    row = _row_by_id(session, state, ds, trajectory_id)
    if row.status == TrajectoryStatus.DELETED:
        raise ProblemError(410, "trajectory-deleted", f"Trajectory {trajectory_id!r} was already deleted.",
                           id_key=row.id_key, deleted_at=row.deleted_at.isoformat() if row.deleted_at else None)
    found = blockers(session, ds, [row])
    if found:
        raise _in_use(f"Trajectory {trajectory_id!r} of dataset {ds.name!r}", found)
    purged = purge_rows(session, state.store, state.settings, tenant_id=principal.tenant_id, dataset=ds, rows=[row],
                        request_id=None, job_id=None, actor=principal.actor)
    after = purged.dataset_version_after
    append_event(session, tenant_id=principal.tenant_id, event_type="trajectory.deleted", actor=principal.actor,
                 trajectory_keys=[row.id_key],
                 payload={"dataset_id": ds.id, "new_dataset_version_id": None if after is None else after.id,
                          "purged_dataset_versions": purged.purged_dataset_version_ids,
                          "erased_count": len(purged.erased_keys), "blobs_deleted": len(purged.doomed_blobs)})
    _commit_purge(session, state, purged)
    return _purge_out(ds, purged, "trajectory.deleted")
