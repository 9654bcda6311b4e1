"""``rff create-key`` writes into the service's database or refuses: run from another directory it never creates a
fresh SQLite database of its own (whose key the service would answer 401); it finds the service's data through
``--data-dir`` (relative to where it runs) or ``RFF_DATA_DIR``, and an unmigrated PostgreSQL database is refused
too."""

from __future__ import annotations

import os
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from service_support import _admin_execute, _pg_url, migrate
from sqlalchemy import create_engine

from service.auth import authenticate
from service.settings import Settings

SECRET = "test-secret-key-of-sufficient-length-000"


def _run(cwd: Path, *args: str, **env: str) -> subprocess.CompletedProcess[str]:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("RFF_")}
    clean.update(RFF_ENV="development", RFF_SECRET_KEY=SECRET, **env)
    return subprocess.run([sys.executable, "-m", "service.serve", "create-key", "--tenant", "acme", *args], cwd=cwd,
                          env=clean, capture_output=True, text=True, timeout=120)


def _authenticates(settings: Settings, key: str) -> bool:
    engine = create_engine(settings.resolved_database_url)
    try:
        with engine.connect() as conn:
            return authenticate(conn, settings, key) is not None
    finally:
        engine.dispose()


@pytest.fixture
def service_dir(tmp_path: Path) -> Settings:
    """A data dir the service migrated (what `rff serve` / `rff-service migrate` leave)."""
    settings = Settings(env="test", data_dir=tmp_path / "svc", secret_key=SECRET)
    settings.data_dir.mkdir()
    migrate(settings.resolved_database_url)
    return settings


def test_from_another_directory_it_refuses_instead_of_creating_a_database(tmp_path: Path, service_dir: Settings
                                                                          ) -> None:
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    r = _run(elsewhere)
    assert r.returncode == 2 and r.stdout == ""
    assert "rff-service migrate" in r.stderr and "--data-dir" in r.stderr
    assert str(elsewhere / "runs" / "service") in r.stderr  # says where it looked
    assert list(elsewhere.rglob("*")) == []  # nothing created: no directory, no SQLite file


@pytest.mark.parametrize("how", ["--data-dir", "RFF_DATA_DIR"])
def test_it_writes_into_the_service_database_from_anywhere(tmp_path: Path, service_dir: Settings, how: str) -> None:
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    r = (_run(elsewhere, "--data-dir", "../svc") if how == "--data-dir"
         else _run(elsewhere, RFF_DATA_DIR=str(service_dir.data_dir)))
    assert r.returncode == 0, r.stderr
    key = r.stdout.split()[-1]
    assert _authenticates(service_dir, key)  # the key is in the database the service reads
    assert str(service_dir.data_dir / "rff.sqlite3") in r.stderr
    assert list(elsewhere.rglob("*")) == []


@pytest.fixture
def empty_pg(pg_template: str) -> Iterator[str]:
    name = f"rff_ck_{uuid.uuid4().hex[:10]}"
    _admin_execute(f'CREATE DATABASE "{name}"')
    try:
        yield _pg_url(name)
    finally:
        _admin_execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def test_an_unmigrated_postgresql_database_is_refused(tmp_path: Path, empty_pg: str) -> None:
    r = _run(tmp_path, RFF_DATABASE_URL=empty_pg)
    assert r.returncode == 2 and "has no RFF schema" in r.stderr and "rff-service migrate" in r.stderr
    migrate(empty_pg)
    r = _run(tmp_path, RFF_DATABASE_URL=empty_pg)
    assert r.returncode == 0, r.stderr
    assert _authenticates(Settings(env="test", database_url=empty_pg, secret_key=SECRET), r.stdout.split()[-1])
