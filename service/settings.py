"""The one runtime-settings root of the service, the worker and the migrations (environment prefix ``RFF_``).

Research hyperparameters are not here: they live in ``rff_core`` config dataclasses and travel on each job row.
Everything here is deployment: where the database, the broker and the artifacts are, how callers authenticate,
and how big a request may be.

Two shapes:

* **embedded** (the default, ``RFF_ENV=development``): SQLite under ``RFF_DATA_DIR`` and a kombu broker that
  needs no server (``sqla+sqlite`` in the same directory), so ``rff serve`` runs everything on one machine;
* **production** (``RFF_ENV=production``): PostgreSQL and Redis URLs, real secrets. Placeholder secrets
  (anything containing ``changethis``, or the development defaults) are refused outside development, as the
  FastAPI full-stack template does.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["MAX_REQUEST_WINDOW_DAYS", "PLACEHOLDER_SECRET", "Settings", "get_settings"]

PLACEHOLDER_SECRET = "changethis"
MAX_REQUEST_WINDOW_DAYS = 366
"""The longest regulation window in days the deployment or a tenant may set (a year; no regulation allows more)."""
_DEV_SECRET = "changethis-development-only"


class Settings(BaseSettings):
    """Deployment settings. Every field can be set as ``RFF_<FIELD>`` in the environment or a ``.env`` file."""

    model_config = SettingsConfigDict(env_prefix="RFF_", env_file=".env", env_ignore_empty=True, extra="ignore")

    env: Literal["development", "test", "production"] = "development"
    """``development`` / ``test`` accept the placeholder secrets; ``production`` refuses them."""

    data_dir: Path = Path("runs/service")
    """Where the embedded default keeps its SQLite database, broker and artifacts."""

    database_url: str | None = None
    """SQLAlchemy URL, e.g. ``postgresql+psycopg://rff@db/rff``. None: SQLite under ``data_dir``."""

    broker_url: str | None = None
    """Celery broker, e.g. ``redis://redis:6379/0``. None: kombu's SQLAlchemy transport on SQLite under
    ``data_dir`` (single machine, no server)."""

    broker_poll_interval_s: float = 0.1
    """Polling interval of the serverless broker (kombu's default of 1 s would add a second to every job)."""

    artifact_root: Path | None = None
    """Content-addressed store of weights and datasets as a local directory (one machine, or a shared volume).
    None: ``data_dir / "artifacts"``. Ignored when ``artifact_url`` names an object store."""

    artifact_url: str | None = None
    """The artifact store as an fsspec URL: ``s3://bucket/prefix`` (any S3-compatible server, through s3fs) lets
    the API and workers on different machines share it. None, a path or ``file://…``: the local ``artifact_root``
    (a path or ``file://`` URL given here wins over it)."""

    artifact_s3_endpoint_url: str | None = None
    """Endpoint of an S3-compatible server (MinIO, Ceph, …), e.g. ``http://minio:9000``. None: AWS S3."""

    artifact_s3_access_key_id: str | None = None
    """S3 access key. None: botocore's usual chain (``AWS_*`` environment, config files, instance role)."""

    artifact_s3_secret_access_key: str | None = None
    """S3 secret key (with ``artifact_s3_access_key_id``)."""

    artifact_s3_region: str | None = None
    """S3 region name, if the server needs one."""

    scratch_dir: Path | None = None
    """This machine's local scratch directory: upload staging, job work directories and materialised bundles
    when the artifact store is remote (a local store uses its own ``tmp/``). None: ``data_dir / "scratch"``."""

    secret_key: str = _DEV_SECRET
    """Key of the HMAC that turns trajectory IDs into the keyed hashes stored in the audit log, and peppers API-key
    hashes. Rotating it makes old keyed hashes unmatchable, so keep it stable per deployment."""

    log_origin: str = "rff.localhost/audit-log"
    """The audit log's name: the origin line of its signed checkpoints (a schema-less URL naming this deployment,
    e.g. ``rff.example.org/audit-log``) and the name of the key generated for the embedded default."""

    log_signing_key: str | None = None
    """The Ed25519 key that signs the audit log's checkpoints, as a C2SP signed-note private key string
    (``PRIVATE+KEY+<name>+<key id>+<base64>``; ``rff-service generate-log-key`` prints one). Only the API
    processes need it. Unset (and no ``log_signing_key_file``): in development and tests a key is generated once
    and kept in ``data_dir / "log-signing.key"``; in production the API refuses to start."""

    log_signing_key_file: Path | None = None
    """A file holding ``log_signing_key`` (a mounted secret); used when ``log_signing_key`` is unset."""

    log_public_key: str | None = None
    """The verifier key of the log (``<name>+<key id>+<base64>``) that clients trust: ``rff verify-certificate``
    reads it when given no ``--public-key``, and an API started with it refuses a signing key that does not match.
    The service publishes its own at ``GET /.well-known/rff-log-key``."""

    bootstrap_admin_key: str | None = None
    """If set, ``rff serve`` / the prestart step creates this admin API key (for the first tenant) when missing."""

    max_upload_bytes: int = Field(default=256 * 1024 * 1024, ge=1024)
    """Largest dataset or weights upload accepted (bytes)."""

    max_decoded_bytes: int = Field(default=1024 * 1024 * 1024, ge=1024)
    """Most bytes an uploaded dataset's arrays may decode to (all arrays together). Checked from the file's own
    headers before any array is read — NPZ zip entries and .npy headers, HDF5 dataset shapes, chunks and gzip
    streams, Minari metadata, native archive members — so a small compressed file that stands for gigabytes of
    zeros is refused (413) with the API's memory untouched. Parsing a dataset that passes takes about 3× its
    decoded size in memory (the import copies the arrays and rebuilds next_observations; a 98 MB plain NPZ of 1M
    HalfCheetah transitions took the parse and native save 260 MB above the process's baseline), so keep this
    well under a third of the API's memory:
    the default, 1 GiB, holds the D4RL MuJoCo datasets (Hopper/HalfCheetah/Walker2d medium-expert, 2M transitions:
    about 0.35 GB; Ant's 1M with its 111-dim observations: 0.93 GB)."""

    max_request_bytes: int = Field(default=1024 * 1024, ge=1024)
    """Largest JSON request body accepted (bytes)."""

    max_trajectory_ids: int = Field(default=10_000, ge=1)
    """Most trajectory IDs one deletion request may name."""

    request_window_days: int | None = Field(default=None, ge=1, le=MAX_REQUEST_WINDOW_DAYS)
    """The deployment's regulation window: a deletion request's deadline in days after receipt
    (``RFF_REQUEST_WINDOW_DAYS``) for tenants that set none of their own (``PATCH /v1/tenant``); unset: one
    calendar month, as GDPR Art. 12(3) (service.erasure.deadlines). An extension may add two further months."""

    page_size_default: int = Field(default=50, ge=1)
    page_size_max: int = Field(default=500, ge=1)

    long_queue: str = "rff.long"
    """Queue of the unlearning and training jobs (minutes, one at a time per worker process)."""

    short_queue: str = "rff.short"
    """Queue of the short maintenance tasks (the sweeper)."""

    job_time_limit_s: int = Field(default=6 * 3600, ge=10)
    """Hard time limit of one job; the soft limit is 95 % of it."""

    lease_s: int = Field(default=120, ge=5)
    """A running job renews its DB lease every ``lease_s / 3``; a lease older than this is considered lost."""

    sweep_interval_s: int = Field(default=30, ge=1)
    """How often the sweeper looks for jobs whose message was lost or whose lease expired."""

    gc_min_age_s: float = Field(default=3600.0, ge=0)
    """Each sweep deletes the artifact-store blobs no row references once they are this old (seconds since
    written): left by a killed or rolled-back write. Younger ones may belong to an upload or a result write still
    in flight; keep it above the longest of those. Blobs a committed purge doomed go at the next sweep whatever
    their age."""

    enqueue_grace_s: int = Field(default=60, ge=1)
    """A pending job not started this long after its (re-)enqueue is enqueued again by the sweeper."""

    max_attempts: int = Field(default=3, ge=1)
    """A job whose lease expired this many times is failed instead of re-run (a poison job)."""

    worker_threads: int = Field(default=0, ge=0)
    """torch threads per worker process (0: torch's default), set in ``worker_process_init``."""

    enqueue_backoff_s: float = Field(default=5.0, ge=0)
    """After a job message could not be sent, a process does not try the broker again for this long: its sends
    fail at once (the jobs stay pending, and the sweeper re-sends them) instead of each waiting out a reconnect."""

    task_events: bool = True
    """Celery task events (the producer's ``task-sent``, the worker's received/started/succeeded/failed), what
    Flower and ``celery events`` show; they cost about 0.07 ms of API CPU per job sent on Redis."""

    auth_cache_s: float = Field(default=2.0, ge=0)
    """How long an API process remembers an authenticated key (0: never). A key revoked through another API
    process keeps working here for at most this long (see service.api.auth_cache)."""

    intake_threads: int = Field(default=1, ge=1)
    """Threads per API process taking deletion requests in batches. One gives the largest batches and the most
    requests per second on 2 cores (516 against 459 req/s with 2 and 336 with 4, one uvicorn worker under
    benchmarks/api_load.py's load); more overlap one batch's round trips with another's Python work where the
    database is remote."""

    api_gc_gen0_threshold: int = Field(default=50_000, ge=0)
    """Each API process, once started, freezes what startup allocated out of the garbage collector's sight
    (``gc.freeze``) and collects its youngest generation after this many allocations instead of Python's 700
    (0: leave the interpreter's collector alone). Under load the collector's passes over the request objects were
    a tenth of the API's CPU and most of its p99 (api_load's POST load on one uvicorn worker: 451 → 482 req/s, p99
    142 → 105 ms); reference counting still frees everything not in a cycle at once."""

    intake_linger_ms: float = Field(default=1.0, ge=0)
    """Under load (its previous batch held several requests), an intake thread waits this long after a batch's
    first request for more before running it: larger batches, less CPU per request (service.batching). A lone
    request is never held. The trade-off moves with the machine: on a day this machine ran about twice as fast,
    0 ms gave 1.05–1.11× the requests per second of 1 ms with 2 API processes but a p99 2–4 ms higher; 1 ms is
    kept for the p99."""

    intake_max_batch: int = Field(default=64, ge=1)
    """At most this many deletion requests share one batch (its lookups and its one writing statement)."""

    api_audit_chainer: bool = True
    """Whether each API process runs its own audit chainer thread. ``rff-service api`` with several processes sets
    it false in them and runs one chainer in its parent process instead (service.api_server): chaining then
    shares no interpreter lock with the requests."""

    audit_chain_batch: int = Field(default=1000, ge=1)
    """Outbox events the audit chainer moves into the hash chain per transaction (one head lock each)."""

    audit_chain_poll_s: float = Field(default=0.5, gt=0)
    """How often an API process's audit chainer looks for events another process left in the outbox (it is also
    woken after each of its own commits that queued events)."""

    audit_chain_min_interval_s: float = Field(default=0.25, ge=0)
    """After chaining something, the chainer waits this long before its next round (larger batches under load)."""

    rate_limit_enabled: bool = True
    """Whether each API key's requests are rate limited (``rate_limit``). Only requests that present a key are
    counted: ``/healthz``, ``/readyz``, ``/metrics``, the OpenAPI document and the problem pages are never limited
    (service.api.rate_limit)."""

    rate_limit: str = "100/second;3000/minute"
    """The limits of one API key, in the ``limits`` library's notation: ``N/second`` (``minute``, ``hour``,
    ``day``; also ``N per 10 minutes``), several joined by ``;``, each enforced. A request past any of them is
    answered 429 ``rate-limited`` with ``Retry-After``. The default lets a key burst to 100 requests in a second and
    sustain 50 a second."""

    rate_limit_strategy: Literal["sliding-window-counter", "fixed-window", "moving-window"] = \
        "sliding-window-counter"
    """How the ``limits`` library counts: ``sliding-window-counter`` (the current and the previous window's counts,
    weighted: no burst of twice the limit at a window's edge, two counters per key), ``fixed-window`` (one
    counter per key and window: the cheapest) or ``moving-window`` (every request's time: exact, the most work)."""

    rate_limit_storage_url: str | None = None
    """Where the rate-limit counters live, as a ``limits`` storage URI (``redis://redis:6379/1``, ``memory://``).
    None: the broker's Redis when ``broker_url`` is a Redis URL (every API process of the deployment shares each
    key's counters), else in-process memory (the embedded default: each API process counts on its own)."""

    eval_episodes: int = Field(default=3, ge=0)
    """Episodes rolled out for the before/after evaluation of every unlearning job (0: no evaluation)."""

    audit_shadow_count: int = Field(default=2, ge=1)
    """TrajAuditor shadows per unlearning job (the reference uses 5; see rff_core.jobs.DEFAULT_AUDIT)."""

    audit_shadow_steps: int = Field(default=250, ge=0)
    """Fine-tuning steps per shadow (the reference uses 5000)."""

    audit_trajauditor: bool = True
    """Run TrajAuditor (needs shadows) besides the policy-only audit on every unlearning job."""

    audit_shadow_data: Literal["version", "retain"] = "version"
    """What TrajAuditor's shadows are fine-tuned on (``RFF_AUDIT_SHADOW_DATA``). ``version``: the model version's
    training data, built once per version with its reference set (train job, reference follow-up) so a request
    only scores — a documented departure; ``retain``: D_r of each request, the reference protocol, trained inside
    every request (rff_core.jobs, "TrajAuditor's shadows")."""

    audit_membership: bool = True
    """Run the calibrated membership audit and compute the verdict on every unlearning job; train jobs build the
    version's reference set for it (rff_core.audit.membership, rff_core.audit.verdict)."""

    audit_reference_count: int = Field(default=8, ge=4)
    """Reference agents of the membership audit, each trained from scratch on a random half of the data."""

    audit_reference_steps: int = Field(default=1000, ge=1)
    """Gradient steps of each reference agent (a reduced budget: they calibrate scores, they need not solve the
    task)."""

    utility_share: float = Field(default=0.9, ge=0.0, le=1.0)
    """The utility gate's share s (``RFF_UTILITY_SHARE``): a run whose return after unlearning is significantly
    below s × the return before (its base) — or below s × the return of the model's original, trained version
    when that version's evaluation is recorded — is held for an operator's decision instead of going live
    (``worker.gate``). A job's ``audit_overrides.utility_share`` overrides it for that job."""

    device: str = "auto"
    """Device of the worker's torch computations (``auto`` picks CUDA when present)."""

    webhooks_development: bool | None = None
    """Development mode of the status callbacks (service.notify.destinations): ``http://`` destinations and
    private, loopback and link-local addresses are accepted, so a receiver on 127.0.0.1 can be tested. None
    follows ``env`` (on in ``development``, the embedded default; off in ``test`` and ``production``); true is
    refused in production."""

    webhook_allowed_hosts: str = "*"
    """Comma-separated host patterns a callback destination's host must match (``fnmatch`` syntax, case-blind:
    ``hooks.example.com,*.example.org``). ``*`` allows any host; private and loopback addresses stay refused
    outside development mode whatever the list says. Narrow it in production."""

    webhook_ca_bundle: Path | None = None
    """PEM file of the certificate authorities that receivers' certificates are verified against (a private CA);
    None: the ``certifi`` bundle. Verification is never switched off."""

    webhook_timeout_s: float = Field(default=10.0, gt=0)
    """Connect + read limit of one delivery attempt; a slower receiver counts as a failed attempt."""

    webhook_max_attempts: int = Field(default=8, ge=1)
    """Attempts per delivery before it is given up as ``failed`` (the first included)."""

    webhook_backoff_base_s: float = Field(default=5.0, gt=0)
    """Delay before the second attempt; each later one doubles it (capped by ``webhook_backoff_max_s``), with
    equal jitter: the wait is uniform between half the step and the whole step."""

    webhook_backoff_max_s: float = Field(default=3600.0, gt=0)
    """Longest wait between two attempts of one delivery."""

    webhook_dispatch_interval_s: float = Field(default=2.0, gt=0)
    """How often beat sends the dispatcher (``rff.deliver_webhooks``), which sends every delivery that is due."""

    dashboard_session_s: int = Field(default=8 * 3600, ge=60)
    """How long a dashboard sign-in lasts (seconds): the session cookie's signed timestamp older than this is
    refused and the browser is sent back to the sign-in page (service.dashboard.session)."""

    dashboard_poll_s: float = Field(default=2.0, ge=0.2)
    """How often an open request page asks for its jobs' state (with ``If-None-Match``: an unchanged answer is a
    304 with no body). benchmarks/dashboard_load.py measures the API CPU one open page costs at this rate."""

    @model_validator(mode="after")
    def _refuse_placeholders(self) -> Settings:
        if self.env == "production" and (PLACEHOLDER_SECRET in self.secret_key or len(self.secret_key) < 32):
            raise ValueError(
                "RFF_SECRET_KEY is a placeholder or shorter than 32 characters; set a real secret in production"
            )
        if self.env == "production" and self.bootstrap_admin_key and PLACEHOLDER_SECRET in self.bootstrap_admin_key:
            raise ValueError("RFF_BOOTSTRAP_ADMIN_KEY is a placeholder; set a real key in production")
        if self.env == "production" and self.artifact_s3_secret_access_key and \
                PLACEHOLDER_SECRET in self.artifact_s3_secret_access_key:
            raise ValueError("RFF_ARTIFACT_S3_SECRET_ACCESS_KEY is a placeholder; set a real secret in production")
        if self.env == "production" and self.webhooks_development:
            raise ValueError("RFF_WEBHOOKS_DEVELOPMENT lets callbacks reach internal hosts; refused in production")
        if self.rate_limit_enabled:
            from limits import parse_many

            try:
                parse_many(self.rate_limit)
            except ValueError as exc:
                raise ValueError(f"RFF_RATE_LIMIT {self.rate_limit!r} is not a rate limit such as "
                                 f"'100/second;3000/minute' ({exc})") from exc
        if self.page_size_default > self.page_size_max:
            raise ValueError("RFF_PAGE_SIZE_DEFAULT must not exceed RFF_PAGE_SIZE_MAX")
        return self

    @property
    def resolved_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'rff.sqlite3').resolve()}"

    @property
    def resolved_broker_url(self) -> str:
        if self.broker_url:
            return self.broker_url
        return f"sqla+sqlite:///{(self.data_dir / 'broker.sqlite3').resolve()}"

    @property
    def resolved_rate_limit_storage_url(self) -> str:
        """``rate_limit_storage_url``, else the broker's Redis, else in-process memory."""
        if self.rate_limit_storage_url:
            return self.rate_limit_storage_url
        broker = self.resolved_broker_url
        if broker.startswith(("redis://", "rediss://", "redis+unix://")):
            return broker
        return "memory://"

    @property
    def resolved_artifact_root(self) -> Path:
        """The local artifact directory (``artifact_url`` when it is a path or ``file://`` URL)."""
        url = self.artifact_url
        if url and "://" not in url:
            return Path(url).resolve()
        if url and url.startswith("file://"):
            return Path(url.removeprefix("file://")).resolve()
        return (self.artifact_root or self.data_dir / "artifacts").resolve()

    @property
    def resolved_scratch_dir(self) -> Path:
        return (self.scratch_dir or self.data_dir / "scratch").resolve()

    @property
    def artifact_storage_options(self) -> dict[str, Any]:
        """fsspec options of a remote ``artifact_url`` (s3fs's names for the S3 settings)."""
        options: dict[str, Any] = {}
        if self.artifact_s3_endpoint_url:
            options["endpoint_url"] = self.artifact_s3_endpoint_url
        if self.artifact_s3_access_key_id:
            options["key"] = self.artifact_s3_access_key_id
        if self.artifact_s3_secret_access_key:
            options["secret"] = self.artifact_s3_secret_access_key
        if self.artifact_s3_region:
            options["client_kwargs"] = {"region_name": self.artifact_s3_region}
        return options

    @property
    def webhook_development_mode(self) -> bool:
        """Whether callback destinations may be plain HTTP or internal addresses (``webhooks_development``)."""
        return self.env == "development" if self.webhooks_development is None else self.webhooks_development

    @property
    def embedded_broker(self) -> bool:
        return self.resolved_broker_url.startswith(("sqla+", "filesystem:"))


@functools.lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings (read once; tests build their own :class:`Settings`)."""
    return Settings()
