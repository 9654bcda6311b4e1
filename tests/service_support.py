"""Shared fixtures for the service, worker and end-to-end tests (loaded from tests/conftest.py).

They use the real servers this machine runs — PostgreSQL on 127.0.0.1:5432 (trust auth) and Redis on
127.0.0.1:6379 — and **fail** when those are missing, never skip (CI's ``.ci/run`` starts them first).
Isolation: one PostgreSQL template database is migrated once per test session (``alembic upgrade head``),
and every test gets its own copy (``CREATE DATABASE … TEMPLATE``, ~0.1 s), dropped afterwards. Redis tests get
database 15, flushed before and after.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path

import pytest

PG_ADMIN_URL = os.environ.get("RFF_TEST_PG_ADMIN_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
REDIS_URL = os.environ.get("RFF_TEST_REDIS_URL", "redis://127.0.0.1:6379/15")
ROOT = Path(__file__).resolve().parents[1]
TINY_REFERENCES = {"audit_reference_count": 4, "audit_reference_steps": 2}
"""The membership audit's reference set at a test's budget (the default trains 8 agents × 1000 steps)."""


def cheetah_dataset(prefix: str, seed: int, *, name: str | None = None, trajectories: int = 12,  # type: ignore[no-untyped-def]
                    length: int = 8):
    """A small dataset of HalfCheetah's shape (17 / 6), seeded, trajectory IDs ``{prefix}/run-{k}``, named ``name``
    (default ``prefix``): what the end-to-end tests upload."""
    import numpy as np

    from rff_core.data import Episode, TrajectoryDataset

    rng = np.random.default_rng(seed)
    episodes = []
    for k in range(trajectories):
        obs = rng.standard_normal((length + 1, 17)).astype(np.float32)
        timeouts = np.zeros(length, dtype=bool)
        timeouts[-1] = True
        episodes.append(Episode(observations=obs[:-1], actions=rng.uniform(-1, 1, (length, 6)).astype(np.float32),
                                rewards=rng.standard_normal(length).astype(np.float32), next_observations=obs[1:],
                                terminals=np.zeros(length, dtype=bool), timeouts=timeouts, id=f"{prefix}/run-{k}"))
    return TrajectoryDataset.from_episodes(name or prefix, "HalfCheetah-v5", episodes)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now, for a server a test starts."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pg_url(dbname: str) -> str:
    return PG_ADMIN_URL.rsplit("/", 1)[0] + "/" + dbname


def _admin_execute(sql: str) -> None:
    from sqlalchemy import create_engine, text

    engine = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    try:
        with engine.connect() as conn:
            conn.execute(text(sql))
    finally:
        engine.dispose()


def migrate(url: str, revision: str = "head", *, downgrade: bool = False) -> None:
    """Run Alembic on ``url`` exactly as production does (migrations/env.py)."""
    from alembic import command
    from alembic.config import Config

    cfg = Config(str(ROOT / "alembic.ini"))
    cfg.attributes["url"] = url
    (command.downgrade if downgrade else command.upgrade)(cfg, revision)


@pytest.fixture(scope="session")
def pg_template() -> Iterator[str]:
    """A migrated template database (once per session). Fails if PostgreSQL is not reachable."""
    name = f"rff_tmpl_{uuid.uuid4().hex[:10]}"
    try:
        _admin_execute(f'CREATE DATABASE "{name}"')
    except Exception as exc:  # the server must be there: fail loudly, never skip
        pytest.fail(f"PostgreSQL is required at {PG_ADMIN_URL} and is not reachable: {exc}")
    try:
        migrate(_pg_url(name))
        yield name
    finally:
        _admin_execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.fixture
def pg_url(pg_template: str) -> Iterator[str]:
    """A fresh, migrated PostgreSQL database for one test."""
    name = f"rff_t_{uuid.uuid4().hex[:12]}"
    _admin_execute(f'CREATE DATABASE "{name}" TEMPLATE "{pg_template}"')
    try:
        yield _pg_url(name)
    finally:
        from service.db import dispose_engines

        dispose_engines()
        _admin_execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.fixture
def redis_url() -> Iterator[str]:
    """Redis database 15, empty at the start and the end of the test. Fails if Redis is not reachable."""
    import redis

    client = redis.Redis.from_url(REDIS_URL)
    try:
        client.flushdb()
    except Exception as exc:
        pytest.fail(f"Redis is required at {REDIS_URL} and is not reachable: {exc}")
    yield REDIS_URL
    client.flushdb()
    client.close()


@pytest.fixture
def pg_settings(tmp_path: Path, pg_url: str, redis_url: str):  # type: ignore[no-untyped-def]
    """Production-shaped settings: PostgreSQL + Redis, artifacts under tmp_path."""
    from service.settings import Settings

    return Settings(env="test", data_dir=tmp_path / "svc", database_url=pg_url, broker_url=redis_url,
                    artifact_root=tmp_path / "artifacts", secret_key="test-secret-key-of-sufficient-length-000",
                    **TINY_REFERENCES)


@pytest.fixture
def sqlite_settings(tmp_path: Path):  # type: ignore[no-untyped-def]
    """Embedded-default settings (SQLite + serverless broker under tmp_path), migrated."""
    from service.settings import Settings

    settings = Settings(env="test", data_dir=tmp_path / "svc", secret_key="test-secret-key-of-sufficient-length-000",
                        **TINY_REFERENCES)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    migrate(settings.resolved_database_url)
    return settings


S3_KEY, S3_SECRET, S3_REGION = "rff-test-key", "rff-test-secret-0123456789abcdef", "eu-west-1"


@contextlib.contextmanager
def moto_s3_server(host: str = "127.0.0.1", port: int | None = None, *, wrap: Sequence[str] = (),
                   log_path: Path | None = None, timeout_s: float = 60.0) -> Iterator[str]:
    """A real S3 API server (``moto`` in server mode) as a subprocess on ``host:port``; yields its endpoint URL.
    ``wrap`` prefixes the command (e.g. ``ip netns exec NS`` to run it inside a network namespace); readiness is
    probed from inside the same wrapper. Stopped (its process group) on exit."""
    import subprocess
    import sys
    import time

    port = port or free_port()
    endpoint = f"http://{host}:{port}"
    log = open(log_path, "ab") if log_path else subprocess.DEVNULL  # noqa: SIM115 - the child keeps writing
    proc = subprocess.Popen([*wrap, sys.executable, "-m", "moto.server", "-H", host, "-p", str(port)],
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    probe = [*wrap, sys.executable, "-c", f"import urllib.request; urllib.request.urlopen({endpoint + '/'!r}, "
             "timeout=2)"]
    try:
        deadline = time.monotonic() + timeout_s
        while subprocess.run(probe, capture_output=True).returncode != 0:
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"moto's S3 server did not start on {endpoint} (exit {proc.poll()})")
            time.sleep(0.3)
        yield endpoint
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        if log_path:
            log.close()  # type: ignore[union-attr]


def create_bucket(endpoint: str, bucket: str) -> None:
    import s3fs

    s3fs.S3FileSystem(endpoint_url=endpoint, key=S3_KEY, secret=S3_SECRET,
                      client_kwargs={"region_name": S3_REGION}).mkdir(bucket)


@pytest.fixture(scope="session")
def s3_endpoint() -> Iterator[str]:
    """One moto S3 server on 127.0.0.1 for the test session."""
    with moto_s3_server() as endpoint:
        yield endpoint


@pytest.fixture
def s3_settings(pg_settings, s3_endpoint: str, tmp_path: Path):  # type: ignore[no-untyped-def]
    """:func:`pg_settings` with the artifact store in a fresh bucket of the moto server."""
    bucket = f"rff-{uuid.uuid4().hex[:12]}"
    create_bucket(s3_endpoint, bucket)
    return pg_settings.model_copy(update={
        "artifact_url": f"s3://{bucket}/artifacts", "artifact_s3_endpoint_url": s3_endpoint,
        "artifact_s3_access_key_id": S3_KEY, "artifact_s3_secret_access_key": S3_SECRET,
        "artifact_s3_region": S3_REGION, "scratch_dir": tmp_path / "scratch"})
