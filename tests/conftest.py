"""Shared test set-up.

torch uses one thread (2 cores are shared by API, worker and tests). API tests run on
SQLite and on the real PostgreSQL server: one freshly migrated database per run and
backend, each test inside a transaction that is rolled back at its end.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import uuid
from collections.abc import Iterator
from contextlib import nullcontext
from pathlib import Path

import pytest

from learning.runtime import configure_torch

configure_torch(1)  # as every bcserve process does: one thread, subnormals flushed

PG_ADMIN_URL = os.environ.get(
    "BCSERVE_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)
# The e2e broker database: it is flushed, so concurrent runs on one Redis each set their own.
REDIS_URL = os.environ.get("BCSERVE_TEST_REDIS_URL", "redis://127.0.0.1:6379/15")


def _fresh_postgres_database() -> tuple[str, callable]:
    from sqlalchemy import create_engine, text

    name = f"bcserve_test_{uuid.uuid4().hex[:10]}"
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    url = PG_ADMIN_URL.rsplit("/", 1)[0] + f"/{name}"

    def drop() -> None:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()

    return url, drop


def make_database(backend: str, directory: Path) -> tuple[str, callable]:
    """A new, migrated database of ``backend``; returns its URL and a function dropping it."""
    from app.db.migrate import upgrade

    if backend == "sqlite":
        url, drop = f"sqlite:///{directory / 'bcserve.db'}", (lambda: None)
    else:
        url, drop = _fresh_postgres_database()
    upgrade(url)
    return url, drop


@pytest.fixture(scope="session", params=["sqlite", "postgresql"])
def database_url(request, tmp_path_factory) -> Iterator[str]:
    url, drop = make_database(request.param, tmp_path_factory.mktemp(request.param))
    yield url
    drop()


@pytest.fixture
def settings_factory(tmp_path, database_url):
    from app.config import Settings

    def make(**overrides):
        values = {
            "data_dir": tmp_path / "var",
            "database_url": database_url,
            "broker_url": f"sqla+sqlite:///{tmp_path / 'broker.db'}",
            **overrides,
        }
        return Settings(**values)

    return make


@pytest.fixture
def app_factory(settings_factory):
    """Apps whose sessions all join one outer transaction, rolled back after the test."""
    from sqlalchemy.orm import sessionmaker

    from app.db.session import reader
    from app.main import create_app

    made = []

    def make(**overrides):
        app = create_app(settings_factory(**overrides))
        # A reader's connection: on SQLite the outer transaction takes the write lock only
        # once the test writes, so other connections may write before that (e.g. the CLI).
        connection = reader(app.state.engine).connect()
        outer = connection.begin()
        app.state.sessionmaker = app.state.read_sessionmaker = sessionmaker(
            bind=connection, expire_on_commit=False, join_transaction_mode="create_savepoint"
        )
        app.state.connect = lambda: nullcontext(connection)
        made.append((app, connection, outer))
        return app

    yield make
    for app, connection, outer in made:
        outer.rollback()
        # The app's lifespan may have disposed of its pool already: a connection closed into a
        # disposed pool stays open until garbage collection, so close the DBAPI connection now.
        connection.invalidate()
        connection.close()
        app.state.engine.dispose()


@pytest.fixture
def client(app_factory):
    from fastapi.testclient import TestClient

    with TestClient(app_factory(), raise_server_exceptions=False) as test_client:
        yield test_client
