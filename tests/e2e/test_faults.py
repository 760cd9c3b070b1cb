"""Faults with real processes: workers SIGKILLed, the broker and the database restarted.

Each test is bounded in time and stops what it started. The Redis and PostgreSQL servers
that are restarted are private ones on free ports (tests.e2e.servers), never the shared ones.
"""

from __future__ import annotations

import io
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from sqlalchemy import select

from app.config import Settings
from app.db.models import Job
from app.db.session import make_engine, make_sessionmaker
from bcserve_client.transport import tls_context
from tests.conftest import make_database
from tests.e2e.conftest import Service, start_service, stop_service
from tests.e2e.servers import private_postgres, private_redis
from tests.e2e.test_service import (
    LONG_TRAINING,
    collect,
    random_episodes,
    running_at_epoch,
    wait_for,
)

pytestmark = pytest.mark.slow

TRAINING = LONG_TRAINING
DEFAULTS = {
    f"BCSERVE_{name.upper()}": str(Settings.model_fields[name].default)
    for name in ("heartbeat_every_s", "stale_job_after_s", "reap_every_s")
}
"""The shipped reaper settings (the other e2e services shorten them)."""


def submit_training(service: Service, dataset_id: str, policy: str, config: dict) -> str:
    with service.client() as client:
        return client.jobs.train(dataset_id, policy, config=config).id


def job_rows(service: Service) -> dict[str, Job]:
    """The jobs table as the workers left it (``worker`` is not part of the API)."""
    engine = make_engine(service.env["BCSERVE_DATABASE_URL"])
    try:
        with make_sessionmaker(engine)() as session:
            return {job.id: job for job in session.scalars(select(Job))}
    finally:
        engine.dispose()


def parent_pid(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


def worker_of(job: Job) -> int:
    """The ``bcserve worker`` process whose pool process holds the job."""
    return parent_pid(int(job.worker.rsplit(":", 1)[1]))


def versions_of(service: Service, policy: str) -> list[str]:
    with service.client() as client:
        return [v.job_id for v in client.policies.versions(policy)]


def readiness(service: Service) -> tuple[int, str]:
    try:
        r = httpx.get(f"{service.url}/readyz", timeout=10, verify=tls_context())
    except httpx.HTTPError as exc:
        return 0, str(exc)
    return r.status_code, r.text


def wait_ready(service: Service, up: bool, check: str, timeout: float = 60) -> str:
    """Poll /readyz until it reports ``check`` down (503 naming it) or everything up (200)."""
    def seen() -> str | None:
        status, text = readiness(service)
        if up and status == 200:
            return text
        return text if not up and status == 503 and f"{check} unreachable" in text else None

    return wait_for(seen, timeout=timeout, what=f"/readyz: {check} {'up' if up else 'down'}")


# --- two workers, separate data directories, shared PostgreSQL + Redis + S3 -------------------


@pytest.fixture(scope="module")
def cluster(tmp_path_factory, s3_server) -> Iterator[Service]:
    """API + two workers as on two machines: worker 0 takes only ``train``, worker 1 all
    queues; each has its own data directory; artifacts live in an S3-compatible bucket."""
    import boto3

    directory = tmp_path_factory.mktemp("e2e-cluster")
    boto3.client("s3", endpoint_url=s3_server, region_name="us-east-1").create_bucket(Bucket="cluster")
    database_url, drop = make_database("postgresql", directory)
    with private_redis(directory) as redis:
        service = start_service(
            directory, database_url, redis.url, workers=0,
            BCSERVE_ARTIFACT_URL=f"s3://cluster/artifacts?endpoint_url={s3_server}&region=us-east-1",
            **DEFAULTS,
        )
        try:
            for i, queues in enumerate(("train", "train,evaluate,collect")):
                service.start_worker("--queues", queues, BCSERVE_DATA_DIR=str(directory / f"machine-{i}"))
            yield service
        finally:
            stop_service(service)
            drop()


@pytest.fixture(scope="module")
def s3_server() -> Iterator[str]:
    """A moto S3 server on loopback (as in tests/app/test_storage.py) for the API and workers."""
    import logging
    import os

    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    credentials = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
                   "AWS_DEFAULT_REGION": "us-east-1", "AWS_EC2_METADATA_DISABLED": "true"}
    saved = {k: os.environ.get(k) for k in credentials}
    os.environ.update(credentials)  # inherited by the API and worker processes
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    yield f"http://{host}:{port}"
    server.stop()
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


class TestTwoWorkers:
    def test_four_concurrent_jobs_on_two_machines(self, cluster):
        episodes = random_episodes(8, length=50, obs_dim=4, num_actions=2, seed=1)
        with cluster.client() as client:
            dataset = client.datasets.create("shared", episodes)
            trains = [submit_training(cluster, dataset.id, f"multi-{i}",
                                      {"epochs": 200, "hidden_dims": [64, 64]}) for i in range(2)]
            collects = [client.datasets.collect("CartPole-v1", 3, name=f"c{i}", seed=i).id for i in range(2)]
        jobs = {job_id: cluster.wait_job(job_id, timeout=180) for job_id in trains + collects}
        assert all(job.status == "succeeded" for job in jobs.values()), jobs
        with cluster.client() as client:
            for i in range(2):  # weights written by either machine, served by the API from S3
                assert len(client.policies.artifact(f"multi-{i}", 1)) > 1000
            for job_id in collects:
                raw = client.datasets.download(jobs[job_id].result["dataset_id"])
                with np.load(io.BytesIO(raw), allow_pickle=False) as arrays:
                    assert arrays["observations"].shape[1] == 4
        rows = job_rows(cluster)
        machine = {w.pid: i for i, w in enumerate(cluster.workers)}
        ran_on = {job_id: machine[worker_of(rows[job_id])] for job_id in jobs}
        assert {ran_on[j] for j in collects} == {1}  # worker 0 does not take the collect queue
        assert set(ran_on.values()) == {0, 1}, ran_on  # both machines worked

    def test_sigkill_of_the_training_worker_the_other_finishes_within_60s(self, cluster):
        dataset = collect(cluster, "CartPole-v1", episodes=10, seed=20)
        job_id = submit_training(cluster, dataset.id, "handed-over", TRAINING)
        with cluster.client() as client:
            # Epoch 15 of 40: the kill must land before the last checkpoint. With two CPU hogs
            # beside the suite, a kill seen at epoch 30 came after training had ended, and the
            # other worker resumed from the finished checkpoint with no epoch left to run.
            wait_for(lambda: running_at_epoch(client, job_id, 15), what="a third of the epochs")
        victim = worker_of(job_rows(cluster)[job_id])
        (proc,) = [w for w in cluster.workers if w.pid == victim]
        cluster.kill_worker(proc)
        killed = time.monotonic()
        final = cluster.wait_job(job_id, timeout=120)
        took = time.monotonic() - killed
        print(f"\nworker SIGKILLed at epoch >= 15 of 40; the other finished the job {took:.0f}s later "
              f"(reaper defaults: {DEFAULTS})")
        assert final.status == "succeeded", (final, cluster.logs())
        assert took < 60
        assert final.attempts == 2
        assert 1 < final.metrics.get("resumed_at_epoch", [0])[0] < 40, final.metrics.get("epoch")
        assert worker_of(job_rows(cluster)[job_id]) != victim
        assert versions_of(cluster, "handed-over") == [job_id]


# --- an airl job: actor, critic, discriminator, optimisers, replay buffer, RNGs resumed ----

AIRL_CONFIG = {"hidden_dims": [32, 32]}
AIRL_OPTIONS = {"env_steps": 2500, "round_steps": 500, "random_steps": 500, "disc_updates": 10,
                "rl_batch_size": 64}
"""Five rounds of 500 env steps on Pendulum-v1 (a few seconds of SAC); a round takes longer
than the services' 0.5 s checkpoint period, so each one with SAC updates checkpoints."""
KILL_AFTER = 1000
"""The kill lands once the job is this far with a checkpoint: 1500 steps before its end."""


@pytest.fixture(scope="module")
def pendulum_demos(embedded_service) -> str:
    """Two Pendulum-v1 demonstrations of the built-in expert, collected through the API."""
    return collect(embedded_service, "Pendulum-v1", episodes=2, seed=50).id


def submit_airl(service: Service, dataset_id: str, policy: str) -> str:
    with service.client() as client:
        return client.jobs.train(dataset_id, policy, algorithm="airl", env_id="Pendulum-v1",
                                 config=AIRL_CONFIG, options=AIRL_OPTIONS).id


def checkpointed_mid_run(service: Service, job_id: str) -> Job | None:
    """The job's row once it is running at ``KILL_AFTER`` env steps or later with a
    checkpoint written; fails fast if the job already ended."""
    with service.client() as client:
        job = client.jobs.get(job_id)
    if job.done:
        raise AssertionError(f"job ended before env step {KILL_AFTER}: {job.status} {job.error}")
    if job.status != "running" or job.metrics.get("env_steps", 0) < KILL_AFTER:
        return None
    row = job_rows(service)[job_id]
    return row if row.checkpoint_sha256 else None


def assert_resumed_airl(service: Service, job_id: str, policy: str) -> None:
    """Succeeded in a second attempt from a mid-run checkpoint, every round reported once,
    and the version has its reward and predicts."""
    final = service.wait_job(job_id, timeout=180)
    assert final.status == "succeeded", (final, service.logs())
    assert final.attempts == 2
    total, every = AIRL_OPTIONS["env_steps"], AIRL_OPTIONS["round_steps"]
    (resumed_at,) = final.metrics["resumed_at_env_step"]
    assert 0 < resumed_at < total and resumed_at % every == 0, final.metrics["irl"]
    rounds = final.metrics["irl"]
    steps = [row["env_steps"] for row in rounds]
    assert steps == list(range(every, total + 1, every)), steps  # each round once, in order
    assert all(0 <= row["disc_accuracy"] <= 1 for row in rounds), rounds
    assert final.metrics["env_steps"] == total and final.progress == 1.0
    assert versions_of(service, policy) == [job_id]
    with service.http() as http:
        r = http.get(f"/v1/policies/{policy}/versions/1/reward")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/octet-stream" and len(r.content) > 1000
    obs = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
    with service.client() as client:
        actions = client.policies.predict(policy, obs).actions
    assert actions.shape == (4, 1) and np.all(np.abs(actions) <= 2.0)
    print(f"\nairl resumed at env step {resumed_at} of {total}; rounds {steps}")


class TestAirlResume:
    """On the embedded service (3 s stale-job limit): the cluster's shipped 30 s would add
    half a minute a test, and the BC test there already hands checkpoints across machines."""

    def test_airl_worker_sigkilled_the_other_finishes(self, embedded_service, pendulum_demos):
        service = embedded_service
        service.start_worker()  # a second worker, idle beside the one that takes the job
        job_id = submit_airl(service, pendulum_demos, "airl-handed-over")
        wait_for(lambda: checkpointed_mid_run(service, job_id), timeout=120,
                 what=f"airl at env step {KILL_AFTER} with a checkpoint")
        victim = worker_of(job_rows(service)[job_id])
        (proc,) = [w for w in service.workers if w.pid == victim]
        service.kill_worker(proc)
        assert_resumed_airl(service, job_id, "airl-handed-over")
        assert worker_of(job_rows(service)[job_id]) != victim
        service.workers.sort(key=lambda w: w.poll() is None)  # the survivor last, as tests expect

    def test_airl_whole_worker_killed_and_restarted(self, embedded_service, pendulum_demos):
        service = embedded_service
        job_id = submit_airl(service, pendulum_demos, "airl-phoenix")
        wait_for(lambda: checkpointed_mid_run(service, job_id), timeout=120,
                 what=f"airl at env step {KILL_AFTER} with a checkpoint")
        (live,) = [w for w in service.workers if w.poll() is None]
        service.kill_worker(live)
        service.start_worker()  # at once: its reaper re-sends the silent job
        assert_resumed_airl(service, job_id, "airl-phoenix")


# --- the embedded broker ------------------------------------------------------------------


class TestEmbeddedBrokerFaults:
    def test_whole_worker_killed_and_restarted_at_once_finishes(self, embedded_service):
        service = embedded_service
        dataset = collect(service, "CartPole-v1", episodes=10, seed=41)
        job_id = submit_training(service, dataset.id, "embedded-phoenix", TRAINING)
        with service.client() as client:
            wait_for(lambda: running_at_epoch(client, job_id, 8), what="a few epochs")
        service.kill_worker(service.workers[-1])
        service.start_worker()  # kombu's SQLAlchemy transport never redelivers: the reaper does
        final = service.wait_job(job_id, timeout=180)
        assert final.status == "succeeded", (final, service.logs())
        assert final.attempts == 2
        assert 1 < final.metrics.get("resumed_at_epoch", [0])[0] < 40, final.metrics.get("epoch")
        assert versions_of(service, "embedded-phoenix") == [job_id]


# --- the broker and the database restarted --------------------------------------------------


def test_redis_restart_mid_training(tmp_path):
    """A Redis without persistence restarts: the running job finishes, the queued one whose
    message was lost is re-sent, and /readyz reports the broker down, then up."""
    database_url, drop = make_database("sqlite", tmp_path)
    with private_redis(tmp_path) as redis:
        service = start_service(tmp_path, database_url, redis.url,
                                BCSERVE_QUEUED_JOB_RESEND_AFTER_S="5")
        try:
            dataset = collect(service, "CartPole-v1", episodes=10, seed=30)
            running = submit_training(service, dataset.id, "through-redis", TRAINING)
            with service.client() as client:
                wait_for(lambda: running_at_epoch(client, running, 8), what="a few epochs")
            queued = submit_training(service, dataset.id, "queued-behind", {"epochs": 3})
            redis.stop()
            wait_ready(service, up=False, check="broker")
            redis.start()
            wait_ready(service, up=True, check="broker")
            for job_id in (running, queued):
                final = service.wait_job(job_id, timeout=180)
                assert final.status == "succeeded", (final, service.logs())
            assert versions_of(service, "through-redis") == [running]
            assert versions_of(service, "queued-behind") == [queued]
            worker_log = (tmp_path / "worker-0.log").read_text(errors="replace")
            assert f"re-sending train job {queued}: no worker claimed it" in worker_log
        finally:
            stop_service(service)
    drop()


def test_postgres_restart_mid_training(tmp_path):
    """The database goes away for a few seconds: the worker's writes wait it out, the job
    finishes in its first attempt, and /readyz reports the database down, then up."""
    with private_postgres() as postgres:
        database_url, _ = make_database_at(postgres.url)
        service = start_service(tmp_path, database_url, f"sqla+sqlite:///{tmp_path / 'broker.db'}")
        try:
            dataset = collect(service, "CartPole-v1", episodes=10, seed=31)
            job_id = submit_training(service, dataset.id, "through-postgres", TRAINING)
            with service.client() as client:
                wait_for(lambda: running_at_epoch(client, job_id, 8), what="a few epochs")
            postgres.stop()
            wait_ready(service, up=False, check="database")
            time.sleep(4)  # longer than BCSERVE_STALE_JOB_AFTER_S (3 s) in these services
            postgres.start()
            wait_ready(service, up=True, check="database")
            final = service.wait_job(job_id, timeout=180)
            assert final.status == "succeeded", (final, service.logs())
            assert final.attempts == 1  # retried writes, not a restarted job
            assert versions_of(service, "through-postgres") == [job_id]
        finally:
            stop_service(service)


def make_database_at(admin_url: str) -> tuple[str, None]:
    """A migrated database ``bcserve`` on the server at ``admin_url``."""
    from sqlalchemy import create_engine, text

    from app.db.migrate import upgrade

    admin = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text('CREATE DATABASE "bcserve"'))
    admin.dispose()
    url = admin_url.rsplit("/", 1)[0] + "/bcserve"
    upgrade(url)
    return url, None
