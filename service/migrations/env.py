"""Alembic environment: the URL comes from the service settings (one root for API, worker and migrations).

A caller may pass an open connection in ``config.attributes["connection"]`` (tests, ``rff serve``'s start-up
upgrade); otherwise an engine is made from ``RFF_DATABASE_URL`` or the embedded SQLite default. SQLite runs in
batch mode (it has almost no ALTER TABLE).
"""

from __future__ import annotations

from alembic import context
from sqlalchemy.pool import NullPool

from service.db import make_engine
from service.models import Base
from service.settings import Settings

config = context.config
target_metadata = Base.metadata


def _run(connection) -> None:  # type: ignore[no-untyped-def]
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        compare_type=True,
        render_as_batch=connection.dialect.name == "sqlite",
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _run(connection)
        return
    url = config.attributes.get("url") or Settings().resolved_database_url
    engine = make_engine(url, poolclass=NullPool)
    with engine.connect() as connection:
        _run(connection)
    engine.dispose()


def run_migrations_offline() -> None:
    context.configure(url=config.attributes.get("url") or Settings().resolved_database_url,
                      target_metadata=target_metadata, literal_binds=True)
    with context.begin_transaction():
        context.run_migrations()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
