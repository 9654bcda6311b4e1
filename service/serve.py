"""``rff serve`` and the operator commands: prestart (wait for the database, migrate, bootstrap a key) and the
single-machine supervisor.

``rff serve`` runs the whole service on one machine: the API (``--api-workers`` uvicorn processes, each on its own
``SO_REUSEPORT`` listener: :mod:`service.api_server`) and a Celery worker (prefork, ``--concurrency`` children,
with the sweeper's beat embedded) as child processes of one supervisor; when one of them exits, the supervisor
stops the rest and exits with its code. With no ``RFF_DATABASE_URL`` / ``RFF_BROKER_URL`` this is the embedded
default (SQLite and kombu's SQLAlchemy transport under ``RFF_DATA_DIR``); with them set it is one node of the
production shape (see docker-compose.yml, where the API and the workers are separate containers running the same
image).

The children are separate processes started with ``exec`` semantics (not ``fork`` of this one), so no torch or
SQLAlchemy state crosses into them. They die with the supervisor however it dies (:mod:`service.children`: a
process group each and the kernel's parent-death signal), and ``<data dir>/serve.lock`` / ``serve.json`` make a
restart refuse while a supervisor lives there and stop whatever a dead one left running.

The Alembic scripts are package data (``service/migrations``): :func:`migrate` runs them from the installed
package, with no ``alembic.ini`` needed.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from service import api_server
from service.children import AlreadyRunning, SupervisorState, spawn, stop_process_groups
from service.settings import Settings, get_settings

if TYPE_CHECKING:
    from alembic.config import Config

__all__ = ["MIGRATIONS", "alembic_config", "migrate", "prestart", "register", "serve", "stop_process_groups",
           "unmigrated_reason", "wait_for_database", "wait_ready"]

MIGRATIONS = Path(__file__).resolve().parent / "migrations"
"""The Alembic environment and revisions (package data of ``service``: in a checkout and in an installed wheel)."""


def wait_for_database(settings: Settings, *, attempts: int = 60, delay_s: float = 1.0) -> None:
    """Retry ``SELECT 1`` until the database answers (a container may start before PostgreSQL)."""
    from sqlalchemy import text

    from service.db import make_engine

    last: Exception | None = None
    for _ in range(attempts):
        engine = make_engine(settings.resolved_database_url)
        try:
            with engine.connect() as conn:
                conn.execute(text("SELECT 1"))
            return
        except Exception as exc:  # any connection failure: wait and retry
            last = exc
            time.sleep(delay_s)
        finally:
            engine.dispose()
    raise RuntimeError(f"the database at {settings.resolved_database_url} did not answer: {last}")


def wait_ready(base_url: str, proc: subprocess.Popen[bytes], timeout_s: float, *, path: str = "/readyz") -> None:
    """Poll ``GET {path}`` until it answers 200; RuntimeError if ``proc`` exits first or the time runs out."""
    import httpx

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the service process exited with {proc.returncode} before it was ready")
        try:
            if httpx.get(f"{base_url}{path}", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.3)
    raise RuntimeError(f"the service at {base_url} did not become ready within {timeout_s:.0f} s")


def alembic_config(url: str) -> Config:
    """The Alembic configuration ``rff-service migrate`` runs: the scripts shipped inside this package
    (:data:`MIGRATIONS`), so an installed wheel needs no ``alembic.ini`` (the checkout's one points at the same
    directory, for developers' ``alembic`` commands)."""
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.set_main_option("path_separator", "os")
    cfg.attributes["url"] = url
    return cfg


def migrate(settings: Settings, revision: str = "head") -> None:
    """``alembic upgrade <revision>`` against the settings' database."""
    from alembic import command

    command.upgrade(alembic_config(settings.resolved_database_url), revision)


def prestart(settings: Settings) -> str | None:
    """Wait for the database, migrate it, and create the bootstrap admin key if one is configured."""
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    wait_for_database(settings)
    migrate(settings)
    if settings.bootstrap_admin_key:
        from service.auth import bootstrap

        return bootstrap(settings, "default", key=settings.bootstrap_admin_key)
    return None


def _children(args: argparse.Namespace, settings: Settings) -> list[list[str]]:
    py = sys.executable
    api = [py, "-m", "service.api_server", "--host", args.host, "--port", str(args.port), "--workers",
           str(args.api_workers), "--log-level", args.log_level]
    out = [api]
    if not args.no_worker:
        out.append([py, "-m", "celery", "-A", "worker.app", "--quiet", "worker", "--pool", "prefork", "--concurrency",
                    str(args.concurrency), "-Q", f"{settings.long_queue},{settings.short_queue}", "--beat",
                    "--schedule", str(settings.data_dir.resolve() / "celerybeat-schedule"), "--loglevel",
                    args.log_level.upper(), "--hostname", f"rff-embedded-{os.getpid()}@%h"])
    return out


def serve(args: argparse.Namespace) -> int:
    """Run the API and a worker until interrupted (or until one of them exits)."""
    settings = get_settings()
    state = SupervisorState(settings.data_dir)
    try:
        for line in state.acquire():
            print(f"rff serve: stopped {line}, left running by an rff serve that died", file=sys.stderr, flush=True)
    except AlreadyRunning as exc:
        print(f"rff serve: {exc}", file=sys.stderr)
        return 1
    procs: list[subprocess.Popen[bytes]] = []
    stopping = False

    def stop(*_: object) -> None:
        nonlocal stopping
        stopping = True

    previous: dict[int, Any] = {}
    code = 0
    try:
        prestart(settings)
        previous = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
        env = {**os.environ, "RFF_DATA_DIR": str(settings.data_dir.resolve())}
        # Each child leads its own process group and gets SIGTERM from the kernel if this process dies, SIGKILL
        # included (service.children); the state file lets a restart stop any that outlived us anyway.
        for cmd in _children(args, settings):
            if not stopping:
                procs.append(spawn(cmd, env=env))
        state.record(procs)
        db, broker = settings.resolved_database_url.split("@")[-1], settings.resolved_broker_url.split("@")[-1]
        where = f"database {db}, broker {broker}"
        print(f"rff serve: API on http://{args.host}:{args.port} ({where}); {len(procs) - 1} worker", flush=True)
        while not stopping:
            exited = [p for p in procs if p.poll() is not None]
            if exited:
                code = exited[0].returncode or 1
                print(f"rff serve: child {exited[0].args[2]} exited with {exited[0].returncode}; stopping",
                      file=sys.stderr)
                break
            time.sleep(0.5)
    finally:
        stop_process_groups(procs, 30.0)
        state.release()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return code


def _cmd_migrate(args: argparse.Namespace) -> int:
    settings = get_settings()
    wait_for_database(settings)
    migrate(settings, args.revision)
    print(f"migrated {settings.resolved_database_url.split('@')[-1]} to {args.revision}")
    return 0


def unmigrated_reason(settings: Settings) -> str | None:
    """Why the settings' database is not one ``rff serve`` / ``rff-service migrate`` prepared (None when it is at
    the newest migration). Never creates anything: an SQLite file that does not exist is reported, not made."""
    from alembic.migration import MigrationContext
    from alembic.script import ScriptDirectory

    from service.db import make_engine

    url = settings.resolved_database_url
    where = url.split("@")[-1]
    if url.startswith("sqlite:///") and not Path(url[len("sqlite:///"):]).is_file():
        return f"there is no database at {where}"
    wait_for_database(settings)
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            current = MigrationContext.configure(conn).get_current_revision()
    finally:
        engine.dispose()
    head = ScriptDirectory.from_config(alembic_config(url)).get_current_head()
    if current is None:
        return f"the database at {where} has no RFF schema"
    if current != head:
        return f"the database at {where} is at migration {current}, not the newest ({head})"
    return None


def _service_settings(command: str, data_dir: str | None, what: str) -> Settings | None:
    """The settings of the service's (migrated) database, ``--data-dir`` applied; None (after saying why on
    stderr) when that database is not one the service prepared."""
    settings = get_settings()
    if data_dir is not None:
        settings = settings.model_copy(update={"data_dir": Path(data_dir)})
    # Absolute, as `rff serve` hands it to its children: a relative default is the current directory's.
    settings = settings.model_copy(update={"data_dir": settings.data_dir.resolve()})
    reason = unmigrated_reason(settings)
    if reason is not None:
        print(f"rff {command}: {reason}. {what} must go into the database the service uses: run `rff-service "
              "migrate` (or `rff serve`) first, or point at the service's data with --data-dir / RFF_DATA_DIR "
              f"(now {settings.data_dir}) or RFF_DATABASE_URL.", file=sys.stderr)
        return None
    return settings


def _cmd_create_key(args: argparse.Namespace) -> int:
    from service.auth import bootstrap

    settings = _service_settings("create-key", args.data_dir, "A key")
    if settings is None:
        return 2
    key = bootstrap(settings, args.tenant, scopes=tuple(args.scopes.split(",")))
    print(f"rff create-key: key for tenant {args.tenant!r} stored in {settings.resolved_database_url.split('@')[-1]}",
          file=sys.stderr)
    print(key)
    return 0


def _window_days(value: str) -> int:
    from service.settings import MAX_REQUEST_WINDOW_DAYS

    try:
        days = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number of days: {value!r}") from None
    if not 1 <= days <= MAX_REQUEST_WINDOW_DAYS:
        raise argparse.ArgumentTypeError(f"must be from 1 to {MAX_REQUEST_WINDOW_DAYS} days, got {days}")
    return days


def _cmd_tenant(args: argparse.Namespace) -> int:
    """Show a tenant's settings as JSON; with --request-window-days or --default-window, change its regulation
    window first (audited as ``tenant.updated``, actor ``cli``)."""
    import json

    from sqlalchemy import select

    from service.api.routes.tenant import tenant_out
    from service.db import session_scope
    from service.erasure.deadlines import set_request_window
    from service.models import Tenant

    settings = _service_settings("tenant", args.data_dir, "A tenant's setting")
    if settings is None:
        return 2
    with session_scope(settings) as session:
        tenant = session.execute(select(Tenant).where(Tenant.name == args.tenant).with_for_update()
                                 ).scalar_one_or_none()
        if tenant is None:
            print(f"rff tenant: there is no tenant named {args.tenant!r} (`rff create-key --tenant NAME` creates "
                  "one)", file=sys.stderr)
            return 2
        if args.default_window or args.request_window_days is not None:
            set_request_window(session, tenant, None if args.default_window else args.request_window_days,
                               actor="cli")
        session.flush()
        print(json.dumps(tenant_out(tenant, settings).model_dump(mode="json"), indent=2))
    return 0


def _cmd_chain_audit(args: argparse.Namespace) -> int:
    from service.audit_chainer import chain_all

    settings = get_settings()
    wait_for_database(settings)
    print(f"chained {chain_all(settings)} audit events from the outbox")
    return 0


def _cmd_verify_audit(args: argparse.Namespace) -> int:
    """The whole chain's verification (global head and counts, which the API shows no tenant), as JSON; exit 1
    when it fails."""
    import json

    from service.audit_chainer import chain_all
    from service.audit_log import verify_chain
    from service.db import session_scope

    settings = get_settings()
    wait_for_database(settings)
    chain_all(settings)
    with session_scope(settings) as session:
        result = verify_chain(session)
    print(json.dumps(result.to_dict(), indent=2))
    return 0 if result.ok else 1


def _read_key(value: str | None) -> str:
    """A verifier key given as itself or as a file holding it; else RFF_LOG_PUBLIC_KEY."""
    if value is None:
        value = get_settings().log_public_key
        if not value:
            raise SystemExit("verify-certificate: give --public-key (the log's verifier key, or a file holding it) or "
                             "set RFF_LOG_PUBLIC_KEY")
    path = Path(value)
    return path.read_text().strip() if "+" not in value or path.is_file() else value


def _cmd_verify_certificate(args: argparse.Namespace) -> int:
    """Check a verifiable certificate offline (no server, no database): exit 0 when every part verifies, 1 when
    one fails (each part is printed, the failed ones marked), 2 when the inputs cannot be read."""
    import json

    from service.ledger.certificate import verify_document
    from service.ledger.signed_note import NoteError, Verifier

    try:
        verifier = Verifier.parse(_read_key(args.public_key))
        doc = json.loads(Path(args.certificate).read_text())
        earlier = Path(args.earlier_checkpoint).read_text() if args.earlier_checkpoint else None
        consistency = json.loads(Path(args.consistency_proof).read_text()) if args.consistency_proof else None
    except (OSError, ValueError, NoteError) as exc:
        print(f"verify-certificate: {exc}", file=sys.stderr)
        return 2
    if (earlier is None) != (consistency is None):
        print("verify-certificate: --earlier-checkpoint and --consistency-proof go together", file=sys.stderr)
        return 2
    report = verify_document(doc, verifier, origin=args.origin, earlier_checkpoint=earlier, consistency=consistency)
    print("\n".join(report.lines()))
    if report.ok:
        print("certificate verified")
        return 0
    print(f"certificate NOT verified: {', '.join(report.failed)} failed", file=sys.stderr)
    return 1


def _cmd_generate_log_key(args: argparse.Namespace) -> int:
    """A new checkpoint-signing key: the private key (for RFF_LOG_SIGNING_KEY) on stdout's first line, its
    verifier key (for RFF_LOG_PUBLIC_KEY and verifiers) on the second."""
    from service.ledger.signed_note import Signer

    signer = Signer.generate(args.name or get_settings().log_origin)
    print(signer.private_key_string())
    print(signer.verifier)
    return 0


def _cmd_repair_lineage(args: argparse.Namespace) -> int:
    import json

    from service.erasure.repair import repair_lineage

    settings = get_settings()
    wait_for_database(settings)
    reports = repair_lineage(settings, dry_run=args.dry_run)
    print(json.dumps([r.as_dict() for r in reports if r.status != "ok" or args.all], indent=2))
    print(f"{len(reports)} dataset(s) checked: " + ", ".join(
        f"{sum(r.status == s for r in reports)} {s}" for s in ("ok", "repaired", "would-repair", "skipped")))
    return 1 if any(r.status == "skipped" for r in reports) else 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from service.demo import run_service_demo

    return run_service_demo(Path(args.out), port=args.port, train_steps=args.train_steps)


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Entry point of the ``rff.cli`` group: adds ``serve``, ``api``, ``migrate``, ``create-key``, ``tenant``,
    ``chain-audit``,
    ``verify-audit``, ``verify-certificate``, ``generate-log-key``, ``repair-lineage``, ``service-demo`` and
    ``remote`` (the API's client, :mod:`service.remote`)."""
    from service.remote import add_remote_command

    add_remote_command(sub)
    p = sub.add_parser("serve", help="run the API and a worker on this machine (embedded default: SQLite, no broker "
                                     "server)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--api-workers", type=int, default=1, help="API server processes (service.api_server)")
    p.add_argument("--concurrency", type=int, default=1, help="Celery worker processes (one job each)")
    p.add_argument("--no-worker", action="store_true", help="serve the API only")
    p.add_argument("--log-level", default="warning")
    p.set_defaults(func=serve)
    p = sub.add_parser("api", help="serve the API alone: uvicorn processes, each on its own SO_REUSEPORT listener, "
                                   "supervised (what the API container runs)")
    api_server.add_arguments(p)
    p.set_defaults(func=api_server.run_from_args)
    p = sub.add_parser("migrate", help="wait for the database and apply the Alembic migrations")
    p.add_argument("--revision", default="head")
    p.set_defaults(func=_cmd_migrate)
    p = sub.add_parser("create-key", help="create a tenant (if new) and an API key in the service's (migrated) "
                                          "database; prints the key once")
    p.add_argument("--tenant", default="default")
    p.add_argument("--scopes", default="admin", help="comma-separated: requester,operator,auditor,admin")
    p.add_argument("--data-dir", default=None, help="the service's data directory (default: RFF_DATA_DIR, else "
                                                    "runs/service under the current directory); the database must "
                                                    "exist (rff-service migrate)")
    p.set_defaults(func=_cmd_create_key)
    p = sub.add_parser("tenant", help="show a tenant's settings (JSON); change its regulation window of deletion "
                                      "requests (audited)")
    p.add_argument("tenant", help="the tenant's name (as given to create-key --tenant)")
    window = p.add_mutually_exclusive_group()
    window.add_argument("--request-window-days", type=_window_days, metavar="W",
                        help="deletion requests received from now on are due W days after receipt (1-366)")
    window.add_argument("--default-window", action="store_true",
                        help="back to the deployment's window (RFF_REQUEST_WINDOW_DAYS, else one calendar month)")
    p.add_argument("--data-dir", default=None, help="the service's data directory (as for create-key)")
    p.set_defaults(func=_cmd_tenant)
    p = sub.add_parser("chain-audit", help="move the audit events waiting in the outbox into the hash chain (API "
                                           "processes and the sweeper do this on their own)")
    p.set_defaults(func=_cmd_chain_audit)
    p = sub.add_parser("verify-audit", help="verify the whole audit hash chain (every tenant's events) and print the "
                                            "global head; exit 1 if it is broken")
    p.set_defaults(func=_cmd_verify_audit)
    p = sub.add_parser("verify-certificate", help="check a verifiable certificate (GET /v1/certificates/{id}) "
                                                  "offline: its hash, audit entry, inclusion proof and signed "
                                                  "checkpoint; names the part that fails")
    p.add_argument("certificate", help="the certificate document (JSON)")
    p.add_argument("--public-key", help="the log's verifier key (name+keyid+base64) or a file holding it "
                                        "(default: RFF_LOG_PUBLIC_KEY)")
    p.add_argument("--origin", help="the log origin the checkpoint must name")
    p.add_argument("--earlier-checkpoint", help="a checkpoint seen before (signed note file): check that the log "
                                                "only grew since (needs --consistency-proof)")
    p.add_argument("--consistency-proof", help="GET /v1/audit/consistency between the two checkpoints' sizes (JSON)")
    p.set_defaults(func=_cmd_verify_certificate)
    p = sub.add_parser("generate-log-key", help="print a new checkpoint-signing key (RFF_LOG_SIGNING_KEY) and its "
                                                "verifier key")
    p.add_argument("--name", help="the key's name (default: RFF_LOG_ORIGIN)")
    p.set_defaults(func=_cmd_generate_log_key)
    p = sub.add_parser("repair-lineage", help="find dataset lineages forked by older releases (two models deriving "
                                              "versions from their own bases) and rebuild one line per dataset")
    p.add_argument("--dry-run", action="store_true", help="report what would be done, write nothing")
    p.add_argument("--all", action="store_true", help="list every dataset checked, not only those needing repair")
    p.set_defaults(func=_cmd_repair_lineage)
    p = sub.add_parser("service-demo", help="the whole story through the embedded service (what `make demo` runs)")
    p.add_argument("--out", default="runs/service-demo")
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--train-steps", type=int, default=3000)
    p.set_defaults(func=_cmd_demo)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rff-service", description="the RFF service's commands (serve, api, migrate, "
                                     "create-key, tenant, chain-audit, verify-audit, verify-certificate, "
                                     "generate-log-key, repair-lineage, service-demo)")
    register(parser.add_subparsers(required=True))
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
