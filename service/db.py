"""Engines and sessions, one engine per process (never shared across ``fork``: SQLAlchemy's pooling rules).

SQLite (the embedded default) is opened in WAL mode with a busy timeout, so the API process and the worker
processes can write the same file; every transaction there takes the write lock up front, so reads that need no
transaction use :func:`autocommit_connection`. PostgreSQL is used as is. :func:`session_scope` is the one transaction
helper: commit on success, roll back on any exception, so a crash mid-write leaves nothing half written.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from typing import Any

from sqlalchemy import Connection, Dialect, Engine, create_engine, event
from sqlalchemy.orm import Session, sessionmaker

from service.settings import Settings

__all__ = ["autocommit_connection", "dialect_of", "dispose_engines", "get_engine", "get_sessionmaker", "is_sqlite",
           "make_engine", "on_postgresql", "session_scope", "single_write_session"]

_SQLITE_BUSY_MS = 30_000
_NO_BEGIN = "rff_no_begin"
POOL_SIZE = 40
"""Pooled connections per process (anyio's default thread limiter is 40 too); 10 more may overflow."""

_engines: dict[tuple[int, str], Engine] = {}
_makers: dict[tuple[int, str], sessionmaker[Session]] = {}


def dialect_of(db: Session | Connection) -> Dialect:
    """The dialect ``db`` (a session or a connection) talks."""
    return db.get_bind().dialect if isinstance(db, Session) else db.dialect


def on_postgresql(db: Session | Connection) -> bool:
    """Whether ``db`` talks to PostgreSQL (picks the statement variant for its dialect)."""
    return dialect_of(db).name == "postgresql"


def is_sqlite(url: str) -> bool:
    return url.startswith("sqlite")


def make_engine(url: str, **kwargs: Any) -> Engine:
    """A new engine for ``url`` with the service's connection settings."""
    if is_sqlite(url):
        path = url.split("///", 1)[-1]
        if path and path != ":memory:":
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        engine = create_engine(url, connect_args={"timeout": _SQLITE_BUSY_MS / 1000, "check_same_thread": False},
                               **kwargs)

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
            # Let SQLAlchemy, not pysqlite, open transactions, so BEGIN IMMEDIATE below takes the write lock up
            # front (no lock-upgrade deadlocks between the API and the worker).
            dbapi_conn.isolation_level = None
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute(f"PRAGMA busy_timeout={_SQLITE_BUSY_MS}")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()

        @event.listens_for(engine, "begin")
        def _sqlite_begin(conn: Any) -> None:
            if conn.get_execution_options().get(_NO_BEGIN):
                return  # a autocommit_connection(): pysqlite runs each statement on its own; a WAL reader takes no lock
            conn.exec_driver_sql("BEGIN IMMEDIATE")

        return engine
    if "poolclass" not in kwargs:
        # As many pooled connections as the API's worker threads (anyio's default limiter: 40), so a request never
        # waits for the pool. They must be kept, not overflow: an overflow connection is closed when returned, so
        # under load every request beyond pool_size paid a new connection (a PostgreSQL backend fork). The pool
        # opens connections lazily, so a lightly used process (a worker) keeps few. Connections are recycled
        # rather than pinged on every checkout (a round trip each).
        kwargs.setdefault("pool_size", POOL_SIZE)
        kwargs.setdefault("max_overflow", 10)
        kwargs.setdefault("pool_recycle", 1800)
    return create_engine(url, **kwargs)


def get_engine(settings: Settings) -> Engine:
    """This process's engine for the settings' database (rebuilt after a fork)."""
    key = (os.getpid(), settings.resolved_database_url)
    if key not in _engines:
        _engines[key] = make_engine(settings.resolved_database_url)
    return _engines[key]


def get_sessionmaker(settings: Settings) -> sessionmaker[Session]:
    key = (os.getpid(), settings.resolved_database_url)
    if key not in _makers:
        # ``info["settings"]``: what a function given only a session needs to reach the artifact store
        _makers[key] = sessionmaker(get_engine(settings), expire_on_commit=False, info={"settings": settings})
    return _makers[key]


@contextmanager
def _committed(session: Session) -> Iterator[Session]:
    """Commit ``session`` if the block succeeds, roll it back if it raises; close it either way."""
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


def session_scope(settings: Settings) -> AbstractContextManager[Session]:
    """One transaction: commit if the block succeeds, roll back if it raises."""
    return _committed(get_sessionmaker(settings)())


@contextmanager
def autocommit_connection(settings: Settings) -> Iterator[Connection]:
    """A connection without a transaction, each statement on its own: for independent reads, and for a lone
    statement that must commit by itself (the idempotency claim on PostgreSQL). No BEGIN/ROLLBACK round trips on
    PostgreSQL; on SQLite no write lock for a read (every transaction there takes it, ``BEGIN IMMEDIATE``)."""
    with get_engine(settings).connect() as conn:
        if is_sqlite(settings.resolved_database_url):
            # Not the AUTOCOMMIT isolation level: returning such a connection to the pool resets pysqlite's own
            # transaction handling, which the BEGIN IMMEDIATE scheme above has turned off.
            yield conn.execution_options(**{_NO_BEGIN: True})
        else:
            yield conn.execution_options(isolation_level="AUTOCOMMIT")


@contextmanager
def single_write_session(settings: Settings) -> Iterator[Session]:
    """A session for a unit of work that reads, then writes everything in **one statement**: on PostgreSQL each
    statement commits on its own (an autocommitted connection: no BEGIN and COMMIT round trips), so the caller's
    single writing statement is what makes the work atomic — a second writing statement would commit apart. The
    session's commit events still fire (the audit chainer is woken as usual). Its reads see what each statement's
    snapshot sees, as in a READ COMMITTED transaction. On SQLite it is :func:`session_scope`'s transaction."""
    if is_sqlite(settings.resolved_database_url):
        with session_scope(settings) as session:
            yield session
        return
    with autocommit_connection(settings) as conn, _committed(Session(bind=conn, expire_on_commit=False)) as session:
        yield session


def dispose_engines() -> None:
    """Forget this process's engines (after fork, in a child: do not close the parent's connections)."""
    pid = os.getpid()
    for key in [k for k in _engines if k[0] != pid]:
        _engines.pop(key).dispose(close=False)
        _makers.pop(key, None)
    for key in [k for k in _engines if k[0] == pid]:
        _engines.pop(key).dispose()
        _makers.pop(key, None)
