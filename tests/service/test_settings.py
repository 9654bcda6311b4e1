"""The settings root: RFF_ environment variables, the embedded defaults, and placeholder secrets refused outside
development."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from service.settings import Settings


def test_embedded_defaults_live_under_the_data_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("RFF_DATABASE_URL", "RFF_BROKER_URL", "RFF_ARTIFACT_ROOT", "RFF_ENV"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("RFF_DATA_DIR", str(tmp_path))
    s = Settings(_env_file=None)
    assert s.resolved_database_url == f"sqlite:///{tmp_path.resolve() / 'rff.sqlite3'}"
    assert s.resolved_broker_url == f"sqla+sqlite:///{tmp_path.resolve() / 'broker.sqlite3'}"
    assert s.resolved_artifact_root == (tmp_path / "artifacts").resolve()
    assert s.embedded_broker


def test_environment_variables_configure_production(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RFF_ENV", "production")
    monkeypatch.setenv("RFF_DATABASE_URL", "postgresql+psycopg://rff@db/rff")
    monkeypatch.setenv("RFF_BROKER_URL", "redis://redis:6379/0")
    monkeypatch.setenv("RFF_SECRET_KEY", "k" * 40)
    monkeypatch.setenv("RFF_MAX_TRAJECTORY_IDS", "7")
    s = Settings(_env_file=None)
    assert (s.resolved_database_url, s.resolved_broker_url, s.max_trajectory_ids) == (
        "postgresql+psycopg://rff@db/rff", "redis://redis:6379/0", 7)
    assert not s.embedded_broker


@pytest.mark.parametrize("secret", ["changethis-development-only", "changethis" * 4, "short-but-real"])
def test_placeholder_or_short_secret_is_refused_in_production(secret: str) -> None:
    with pytest.raises(ValidationError, match="RFF_SECRET_KEY"):
        Settings(_env_file=None, env="production", secret_key=secret)
    assert Settings(_env_file=None, env="development", secret_key=secret).secret_key == secret  # dev tolerates it


def test_placeholder_bootstrap_key_is_refused_in_production() -> None:
    with pytest.raises(ValidationError, match="RFF_BOOTSTRAP_ADMIN_KEY"):
        Settings(_env_file=None, env="production", secret_key="s" * 40, bootstrap_admin_key="changethis")


def test_default_page_size_may_not_exceed_the_maximum() -> None:
    with pytest.raises(ValidationError, match="PAGE_SIZE"):
        Settings(_env_file=None, page_size_default=600, page_size_max=500)
