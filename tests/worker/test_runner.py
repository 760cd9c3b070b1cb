"""The job lifecycle on a real database: claim, leases, attempts, cancel, failure, heartbeat."""

import os
import socket
import time
from datetime import timedelta

import pytest
from sqlalchemy import update
from sqlalchemy.exc import IntegrityError, OperationalError

from app.db.models import Job, utcnow
from app.db.session import make_engine, make_sessionmaker
from app.storage import LocalArtifactStore
from worker.retry import with_retries
from worker.runner import LeaseLost, _claim, run_job


@pytest.fixture
def env(settings_factory, tmp_path):
    settings = settings_factory(max_job_attempts=2)
    engine = make_engine(settings.database_url)
    factory = make_sessionmaker(engine)
    store = LocalArtifactStore(tmp_path / "artifacts")
    yield settings, factory, store
    engine.dispose()


def new_job(factory, **fields) -> str:
    with factory.begin() as session:
        job = Job(kind="train", params={"x": 1}, **fields)
        session.add(job)
        session.flush()
        return job.id


def job_row(factory, job_id) -> Job:
    with factory() as session:
        return session.get(Job, job_id)


def silence(factory, job_id, seconds: float = 3600) -> None:
    """Age the job's heartbeat, as if its worker had died ``seconds`` ago."""
    with factory.begin() as session:
        session.execute(
            update(Job).where(Job.id == job_id).values(heartbeat_at=utcnow() - timedelta(seconds=seconds))
        )


class TestRunJob:
    def test_success_stores_result_and_progress(self, env):
        settings, factory, store = env
        job_id = new_job(factory)

        def handler(ctx):
            ctx.report(0.5, {"loss": [1.0]}, force=True)
            assert job_row(factory, job_id).progress == 0.5
            return {"answer": ctx.params["x"] + 1}

        run_job(job_id, handler, factory=factory, store=store, settings=settings)
        job = job_row(factory, job_id)
        assert (job.status, job.result, job.progress, job.attempts) == ("succeeded", {"answer": 2}, 1.0, 1)
        assert job.metrics == {"loss": [1.0]}
        assert job.started_at and job.finished_at

    def test_failure_is_readable_and_final(self, env):
        settings, factory, store = env
        job_id = new_job(factory)

        def handler(ctx):
            raise ValueError("epochs must be positive")

        run_job(job_id, handler, factory=factory, store=store, settings=settings)
        job = job_row(factory, job_id)
        assert job.status == "failed"
        assert job.error == "ValueError: epochs must be positive"

    def test_cancel_flag_stops_at_next_report(self, env):
        settings, factory, store = env
        job_id = new_job(factory)

        def handler(ctx):
            with factory.begin() as session:
                session.get(Job, job_id).cancel_requested = True
            ctx.report(0.1, force=True)
            raise AssertionError("report should have raised")

        run_job(job_id, handler, factory=factory, store=store, settings=settings)
        assert job_row(factory, job_id).status == "cancelled"

    def test_finished_job_is_not_run_again(self, env):
        settings, factory, store = env
        job_id = new_job(factory)
        calls = []
        for _ in range(2):
            run_job(job_id, lambda ctx: calls.append(1) or {}, factory=factory, store=store,
                    settings=settings)
        assert calls == [1]

    def test_gives_up_after_max_attempts(self, env):
        settings, factory, _store = env
        job_id = new_job(factory)
        assert _claim(factory, job_id, settings) is not None  # delivery 1, worker "dies"
        silence(factory, job_id)
        assert _claim(factory, job_id, settings) is not None  # delivery 2, dies again
        silence(factory, job_id)
        assert _claim(factory, job_id, settings) is None
        job = job_row(factory, job_id)
        assert job.status == "failed" and "gave up after 2 attempts" in job.error

    def test_older_delivery_loses_its_lease(self, env):
        settings, factory, store = env
        job_id = new_job(factory)
        first = _claim(factory, job_id, settings)
        silence(factory, job_id)
        second = _claim(factory, job_id, settings)
        first.store = second.store = store
        with pytest.raises(LeaseLost):
            first.report(0.3, force=True)
        second.report(0.3, force=True)
        with pytest.raises(LeaseLost):
            first.finish(lambda session: {"from": "old"})
        assert second.finish(lambda session: {"from": "new"}) == {"from": "new"}
        assert job_row(factory, job_id).result == {"from": "new"}

    def test_checkpoint_replaces_the_previous_one(self, env):
        settings, factory, store = env
        job_id = new_job(factory)
        ctx = _claim(factory, job_id, settings)
        ctx.store = store
        ctx.save_checkpoint(b"one")
        first = ctx.checkpoint_sha256
        ctx.save_checkpoint(b"two")
        assert not store.exists(first)
        assert job_row(factory, job_id).checkpoint_sha256 == ctx.checkpoint_sha256
        silence(factory, job_id)
        again = _claim(factory, job_id, settings)
        again.store = store
        assert again.load_checkpoint() == b"two"

    def test_queued_cancel_is_honoured_at_claim(self, env):
        settings, factory, store = env
        job_id = new_job(factory, cancel_requested=True)
        run_job(job_id, lambda ctx: {}, factory=factory, store=store, settings=settings)
        assert job_row(factory, job_id).status == "cancelled"


@pytest.fixture
def beating(settings_factory):
    """Settings with a heartbeat every 0.1 s, and a session factory."""
    settings = settings_factory(heartbeat_every_s=0.1, stale_job_after_s=1)
    engine = make_engine(settings.database_url)
    yield settings, make_sessionmaker(engine)
    engine.dispose()


class TestDeliveries:
    def test_duplicate_of_a_live_job_is_dropped(self, env):
        settings, factory, _store = env
        job_id = new_job(factory)
        first = _claim(factory, job_id, settings)
        assert _claim(factory, job_id, settings) is None  # its heartbeat is fresh
        job = job_row(factory, job_id)
        assert (job.attempts, job.lease, job.status) == (1, first.lease, "running")
        assert job.worker.endswith(f":{os.getpid()}")

    def test_heartbeat_beats_while_the_handler_is_silent(self, beating, tmp_path):
        settings, factory = beating
        job_id = new_job(factory)
        beats = []

        def handler(ctx):  # never reports: rollouts, loading, publishing...
            for _ in range(3):
                time.sleep(0.3)
                beats.append(job_row(factory, job_id).heartbeat_at)
            return {}

        run_job(job_id, handler, factory=factory, store=LocalArtifactStore(tmp_path), settings=settings)
        assert beats[0] < beats[1] < beats[2]

    def test_heartbeat_notices_a_newer_delivery(self, beating, tmp_path):
        settings, factory = beating
        job_id = new_job(factory)
        outcome = []

        def handler(ctx):
            with factory.begin() as session:  # another worker's delivery takes the lease
                session.execute(update(Job).where(Job.id == job_id).values(lease="newer"))
            time.sleep(0.5)
            assert ctx.lost
            try:
                ctx.report(0.5)
            except LeaseLost:
                outcome.append("stopped")
                raise

        run_job(job_id, handler, factory=factory, store=LocalArtifactStore(tmp_path), settings=settings)
        assert outcome == ["stopped"]
        assert job_row(factory, job_id).status == "running"  # the newer delivery owns it


def _refused_url() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens here once the socket is closed
    return f"postgresql+psycopg://postgres@127.0.0.1:{port}/none"


class TestRetries:
    def test_transient_errors_are_retried_until_the_database_answers(self, env):
        _settings, factory, _store = env
        down = make_engine(_refused_url())
        calls = []

        def write():
            calls.append(1)
            if len(calls) < 3:  # the server is away for the first two tries
                with down.connect():
                    pass
            return new_job(factory)

        assert with_retries(write, within_s=10, what="test")
        assert len(calls) == 3
        down.dispose()

    def test_an_outage_longer_than_the_budget_raises(self):
        down = make_engine(_refused_url())
        started = time.monotonic()
        with pytest.raises(OperationalError):
            with_retries(lambda: down.connect().close(), within_s=0.6, what="test")
        assert 0.6 <= time.monotonic() - started < 5
        down.dispose()

    def test_constraint_errors_are_not_retried(self, env):
        _settings, factory, _store = env
        job_id = new_job(factory)
        calls = []

        def duplicate():
            calls.append(1)
            with factory.begin() as session:
                session.add(Job(id=job_id, kind="train", params={}))

        with pytest.raises(IntegrityError):
            with_retries(duplicate, within_s=10, what="test")
        assert calls == [1]
