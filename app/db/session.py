"""Engines, sessions, and the transaction a request runs in."""

from __future__ import annotations

from types import TracebackType
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import NullPool

READ_ONLY = "bcserve_read_only"


def make_engine(url: str, *, pooled: bool = True) -> Engine:
    """An engine with settings that make SQLite safe for an API and workers at once.

    ``pooled=False``: a connection per checkout, closed after it (a background thread's
    engine, which should hold no idle connection)."""
    pool: dict[str, Any] = {} if pooled else {"poolclass": NullPool}
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30}, **pool)

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record) -> None:  # type: ignore[no-untyped-def]
            # pysqlite's own transaction handling breaks SAVEPOINTs; SQLAlchemy emits BEGIN.
            dbapi_conn.isolation_level = None
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.close()

        @event.listens_for(engine, "reset")
        def _sqlite_end_failed_commit(dbapi_conn, _record, _state) -> None:  # type: ignore[no-untyped-def]
            # A COMMIT that SQLite refuses (a deferred constraint, SQLITE_BUSY) leaves the
            # transaction open, while SQLAlchemy takes it as ended and skips its rollback.
            if dbapi_conn.in_transaction:
                dbapi_conn.rollback()

        @event.listens_for(engine, "begin")
        def _sqlite_begin(conn) -> None:  # type: ignore[no-untyped-def]
            # A deferred transaction that has read and then writes fails at once (SQLITE_BUSY,
            # no waiting) if another writer committed meanwhile; IMMEDIATE takes the write lock
            # up front and waits its turn. Readers (``reader(engine)``) need no lock.
            read_only = conn.get_execution_options().get(READ_ONLY, False)
            conn.exec_driver_sql("BEGIN" if read_only else "BEGIN IMMEDIATE")

        return engine
    if not pooled:
        return create_engine(url, **pool)
    return create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=20)


def reader(engine: Engine) -> Engine:
    """The same engine (pool, settings) for transactions that only read."""
    return engine.execution_options(**{READ_ONLY: True})


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


class Transaction:
    """``with Transaction(factory) as session``: commit on a clean exit, roll back on an error.

    The commit's own failure propagates from the ``with`` statement; the session is closed
    whatever happens. Code inside may commit early (e.g. before sending a task)."""

    def __init__(self, factory: sessionmaker[Session]) -> None:
        self.session = factory()

    def __enter__(self) -> Session:
        return self.session

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        with self.session:  # close() rolls back whatever was not committed
            if exc_type is None:
                self.session.commit()
