"""Models, their versions (lineage), aliases, and training jobs.

``POST /v1/models/{id}/train`` creates a ``train`` job (202 + ``Location`` of the job; the worker trains).
``POST /v1/models/{id}/versions`` registers a checkpoint archive written by ``rff train`` (validated by
:mod:`service.lineage` from its safetensors headers and ``state.json``, without torch). A model's first version
gets the ``production`` alias; ``PUT /v1/models/{id}/aliases/{alias}`` moves an alias and appends the move to
the alias history and the audit log. A version whose weights were purged (it was trained on erased data and
superseded by an unlearned version) cannot be pointed at.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, File, Form, Header, Path, Request, Response, UploadFile
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service import idempotency, lineage
from service.api.common import (
    enqueue_committed,
    get_owned,
    job_out,
    model_out,
    model_version_out,
    problems,
    unknown_reference,
)
from service.api.deps import Operator, PageDep, Principal, Reader, SessionDep, StateDep
from service.api.idempotent import idempotent_call
from service.api.pagination import paginate
from service.api.schemas import (
    AliasesOut,
    AliasMoveIn,
    AliasMoveOut,
    AliasOut,
    JobOut,
    LineageEntry,
    ModelCreate,
    ModelDetail,
    ModelOut,
    ModelVersionDetail,
    ModelVersionOut,
    PageOf,
    StoredStr,
    TrainRequest,
)
from service.api.uploads import staged_upload
from service.audit_log import append_event
from service.models import AliasMove, DatasetVersion, Job, Model, ModelAlias, ModelVersion, VersionStatus
from service.problems import ProblemError

__all__ = ["ALIAS_PATTERN", "router", "versions_router"]

router = APIRouter(prefix="/v1/models", tags=["models"])
versions_router = APIRouter(prefix="/v1/model-versions", tags=["models"])

ALIAS_PATTERN = r"^[a-z][a-z0-9_\-]{0,63}$"
_MAX_LINEAGE = 10_000  # a lineage chain longer than this is a cycle in corrupted data, not a real history


def _owned_dataset_version(session: Session, tenant_id: str, version_id: str, field: str) -> DatasetVersion:
    dv = session.execute(select(DatasetVersion).where(DatasetVersion.id == version_id,
                                                      DatasetVersion.tenant_id == tenant_id)).scalar_one_or_none()
    if dv is None:
        raise unknown_reference(field, "dataset version", version_id)
    if dv.bundle is None:
        newest = session.execute(select(DatasetVersion.id).where(DatasetVersion.dataset_id == dv.dataset_id)
                                 .order_by(DatasetVersion.version.desc()).limit(1)).scalar_one()
        raise ProblemError(409, "conflict", f"Dataset version {dv.version} ({dv.id}) was purged because it held "
                           f"erased trajectories; use the dataset's newest version {newest}.",
                           newest_dataset_version_id=newest)
    return dv


@router.post("", status_code=201, response_model=ModelDetail, operation_id="createModel", summary="Create a model",
             responses=problems(401, 403, 409, 413, 422))
def create_model(body: ModelCreate, principal: Operator, session: SessionDep, response: Response) -> ModelDetail:
    existing = session.execute(select(Model.id).where(Model.tenant_id == principal.tenant_id,
                                                      Model.name == body.name)).scalar_one_or_none()
    if existing is not None:
        raise ProblemError(409, "conflict", f"A model named {body.name!r} already exists (ID {existing}).",
                           existing_id=existing)
    model = Model(tenant_id=principal.tenant_id, name=body.name)
    session.add(model)
    session.flush()
    append_event(session, tenant_id=principal.tenant_id, event_type="model.created", actor=principal.actor,
                 model_id=model.id, payload={"name": body.name})
    try:
        session.commit()
    except IntegrityError as exc:
        session.rollback()
        raise ProblemError(409, "conflict", f"A model named {body.name!r} already exists.") from exc
    response.headers["Location"] = f"/v1/models/{model.id}"
    return ModelDetail(**model_out(session, model).model_dump())


@router.get("", response_model=PageOf[ModelOut], operation_id="listModels", summary="List models",
            responses=problems(400, 401, 403))
def list_models(principal: Reader, session: SessionDep, state: StateDep, page: PageDep) -> PageOf[ModelOut]:
    result = paginate(session, select(Model).where(Model.tenant_id == principal.tenant_id),
                      columns=[Model.created_at, Model.id], scope=["models", principal.tenant_id],
                      codec=state.codec, page_size=page.size, page_token=page.token)
    return PageOf[ModelOut](items=[model_out(session, m) for m in result.items], next_page_token=result.next_page_token)


@router.get("/{model_id}", response_model=ModelDetail, operation_id="getModel", summary="A model",
            responses=problems(401, 403, 404))
def get_model(model_id: str, principal: Reader, session: SessionDep) -> ModelDetail:
    model = get_owned(session, Model, model_id, principal.tenant_id, "model")
    return ModelDetail(**model_out(session, model).model_dump())


def _create_train_job(session: Session, principal: Principal, model_id: str, body: TrainRequest) -> Job:
    dv = _owned_dataset_version(session, principal.tenant_id, body.dataset_version_id, "dataset_version_id")
    job = Job(tenant_id=principal.tenant_id, kind="train", model_id=model_id, dataset_version_id=dv.id,
              method="train", config={"steps": body.steps, "seed": body.seed,
                                      "agent_overrides": dict(body.agent_overrides)})
    session.add(job)
    session.flush()
    append_event(session, tenant_id=principal.tenant_id, event_type="job.created", actor=principal.actor,
                 model_id=model_id, job_id=job.id,
                 payload={"kind": "train", "dataset_version_id": dv.id, "config": job.config})
    return job


@router.post("/{model_id}/train", status_code=202, response_model=JobOut, operation_id="trainModel",
             summary="Start a training job (202 + Location of the job)",
             responses={**problems(400, 401, 403, 404, 409, 413, 422),
                        202: {"headers": {"Location": {"description": "The job", "schema": {"type": "string"}}}}})
def train_model(
    model_id: str, body: TrainRequest, principal: Operator, session: SessionDep, state: StateDep, request: Request,
    idempotency_key: Annotated[str | None, Header(alias="Idempotency-Key",
                                                  description="Makes retries safe (≤ 255 characters).")] = None,
) -> Any:
    key = idempotency.parse_key(idempotency_key)
    owned_id = get_owned(session, Model, model_id, principal.tenant_id, "model").id
    session.rollback()  # the work runs in its own transaction; do not hold this one (SQLite's lock) meanwhile

    def work(work_session: Session) -> tuple[idempotency.StoredResponse, list[Job]]:
        job = _create_train_job(work_session, principal, owned_id, body)
        payload = job_out(job).model_dump(mode="json")
        return idempotency.StoredResponse(202, payload, {"Location": f"/v1/jobs/{job.id}"}), [job]

    return idempotent_call(state, principal, key, route=f"POST /v1/models/{owned_id}/train",
                           body=body.model_dump(mode="json", exclude_unset=True), instance=request.url.path, work=work,
                           after_commit=lambda jobs: enqueue_committed(state, jobs))


@router.post("/{model_id}/versions", status_code=201, response_model=ModelVersionDetail,
             operation_id="uploadModelVersion", summary="Register an uploaded checkpoint as the next version",
             responses=problems(401, 403, 404, 409, 413, 422))
def upload_version(
    model_id: str, principal: Operator, session: SessionDep, state: StateDep, response: Response,
    file: Annotated[UploadFile, File(description="A .zip or .tar of a checkpoint directory written by `rff train` "
                                                 "(weights.safetensors, training.safetensors, state.json).")],
    dataset_version_id: Annotated[StoredStr, Form(min_length=1, max_length=36,
                                            description="The dataset version it was trained on.")],
) -> ModelVersionDetail:
    model = get_owned(session, Model, model_id, principal.tenant_id, "model")
    dv = _owned_dataset_version(session, principal.tenant_id, dataset_version_id, "dataset_version_id")
    with staged_upload(file, state.store, state.settings.max_upload_bytes) as (path, _size):
        try:
            version = lineage.register_uploaded_checkpoint(session, state.store, state.settings,
                                                           tenant_id=principal.tenant_id, model=model,
                                                           archive_path=path, dataset_version=dv,
                                                           actor=principal.actor)
            session.commit()
        except lineage.LineageError as exc:
            session.rollback()
            raise ProblemError(422, "invalid-upload", f"The checkpoint cannot be registered: {exc}") from exc
    response.headers["Location"] = f"/v1/model-versions/{version.id}"
    return _version_detail(session, version)


@router.get("/{model_id}/versions", response_model=PageOf[ModelVersionOut], operation_id="listModelVersions",
            summary="The model's versions, oldest first", responses=problems(400, 401, 403, 404))
def list_versions(model_id: str, principal: Reader, session: SessionDep, state: StateDep,
                  page: PageDep) -> PageOf[ModelVersionOut]:
    model = get_owned(session, Model, model_id, principal.tenant_id, "model")
    result = paginate(session, select(ModelVersion).where(ModelVersion.model_id == model.id,
                                                          ModelVersion.tenant_id == principal.tenant_id),
                      columns=[ModelVersion.version], scope=["model-versions", principal.tenant_id, model.id],
                      codec=state.codec, page_size=page.size, page_token=page.token)
    return PageOf[ModelVersionOut](items=[model_version_out(v) for v in result.items],
                                   next_page_token=result.next_page_token)


def _version_detail(session: Session, version: ModelVersion) -> ModelVersionDetail:
    chain: list[LineageEntry] = []
    current: ModelVersion | None = version
    seen: set[str] = set()
    while current is not None and current.id not in seen and len(chain) < _MAX_LINEAGE:
        seen.add(current.id)
        chain.append(LineageEntry(id=current.id, version=current.version, method=current.method,
                                  dataset_version_id=current.dataset_version_id,
                                  created_by_job_id=current.created_by_job_id,
                                  weights_sha256=current.weights_sha256, purged=not current.bundle))
        parent_id = current.parent_version_id
        current = None if parent_id is None else session.execute(select(ModelVersion).where(
            ModelVersion.id == parent_id, ModelVersion.tenant_id == version.tenant_id)).scalar_one_or_none()
    return ModelVersionDetail(**model_version_out(version).model_dump(), lineage=chain)


@versions_router.get("/{version_id}", response_model=ModelVersionDetail, operation_id="getModelVersion",
                     summary="A model version with its lineage (parent chain)", responses=problems(401, 403, 404))
def get_version(version_id: str, principal: Reader, session: SessionDep) -> ModelVersionDetail:
    return _version_detail(session, get_owned(session, ModelVersion, version_id, principal.tenant_id,
                                              "model version"))


def _aliases(session: Session, model: Model) -> AliasesOut:
    rows = session.execute(select(ModelAlias, ModelVersion.version).join(
        ModelVersion, ModelVersion.id == ModelAlias.model_version_id).where(
        ModelAlias.model_id == model.id).order_by(ModelAlias.alias)).tuples().all()
    history = session.execute(select(AliasMove).where(AliasMove.model_id == model.id).order_by(
        AliasMove.moved_at, AliasMove.id)).scalars()
    return AliasesOut(aliases=[AliasOut(alias=a.alias, model_version_id=a.model_version_id, version=v,
                                        updated_at=a.updated_at) for a, v in rows],
                      history=[AliasMoveOut.model_validate(m) for m in history])


@router.get("/{model_id}/aliases", response_model=AliasesOut, operation_id="listModelAliases",
            summary="The model's aliases and their history", responses=problems(401, 403, 404))
def list_aliases(model_id: str, principal: Reader, session: SessionDep) -> AliasesOut:
    return _aliases(session, get_owned(session, Model, model_id, principal.tenant_id, "model"))


@router.put("/{model_id}/aliases/{alias}", response_model=AliasesOut, operation_id="moveModelAlias",
            summary="Point an alias at a version (appends to the alias history)",
            responses=problems(401, 403, 404, 409, 413, 422))
def move_alias(
    model_id: str, body: AliasMoveIn, principal: Operator, session: SessionDep,
    alias: Annotated[str, Path(pattern=ALIAS_PATTERN, description="Lower-case name, e.g. production.")],
) -> AliasesOut:
    model = get_owned(session, Model, model_id, principal.tenant_id, "model")
    version = session.execute(select(ModelVersion).where(ModelVersion.id == body.version_id,
                                                         ModelVersion.model_id == model.id,
                                                         ModelVersion.tenant_id == principal.tenant_id)
                              ).scalar_one_or_none()
    if version is None:
        raise unknown_reference("version_id", f"version of model {model.name!r}", body.version_id)
    if version.status == VersionStatus.HELD:
        raise ProblemError(409, "version-held", f"Version {version.version} of model {model.name!r} is held by the "
                           "utility gate; it goes live only through POST /v1/jobs/{id}/decision (accept), which also "
                           f"purges and certifies: see job {version.created_by_job_id}.",
                           job_id=version.created_by_job_id)
    if not version.bundle:
        raise ProblemError(409, "conflict", f"Version {version.version} of model {model.name!r} was purged (it was "
                           "trained on erased trajectories and superseded); point the alias at a newer version.")
    lineage.move_alias(session, tenant_id=principal.tenant_id, model=model, alias=alias, version=version,
                       moved_by=principal.actor)
    session.commit()
    return _aliases(session, model)
