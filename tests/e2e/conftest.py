"""End-to-end: a real API process and a real ``bcserve worker`` process on a real broker."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from bcserve_client import Client, Job
from bcserve_client.transport import tls_context
from tests.conftest import REDIS_URL, make_database

ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Service:
    """A running API + worker pair sharing a database, broker and artifact directory."""

    url: str
    env: dict[str, str]
    directory: Path
    api: subprocess.Popen
    workers: list[subprocess.Popen] = field(default_factory=list)

    def client(self) -> Client:
        return Client(self.url, timeout=60)

    def http(self) -> httpx.Client:
        """Plain HTTP, for what the client has no verb for (``/metrics``)."""
        return httpx.Client(base_url=self.url, timeout=60, verify=tls_context())

    def start_worker(self, *args: str, **env: str) -> subprocess.Popen:
        """Another ``bcserve worker ARGS`` (e.g. ``--queues train``), with ``env`` overrides."""
        log = (self.directory / f"worker-{len(self.workers)}.log").open("wb")
        proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "worker", *args], env={**self.env, **env}, cwd=ROOT,
            stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
        )
        self.workers.append(proc)
        return proc

    def kill_worker(self, proc: subprocess.Popen) -> None:
        """SIGKILL a whole worker: its main process and its pool, at once."""
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(20)

    def stop_workers(self) -> None:
        """SIGKILL what is left of each worker (its process group): nothing after a test needs
        a warm shutdown, which took 6-7 s a worker on a busy box (billiard's pool threads and
        the broker poll wind down in steps); test_cli checks the graceful stop of bcserve up."""
        for proc in self.workers:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
        for proc in self.workers:
            proc.wait(20)

    def logs(self) -> str:
        return "\n".join(
            f"--- {p.name}\n{p.read_text(errors='replace')[-4000:]}"
            for p in sorted(self.directory.glob("*.log"))
        )

    def wait_job(self, job_id: str, timeout: float = 240, statuses: list | None = None) -> Job:
        """Poll a job until it ends; ``statuses`` collects each distinct status seen."""
        deadline = time.monotonic() + timeout
        with self.client() as client:
            while time.monotonic() < deadline:
                job = client.jobs.get(job_id)
                if statuses is not None and (not statuses or statuses[-1] != job.status):
                    statuses.append(job.status)
                if job.done:
                    return job
                time.sleep(0.2)
        raise AssertionError(f"job {job_id} did not finish in {timeout}s: {job}\n{self.logs()}")


def start_service(
    directory: Path, database_url: str, broker_url: str, *, workers: int = 1, **extra: str
) -> Service:
    """Start ``bcserve api`` (and ``workers`` worker processes); returns once /readyz says 200."""
    port = _free_port()
    env = {
        **os.environ,
        "BCSERVE_DATA_DIR": str(directory / "var"),
        "BCSERVE_DATABASE_URL": database_url,
        "BCSERVE_BROKER_URL": broker_url,
        "BCSERVE_RESULT_BACKEND_URL": f"db+sqlite:///{directory / 'results.db'}",
        "BCSERVE_PORT": str(port),
        "BCSERVE_CHECKPOINT_EVERY_S": "0.5",
        "BCSERVE_HEARTBEAT_EVERY_S": "0.5",
        "BCSERVE_STALE_JOB_AFTER_S": "3",
        "BCSERVE_REAP_EVERY_S": "0.5",
        "OMP_NUM_THREADS": "1",
        "PYTHONUNBUFFERED": "1",
        **extra,
    }
    log = (directory / "api.log").open("wb")
    api = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "api", "--port", str(port)], env=env, cwd=ROOT,
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )
    service = Service(url=f"http://127.0.0.1:{port}", env=env, directory=directory, api=api)
    for _ in range(workers):
        service.start_worker()
    deadline = time.monotonic() + 90
    with Client(service.url, timeout=2, retries=0) as probe:
        while time.monotonic() < deadline:
            if probe.ready():
                return service
            if api.poll() is not None:
                break
            time.sleep(0.3)
    stop_service(service)
    raise RuntimeError(f"the API did not become ready:\n{service.logs()}")


def stop_service(service: Service) -> None:
    service.stop_workers()
    if service.api.poll() is None:
        os.killpg(service.api.pid, signal.SIGTERM)
        service.api.wait(20)


def _flush_redis(url: str) -> None:
    import redis

    redis.Redis.from_url(url).flushdb()


@pytest.fixture(scope="session")
def redis_service(tmp_path_factory) -> Iterator[Service]:
    """API + worker on PostgreSQL and the real Redis broker."""
    directory = tmp_path_factory.mktemp("e2e-redis")
    database_url, drop = make_database("postgresql", directory)
    broker = REDIS_URL
    _flush_redis(broker)
    service = start_service(directory, database_url, broker)
    yield service
    stop_service(service)
    drop()


@pytest.fixture(scope="session")
def embedded_service(tmp_path_factory) -> Iterator[Service]:
    """API + worker on the embedded defaults: SQLite database, SQLite-backed broker."""
    directory = tmp_path_factory.mktemp("e2e-embedded")
    database_url, drop = make_database("sqlite", directory)
    service = start_service(directory, database_url, f"sqla+sqlite:///{directory / 'broker.db'}")
    yield service
    stop_service(service)
    drop()
