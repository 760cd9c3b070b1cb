"""The job lifecycle on a real database: claim, leases, attempts, cancel, failure."""

import pytest

from app.db.models import Job
from app.db.session import make_engine, make_sessionmaker
from app.storage import LocalArtifactStore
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
        assert _claim(factory, job_id, settings) is not None  # delivery 2, dies again
        assert _claim(factory, job_id, settings) is None
        job = job_row(factory, job_id)
        assert job.status == "failed" and "gave up after 2 attempts" in job.error

    def test_older_delivery_loses_its_lease(self, env):
        settings, factory, store = env
        job_id = new_job(factory)
        first = _claim(factory, job_id, settings)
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
        again = _claim(factory, job_id, settings)
        again.store = store
        assert again.load_checkpoint() == b"two"

    def test_queued_cancel_is_honoured_at_claim(self, env):
        settings, factory, store = env
        job_id = new_job(factory, cancel_requested=True)
        run_job(job_id, lambda ctx: {}, factory=factory, store=store, settings=settings)
        assert job_row(factory, job_id).status == "cancelled"
