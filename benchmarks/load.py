"""Load: concurrent clients mixing predict, reads and uploads while a training job runs.

For each backend it starts real ``bcserve api`` and ``bcserve worker`` processes on free
ports, collects expert demonstrations and trains a small policy through the API, starts a
long training job, then runs the clients for ``--duration`` seconds and prints requests/s,
p50/p99 latency per route and the error count (which must be 0: any 4xx/5xx, transport
error, or a training job that did not survive the load counts). The reference printed
first is ``/healthz`` alone under the same number of clients: the HTTP stack's ceiling.

    python benchmarks/load.py [--duration 60] [--clients 32] [--backends embedded,postgres]

``postgres`` uses PostgreSQL (a fresh database on BCSERVE_BENCH_POSTGRES_URL, default the
local server) and Redis (BCSERVE_BENCH_REDIS_URL, default db 1, flushed first).
Exit status 1 when there were errors.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections import defaultdict
from collections.abc import Awaitable, Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PG_URL = os.environ.get("BCSERVE_BENCH_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")
REDIS_URL = os.environ.get("BCSERVE_BENCH_REDIS_URL", "redis://127.0.0.1:6379/1")
BATCH = 256
MIX = {  # route -> share of requests
    "predict_single": 0.35,
    "predict_batch": 0.15,
    "get_dataset": 0.10,
    "list_datasets": 0.10,
    "get_job": 0.10,
    "list_policies": 0.05,
    "upload_npz": 0.10,
    "upload_json": 0.05,
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def database(backend: str, directory: Path) -> Iterator[tuple[str, str]]:
    """(database URL, broker URL) of a fresh, migrated database; dropped afterwards."""
    from sqlalchemy import create_engine, text

    from app.db.migrate import upgrade

    if backend == "embedded":
        url = f"sqlite:///{directory / 'bcserve.db'}"
        upgrade(url)
        yield url, f"sqla+sqlite:///{directory / 'broker.db'}"
        return
    import redis

    redis.Redis.from_url(REDIS_URL).flushdb()
    name = f"bcserve_load_{uuid.uuid4().hex[:8]}"
    admin = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    url = PG_URL.rsplit("/", 1)[0] + f"/{name}"
    try:
        upgrade(url)
        yield url, REDIS_URL
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@contextmanager
def service(directory: Path, database_url: str, broker_url: str) -> Iterator[str]:
    """A real API process and a real worker process; both stopped (SIGTERM) at the end."""
    port = free_port()
    env = {
        **os.environ,
        "BCSERVE_DATA_DIR": str(directory / "var"),
        "BCSERVE_DATABASE_URL": database_url,
        "BCSERVE_BROKER_URL": broker_url,
        "BCSERVE_RESULT_BACKEND_URL": f"db+sqlite:///{directory / 'results.db'}",
        "OMP_NUM_THREADS": "1",
    }
    me = [sys.executable, "-m", "app.cli"]
    procs = [
        subprocess.Popen([*me, "api", "--port", str(port)], env=env, cwd=ROOT, start_new_session=True,
                         stdout=(directory / "api.log").open("wb"), stderr=subprocess.STDOUT),
        subprocess.Popen([*me, "worker"], env=env, cwd=ROOT, start_new_session=True,
                         stdout=(directory / "worker.log").open("wb"), stderr=subprocess.STDOUT),
    ]
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                raise RuntimeError(f"the service did not start; see {directory}/*.log")
            time.sleep(0.3)
        yield url
    finally:
        for proc in procs:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


def wait_job(client: httpx.Client, job_id: str, until: tuple[str, ...], timeout: float = 300) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["status"] in until:
            return job
        time.sleep(0.3)
    raise RuntimeError(f"job {job_id} not {until} after {timeout}s: {job}")


@dataclass
class Fixtures:
    dataset_id: str
    job_id: str
    """The training job that runs during the load."""


def prepare(client: httpx.Client) -> Fixtures:
    """Expert demonstrations, a small trained policy, and a long training job running."""
    job = client.post("/v1/datasets/collect", json={"name": "load", "env_id": "CartPole-v1",
                                                    "episodes": 10, "seed": 0}).json()
    dataset_id = wait_job(client, job["id"], ("succeeded",))["result"]["dataset_id"]
    job = client.post("/v1/training-jobs", json={"dataset_id": dataset_id, "policy_name": "load",
                                                 "config": {"hidden_dims": [64, 64], "epochs": 2}}).json()
    wait_job(client, job["id"], ("succeeded",))
    long = client.post("/v1/training-jobs", json={"dataset_id": dataset_id, "policy_name": "background",
                                                  "config": {"epochs": 100_000}}).json()
    wait_job(client, long["id"], ("running",))
    return Fixtures(dataset_id, long["id"])


def npz_bytes(rng: random.Random) -> bytes:
    gen = np.random.default_rng(rng.getrandbits(32))
    buf = io.BytesIO()
    np.savez(buf, observations=gen.normal(size=(200, 4)).astype(np.float32),
             actions=gen.integers(0, 2, size=200), episode_ids=np.repeat(np.arange(10), 20))
    return buf.getvalue()


def requests_for(fixtures: Fixtures) -> dict[str, Callable[[httpx.AsyncClient, random.Random], Awaitable]]:
    def obs(rng: random.Random) -> list[float]:
        return [rng.uniform(-0.2, 0.2) for _ in range(4)]

    return {
        "predict_single": lambda c, r: c.post("/v1/predict", json={"policy": "load", "observation": obs(r)}),
        "predict_batch": lambda c, r: c.post("/v1/predict", json={
            "policy": "load", "observations": [obs(r) for _ in range(BATCH)]}),
        "get_dataset": lambda c, r: c.get(f"/v1/datasets/{fixtures.dataset_id}"),
        "list_datasets": lambda c, r: c.get("/v1/datasets?limit=20"),
        "get_job": lambda c, r: c.get(f"/v1/jobs/{fixtures.job_id}"),
        "list_policies": lambda c, r: c.get("/v1/policies"),
        "upload_npz": lambda c, r: c.post("/v1/datasets", files={"file": ("d.npz", npz_bytes(r))},
                                          data={"name": "load-upload"}),
        "upload_json": lambda c, r: c.post("/v1/datasets", json={"name": "load-json", "episodes": [
            {"observations": [obs(r) for _ in range(20)], "actions": [r.randint(0, 1) for _ in range(20)]}]}),
    }


@dataclass
class Results:
    latencies: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    errors: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    examples: list[str] = field(default_factory=list)


async def run_clients(url: str, clients: int, duration: float,
                      requests: dict[str, Callable[[httpx.AsyncClient, random.Random], Awaitable]],
                      mix: dict[str, float]) -> Results:
    results = Results()
    routes, weights = list(mix), list(mix.values())
    # Clients are made before the clock starts: each loads its TLS context (tens of ms of
    # CPU), which inside the window made the /healthz reference look like 2-5 requests/s.
    https = [httpx.AsyncClient(base_url=url, timeout=60) for _ in range(clients)]
    stop = time.monotonic() + duration

    async def client_loop(seed: int) -> None:
        rng = random.Random(seed)
        async with https[seed] as http:
            while time.monotonic() < stop:
                route = rng.choices(routes, weights)[0]
                start = time.perf_counter()
                try:
                    response = await requests[route](http, rng)
                    failed = response.status_code >= 400
                    detail = f"{route}: {response.status_code} {response.text[:200]}"
                except httpx.HTTPError as exc:
                    failed, detail = True, f"{route}: {type(exc).__name__}: {exc}"
                results.latencies[route].append(time.perf_counter() - start)
                if failed:
                    results.errors[route] += 1
                    if len(results.examples) < 5:
                        results.examples.append(detail)

    await asyncio.gather(*(client_loop(seed) for seed in range(clients)))
    return results


def report(title: str, results: Results, duration: float) -> int:
    total = sum(len(v) for v in results.latencies.values())
    errors = sum(results.errors.values())
    print(f"\n{title}: {total / duration:.1f} requests/s, {total} requests, {errors} errors")
    print(f"  {'route':<16}{'count':>8}{'req/s':>9}{'p50 ms':>9}{'p99 ms':>9}{'errors':>8}")
    for route in sorted(results.latencies):
        ms = np.asarray(results.latencies[route]) * 1000
        print(f"  {route:<16}{len(ms):>8}{len(ms) / duration:>9.1f}{np.percentile(ms, 50):>9.1f}"
              f"{np.percentile(ms, 99):>9.1f}{results.errors[route]:>8}")
    for example in results.examples:
        print(f"  error: {example}")
    return errors


def bench(backend: str, clients: int, duration: float) -> int:
    with tempfile.TemporaryDirectory(prefix=f"bcserve-load-{backend}-") as tmp:
        directory = Path(tmp)
        with database(backend, directory) as (database_url, broker_url), \
                service(directory, database_url, broker_url) as url:
            with httpx.Client(base_url=url, timeout=60) as client:
                fixtures = prepare(client)
                reference_s = min(5.0, duration)
                healthz = {"healthz": lambda c, r: c.get("/healthz")}
                errors = report(f"[{backend}] reference: /healthz only, {clients} clients, {reference_s:g} s",
                                asyncio.run(run_clients(url, clients, reference_s, healthz, {"healthz": 1})),
                                reference_s)
                results = asyncio.run(run_clients(url, clients, duration, requests_for(fixtures), MIX))
                job = client.get(f"/v1/jobs/{fixtures.job_id}").json()
                if job["status"] != "running":
                    results.errors["training_job"] += 1
                    results.examples.append(f"the training job is {job['status']}: {job.get('error')}")
                print(f"  training job during the load: {job['status']}, epoch {job['metrics'].get('epoch')}")
                title = f"[{backend}] mixed load, {clients} clients, {duration:g} s"
                errors += report(title, results, duration)
                client.post(f"/v1/jobs/{fixtures.job_id}/cancel")
    return errors


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="seconds of mixed load per backend")
    parser.add_argument("--clients", type=int, default=32)
    parser.add_argument("--backends", default="embedded,postgres", help="embedded and/or postgres")
    args = parser.parse_args()
    print(f"bcserve load: {args.clients} clients, {args.duration:g} s, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f}")
    errors = sum(bench(b.strip(), args.clients, args.duration) for b in args.backends.split(","))
    print(f"\ntotal errors: {errors}")
    sys.exit(1 if errors else 0)


if __name__ == "__main__":
    main()
