"""A real ``bcserve api`` process SIGKILLed in the middle of an upload: after a restart there
is no dataset row, and the temp file or artifacts it left are swept at start."""

from __future__ import annotations

import io
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np
from sqlalchemy import create_engine, text

from bcserve_client.transport import tls_context
from tests.conftest import make_database
from tests.e2e.conftest import ROOT, _free_port

BOUNDARY = "bcserve-crash-test"
SWEEP_AFTER_S = 1.0


def multipart(content: bytes) -> tuple[bytes, bytes]:
    """(everything up to and including the file's bytes, the closing part) of an upload form."""
    head = (
        f"--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"name\"\r\n\r\ncrash\r\n"
        f"--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"d.npz\"\r\n"
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode()
    return head + content, f"\r\n--{BOUNDARY}--\r\n".encode()


def big_npz() -> bytes:
    rng = np.random.default_rng(0)
    buf = io.BytesIO()
    np.savez(buf, observations=rng.normal(size=(60_000, 8)).astype(np.float32),
             actions=rng.integers(0, 2, size=60_000), episode_ids=np.repeat(np.arange(60), 1000))
    return buf.getvalue()


@contextmanager
def api(directory: Path, database_url: str) -> Iterator[tuple[subprocess.Popen, str]]:
    port = _free_port()
    env = {
        **os.environ,
        "BCSERVE_DATA_DIR": str(directory / "var"),
        "BCSERVE_DATABASE_URL": database_url,
        "BCSERVE_BROKER_URL": f"sqla+sqlite:///{directory / 'broker.db'}",
        "BCSERVE_SWEEP_ORPHANS_AFTER_S": str(SWEEP_AFTER_S),
        "OMP_NUM_THREADS": "1",
    }
    with (directory / f"api-{port}.log").open("wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "app.cli", "api", "--port", str(port)], env=env,
                                cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_until(lambda: _healthy(url) or proc.poll() is not None, 90, "the API to start")
        assert proc.poll() is None, (directory / f"api-{port}.log").read_text()
        yield proc, url
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(30)


def _healthy(url: str) -> bool:
    try:
        return httpx.get(f"{url}/healthz", timeout=2, verify=tls_context()).status_code == 200
    except httpx.HTTPError:
        return False


def wait_until(condition: Callable[[], object], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout}s waiting for {what}")
        time.sleep(0.05)


def artifacts(var: Path) -> list[Path]:
    return [p for p in (var / "artifacts").glob("??/??/*") if p.is_file()]


def temp_files(var: Path) -> list[Path]:
    return [p for p in (var / "artifacts" / "tmp").glob("*") if p.is_file()]


def start_upload(url: str, body: bytes, declared: int) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", int(url.rsplit(":", 1)[1])), timeout=30)
    sock.sendall(
        f"POST /v1/datasets HTTP/1.1\r\nHost: x\r\nContent-Length: {declared}\r\n"
        f"Content-Type: multipart/form-data; boundary={BOUNDARY}\r\n\r\n".encode() + body
    )
    return sock


def kill(proc: subprocess.Popen) -> None:
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(30)


def restart_and_check(directory: Path, database_url: str) -> None:
    """Start the API again: no row, and it swept what the killed one left."""
    time.sleep(SWEEP_AFTER_S + 0.5)
    with api(directory, database_url) as (_, url):
        listed = httpx.get(f"{url}/v1/datasets", timeout=30, verify=tls_context()).json()
        assert listed["count"] == 0, listed
    var = directory / "var"
    assert artifacts(var) == [] and temp_files(var) == []


class TestKilledMidUpload:
    def test_killed_while_streaming_leaves_nothing(self, tmp_path):
        """Embedded defaults: killed with half of the file received (a temp file on disk)."""
        database_url, drop = make_database("sqlite", tmp_path)
        content = big_npz()
        head, tail = multipart(content)
        try:
            with api(tmp_path, database_url) as (proc, url):
                sock = start_upload(url, head[: len(head) // 2], declared=len(head) + len(tail))
                wait_until(lambda: any(p.stat().st_size > 0 for p in temp_files(tmp_path / "var")), 30,
                           "the upload to be staged")
                kill(proc)
                sock.close()
            assert temp_files(tmp_path / "var"), "the killed upload left its temp file"
            restart_and_check(tmp_path, database_url)
        finally:
            drop()

    def test_killed_after_storing_before_commit_leaves_nothing(self, tmp_path):
        """PostgreSQL: the datasets table is locked, so the upload stores its artifacts and
        then waits to insert its row; killed there, its artifacts belong to no row."""
        database_url, drop = make_database("postgresql", tmp_path)
        head, tail = multipart(big_npz())
        locker = create_engine(database_url)
        try:
            with api(tmp_path, database_url) as (proc, url), locker.connect() as conn:
                conn.execute(text("LOCK TABLE datasets IN EXCLUSIVE MODE"))  # reads pass, writes wait
                sock = start_upload(url, head + tail, declared=len(head) + len(tail))
                wait_until(lambda: len(artifacts(tmp_path / "var")) == 2, 60, "the upload's artifacts")
                time.sleep(0.5)  # it is waiting on the lock now, its row not written
                kill(proc)
                sock.close()
                conn.rollback()  # the killed API's transaction never commits: its client is gone
            restart_and_check(tmp_path, database_url)
        finally:
            locker.dispose()
            drop()
