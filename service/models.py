"""SQLAlchemy 2 typed models: the service's system of record (job state lives here, not in Celery's backend).

Tables and what they hold::

    tenants, api_keys            callers (a tenant carries its regulation window); keys stored as peppered SHA-256,
                                 with scopes
    datasets, dataset_versions   a dataset is a line of versions; each version is a bundle in the artifact store
    trajectories                 one row per trajectory ID per dataset: keyed hash, content hash, status; the raw
                                 ID is kept only while the trajectory is live (nulled on purge)
    models, model_versions       lineage: parent version, dataset version, method, resolved config, weights SHA-256
    model_aliases, alias_moves   named pointers (``production``) and their append-only history
    deletion_requests            what a data controller asked for (+ deletion_request_trajectories)
    idempotency_keys             stored answers of POSTs carrying an ``Idempotency-Key``
    jobs                         status, phase, progress, attempts, lease, timings, error, results
    fisher_stats, auditor_reports, evaluations   the evidence a job produced
    audit_events, audit_chain_head               append-only, hash-chained log (see :mod:`service.audit_log`)
    audit_outbox                 events committed by the request path, waiting to be chained (see audit_log)
    audit_tree_nodes             the RFC 9162 Merkle tree over audit_events: every perfect subtree's hash
                                 (see :mod:`service.ledger.tree`)
    certificates                 the deletion certificate of a finished request/job
    blob_deletions               blobs a committed purge doomed, until they are gone from the artifact store
    webhook_endpoints            a tenant's callback destinations for every request (signing secret derived, not kept)
    webhook_events, webhook_deliveries, webhook_attempts
                                 the callbacks' outbox: an event per request status change (written with the change),
                                 one delivery per destination, one attempt row per try (see service.notify)

Every tenant-owned row carries ``tenant_id`` and every query filters on it: another tenant's IDs answer 404.
Primary keys are UUID strings (portable across SQLite and PostgreSQL), time-ordered (:func:`new_id`); audit events
also carry a dense ``seq``.
"""

from __future__ import annotations

import os
import time
import uuid
from datetime import UTC, datetime
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    SmallInteger,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column
from sqlalchemy.types import TypeDecorator

__all__ = [
    "AliasMove",
    "ApiKey",
    "AuditChainHead",
    "AuditEvent",
    "AuditOutbox",
    "AuditorReport",
    "Base",
    "BlobDeletion",
    "Certificate",
    "Dataset",
    "DatasetVersion",
    "DeletionRequest",
    "DeletionRequestTrajectory",
    "Evaluation",
    "FisherStat",
    "IdempotencyKey",
    "Job",
    "JobStatus",
    "Model",
    "ModelAlias",
    "ModelVersion",
    "Tenant",
    "Trajectory",
    "TrajectoryStatus",
    "VersionStatus",
    "WebhookAttempt",
    "WebhookDelivery",
    "WebhookEndpoint",
    "WebhookEvent",
    "new_id",
    "utcnow",
]


def new_id() -> str:
    """A new key: a UUID of version 7 (RFC 9562), whose first 48 bits are the Unix time in milliseconds and whose
    other 74 (but for the version and variant) are random.

    Time-ordered on purpose. A random (version 4) key lands on a random leaf page of every index it is in — the
    primary keys, ``audit_outbox.id`` and ``audit_events.id``, ``jobs.deletion_request_id``,
    ``audit_events.request_id`` — so under the deletion-request load each insert dirties a page anywhere in those
    indexes, the indexes' working set grows with the tables, and each such page's first change after a checkpoint
    is logged whole. Version 7 keys go to the right-hand end of each index. Under benchmarks/api_load.py's load
    (2 API processes; 3 interleaved rounds of 10 s against version 4 keys) requests per second rose 3–4% at 24 and
    32 connections and the p99 fell from 29 to 28 ms and from 37 to 33 ms; over three more runs at 24 connections
    PostgreSQL's CPU per request fell from 0.28 to 0.25 ms and the WAL per request from 7.6 to 7.4 kB.

    Keys made in the same millisecond are in random order among themselves. The time a key shows is its row's
    ``created_at`` anyway. The canonical string form sorts as the number does (fixed-width hex).
    """
    rand = int.from_bytes(os.urandom(10), "big")  # 80 bits: the top 12 are rand_a, the low 62 rand_b
    value = ((time.time_ns() // 1_000_000) << 80 | 0x7 << 76 | (rand >> 68) << 64 | 0b10 << 62
             | rand & ((1 << 62) - 1))
    return str(uuid.UUID(int=value))


def utcnow() -> datetime:
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """Timezone-aware UTC datetimes on every backend (SQLite drops the zone; this puts it back)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is not None and value.tzinfo is None:
            raise ValueError("naive datetime given to a UTC column")
        return None if value is None else value.astimezone(UTC)

    def process_result_value(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Base(DeclarativeBase):
    type_annotation_map: ClassVar[dict[Any, Any]] = {dict[str, Any]: JSON, list[Any]: JSON, datetime: UTCDateTime()}


class JobStatus:
    """Job states (strings in the DB). ``pending`` → ``running`` → ``succeeded`` | ``failed``; ``cancelled``
    only from ``pending``.

    ``running`` → ``needs_attention`` when a run ended in a state a person must act on (``Job.attention`` says
    why: ``{"reason": "utility_loss", ...}``, what was kept and which decisions ``POST /v1/jobs/{id}/decision``
    accepts). It is not finished: the job's request stays open. A decision moves it on: ``accept`` →
    ``pending`` (phase ``accepted``; the worker applies it) → ``succeeded``; ``retry`` → ``retried`` (finished;
    ``result.retried_as_job_id`` names the job that replaces it, which the request then waits for)."""

    PENDING = "pending"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"
    NEEDS_ATTENTION = "needs_attention"
    RETRIED = "retried"
    FINISHED = (SUCCEEDED, FAILED, CANCELLED, RETRIED)
    ALL = (PENDING, RUNNING, SUCCEEDED, FAILED, CANCELLED, NEEDS_ATTENTION, RETRIED)


class VersionStatus:
    """Model-version states. ``ready``: on the model's line (servable; the newest ready version is the model's
    current version, the base of its next job). ``held``: registered by a run whose utility gate flagged a loss;
    no alias points at it and no job starts from it until a person decides (``accept`` → ``ready``; ``retry`` →
    ``discarded``: its weights are removed from the store)."""

    READY = "ready"
    HELD = "held"
    DISCARDED = "discarded"


class TrajectoryStatus:
    ACTIVE = "active"
    DELETED = "deleted"


class Tenant(Base):
    __tablename__ = "tenants"
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    request_window_days: Mapped[int | None] = mapped_column(SmallInteger, default=None)
    """The tenant's regulation window for deletion requests, in days (1–366); None: the deployment's
    (``RFF_REQUEST_WINDOW_DAYS``, itself one calendar month when unset). See service.erasure.deadlines."""


class ApiKey(Base):
    __tablename__ = "api_keys"
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    name: Mapped[str] = mapped_column(String(200))
    prefix: Mapped[str] = mapped_column(String(16), unique=True)
    """The public part of the key (``rff_<prefix>_<secret>``), used to find the row."""
    key_hash: Mapped[str] = mapped_column(String(64))
    """HMAC-SHA256 of the whole key under the settings' secret key (hex)."""
    scopes: Mapped[list[Any]] = mapped_column(default=list)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(default=None)


class Dataset(Base):
    __tablename__ = "datasets"
    __table_args__ = (UniqueConstraint("tenant_id", "name"),)
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    name: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class DatasetVersion(Base):
    __tablename__ = "dataset_versions"
    __table_args__ = (UniqueConstraint("dataset_id", "version"),)
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    dataset_id: Mapped[str] = mapped_column(ForeignKey("datasets.id"), index=True)
    version: Mapped[int] = mapped_column(Integer)
    parent_version_id: Mapped[str | None] = mapped_column(ForeignKey("dataset_versions.id"), default=None)
    source_format: Mapped[str] = mapped_column(String(20))
    bundle: Mapped[dict[str, Any] | None] = mapped_column(default=None)
    """``{file name: sha256}`` of the native-format files in the artifact store; None once purged."""
    fingerprint: Mapped[str] = mapped_column(String(64))
    env_id: Mapped[str] = mapped_column(String(100))
    num_trajectories: Mapped[int] = mapped_column(Integer)
    num_transitions: Mapped[int] = mapped_column(BigInteger)
    purged_at: Mapped[datetime | None] = mapped_column(default=None)
    created_by_job_id: Mapped[str | None] = mapped_column(String(36), default=None)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Trajectory(Base):
    __tablename__ = "trajectories"
    __table_args__ = (UniqueConstraint("dataset_id", "id_key"), Index("ix_trajectories_ds_order", "dataset_id",
                                                                       "position"))
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    dataset_id: Mapped[str] = mapped_column(ForeignKey("datasets.id"))
    id_key: Mapped[str] = mapped_column(String(64), index=True)
    """Keyed hash (HMAC-SHA256) of the trajectory ID: what the audit log and deleted rows keep."""
    external_id: Mapped[str | None] = mapped_column(String(500), default=None)
    """The user's trajectory ID while the trajectory is live; set to NULL when it is purged."""
    position: Mapped[int] = mapped_column(Integer)
    content_sha256: Mapped[str] = mapped_column(String(64))
    task: Mapped[int | None] = mapped_column(Integer, default=None)
    length: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16), default=TrajectoryStatus.ACTIVE)
    added_in_version_id: Mapped[str] = mapped_column(ForeignKey("dataset_versions.id"))
    deleted_in_version_id: Mapped[str | None] = mapped_column(ForeignKey("dataset_versions.id"), default=None)
    deleted_at: Mapped[datetime | None] = mapped_column(default=None)


class Model(Base):
    __tablename__ = "models"
    __table_args__ = (UniqueConstraint("tenant_id", "name"),)
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    name: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class ModelVersion(Base):
    __tablename__ = "model_versions"
    __table_args__ = (UniqueConstraint("model_id", "version"),)
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    model_id: Mapped[str] = mapped_column(ForeignKey("models.id"), index=True)
    version: Mapped[int] = mapped_column(Integer)
    parent_version_id: Mapped[str | None] = mapped_column(ForeignKey("model_versions.id"), default=None)
    dataset_version_id: Mapped[str | None] = mapped_column(ForeignKey("dataset_versions.id"), default=None)
    """The data this version is (now) trained on: after an unlearning job, the version without D_f."""
    method: Mapped[str] = mapped_column(String(40))
    """``train`` | ``upload`` | an unlearning method name."""
    config: Mapped[dict[str, Any]] = mapped_column(default=dict)
    """Resolved agent config and, for unlearning versions, the resolved method config."""
    holdout_ids_sha: Mapped[list[Any]] = mapped_column(default=list)
    """Keyed hashes of the trajectories held out of training (never trained on: the audits' non-members)."""
    bundle: Mapped[dict[str, Any]] = mapped_column(default=dict)
    """``{file name: sha256}`` of the checkpoint files in the artifact store."""
    weights_sha256: Mapped[str] = mapped_column(String(64))
    reference_bundle: Mapped[dict[str, Any] | None] = mapped_column(default=None)
    """The membership audit's reference set for this version (``service.reference_sets``: a flattened directory
    of ``{name: sha256}``); None until built. Agents trained on the data: purged with it."""
    purged_at: Mapped[datetime | None] = mapped_column(default=None)
    """When the weights were removed from the store (an unlearned descendant superseded this version, or a held
    version was discarded)."""
    status: Mapped[str] = mapped_column(String(16), default=VersionStatus.READY, server_default=VersionStatus.READY)
    """:class:`VersionStatus`: ``ready`` | ``held`` | ``discarded``."""
    created_by_job_id: Mapped[str | None] = mapped_column(String(36), default=None)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class ModelAlias(Base):
    __tablename__ = "model_aliases"
    model_id: Mapped[str] = mapped_column(ForeignKey("models.id"), primary_key=True)
    alias: Mapped[str] = mapped_column(String(64), primary_key=True)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    model_version_id: Mapped[str] = mapped_column(ForeignKey("model_versions.id"))
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)


class AliasMove(Base):
    """Append-only history of alias moves (who pointed ``production`` where, when, why)."""

    __tablename__ = "alias_moves"
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    model_id: Mapped[str] = mapped_column(ForeignKey("models.id"), index=True)
    alias: Mapped[str] = mapped_column(String(64))
    from_version_id: Mapped[str | None] = mapped_column(ForeignKey("model_versions.id"), default=None)
    to_version_id: Mapped[str] = mapped_column(ForeignKey("model_versions.id"))
    moved_by: Mapped[str] = mapped_column(String(100))
    """``key:<api key id>`` or ``job:<job id>``."""
    moved_at: Mapped[datetime] = mapped_column(default=utcnow)


class DeletionRequest(Base):
    __tablename__ = "deletion_requests"
    __table_args__ = (Index("ix_deletion_requests_tenant_external", "tenant_id", "external_id"),
                      Index("ix_deletion_requests_tenant_due", "tenant_id", "due_at"))
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    api_key_id: Mapped[str] = mapped_column(ForeignKey("api_keys.id"))
    reason: Mapped[str] = mapped_column(Text)
    selector: Mapped[dict[str, Any] | None] = mapped_column(default=None)
    """A behaviour selector (e.g. ``{"task": 1}``) when the request names behaviour rather than IDs."""
    model_id: Mapped[str | None] = mapped_column(ForeignKey("models.id"), default=None)
    method: Mapped[str] = mapped_column(String(40))
    method_config: Mapped[dict[str, Any]] = mapped_column(default=dict)
    num_trajectories: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    status_callback_urls: Mapped[list[Any]] = mapped_column(default=list)
    """Where this request's status changes are POSTed, signed (OpenDSR's ``status_callback_urls``; checked by
    service.notify.destinations at intake and again at every send)."""
    external_id: Mapped[str | None] = mapped_column(String(255), default=None)
    """The controller's own ID for the request (OpenDSR's ``subject_request_id``; Fides' ``external_id``)."""
    received_at: Mapped[datetime] = mapped_column(default=utcnow)
    due_at: Mapped[datetime | None] = mapped_column(default=None)
    """The deadline (service.erasure.deadlines): the window after received_at unless extended."""
    window_days: Mapped[int | None] = mapped_column(SmallInteger, default=None)
    """The regulation window in force at intake, in days; None: one calendar month. due_at and the extension
    limit are computed from it, so a tenant's later change of window leaves this request's alone."""
    extension_reason: Mapped[str | None] = mapped_column(Text, default=None)
    """Why due_at was extended (the extension's audit event holds it too); None while not extended."""


class DeletionRequestTrajectory(Base):
    __tablename__ = "deletion_request_trajectories"
    request_id: Mapped[str] = mapped_column(ForeignKey("deletion_requests.id"), primary_key=True)
    trajectory_id: Mapped[str] = mapped_column(ForeignKey("trajectories.id"), primary_key=True)


class IdempotencyKey(Base):
    __tablename__ = "idempotency_keys"
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), primary_key=True)
    key: Mapped[str] = mapped_column(String(255), primary_key=True)
    route: Mapped[str] = mapped_column(String(100))
    fingerprint: Mapped[str] = mapped_column(String(64))
    """SHA-256 of the canonical request body: the same key with another body answers 422."""
    completed: Mapped[bool] = mapped_column(Boolean, default=False)
    response_status: Mapped[int | None] = mapped_column(Integer, default=None)
    response_body: Mapped[dict[str, Any] | None] = mapped_column(default=None)
    response_headers: Mapped[dict[str, Any] | None] = mapped_column(default=None)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Job(Base):
    __tablename__ = "jobs"
    __table_args__ = (Index("ix_jobs_status_model", "status", "model_id"),)
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    kind: Mapped[str] = mapped_column(String(20))
    """``unlearn`` | ``train``."""
    deletion_request_id: Mapped[str | None] = mapped_column(ForeignKey("deletion_requests.id"), default=None,
                                                            index=True)
    model_id: Mapped[str | None] = mapped_column(ForeignKey("models.id"), default=None)
    base_version_id: Mapped[str | None] = mapped_column(ForeignKey("model_versions.id"), default=None)
    """The model version the job starts from (for unlearning: rebased on the model's newest version at start)."""
    dataset_version_id: Mapped[str | None] = mapped_column(ForeignKey("dataset_versions.id"), default=None)
    output_version_id: Mapped[str | None] = mapped_column(ForeignKey("model_versions.id"), default=None)
    merged_into_job_id: Mapped[str | None] = mapped_column(String(36), default=None)
    """Set when this job's request was merged into another job's run (same model, same method and config)."""
    method: Mapped[str] = mapped_column(String(40))
    config: Mapped[dict[str, Any]] = mapped_column(default=dict)
    status: Mapped[str] = mapped_column(String(16), default=JobStatus.PENDING)
    phase: Mapped[str] = mapped_column(String(40), default="queued")
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    eta_s: Mapped[float | None] = mapped_column(Float, default=None)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    lease_owner: Mapped[str | None] = mapped_column(String(200), default=None)
    lease_expires_at: Mapped[datetime | None] = mapped_column(default=None)
    enqueued_at: Mapped[datetime | None] = mapped_column(default=None)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(default=None)
    finished_at: Mapped[datetime | None] = mapped_column(default=None)
    error: Mapped[dict[str, Any] | None] = mapped_column(default=None)
    result: Mapped[dict[str, Any] | None] = mapped_column(default=None)
    attention: Mapped[dict[str, Any] | None] = mapped_column(default=None)
    """Why the job needs (or needed) a person, and the decision taken: ``{"reason": ..., "detail": ...,
    "actions": [...], "decision": {...}}`` (see :class:`JobStatus`); None for a job that never did."""


class FisherStat(Base):
    __tablename__ = "fisher_stats"
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), index=True)
    model_version_id: Mapped[str] = mapped_column(ForeignKey("model_versions.id"))
    layer: Mapped[str] = mapped_column(String(200))
    stats: Mapped[dict[str, Any]] = mapped_column(default=dict)


class AuditorReport(Base):
    __tablename__ = "auditor_reports"
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), index=True)
    model_version_id: Mapped[str] = mapped_column(ForeignKey("model_versions.id"))
    auditor: Mapped[str] = mapped_column(String(40))
    subject: Mapped[str] = mapped_column(String(20))
    """``before`` (the parent version) or ``after`` (the new version)."""
    positive_rate: Mapped[float | None] = mapped_column(Float, default=None)
    auc: Mapped[float | None] = mapped_column(Float, default=None)
    report: Mapped[dict[str, Any]] = mapped_column(default=dict)


class Evaluation(Base):
    __tablename__ = "evaluations"
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), index=True)
    model_version_id: Mapped[str] = mapped_column(ForeignKey("model_versions.id"))
    subject: Mapped[str] = mapped_column(String(20))
    metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)


class AuditChainHead(Base):
    """One row per chain: the newest event's seq and hash. Appenders and the outbox chainer lock it
    (``SELECT … FOR UPDATE``), which serialises chain writes across API and worker processes on PostgreSQL."""

    __tablename__ = "audit_chain_head"
    chain: Mapped[str] = mapped_column(String(20), primary_key=True)
    last_seq: Mapped[int] = mapped_column(BigInteger)
    last_hash: Mapped[str] = mapped_column(String(64))


class AuditEvent(Base):
    __tablename__ = "audit_events"
    seq: Mapped[int] = mapped_column(BigInteger, primary_key=True, autoincrement=False)
    id: Mapped[str] = mapped_column(String(36), unique=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(String(36), index=True)
    created_at: Mapped[str] = mapped_column(String(40))
    """ISO-8601 UTC text, so the hashed form and the stored form are the same string on every database."""
    event_type: Mapped[str] = mapped_column(String(60))
    actor: Mapped[str] = mapped_column(String(100))
    model_id: Mapped[str | None] = mapped_column(String(36), default=None, index=True)
    model_version_id: Mapped[str | None] = mapped_column(String(36), default=None)
    request_id: Mapped[str | None] = mapped_column(String(36), default=None, index=True)
    job_id: Mapped[str | None] = mapped_column(String(36), default=None)
    trajectory_keys: Mapped[list[Any]] = mapped_column(default=list)
    """Keyed hashes of the trajectory IDs the event concerns — never the raw IDs."""
    payload: Mapped[dict[str, Any]] = mapped_column(default=dict)
    prev_hash: Mapped[str] = mapped_column(String(64))
    hash: Mapped[str] = mapped_column(String(64))


class AuditOutbox(Base):
    """An event committed with its request's transaction but not yet in the chain: the chainer
    (:func:`service.audit_log.chain_pending`) moves outbox rows into ``audit_events`` in ``position`` order and
    deletes them in the same transaction. Rows are never updated (a trigger refuses it)."""

    __tablename__ = "audit_outbox"
    position: Mapped[int] = mapped_column(BigInteger().with_variant(Integer, "sqlite"), primary_key=True,
                                          autoincrement=True)
    id: Mapped[str] = mapped_column(String(36), unique=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(String(36))
    created_at: Mapped[str] = mapped_column(String(40))
    event_type: Mapped[str] = mapped_column(String(60))
    actor: Mapped[str] = mapped_column(String(100))
    model_id: Mapped[str | None] = mapped_column(String(36), default=None)
    model_version_id: Mapped[str | None] = mapped_column(String(36), default=None)
    request_id: Mapped[str | None] = mapped_column(String(36), default=None)
    job_id: Mapped[str | None] = mapped_column(String(36), default=None)
    trajectory_keys: Mapped[list[Any]] = mapped_column(default=list)
    payload: Mapped[dict[str, Any]] = mapped_column(default=dict)


class AuditTreeNode(Base):
    """One perfect subtree of the audit log's Merkle tree: ``level`` ℓ, ``idx`` i cover events
    seq i·2^ℓ + 1 … (i+1)·2^ℓ. Written with the events that complete it, in their transaction; never updated
    (triggers refuse UPDATE and DELETE, as on audit_events)."""

    __tablename__ = "audit_tree_nodes"
    level: Mapped[int] = mapped_column(SmallInteger, primary_key=True, autoincrement=False)
    idx: Mapped[int] = mapped_column(BigInteger, primary_key=True, autoincrement=False)
    hash: Mapped[str] = mapped_column(String(64))
    """SHA-256, hex."""


class Certificate(Base):
    __tablename__ = "certificates"
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    deletion_request_id: Mapped[str] = mapped_column(ForeignKey("deletion_requests.id"), index=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), unique=True)
    body: Mapped[dict[str, Any]] = mapped_column(default=dict)
    body_sha256: Mapped[str] = mapped_column(String(64))
    audit_seq: Mapped[int] = mapped_column(BigInteger)
    audit_hash: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class BlobDeletion(Base):
    """A blob a committed purge doomed: written in the purge's transaction, removed once the blob is gone from the
    artifact store (right after the commit, or by the sweeper when the writer died in between). Digests only: a
    blob's name says nothing about its content."""

    __tablename__ = "blob_deletions"
    id: Mapped[int] = mapped_column(BigInteger().with_variant(Integer, "sqlite"), primary_key=True,
                                    autoincrement=True)
    digest: Mapped[str] = mapped_column(String(64), index=True)
    job_id: Mapped[str | None] = mapped_column(String(36), default=None, index=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class WebhookEndpoint(Base):
    """A destination that receives the status changes of every deletion request of its tenant. Its signing
    secret is derived from the settings' secret key and ``secret_salt`` (service.notify.signing): shown once at
    creation, never stored. Deleting an endpoint sets ``deleted_at`` (its deliveries keep pointing at it)."""

    __tablename__ = "webhook_endpoints"
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    url: Mapped[str] = mapped_column(String(2048))
    description: Mapped[str] = mapped_column(String(500), default="")
    secret_salt: Mapped[str] = mapped_column(String(64))
    created_by: Mapped[str] = mapped_column(String(100))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    deleted_at: Mapped[datetime | None] = mapped_column(default=None)


class WebhookEvent(Base):
    """One status change of a deletion request, written in the transaction that changed it. ``id`` is the
    ``webhook-id`` every delivery and retry of it carries; ``body`` is the exact JSON sent (and signed)."""

    __tablename__ = "webhook_events"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    request_id: Mapped[str] = mapped_column(ForeignKey("deletion_requests.id"), index=True)
    event_type: Mapped[str] = mapped_column(String(60))
    status: Mapped[str] = mapped_column(String(32))
    """The request's status this event announces (the next change is compared with the newest one)."""
    body: Mapped[str] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class WebhookDelivery(Base):
    """One event to one destination: ``pending`` (``next_attempt_at`` says when) → ``delivered`` | ``failed``
    (attempts exhausted) | ``abandoned`` (its endpoint was deleted)."""

    __tablename__ = "webhook_deliveries"
    __table_args__ = (Index("ix_webhook_deliveries_due", "status", "next_attempt_at"),)
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    event_id: Mapped[str] = mapped_column(ForeignKey("webhook_events.id"), index=True)
    request_id: Mapped[str] = mapped_column(ForeignKey("deletion_requests.id"), index=True)
    endpoint_id: Mapped[str | None] = mapped_column(ForeignKey("webhook_endpoints.id"), default=None)
    """None: one of the request's own ``status_callback_urls``."""
    url: Mapped[str] = mapped_column(String(2048))
    status: Mapped[str] = mapped_column(String(16), default="pending")
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    next_attempt_at: Mapped[datetime | None] = mapped_column(default=None)
    last_status_code: Mapped[int | None] = mapped_column(Integer, default=None)
    last_error: Mapped[str | None] = mapped_column(Text, default=None)
    delivered_at: Mapped[datetime | None] = mapped_column(default=None)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class WebhookAttempt(Base):
    """One try of a delivery: written (``outcome`` ``sending``) before the request leaves, completed after it;
    an attempt still ``sending`` once its claim ran out was cut short by a crash."""

    __tablename__ = "webhook_attempts"
    __table_args__ = (UniqueConstraint("delivery_id", "attempt"),)
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    delivery_id: Mapped[str] = mapped_column(ForeignKey("webhook_deliveries.id"), index=True)
    attempt: Mapped[int] = mapped_column(Integer)
    outcome: Mapped[str] = mapped_column(String(16), default="sending")
    """``sending`` | ``delivered`` | ``retry`` (failed, another attempt is scheduled) | ``failed`` (the last)."""
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column(default=None)
    status_code: Mapped[int | None] = mapped_column(Integer, default=None)
    error: Mapped[str | None] = mapped_column(Text, default=None)
    next_attempt_at: Mapped[datetime | None] = mapped_column(default=None)
