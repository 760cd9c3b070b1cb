"""The job reaper on a real database: what it re-sends, once, whichever worker sweeps."""

import threading
import time
from datetime import timedelta
from types import SimpleNamespace

import pytest
from sqlalchemy import delete, update

from app.db.models import Job, utcnow
from app.db.session import make_engine, make_sessionmaker
from worker.reaper import Reaper, is_due, reap


@pytest.fixture
def env(settings_factory):
    settings = settings_factory(stale_job_after_s=30, queued_job_resend_after_s=120)
    engine = make_engine(settings.database_url)
    factory = make_sessionmaker(engine)
    with factory.begin() as session:  # the database lives for the session: start clean
        session.execute(delete(Job))
    yield settings, factory
    engine.dispose()


def add_job(factory, *, status: str, age_s: float = 0, silent_s: float | None = None, kind="train") -> str:
    """A job created ``age_s`` ago whose heartbeat (if ``silent_s``) stopped ``silent_s`` ago."""
    now = utcnow()
    with factory.begin() as session:
        job = Job(kind=kind, status=status, params={}, created_at=now - timedelta(seconds=age_s))
        if silent_s is not None:
            job.heartbeat_at = now - timedelta(seconds=silent_s)
        session.add(job)
        session.flush()
        return job.id


def set_sent(factory, job_ids, *, seconds_ago: float) -> None:
    with factory.begin() as session:
        when = utcnow() - timedelta(seconds=seconds_ago)
        session.execute(update(Job).where(Job.id.in_(job_ids)).values(sent_at=when))


class Sent(list):
    def __call__(self, kind, job_id):
        self.append((kind, job_id))


class TestReap:
    def test_resends_exactly_the_jobs_that_lost_their_worker_or_message(self, env):
        settings, factory = env
        dead = add_job(factory, status="running", age_s=600, silent_s=31, kind="dagger")
        lost = add_job(factory, status="queued", age_s=121, kind="evaluate")
        add_job(factory, status="running", age_s=600, silent_s=5)  # alive
        add_job(factory, status="queued", age_s=60)  # still waiting its turn
        add_job(factory, status="succeeded", age_s=600, silent_s=600)
        sent = Sent()
        assert sorted(reap(factory, settings, sent)) == sorted([dead, lost])
        assert sorted(sent) == sorted([("dagger", dead), ("evaluate", lost)])

    def test_a_resent_job_is_not_resent_again_within_the_window(self, env):
        settings, factory = env
        dead = add_job(factory, status="running", age_s=600, silent_s=100)
        lost = add_job(factory, status="queued", age_s=200)
        sent = Sent()
        assert len(reap(factory, settings, sent)) == 2
        assert reap(factory, settings, sent) == []  # a second worker's sweep, right after
        # Nobody claimed the re-sends. The next waits as long as the job had been silent then
        # (running: 60 s, queued: 100 s), and at least the threshold (30 s, 120 s).
        set_sent(factory, [dead], seconds_ago=40)
        set_sent(factory, [lost], seconds_ago=100)
        assert reap(factory, settings, sent) == []
        set_sent(factory, [dead], seconds_ago=61)
        set_sent(factory, [lost], seconds_ago=121)
        assert sorted(reap(factory, settings, sent)) == sorted([dead, lost])

    def test_running_jobs_can_be_left_alone(self, env):
        settings, factory = env
        add_job(factory, status="running", age_s=600, silent_s=100)
        lost = add_job(factory, status="queued", age_s=600)
        assert reap(factory, settings, Sent(), running=False) == [lost]

    def test_a_failed_send_leaves_the_job_due(self, env):
        settings, factory = env
        dead = add_job(factory, status="running", age_s=600, silent_s=100)

        def broker_down(kind, job_id):
            raise ConnectionError("broker unreachable")

        with pytest.raises(ConnectionError):
            reap(factory, settings, broker_down)
        assert reap(factory, settings, Sent()) == [dead]

    def test_concurrent_sweeps_send_each_job_once(self, env):
        settings, factory = env
        jobs = [add_job(factory, status="running", age_s=600, silent_s=100) for _ in range(8)]
        sent = Sent()
        start = threading.Barrier(4)
        errors = []

        def sweep():
            start.wait()
            try:
                reap(factory, settings, sent)
            except Exception as exc:  # e.g. SQLite refusing a write: that sweep sends nothing
                errors.append(exc)

        threads = [threading.Thread(target=sweep) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        ids = [job_id for _kind, job_id in sent]
        assert len(ids) == len(set(ids))  # never twice
        assert set(ids) | set(reap(factory, settings, sent)) == set(jobs)  # all, eventually


def test_resends_back_off_while_a_job_waits_its_turn(settings_factory):
    settings = settings_factory(queued_job_resend_after_s=120)
    start = utcnow()
    job = SimpleNamespace(status="queued", created_at=start, heartbeat_at=None, sent_at=None)
    sends_at = []
    for t in range(0, 6 * 3600, 10):  # six hours behind a long training, swept every 10 s
        now = start + timedelta(seconds=t)
        if is_due(job, settings, now):
            sends_at.append(t)
            job.sent_at = now
    assert sends_at[:4] == [120, 240, 480, 960]
    assert len(sends_at) == 8


class TestReaperThread:
    def test_sweeps_until_stopped(self, env, settings_factory):
        _settings, factory = env
        settings = settings_factory(reap_every_s=0.1, stale_job_after_s=1, heartbeat_every_s=0.1)
        sent = Sent()
        reaper = Reaper(settings, sent)
        reaper.start()
        try:
            dead = add_job(factory, status="running", age_s=60, silent_s=0.5)  # stale in 0.5 s
            deadline = time.monotonic() + 10
            while not sent and time.monotonic() < deadline:
                time.sleep(0.05)
            assert sent == [("train", dead)]
        finally:
            reaper.stop()
        assert not reaper._thread.is_alive()
