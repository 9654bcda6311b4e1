"""Request and response models of the HTTP API (the OpenAPI document is generated from these).

Request bodies forbid unknown fields (a typo is an error, not a silently ignored option) and bound every
string, list and free-form object. Deleted trajectories appear only by their keyed hash.
"""

from __future__ import annotations

import re
from datetime import datetime
from typing import Annotated, Any, Generic, Literal, TypeVar

from pydantic import (
    AwareDatetime,
    BaseModel,
    ConfigDict,
    Field,
    GetCoreSchemaHandler,
    GetJsonSchemaHandler,
    StringConstraints,
    WithJsonSchema,
    field_validator,
    model_validator,
)
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import CoreSchema, core_schema

from service.security import SCOPES, canonical_json
from service.settings import MAX_REQUEST_WINDOW_DAYS

__all__ = [
    "MAX_EXTERNAL_ID_CHARS",
    "MAX_STATUS_CALLBACK_URLS",
    "STORABLE_PATTERN",
    "UNLEARNING_METHODS",
    "AliasMoveIn",
    "AliasMoveOut",
    "AliasOut",
    "AliasesOut",
    "ApiKeyCreate",
    "ApiKeyCreated",
    "ApiKeyOut",
    "AuditEventOut",
    "CallbackUrl",
    "CertificateOut",
    "CertificatesOut",
    "ChainVerificationOut",
    "DatasetCreated",
    "DatasetDetail",
    "DatasetOut",
    "DatasetVersionOut",
    "DecisionIn",
    "DecisionOut",
    "DeletionRequestAccepted",
    "DeletionRequestCreate",
    "DeletionRequestExtend",
    "DeletionRequestOut",
    "Health",
    "JobOut",
    "JobRef",
    "LineageEntry",
    "ModelCreate",
    "ModelDetail",
    "ModelOut",
    "ModelVersionDetail",
    "ModelVersionOut",
    "PageOf",
    "ProblemDetails",
    "ProblemTypeOut",
    "PurgeOut",
    "Selector",
    "StoredStr",
    "TenantOut",
    "TenantUpdate",
    "TrainRequest",
    "TrajectoryOut",
    "TrajectoryWhereabouts",
    "WebhookAttemptOut",
    "WebhookDeliveriesOut",
    "WebhookDeliveryOut",
    "WebhookEndpointCreate",
    "WebhookEndpointCreated",
    "WebhookEndpointOut",
    "unstorable",
]

T = TypeVar("T")

UNLEARNING_METHODS = ("rff", "retrain", "finetune", "random_reward", "trajdeleter", "erasediff")
"""The names of rff_core.unlearning's registry, repeated here because importing it would import torch."""

UnlearningMethod = Literal["rff", "retrain", "finetune", "random_reward", "trajdeleter", "erasediff"]
Scope = Literal["requester", "operator", "auditor", "admin"]
assert set(Scope.__args__) == set(SCOPES)  # type: ignore[attr-defined]

MAX_CONFIG_BYTES = 16 * 1024
MAX_CONFIG_DEPTH = 6
MAX_REASON_CHARS = 2000
MAX_EXTERNAL_ID_CHARS = 255  # the width of deletion_requests.external_id
MAX_TRAJECTORY_ID_CHARS = 500  # the width of trajectories.external_id
MAX_TASK_INDEX = 2**31 - 1  # trajectories.task is a 32-bit INTEGER

STORABLE_PATTERN = r"^[^\x00]*$"
"""What every text field the service stores matches: no NUL (PostgreSQL text cannot hold one). Nor may it hold
an unpaired UTF-16 surrogate (``"\\ud800"`` is valid JSON but not Unicode, and cannot be encoded to UTF-8); a JSON
schema string is Unicode by definition, so the pattern need not say so."""
_UNSTORABLE = re.compile("[\x00\ud800-\udfff]")
_SURROGATE = re.compile("[\ud800-\udfff]")


def unstorable(value: str, *, nul_allowed: bool = False) -> str | None:
    """Why ``value`` cannot be stored as text (``"a NUL character at position 3"``), or None if it can
    (``nul_allowed``: inside a JSON column, where a NUL is stored escaped)."""
    found = (_SURROGATE if nul_allowed else _UNSTORABLE).search(value)
    if found is None:
        return None
    what = "a NUL character" if found.group() == "\x00" else "an unpaired surrogate code point"
    return f"{what} at position {found.start()}"


def _storable(value: str) -> str:
    reason = unstorable(value)
    if reason is not None:
        raise ValueError(f"must not contain {reason}")
    return value


class _Storable:
    """``Annotated`` marker: the string must be storable text (:data:`STORABLE_PATTERN`), checked with a message
    naming the character, and declared as that pattern in the JSON schema (unless the field has its own)."""

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> CoreSchema:
        return core_schema.no_info_after_validator_function(_storable, handler(source))

    def __get_pydantic_json_schema__(self, schema: CoreSchema, handler: GetJsonSchemaHandler) -> JsonSchemaValue:
        out = handler(schema)
        out.setdefault("pattern", STORABLE_PATTERN)
        return out


StoredStr = Annotated[str, _Storable()]
"""A request string that is stored or compared in the database: no NUL, no unpaired surrogate."""
TrajectoryId = Annotated[str, StringConstraints(min_length=1, max_length=MAX_TRAJECTORY_ID_CHARS), _Storable()]
CallbackUrl = Annotated[str, StringConstraints(min_length=1, max_length=2048), _Storable()]
"""A status callback destination (``https://…``; checked by service.notify.destinations, whose refusal names it)."""
MAX_STATUS_CALLBACK_URLS = 5
TaskIndex = Annotated[int, WithJsonSchema({"type": "integer", "minimum": 0, "maximum": MAX_TASK_INDEX})]
"""A task index (range checked by :class:`Selector`, whose message names it, rather than per union member)."""
_TASK_LIST_SCHEMA = {"type": "array", "minItems": 1, "maxItems": 1000,
                     "items": {"type": "integer", "minimum": 0, "maximum": MAX_TASK_INDEX}}


def _depth(value: Any) -> int:
    if isinstance(value, dict):
        return 1 + max((_depth(v) for v in value.values()), default=0)
    if isinstance(value, list):
        return 1 + max((_depth(v) for v in value), default=0)
    return 0


def _unstorable_text(value: Any, path: str) -> str | None:
    """Where a free-form JSON value holds a string (or key) that is not Unicode text, and why."""
    if isinstance(value, str):
        reason = unstorable(value, nul_allowed=True)
        return None if reason is None else f"{path}: {reason}"
    if isinstance(value, dict):
        for key, item in value.items():
            found = _unstorable_text(key, f"{path} (a key)") or _unstorable_text(item, f"{path}.{key}")
            if found:
                return found
    if isinstance(value, list):
        for i, item in enumerate(value):
            found = _unstorable_text(item, f"{path}[{i}]")
            if found:
                return found
    return None


def _bounded_object(value: dict[str, Any] | None, what: str) -> dict[str, Any] | None:
    if value is None:
        return None
    if _depth(value) > MAX_CONFIG_DEPTH:
        raise ValueError(f"{what} nests deeper than {MAX_CONFIG_DEPTH} levels")
    bad = _unstorable_text(value, what)
    if bad is not None:
        raise ValueError(f"text must not contain unpaired surrogates; {bad}")
    try:
        size = len(canonical_json(value))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be plain JSON (finite numbers, strings, lists, objects)") from exc
    if size > MAX_CONFIG_BYTES:
        raise ValueError(f"{what} is {size} bytes of JSON; the maximum is {MAX_CONFIG_BYTES}")
    return value


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class ProblemDetails(BaseModel):
    """RFC 9457 problem details (``application/problem+json``); extension members vary by type."""

    model_config = ConfigDict(extra="allow", json_schema_extra={"additionalProperties": True})
    type: str = Field(description="URI of the problem type; GET it for a description (about:blank: plain HTTP).")
    title: str
    status: int
    detail: str
    instance: str = Field(description="The request path this problem occurred on.")


class ProblemTypeOut(BaseModel):
    type: str
    title: str
    description: str


class PageOf(BaseModel, Generic[T]):
    items: list[T]
    next_page_token: str = Field(description="Pass as page_token for the next page; empty on the last page.")


# ---------------------------------------------------------------------------------------------- health
class Health(BaseModel):
    """Liveness (``ok``) or readiness (``ready``, with the result of each dependency check)."""

    status: Literal["ok", "ready"]
    checks: dict[str, str] = Field(default_factory=dict)


# ---------------------------------------------------------------------------------------------- api keys
class TenantOut(_Out):
    id: str
    name: str
    created_at: datetime
    request_window_days: int | None = Field(
        description="The tenant's regulation window for deletion requests, in days; null: the deployment's.")
    effective_request_window: str = Field(
        description="The window a deletion request received now gets, as an ISO 8601 duration: P<n>D (the "
                    "tenant's or the deployment's window in days) or P1M (one calendar month, GDPR Art. 12(3)).")
    links: dict[str, str] = Field(default_factory=dict)


class TenantUpdate(_Strict):
    request_window_days: int | None = Field(
        default=None, ge=1, le=MAX_REQUEST_WINDOW_DAYS, strict=True,
        description="The tenant's regulation window in days (a deletion request's due_at is this many days after "
                    "its receipt; an extension may add two further months); null: the deployment's window "
                    "(RFF_REQUEST_WINDOW_DAYS, else one calendar month). Left out: unchanged. Applies to requests "
                    "received from now on.")


class ApiKeyCreate(_Strict):
    name: StoredStr = Field(min_length=1, max_length=200)
    scopes: list[Scope] = Field(min_length=1, max_length=len(SCOPES))


class ApiKeyOut(_Out):
    id: str
    name: str
    prefix: str
    scopes: list[str]
    created_at: datetime
    revoked_at: datetime | None


class ApiKeyCreated(ApiKeyOut):
    key: str = Field(description="The full API key. It is shown only in this response; store it now.")


# ---------------------------------------------------------------------------------------------- datasets
class DatasetVersionOut(_Out):
    id: str
    version: int
    parent_version_id: str | None
    source_format: str
    fingerprint: str
    env_id: str
    num_trajectories: int
    num_transitions: int
    purged: bool = Field(description="True once the version's data was removed (it held erased trajectories).")
    purged_at: datetime | None
    created_by_job_id: str | None
    created_at: datetime


class DatasetOut(BaseModel):
    id: str
    name: str
    created_at: datetime
    latest_version: DatasetVersionOut | None
    links: dict[str, str]


class DatasetDetail(DatasetOut):
    versions: list[DatasetVersionOut]


class DatasetCreated(DatasetDetail):
    """The answer of an upload: the new dataset with its version 1."""


class TrajectoryOut(BaseModel):
    trajectory_id: str | None = Field(description="The caller's ID; null once deleted.")
    id_key: str = Field(description="Keyed hash of the trajectory ID (what the audit log records).")
    status: Literal["active", "deleted"]
    content_sha256: str | None
    task: int | None
    length: int | None
    added_in_version: int
    deleted_in_version: int | None
    deleted_at: datetime | None
    links: dict[str, str]


class PurgeOut(BaseModel):
    """What ``DELETE /v1/datasets/{id}`` or ``DELETE /v1/datasets/{id}/trajectories/{trajectory_id}`` purged."""

    dataset_id: str
    dataset_deleted: bool = Field(description="True when every version of the dataset was purged.")
    new_dataset_version_id: str | None = Field(
        description="The line's new version without the trajectory (null when the whole dataset went).")
    erased_count: int
    erased_trajectory_keys: list[str] = Field(description="Keyed hashes of the erased trajectories (capped list).")
    purged_dataset_version_ids: list[str]
    retained_dataset_version_ids: list[str] = Field(
        description="Older versions still needed by a consumer; they keep their data (empty when none).")
    blobs_deleted: int
    audit_event_type: str
    links: dict[str, str]


# ---------------------------------------------------------------------------------------------- where is this ID
class HeldInVersion(BaseModel):
    id: str
    version: int
    purged: bool = Field(description="True once this version's data was removed from the store.")


class TrainedVersion(HeldInVersion):
    status: str = Field(description="ready, held (by the utility gate: never served) or discarded.")


class RemovalOut(BaseModel):
    """The model version that no longer holds the trajectory, and the job and evidence behind it."""

    model_version_id: str
    version: int
    method: str
    job_id: str | None
    deletion_request_id: str | None
    certificate_id: str | None
    verdict: dict[str, Any] | None = Field(description="The certificate's verdict (evidence['verdict']).")
    evidence: dict[str, Any] = Field(description="The certificate's auditor and evaluation summaries.")


class ModelWhereabouts(BaseModel):
    model_id: str
    model_name: str
    trained_versions: list[TrainedVersion] = Field(
        description="The model versions trained on data holding the trajectory (held-out versions excluded); "
                    "'purged': their weights were removed.")
    current_version_id: str
    currently_trained_on: bool = Field(description="Whether the model's newest version is one of them.")
    removed_in: RemovalOut | None = Field(description="The version that removed it from the model (null: none).")


class DatasetWhereabouts(BaseModel):
    dataset_id: str
    dataset_name: str
    id_key: str = Field(description="The keyed hash of the ID in this dataset (what the audit log records).")
    status: Literal["active", "deleted"]
    added_in_version: int
    deleted_in_version: int | None
    deleted_at: datetime | None
    versions: list[HeldInVersion] = Field(description="The dataset versions that held it.")
    raw_data_remains: bool = Field(description="The raw ID or a version holding its data is still stored.")
    models: list[ModelWhereabouts]


class RequestJobOut(BaseModel):
    id: str
    kind: str
    status: str
    model_id: str | None
    dataset_version_id: str | None
    certificate_id: str | None
    verdict: dict[str, Any] | None


class RequestWhereabouts(BaseModel):
    id: str
    status: str
    created_at: datetime
    jobs: list[RequestJobOut]
    links: dict[str, str]


class TrajectoryWhereabouts(BaseModel):
    """Everything the service knows of one trajectory ID across the caller's datasets."""

    trajectory_id: str | None = Field(description="The ID asked about (null when looked up by keyed hash).")
    raw_data_remains: bool = Field(description="Raw data of the ID is still stored in some dataset.")
    trained_weights_remain: bool = Field(
        description="Some model version trained on it still has its weights (live or not yet purged).")
    datasets: list[DatasetWhereabouts]
    deletion_requests: list[RequestWhereabouts] = Field(description="The requests naming it, oldest first.")


# ---------------------------------------------------------------------------------------------- models
class ModelCreate(_Strict):
    name: str = Field(min_length=1, max_length=200, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


class ModelVersionOut(_Out):
    id: str
    model_id: str
    version: int
    parent_version_id: str | None
    dataset_version_id: str | None
    method: str
    config: dict[str, Any]
    weights_sha256: str
    holdout_count: int
    purged: bool = Field(description="True once the weights were removed (superseded by an unlearned version).")
    status: Literal["ready", "held", "discarded"] = Field(
        default="ready", description="ready: on the model's line; held: a run the utility gate flagged, not live "
                                     "until an operator accepts it; discarded: an operator asked for another run.")
    created_by_job_id: str | None
    created_at: datetime
    links: dict[str, str]


class LineageEntry(BaseModel):
    id: str
    version: int
    method: str
    dataset_version_id: str | None
    created_by_job_id: str | None
    weights_sha256: str
    purged: bool


class ModelVersionDetail(ModelVersionOut):
    lineage: list[LineageEntry] = Field(description="This version and its ancestors, newest first.")


class ModelOut(BaseModel):
    id: str
    name: str
    created_at: datetime
    latest_version: ModelVersionOut | None
    aliases: dict[str, str] = Field(description="Alias name → model version ID.")
    links: dict[str, str]


class ModelDetail(ModelOut):
    """One model (the same fields as in listings, under its own schema name)."""


class TrainRequest(_Strict):
    dataset_version_id: StoredStr = Field(min_length=1, max_length=36)
    steps: int = Field(ge=1, le=10_000_000, description="Gradient steps of Diffusion-QL.")
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    agent_overrides: dict[str, Any] = Field(default_factory=dict,
                                            description="DiffusionQLConfig fields to change, e.g. {'hidden_dim': 64}.")

    @field_validator("agent_overrides")
    @classmethod
    def _bounded(cls, value: dict[str, Any]) -> dict[str, Any]:
        return _bounded_object(value, "agent_overrides") or {}


class AliasMoveIn(_Strict):
    version_id: StoredStr = Field(min_length=1, max_length=36)


class AliasOut(BaseModel):
    alias: str
    model_version_id: str
    version: int
    updated_at: datetime


class AliasMoveOut(_Out):
    id: str
    alias: str
    from_version_id: str | None
    to_version_id: str
    moved_by: str
    moved_at: datetime


class AliasesOut(BaseModel):
    aliases: list[AliasOut]
    history: list[AliasMoveOut] = Field(description="Every move, oldest first (append-only).")


# ---------------------------------------------------------------------------------------------- deletion requests
class Selector(_Strict):
    """Behaviour to forget instead of named IDs: every live trajectory of these tasks."""

    task: TaskIndex | Annotated[list[int], WithJsonSchema(_TASK_LIST_SCHEMA)] = Field(
        description="A task index, or a list of them (any of).")

    @field_validator("task")
    @classmethod
    def _tasks(cls, value: int | list[int]) -> int | list[int]:
        if isinstance(value, list) and not 1 <= len(value) <= 1000:
            raise ValueError("task lists must hold 1 to 1000 task indices")
        bad = [t for t in (value if isinstance(value, list) else [value]) if not 0 <= t <= MAX_TASK_INDEX]
        if bad:
            raise ValueError(f"task indices must be 0 to {MAX_TASK_INDEX}; got {bad[:5]}")
        return value

    def tasks(self) -> list[int]:
        return sorted(set(self.task)) if isinstance(self.task, list) else [self.task]


class DeletionRequestCreate(_Strict):
    # Exactly one of trajectory_ids and selector (absent and null are the same), as the schema says too.
    model_config = ConfigDict(extra="forbid", json_schema_extra={"oneOf": [
        {"required": ["trajectory_ids"], "properties": {"trajectory_ids": {"type": "array"}}},
        {"required": ["selector"], "properties": {"selector": {"type": "object"}}},
    ]})

    trajectory_ids: list[TrajectoryId] | None = Field(
        default=None, min_length=1, description="IDs to forget (exactly one of trajectory_ids, selector).")
    selector: Selector | None = None
    reason: StoredStr = Field(
        min_length=1, max_length=MAX_REASON_CHARS,
        description="Why (e.g. the legal basis); kept in the request row, hashed in the audit log.")
    model_id: StoredStr | None = Field(
        default=None, min_length=1, max_length=36,
        description="Only this model; default: every current model version holding them.")
    dataset_id: StoredStr | None = Field(default=None, min_length=1, max_length=36,
                                         description="Look the IDs up in this dataset only.")
    method: UnlearningMethod = "rff"
    method_config: dict[str, Any] | None = Field(default=None, description="Overrides of the method's config.")
    external_id: StoredStr | None = Field(
        default=None, min_length=1, max_length=MAX_EXTERNAL_ID_CHARS,
        description="The controller's own ID for this request (OpenDSR's subject_request_id); find it again with "
                    "GET /v1/deletion-requests?external_id=.")
    status_callback_urls: list[CallbackUrl] = Field(
        default_factory=list, max_length=MAX_STATUS_CALLBACK_URLS,
        description="Where each status change of the request is POSTed, signed with the Standard Webhooks scheme "
                    "under the answer's status_callback_secret (https only; hosts in the allow-list, no private "
                    "or loopback addresses).")

    @field_validator("reason")
    @classmethod
    def _reason(cls, value: str) -> str:
        if not value.strip():
            raise ValueError("reason must not be blank")
        return value

    @field_validator("method_config")
    @classmethod
    def _config(cls, value: dict[str, Any] | None) -> dict[str, Any] | None:
        return _bounded_object(value, "method_config")

    @model_validator(mode="after")
    def _one_target(self) -> DeletionRequestCreate:
        if (self.trajectory_ids is None) == (self.selector is None):
            raise ValueError("give exactly one of trajectory_ids and selector")
        return self


class JobRef(BaseModel):
    id: str
    kind: str
    status: str
    model_id: str | None
    base_version_id: str | None
    dataset_version_id: str | None
    links: dict[str, str]


class DeletionRequestAccepted(BaseModel):
    request_id: str
    status: Literal["accepted"]
    num_trajectories: int
    jobs: list[JobRef]
    trajectories_not_held: list[str] = Field(
        description="Named IDs with a copy in data no current model version is trained on: a purge job of the "
                    "request removes that copy directly, with nothing to unlearn (capped list).")
    trajectories_not_held_count: int
    links: dict[str, str]
    status_callback_secret: str | None = Field(
        default=None, description="With status_callback_urls: the whsec_ secret that signs this request's "
                                  "callbacks (verify them with standardwebhooks' Webhook(secret).verify).")


class DeletionRequestOut(BaseModel):
    id: str
    status: Literal["pending", "running", "succeeded", "failed", "cancelled", "partially_succeeded",
                    "needs_attention"] = Field(
        description="needs_attention: a job of the request waits for an operator's decision (see attention); jobs "
                    "an operator replaced by a retry (status retried) do not count.")
    reason: str
    selector: dict[str, Any] | None
    model_id: str | None
    method: str
    method_config: dict[str, Any]
    num_trajectories: int
    created_at: datetime
    job_counts: dict[str, int]
    jobs: list[JobRef]
    attention: list[dict[str, Any]] = Field(
        default_factory=list,
        description="Per job that needs (or needed) a person: reason (utility_loss), detail, the utility gate's "
                    "numbers and intervals, the actions POST /v1/jobs/{id}/decision takes, and the decision.")
    links: dict[str, str]
    status_callback_urls: list[str] = Field(default_factory=list,
                                            description="Where the request's status changes are POSTed (signed).")
    opendsr_status: Literal["pending", "in_progress", "completed", "cancelled"] = Field(
        description="The status in OpenDSR's terms: running, needs_attention, failed and partially_succeeded are "
                    "in_progress (the native status says which); succeeded is completed.")
    external_id: str | None = Field(default=None, description="The controller's own ID for the request.")
    received_at: datetime
    due_at: datetime | None = Field(
        default=None, description="The deadline: the regulation window after received_at unless an operator "
                                  "extended it.")
    window: str = Field(default="P1M", description="The regulation window the request got at intake, as an ISO "
                                                   "8601 duration: P1M (one calendar month, GDPR Art. 12(3)) or "
                                                   "P<n>D (the tenant's or the deployment's window in days).")
    latest_due_at: datetime | None = Field(
        default=None, description="The furthest an extension may move due_at: two further months after the "
                                  "window (GDPR Art. 12(3)).")
    days_left: int | None = Field(
        default=None, description="Whole days until due_at, truncated toward zero (0 in its last day and "
                                  "its first overdue day, negative after; null once the request is completed "
                                  "or cancelled).")
    overdue: bool = Field(default=False, description="due_at has passed and the request is still open.")
    extension_reason: str | None = Field(default=None, description="Why an operator extended due_at.")
    expected_completion_at: datetime | None = Field(
        default=None, description="When the request is expected to be done, from the running jobs' ETAs and "
                                  "the measured run times of earlier jobs of the same kind (null with nothing "
                                  "to go on or while a job waits for a person; to the minute); for a finished "
                                  "request, when its last job finished.")


class DeletionRequestExtend(_Strict):
    extend_to: AwareDatetime = Field(
        description="The new deadline: later than the current due_at, at most two further months after the "
                    "regulation window (received_at + 3 months by default).")
    reason: StoredStr = Field(min_length=1, max_length=MAX_REASON_CHARS,
                              description="Why (GDPR Art. 12(3): the request's complexity or number); audited.")

    @field_validator("reason")
    @classmethod
    def _reason(cls, value: str) -> str:
        if not value.strip():
            raise ValueError("reason must not be blank")
        return value


class CertificateOut(BaseModel):
    id: str
    job_id: str
    body: dict[str, Any]
    body_sha256: str
    audit_seq: int = Field(description="Position of the certificate's audit event in the hash chain.")
    audit_hash: str = Field(description="Hash of that audit event (verify with GET /v1/audit/verify).")
    created_at: datetime
    verifiable: str = Field(description="Where the certificate with its inclusion proof and signed checkpoint is "
                                        "(GET; check it offline with 'rff verify-certificate').")


class CertificatesOut(BaseModel):
    request_id: str
    complete: bool = Field(description="True when every job of the request has its certificate.")
    certificates: list[CertificateOut]
    pending_jobs: list[JobRef]
    chain_head: dict[str, Any]


# ---------------------------------------------------------------------------------------------- jobs
class JobOut(BaseModel):
    id: str
    kind: str
    status: str
    phase: str
    progress: float = Field(description="Fraction done, 0 to 1.")
    progress_percent: float
    eta_s: float | None
    attempts: int
    method: str
    config: dict[str, Any]
    deletion_request_id: str | None
    model_id: str | None
    base_version_id: str | None
    dataset_version_id: str | None
    output_version_id: str | None
    merged_into_job_id: str | None
    timings: dict[str, Any] = Field(
        description="created_at / enqueued_at / started_at / finished_at, queued_s and run_s (null until the job "
                    "finished: a running job has run since started_at), and phases_s: the seconds each phase took "
                    "(finished jobs; from the phase history in result.phases)")
    error: dict[str, Any] | None
    result: dict[str, Any] | None
    attention: dict[str, Any] | None = Field(
        default=None,
        description="Set when the job needs (or needed) a person (status needs_attention): reason, detail, "
                    "held_version_id, utility_gate (against the base and the original version, with intervals), "
                    "actions (what POST /v1/jobs/{id}/decision accepts) and, once taken, decision.")
    links: dict[str, str]
    plots: dict[str, str] = Field(
        default_factory=dict,
        description="The job's evidence plots (unlearning jobs, once finished): name (membership, returns, fisher, "
                    "visitation) → URL of the PNG (GET /v1/jobs/{id}/plots/{name}.png). A plot whose numbers the "
                    "run did not have (e.g. no evaluation rollouts: no returns) is absent.")


class DecisionIn(_Strict):
    """An operator's decision on a job in ``needs_attention`` (applies to every job of its run). ``method`` and
    ``method_config`` belong to a retry (an accept with them is refused, 422 ``decision-body-mismatch``); a retry
    must change at least one of them (422 ``retry-unchanged``). The document states the first rule too
    (``if``/``then``), so a client generating bodies from it does not send an accept with a method."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "if": {"properties": {"action": {"const": "accept"}}, "required": ["action"]},
        "then": {"properties": {"method": {"type": "null"}, "method_config": {"type": "null"}}}})

    action: Literal["accept", "retry"]
    method: UnlearningMethod | None = Field(default=None, description="retry only: the method of the new run "
                                                                      "(default: the held run's).")
    method_config: dict[str, Any] | None = Field(
        default=None, description="retry only: the new run's method config (default: the held run's when the method "
                                  "is the same, the method's defaults when it changes).")
    note: StoredStr | None = Field(default=None, max_length=MAX_REASON_CHARS,
                                   description="Why; kept with the decision and in the audit log.")

    @field_validator("method_config")
    @classmethod
    def _config(cls, value: dict[str, Any] | None) -> dict[str, Any] | None:
        return _bounded_object(value, "method_config")


class DecisionOut(BaseModel):
    job_id: str
    action: Literal["accept", "retry"]
    held_version_id: str
    decided_jobs: list[JobRef] = Field(description="The run's jobs the decision applied to.")
    new_jobs: list[JobRef] = Field(description="retry: the new job of each request (accept: empty).")
    links: dict[str, str]


# ---------------------------------------------------------------------------------------------- audit
class AuditEventOut(_Out):
    """One chained event with every field its hash covers (``service.audit_log.event_hash``): the chain can be
    recomputed from these alone, and ``JCS`` of them is the event's Merkle leaf (``service.ledger.tree``)."""

    seq: int
    id: str
    tenant_id: str
    created_at: str
    event_type: str
    actor: str
    model_id: str | None
    model_version_id: str | None
    request_id: str | None
    job_id: str | None
    trajectory_keys: list[str]
    payload: dict[str, Any]
    prev_hash: str
    hash: str


class InclusionProofOut(BaseModel):
    leaf_index: int = Field(description="The event's leaf: seq − 1.")
    tree_size: int
    entry: dict[str, Any] = Field(description="The event's entry; its leaf is RFC 8785 JSON of it.")
    proof: list[str] = Field(description="RFC 9162 inclusion proof (PATH), base64 hashes, leaf side first.")


class ConsistencyProofOut(BaseModel):
    first: int
    second: int
    proof: list[str] = Field(description="RFC 9162 consistency proof (PROOF(first, D[second])), base64 hashes.")


class ChainVerificationOut(BaseModel):
    """A verification of the deployment's one hash chain, as the caller's tenant sees it."""

    ok: bool = Field(description="Whether the whole chain (every tenant's events) verified.")
    checked: int = Field(description="How many of the tenant's events the check covered.")
    head_seq: int = Field(description="The seq of the tenant's newest covered event (0: none).")
    head_hash: str = Field(description="That event's hash (the genesis hash when there is none).")
    first_bad_seq: int | None = Field(description="The first bad row, when it is one of the tenant's events.")
    reason: str | None
    scope: Literal["tenant"] = Field(description="The figures are the tenant's share ('rff-service verify-audit' "
                                                 "gives the deployment's operator the global ones).")
    pending: int = Field(description="The tenant's events committed but not yet chained when the check ran (not "
                                     "covered by it; the check chains what is pending first, so this is only what "
                                     "arrived since).")


# ---------------------------------------------------------------------------------------------- webhooks
class WebhookEndpointCreate(_Strict):
    url: CallbackUrl = Field(description="https:// destination of every deletion request's status changes.")
    description: StoredStr = Field(default="", max_length=500)


class WebhookEndpointOut(_Out):
    id: str
    url: str
    description: str
    created_by: str
    created_at: datetime
    deleted_at: datetime | None


class WebhookEndpointCreated(WebhookEndpointOut):
    secret: str = Field(description="The whsec_ signing secret. It is shown only in this response; store it now.")


class WebhookAttemptOut(_Out):
    attempt: int
    outcome: Literal["sending", "delivered", "retry", "failed", "interrupted"]
    started_at: datetime
    finished_at: datetime | None
    status_code: int | None
    error: str | None
    next_attempt_at: datetime | None


class WebhookDeliveryOut(BaseModel):
    id: str
    webhook_id: str = Field(description="The webhook-id header: the same on every retry of the event.")
    event_type: str
    event_status: str = Field(description="The request status the event announces.")
    endpoint_id: str | None = Field(description="None: one of the request's status_callback_urls.")
    url: str
    status: Literal["pending", "delivered", "failed", "abandoned"]
    attempts: int
    next_attempt_at: datetime | None
    last_status_code: int | None
    last_error: str | None
    delivered_at: datetime | None
    created_at: datetime
    attempt_log: list[WebhookAttemptOut]


class WebhookDeliveriesOut(BaseModel):
    request_id: str
    deliveries: list[WebhookDeliveryOut]
