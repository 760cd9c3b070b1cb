"""Engines, sessions, and the transaction a request runs in."""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from types import TracebackType
from typing import Any

from sqlalchemy import Connection, Engine, create_engine, event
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


class KeptConnections:
    """``with kept() as conn``: a Core connection that stays checked out between uses.

    The predict path reads one indexed row per call; checking a connection out of the pool
    and back in (events, the reset's rollback) cost more than the read. A connection is handed
    back here instead, with no transaction open (one SQLAlchemy began is rolled back; the
    DBAPI's own, e.g. a raw cursor's on PostgreSQL, too, which is free when there is none),
    and reused by the next call: every read is still a fresh one. An invalidated or closed
    connection is dropped, and so is any beyond ``idle`` kept at once (back to the pool).
    """

    def __init__(self, engine: Engine, idle: int = 4) -> None:
        self.engine, self.idle = engine, idle
        self._free: deque[Connection] = deque()

    @contextmanager
    def __call__(self) -> Iterator[Connection]:
        try:
            conn = self._free.pop()
        except IndexError:
            conn = self.engine.connect()
        try:
            yield conn
        finally:
            self._give_back(conn)

    def _give_back(self, conn: Connection) -> None:
        try:
            if not conn.invalidated and not conn.closed:
                if conn.in_transaction():
                    conn.rollback()
                conn.connection.dbapi_connection.rollback()  # type: ignore[union-attr]
                if len(self._free) < self.idle:
                    self._free.append(conn)
                    return
        except Exception:  # a broken connection: not kept
            conn.invalidate()
        conn.close()

    def close(self) -> None:
        """Return every kept connection to the pool (before ``engine.dispose()``)."""
        while self._free:
            self._free.pop().close()
