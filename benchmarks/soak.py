"""Soak: mixed load while workers are SIGKILLed at random and the broker restarts once.

Starts ``bcserve api`` and ``--workers`` ``bcserve worker`` processes on PostgreSQL (a fresh
database on BCSERVE_BENCH_POSTGRES_URL's server, default the local one) and a Redis server
of its own (``redis-server`` on a free port, no persistence: its restart loses every queued
message, which the job reaper re-sends). ``--clients`` threads upload datasets, start
trainings and evaluations and call predict for ``--minutes``; meanwhile a worker is SIGKILLed
every ``--kill-every`` seconds on average (and a new one started), and Redis is killed and
restarted once, halfway. Then it waits for every accepted job to end and checks:

- every accepted job ended exactly once: a terminal status, one version per succeeded
  training, one evaluation row per succeeded evaluation, none for the others;
- every accepted dataset downloads with its sha256, every version's weights with theirs;
- no 5xx was answered, except 503 while the broker was away (and a few seconds after);
- no transport error (a dropped connection) at all.

    python benchmarks/soak.py [--minutes 10] [--clients 16] [--workers 2] [--kill-every 20]

It prints the counts; exit status 1 when an invariant failed.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.e2e.conftest import _free_port, start_service, stop_service  # noqa: E402

PG_URL = os.environ.get("BCSERVE_BENCH_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")
BROKER_GRACE_S = 10.0
"""503s up to this long after Redis is back still count as the broker's (clients reconnect)."""
TERMINAL = {"succeeded", "failed", "cancelled"}


@dataclass
class Tally:
    lock: threading.Lock = field(default_factory=threading.Lock)
    answers: Counter = field(default_factory=Counter)
    """(operation, status) -> count"""
    bad_5xx: list[str] = field(default_factory=list)
    broker_503: int = 0
    transport: list[str] = field(default_factory=list)
    datasets: dict[str, str] = field(default_factory=dict)
    """accepted dataset id -> sha256 of the bytes sent"""
    jobs: dict[str, str] = field(default_factory=dict)
    """accepted job id -> kind"""
    broker_away: list[float] = field(default_factory=lambda: [0.0, 0.0])
    """[start, end] of the broker's absence (monotonic), end 0 while away"""
    chaos_error: str = ""

    def broker_window(self, t: float) -> bool:
        start, end = self.broker_away
        return start > 0 and start <= t <= (end or float("inf")) + BROKER_GRACE_S


def npz(rng: np.random.Generator) -> bytes:
    rows = int(rng.integers(40, 200))
    obs = rng.normal(size=(rows, 4)).astype(np.float32)
    buf = io.BytesIO()
    np.savez(buf, observations=obs, actions=(obs[:, 0] > 0).astype(np.int64),
             episode_ids=np.repeat(np.arange(4), -(-rows // 4))[:rows])
    return buf.getvalue()


class Redis:
    """A redis-server of the soak's own, to be killed and restarted on the same port."""

    def __init__(self, directory: Path) -> None:
        self.port, self.directory, self.proc = _free_port(), directory, None

    def start(self) -> None:
        log = (self.directory / "redis.log").open("ab")
        self.proc = subprocess.Popen(
            ["redis-server", "--port", str(self.port), "--save", "", "--appendonly", "no",
             "--dir", str(self.directory)], stdout=log, stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and self.proc.poll() is None:
            ping = subprocess.run(["redis-cli", "-p", str(self.port), "ping"], capture_output=True)
            if ping.stdout.strip() == b"PONG":
                return
            time.sleep(0.1)
        log_text = (self.directory / "redis.log").read_text()[-500:]
        raise RuntimeError(f"redis-server did not start: {log_text}")

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait(10)


def client_loop(url: str, tally: Tally, deadline: float, seed: int, dataset0: str) -> None:
    rng = np.random.default_rng(seed)
    ops = ["predict"] * 12 + ["upload"] * 4 + ["train"] * 2 + ["evaluate"] * 2
    with httpx.Client(base_url=url, timeout=120) as http:
        while time.monotonic() < deadline:
            op = ops[int(rng.integers(len(ops)))]
            t = time.monotonic()
            try:
                if op == "predict":
                    obs = rng.normal(size=(1, 4)).tolist()
                    r = http.post("/v1/predict", json={"policy": "soak", "observations": obs})
                elif op == "upload":
                    body = npz(rng)
                    r = http.post("/v1/datasets", files={"file": ("d.npz", body)}, data={"name": f"s{seed}"})
                    if r.status_code == 201:
                        with tally.lock:
                            tally.datasets[r.json()["id"]] = hashlib.sha256(body).hexdigest()
                elif op == "train":
                    with tally.lock:
                        ids = list(tally.datasets) or [dataset0]
                    r = http.post("/v1/training-jobs", json={
                        "dataset_id": ids[int(rng.integers(len(ids)))], "policy_name": f"soak{seed % 4}",
                        "config": {"hidden_dims": [16], "epochs": int(rng.integers(5, 40)), "batch_size": 32},
                    })
                else:
                    r = http.post("/v1/evaluations", json={"policy": "soak", "env_id": "CartPole-v1",
                                                           "episodes": 2, "max_steps": 200})
            except httpx.HTTPError as exc:
                with tally.lock:
                    tally.transport.append(f"{op}: {type(exc).__name__}: {exc}")
                continue
            t = time.monotonic()  # answered: a broker lost while the request ran counts as away
            with tally.lock:
                tally.answers[(op, r.status_code)] += 1
                if r.status_code == 202:
                    tally.jobs[r.json()["id"]] = op
                if r.status_code >= 500:
                    if r.status_code == 503 and tally.broker_window(t):
                        tally.broker_503 += 1
                    else:
                        tally.bad_5xx.append(f"{op} {r.status_code} at {t:.1f}: {r.text[:200]}")
            time.sleep(0.05)


def chaos(service, redis: Redis, tally: Tally, deadline: float, kill_every: float, rng: random.Random,
          kills: list[int]) -> None:
    try:
        _chaos(service, redis, tally, deadline, kill_every, rng, kills)
    except Exception as exc:  # reported: the soak's own failure, not the service's
        tally.chaos_error = f"{type(exc).__name__}: {exc}"
        if redis.proc.poll() is not None:
            redis.start()


def _chaos(service, redis: Redis, tally: Tally, deadline: float, kill_every: float, rng: random.Random,
           kills: list[int]) -> None:
    start = time.monotonic()
    halfway, restarted = start + (deadline - start) / 2, False
    next_kill = start + rng.expovariate(1 / kill_every)
    while time.monotonic() < deadline:
        now = time.monotonic()
        if not restarted and now >= halfway:
            tally.broker_away[0] = time.monotonic()
            redis.kill()
            time.sleep(3)
            redis.start()
            tally.broker_away[1] = time.monotonic()
            restarted = True
        if now >= next_kill:
            alive = [p for p in service.workers if p.poll() is None]
            if alive:
                service.kill_worker(rng.choice(alive))
                kills[0] += 1
                service.start_worker()
            next_kill = now + rng.expovariate(1 / kill_every)
        time.sleep(0.2)


def wait_jobs(http: httpx.Client, jobs: dict[str, str], timeout: float) -> dict[str, dict]:
    deadline, ended = time.monotonic() + timeout, {}
    while time.monotonic() < deadline and len(ended) < len(jobs):
        for job_id in [j for j in jobs if j not in ended]:
            job = http.get(f"/v1/jobs/{job_id}").json()
            if job["status"] in TERMINAL:
                ended[job_id] = job
        time.sleep(1)
    return ended


def check(service, db_url: str, tally: Tally, ended: dict[str, dict]) -> list[str]:
    from sqlalchemy import create_engine, func, select

    from app.db.models import Evaluation, PolicyVersion

    problems = [f"job {j} ({k}) never ended" for j, k in tally.jobs.items() if j not in ended]
    engine = create_engine(db_url)
    with engine.connect() as conn:
        versions = Counter(dict(conn.execute(
            select(PolicyVersion.job_id, func.count()).group_by(PolicyVersion.job_id)).all()))
        evaluations = Counter(dict(conn.execute(
            select(Evaluation.job_id, func.count()).group_by(Evaluation.job_id)).all()))
        weights = conn.execute(select(PolicyVersion.policy_name, PolicyVersion.version,
                                      PolicyVersion.weights_sha256)).all()
    engine.dispose()
    for job_id, job in ended.items():
        rows = versions[job_id] if job["kind"] == "train" else evaluations[job_id]
        want = 1 if job["status"] == "succeeded" else 0
        if rows != want:
            what = f"job {job_id} ({job['kind']}, {job['status']})"
            problems.append(f"{what} has {rows} result rows, not {want}")
    with httpx.Client(base_url=service.url, timeout=120) as http:
        for dataset_id, sha in tally.datasets.items():
            r = http.get(f"/v1/datasets/{dataset_id}/download")
            if r.status_code != 200 or hashlib.sha256(r.content).hexdigest() != sha:
                problems.append(f"dataset {dataset_id}: download {r.status_code}, not the bytes sent")
        for name, version, sha in weights:
            r = http.get(f"/v1/policies/{name}/versions/{version}/artifact")
            if r.status_code != 200 or hashlib.sha256(r.content).hexdigest() != sha:
                problems.append(f"policy {name} v{version}: weights {r.status_code}, not its sha256")
    chaos = [f"chaos: {tally.chaos_error}"] if tally.chaos_error else []
    transport = [f"transport: {t}" for t in tally.transport]
    return chaos + problems + [f"5xx: {b}" for b in tally.bad_5xx] + transport


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--minutes", type=float, default=10)
    parser.add_argument("--clients", type=int, default=16)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--kill-every", type=float, default=20.0, help="mean seconds between worker kills")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # a timeout still stops what it started
    import torch

    torch.set_num_threads(1)
    from tests.conftest import _fresh_postgres_database

    os.environ.setdefault("BCSERVE_TEST_POSTGRES_URL", PG_URL)
    directory = Path(tempfile.mkdtemp(prefix="bcserve-soak-"))
    db_url, drop = _fresh_postgres_database()
    from app.db.migrate import upgrade

    upgrade(db_url)
    redis = Redis(directory)
    redis.start()
    service = start_service(directory, db_url, f"redis://127.0.0.1:{redis.port}/0", workers=args.workers,
                            BCSERVE_QUEUED_JOB_RESEND_AFTER_S="5")
    tally, kills = Tally(), [0]
    started = time.monotonic()
    try:
        with httpx.Client(base_url=service.url, timeout=120) as http:  # what every client needs
            body = npz(np.random.default_rng(12345))
            r = http.post("/v1/datasets", files={"file": ("d.npz", body)}, data={"name": "seed"})
            dataset0 = r.json()["id"]
            first = http.post("/v1/training-jobs", json={"dataset_id": dataset0, "policy_name": "soak",
                                                         "config": {"hidden_dims": [16], "epochs": 5}}).json()
            tally.datasets[dataset0] = hashlib.sha256(body).hexdigest()
            tally.jobs[first["id"]] = "train"
            if wait_jobs(http, {first["id"]: "train"}, 300).get(first["id"], {}).get("status") != "succeeded":
                raise RuntimeError(f"the first training did not succeed:\n{service.logs()}")
        deadline = time.monotonic() + args.minutes * 60
        threads = [
            threading.Thread(
                target=client_loop, args=(service.url, tally, deadline, args.seed * 1000 + i, dataset0)
            )
            for i in range(args.clients)
        ]
        chaos_args = (service, redis, tally, deadline, args.kill_every, random.Random(args.seed), kills)
        threads.append(threading.Thread(target=chaos, args=chaos_args))
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        with httpx.Client(base_url=service.url, timeout=120) as http:
            ended = wait_jobs(http, tally.jobs, 300)
        problems = check(service, db_url, tally, ended)
    finally:
        stop_service(service)
        redis.kill()
    statuses = Counter(job["status"] for job in ended.values())
    print(f"soak: {args.minutes:g} min, {args.clients} clients, {args.workers} workers, "
          f"{kills[0]} worker SIGKILLs, 1 Redis restart, {time.monotonic() - started:.0f} s in all")
    for (op, status), n in sorted(tally.answers.items()):
        print(f"  {op:9s} {status}: {n}")
    again = sum(1 for job in ended.values() if (job.get("attempts") or 1) > 1)
    print(f"  accepted jobs: {len(tally.jobs)} ({dict(statuses)}, {again} run more than once); "
          f"accepted datasets: {len(tally.datasets)}")
    print(f"  503 while the broker was away: {tally.broker_503}; other 5xx: {len(tally.bad_5xx)}; "
          f"transport errors: {len(tally.transport)}")
    failed = [j for j in ended.values() if j["status"] == "failed"]
    for reason, n in Counter(j["error"][:120] for j in failed).most_common(5):
        print(f"  failed x{n}: {reason}")
    for problem in problems[:40]:
        print(f"  PROBLEM {problem}")
    print("ok" if not problems else f"{len(problems)} problem(s)")
    drop()
    shutil.rmtree(directory, ignore_errors=True)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
