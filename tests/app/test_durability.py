"""A 2xx means committed: every write route, read back at once on a fresh connection,
against a live server on really committing SQLite and PostgreSQL databases; a commit the
database refuses is a problem+json 5xx, never a 2xx; what a killed process left is swept."""

from __future__ import annotations

import io
import os
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import httpx
import numpy as np
import pytest
from sqlalchemy import Engine, create_engine, select, text
from sqlalchemy.pool import NullPool

from app.db.models import ApiKeyRow, Dataset, Job, PolicyAlias
from app.services.artifacts import sweep_orphans
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.train.config import TrainConfig
from tests.conftest import make_database
from tests.helpers import assert_problem, register_version
from tests.live import committing_app, serve

N = 25
"""Writes per route: each one read back before the next. The ten routes write at once, so
250 interleaved writes per database; a route that answers before its commit is caught on
most of its writes, so more of them only repeat the check (100 took 76 s of CI's 879 s)."""


def npz(i: int) -> bytes:
    """A small CartPole-shaped dataset whose content differs for every ``i``."""
    rng = np.random.default_rng(i + 1000)
    buf = io.BytesIO()
    np.savez(buf, observations=rng.normal(size=(20, 4)).astype(np.float32),
             actions=rng.integers(0, 2, size=20), episode_ids=np.repeat(np.arange(2), 10))
    return buf.getvalue()


@dataclass
class Live:
    app: Any
    http: httpx.Client
    reader: Engine
    """A separate engine without a pool: every read opens a new connection."""
    dataset_id: str = ""

    def seen(self, query: Any) -> bool:
        with self.reader.connect() as conn:
            return conn.execute(query).first() is not None

    def upload(self, i: int) -> dict:
        r = self.http.post("/v1/datasets", files={"file": ("d.npz", npz(i))}, data={"name": f"d{i}"})
        assert r.status_code == 201, r.text
        return r.json()

    def collect(self, i: int) -> dict:
        r = self.http.post("/v1/datasets/collect",
                           json={"name": f"c{i}", "env_id": "CartPole-v1", "episodes": 1, "seed": i})
        assert r.status_code == 202, r.text
        return r.json()


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def live(request, tmp_path_factory) -> Iterator[Live]:
    directory = tmp_path_factory.mktemp(f"live-{request.param}")
    url, drop = make_database(request.param, directory)
    app = committing_app(directory, url)
    reader = create_engine(url, poolclass=NullPool)
    demos = Demonstrations(*_cartpole_rows(), action_spec=ActionSpec("discrete", 1, 2))
    for seed in (0, 1):
        config = TrainConfig(hidden_dims=(8,), epochs=1, seed=seed)
        register_version(app, name="p", demos=demos, config=config, env_id="CartPole-v1")
    with serve(app) as base, httpx.Client(base_url=base, timeout=60) as http:
        state = Live(app, http, reader)
        state.dataset_id = state.upload(-1000)["id"]
        yield state
    reader.dispose()
    app.state.engine.dispose()
    drop()


def _cartpole_rows() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    obs = np.random.default_rng(0).normal(size=(40, 4)).astype(np.float32)
    return obs, (obs[:, 0] > 0).astype(np.int64), np.repeat(np.arange(4), 10)


# Each write route: (live, i, expect) sends its request(s) and calls expect(query, present)
# right after each 2xx: the query must (or, after a delete, must not) find a row.
Expect = Callable[[Any, bool], None]


def _upload(live: Live, i: int, expect: Expect) -> None:
    expect(select(Dataset.id).where(Dataset.id == live.upload(i)["id"]), True)


def _json_upload(live: Live, i: int, expect: Expect) -> None:
    episode = {"observations": [[i, 0.0], [0.0, 1.0]], "actions": [0, 1]}
    r = live.http.post("/v1/datasets", json={"name": f"j{i}", "episodes": [episode]})
    assert r.status_code == 201, r.text
    expect(select(Dataset.id).where(Dataset.id == r.json()["id"]), True)


def _job(job: dict, status: str = "queued") -> Any:
    return select(Job.id).where(Job.id == job["id"], Job.status == status)


def _collect(live: Live, i: int, expect: Expect) -> None:
    expect(_job(live.collect(i)), True)


def _training(live: Live, i: int, expect: Expect) -> None:
    r = live.http.post("/v1/training-jobs", json={"dataset_id": live.dataset_id, "policy_name": f"t{i}"})
    assert r.status_code == 202, r.text
    expect(_job(r.json()), True)


def _evaluation(live: Live, i: int, expect: Expect) -> None:
    r = live.http.post("/v1/evaluations", json={"policy": "p", "version": 1, "episodes": 1, "seed": i})
    assert r.status_code == 202, r.text
    expect(_job(r.json()), True)


def _cancel(live: Live, i: int, expect: Expect) -> None:
    job = live.collect(10_000 + i)
    r = live.http.post(f"/v1/jobs/{job['id']}/cancel")
    assert r.status_code == 200 and r.json()["status"] == "cancelled", r.text
    expect(_job(job, "cancelled"), True)


def _alias(name: str, alias: str, version: int | None = None) -> Any:
    query = select(PolicyAlias.version).where(PolicyAlias.policy_name == name, PolicyAlias.alias == alias)
    return query if version is None else query.where(PolicyAlias.version == version)


def _alias_put(live: Live, i: int, expect: Expect) -> None:
    version = 1 + i % 2  # every PUT moves it
    r = live.http.put("/v1/policies/p/aliases/production", json={"version": version})
    assert r.status_code == 200, r.text
    expect(_alias("p", "production", version), True)
    served = live.http.post("/v1/predict", json={"policy": "p", "observation": [0.1, 0.0, 0.0, 0.0]})
    assert served.json()["version"] == version, "the next predict must see the alias move"


def _alias_delete(live: Live, i: int, expect: Expect) -> None:
    assert live.http.put("/v1/policies/p/aliases/staging", json={"version": 1}).status_code == 200
    expect(_alias("p", "staging"), True)
    r = live.http.delete("/v1/policies/p/aliases/staging")
    assert r.status_code == 204, r.text
    expect(_alias("p", "staging"), False)


def _dataset_delete(live: Live, i: int, expect: Expect) -> None:
    dataset = live.upload(20_000 + i)
    expect(select(Dataset.id).where(Dataset.id == dataset["id"]), True)
    r = live.http.delete(f"/v1/datasets/{dataset['id']}")
    assert r.status_code == 200 and r.json()["artifact_kept"] is False, r.text
    expect(select(Dataset.id).where(Dataset.id == dataset["id"]), False)
    assert not live.app.state.store.exists(dataset["sha256"])


def _key_create(live: Live, i: int, expect: Expect) -> None:
    r = live.http.post("/v1/keys", json={"name": f"k{i}", "role": "read"})
    assert r.status_code == 201, r.text
    expect(select(ApiKeyRow.id).where(ApiKeyRow.id == r.json()["id"]), True)


WRITES: dict[str, Callable[[Live, int, Expect], None]] = {
    "upload": _upload,
    "json_upload": _json_upload,
    "collect": _collect,
    "training": _training,
    "evaluation": _evaluation,
    "cancel": _cancel,
    "alias_put": _alias_put,
    "alias_delete": _alias_delete,
    "dataset_delete": _dataset_delete,
    "key_create": _key_create,
}


def _run_route(live: Live, route: str) -> list[tuple[int, int]]:
    """N writes of ``route``, each read back at once; the (write, check) pairs missed."""
    missed: list[tuple[int, int]] = []
    for i in range(N):
        checks = iter(range(10))

        def expect(query: Any, present: bool, i: int = i, checks: Iterator[int] = checks) -> None:
            n = next(checks)
            if live.seen(query) != present:
                missed.append((i, n))

        WRITES[route](live, i, expect)
    return missed


class TestWriteThenRead:
    def test_fresh_connection_sees_every_write_of_every_route(self, live):
        """All routes at once, as a busy service sees them; each write is read back at once."""
        with ThreadPoolExecutor(len(WRITES)) as pool:
            futures = {route: pool.submit(_run_route, live, route) for route in WRITES}
            missed = {route: future.result(timeout=600) for route, future in futures.items()}
        assert {route: m for route, m in missed.items() if m} == {}


# --- a commit the database refuses ------------------------------------------------------

POISONED = ("datasets", "jobs", "policy_aliases", "api_keys")


def _poison_statements(dialect: str) -> tuple[list[str], list[str]]:
    """DDL making every change to POISONED fail at COMMIT (a deferred foreign key a
    trigger violates), and the DDL removing it again."""
    setup = [
        "CREATE TABLE poison_parent (id INTEGER PRIMARY KEY)",
        "CREATE TABLE poison (ref INTEGER REFERENCES poison_parent (id) DEFERRABLE INITIALLY DEFERRED)",
    ]
    if dialect == "sqlite":
        setup += [
            f"CREATE TRIGGER poison_{table}_{event} AFTER {event} ON {table} "
            "BEGIN INSERT INTO poison VALUES (-1); END"
            for table in POISONED for event in ("INSERT", "UPDATE", "DELETE")
        ]
        teardown = [f"DROP TRIGGER poison_{t}_{e}" for t in POISONED for e in ("INSERT", "UPDATE", "DELETE")]
    else:
        setup.append(
            "CREATE FUNCTION poison_row() RETURNS trigger LANGUAGE plpgsql AS "
            "$$ BEGIN INSERT INTO poison VALUES (-1); RETURN NULL; END $$"
        )
        setup += [
            f"CREATE TRIGGER poison_{table} AFTER INSERT OR UPDATE OR DELETE ON {table} "
            "FOR EACH ROW EXECUTE FUNCTION poison_row()"
            for table in POISONED
        ]
        teardown = [f"DROP TRIGGER poison_{t} ON {t}" for t in POISONED] + ["DROP FUNCTION poison_row()"]
    return setup, [*teardown, "DROP TABLE poison", "DROP TABLE poison_parent"]


@contextmanager
def poisoned(live: Live) -> Iterator[None]:
    setup, teardown = _poison_statements(live.reader.dialect.name)
    with live.reader.begin() as conn:
        for statement in setup:
            conn.execute(text(statement))
    try:
        yield
    finally:
        with live.reader.begin() as conn:
            for statement in teardown:
                conn.execute(text(statement))


def _count(live: Live, model: Any) -> int:
    with live.reader.connect() as conn:
        return len(conn.execute(select(model.id)).all())


class TestCommitRefused:
    def test_no_write_route_answers_2xx(self, live):
        queued = live.collect(0)["id"]
        before = {model: _count(live, model) for model in (Dataset, Job, ApiKeyRow)}
        requests = {
            "upload": lambda: live.http.post("/v1/datasets", files={"file": ("d.npz", npz(-999))},
                                             data={"name": "x"}),
            "json_upload": lambda: live.http.post(
                "/v1/datasets", json={"name": "x", "episodes": [{"observations": [[0.0], [1.0]]}]}),
            "collect": lambda: live.http.post("/v1/datasets/collect",
                                              json={"name": "x", "env_id": "CartPole-v1"}),
            "training": lambda: live.http.post("/v1/training-jobs",
                                               json={"dataset_id": live.dataset_id, "policy_name": "x"}),
            "evaluation": lambda: live.http.post("/v1/evaluations", json={"policy": "p", "episodes": 1}),
            "cancel": lambda: live.http.post(f"/v1/jobs/{queued}/cancel"),
            "alias_put": lambda: live.http.put("/v1/policies/p/aliases/poisoned", json={"version": 1}),
            "dataset_delete": lambda: live.http.delete(f"/v1/datasets/{live.dataset_id}"),
            "key_create": lambda: live.http.post("/v1/keys", json={"name": "x"}),
        }
        with poisoned(live):
            for route, send in requests.items():
                response = send()
                assert response.status_code >= 500, (route, response.status_code, response.text)
                assert_problem(response, response.status_code)
        assert {model: _count(live, model) for model in (Dataset, Job, ApiKeyRow)} == before
        with live.reader.connect() as conn:
            assert conn.execute(select(Job.status).where(Job.id == queued)).scalar_one() == "queued"
            assert conn.execute(_alias("p", "poisoned")).first() is None
            dataset = conn.execute(select(Dataset).where(Dataset.id == live.dataset_id)).one()
        store = live.app.state.store
        assert store.exists(dataset.sha256) and store.exists(dataset.arrays_sha256), "files went first"


# --- what a killed process leaves behind -------------------------------------------------


class TestOrphanSweep:
    def test_old_orphans_go_while_referenced_and_recent_files_stay(self, client):
        store = client.app.state.store
        r = client.post("/v1/datasets", files={"file": ("d.npz", npz(0))}, data={"name": "kept"})
        kept = r.json()
        orphan, recent = store.put_bytes(b"orphan"), store.put_bytes(b"recent")
        old_temp, new_temp = store.temp_file(), store.temp_file()
        an_hour_ago = time.time() - 3600
        for sha in (kept["sha256"], orphan):
            os.utime(store.local_path(sha), (an_hour_ago, an_hour_ago))
        os.utime(old_temp, (an_hour_ago, an_hour_ago))
        with client.app.state.sessionmaker() as session:
            swept = sweep_orphans(session=session, store=store, older_than_s=600)
        assert (swept.temp_files, swept.artifacts) == (1, 1)
        assert not store.exists(orphan) and not old_temp.exists()
        assert store.exists(kept["sha256"]) and store.exists(recent) and new_temp.exists()
        assert client.get(f"/v1/datasets/{kept['id']}/download").content == npz(0)
