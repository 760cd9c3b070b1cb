"""The ``bcserve`` command itself: ``up`` on the embedded defaults, the client verbs, refusals."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from bcserve_client import Client
from tests.e2e.conftest import ROOT, _free_port

pytestmark = pytest.mark.slow

CLI = [sys.executable, "-m", "app.cli"]


def clean_env(**extra: str) -> dict[str, str]:
    """The caller's environment without any BCSERVE_* setting: the embedded defaults apply."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("BCSERVE_")}
    return {**env, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1", **extra}


def run_cli(*args: str, timeout: float = 60, **env: str) -> subprocess.CompletedProcess:
    """Run ``bcserve``; on a timeout its whole process group (API, workers) is killed too."""
    proc = subprocess.Popen([*CLI, *args], cwd=ROOT, env=clean_env(**env), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (children of all its threads), depth first."""
    found = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            children = [int(p) for p in (task / "children").read_text().split()]
        except OSError:
            continue
        for child in children:
            found += [child, *descendants(child)]
    return found


def alive(pid: int) -> bool:
    """Running (a zombie, waiting to be reaped by its parent, has exited)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def alembic_head() -> str:
    from alembic.script import ScriptDirectory

    from app.db.migrate import alembic_config

    return ScriptDirectory.from_config(alembic_config("sqlite://")).get_current_head()


def schema_version(db: Path) -> list[str]:
    with sqlite3.connect(db) as conn:
        return [row[0] for row in conn.execute("SELECT version_num FROM alembic_version")]


@dataclass
class Up:
    proc: subprocess.Popen
    url: str
    data_dir: Path
    log: Path

    def logs(self) -> str:
        return self.log.read_text(errors="replace")[-6000:]


@pytest.fixture(scope="module")
def up(tmp_path_factory) -> Iterator[Up]:
    """``bcserve up`` on the embedded defaults (SQLite, SQLite broker) in a fresh data dir."""
    directory = tmp_path_factory.mktemp("cli-up")
    data_dir, log = directory / "var", directory / "up.log"
    port = _free_port()
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [*CLI, "up", "--port", str(port), "--data-dir", str(data_dir)],
            cwd=ROOT, env=clean_env(), stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
    service = Up(proc, f"http://127.0.0.1:{port}", data_dir, log)
    try:
        deadline = time.monotonic() + 90
        probe = Client(service.url, timeout=2, retries=0)
        while not probe.ready():
            assert proc.poll() is None, f"bcserve up exited with {proc.returncode}:\n{service.logs()}"
            assert time.monotonic() < deadline, f"not ready within 90 s:\n{service.logs()}"
            time.sleep(0.3)
        probe.close()
        yield service
    finally:
        if proc.poll() is None or descendants(proc.pid):
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        proc.wait(10)


class TestUp:
    def test_migrated_embedded_database(self, up):
        db = up.data_dir / "bcserve.db"
        assert db.is_file()
        assert schema_version(db) == [alembic_head()]
        assert (up.data_dir / "broker.db").is_file()  # the embedded broker needs no server
        with Client(up.url) as client:
            assert client.jobs.list().count == 0

    def test_client_verbs(self, up):
        started = run_cli("collect", "CartPole-v1", "--episodes", "3", "--json", "--url", up.url)
        assert started.returncode == 0, started.stderr
        job = json.loads(started.stdout)
        assert job["kind"] == "collect" and job["status"] == "queued"

        waited = run_cli("wait", job["id"], "--json", timeout=90, BCSERVE_URL=up.url)  # URL from the env
        assert waited.returncode == 0, f"{waited.stdout}\n{waited.stderr}\n{up.logs()}"
        result = json.loads(waited.stdout)
        assert result["id"] == job["id"] and result["status"] == "succeeded"
        assert result["error"] is None and result["result"]["dataset_id"]
        assert "100%" in waited.stderr  # the progress bar

        with Client(up.url) as client:
            assert client.datasets.get(result["result"]["dataset_id"]).num_episodes == 3

        listed = run_cli("jobs", "--url", up.url)
        assert listed.returncode == 0, listed.stderr
        (line,) = [ln for ln in listed.stdout.splitlines() if ln.startswith(job["id"])]
        assert line.split()[1:4] == ["collect", "succeeded", "100%"]
        filtered = run_cli("jobs", "--kind", "train", "--url", up.url)
        assert filtered.returncode == 0 and job["id"] not in filtered.stdout

    def test_client_errors_exit_non_zero_with_the_reason(self, up):
        unknown = run_cli("wait", "nosuchjob", "--url", up.url)
        assert unknown.returncode == 1 and "nosuchjob" in unknown.stderr
        no_expert = run_cli("collect", "HalfCheetah-v5", "--episodes", "1", "--url", up.url)
        assert no_expert.returncode == 1 and "expert" in no_expert.stderr

    def test_sigterm_stops_api_and_workers(self, up):
        children = [
            int(p) for p in Path(f"/proc/{up.proc.pid}/task/{up.proc.pid}/children").read_text().split()
        ]
        assert len(children) == 2, children  # the API and one worker
        everything = [*children, *descendants(up.proc.pid)]
        assert all(alive(pid) for pid in everything)
        os.kill(up.proc.pid, signal.SIGTERM)
        try:
            assert up.proc.wait(30) == 0, up.logs()
        except subprocess.TimeoutExpired:
            pytest.fail(f"bcserve up still runs 30 s after SIGTERM:\n{up.logs()}")
        deadline = time.monotonic() + 5
        while any(alive(pid) for pid in everything) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [pid for pid in everything if alive(pid)], up.logs()
        assert "Shutting down" in up.logs() and "Warm shutdown" in up.logs()


def test_client_without_server(tmp_path):
    r = run_cli("jobs", "--url", f"http://127.0.0.1:{_free_port()}", timeout=30)
    assert r.returncode == 1 and "cannot reach" in r.stderr


def test_migrate(tmp_path):
    r = run_cli("migrate", "--data-dir", str(tmp_path / "var"))
    assert r.returncode == 0, r.stderr
    assert schema_version(tmp_path / "var" / "bcserve.db") == [alembic_head()]
    again = run_cli("migrate", "--data-dir", str(tmp_path / "var"))  # idempotent
    assert again.returncode == 0, again.stderr


@pytest.mark.parametrize("command", ["api", "up"])
def test_public_bind_without_api_keys_is_refused(tmp_path, command):
    r = run_cli(command, "--host", "0.0.0.0", "--port", str(_free_port()), "--data-dir",
                str(tmp_path / "var"), timeout=30)  # fmt: skip
    assert r.returncode != 0
    assert "BCSERVE_API_KEYS" in r.stderr and "0.0.0.0" in r.stderr and "refusing" in r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "var").exists()  # nothing was started or created


@pytest.mark.parametrize(
    ("env", "fragment"),
    [({"BCSERVE_API_KEYS": "s3cr3t-key:boss"}, "role 'boss'"), ({"BCSERVE_PORT": "eighty"}, "BCSERVE_PORT")],
)
def test_bad_settings_are_named_without_echoing_secrets(tmp_path, env, fragment):
    r = run_cli("migrate", "--data-dir", str(tmp_path / "var"), timeout=30, **env)
    assert r.returncode == 2 and fragment in r.stderr, r.stderr
    assert "s3cr3t" not in r.stderr and "Traceback" not in r.stderr


def test_up_fails_loudly_when_the_api_cannot_start(tmp_path):
    """A port in use: the API exits, ``up`` stops the worker and exits non-zero saying so."""
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = subprocess.Popen(
            [*CLI, "up", "--port", str(port), "--data-dir", str(tmp_path / "var")], cwd=ROOT, env=clean_env(),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        )  # fmt: skip
        try:
            _, stderr = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 1, stderr[-3000:]
    assert "the API (code" in stderr and "exited on its own; stopped the rest" in stderr
    # the worker was stopped, not left behind: nothing is left in up's process group (the
    # worker and its pool are in it; whether it got as far as "Warm shutdown" is timing)
    with pytest.raises(ProcessLookupError):
        os.killpg(proc.pid, 0)


def test_worker_refuses_an_unmigrated_database(tmp_path):
    r = run_cli("worker", "--data-dir", str(tmp_path / "var"), timeout=60)
    assert r.returncode == 2
    assert "bcserve migrate" in r.stderr


@pytest.mark.parametrize("command", ["worker", "up"])
def test_an_explicit_cuda_device_that_is_not_there_stops_the_workers_at_start(tmp_path, command):
    """This machine's torch has no CUDA: BCSERVE_DEVICE=cuda is refused, not trained on the CPU."""
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    r = run_cli(command, "--data-dir", str(tmp_path / "var"), timeout=60, BCSERVE_DEVICE="cuda")
    assert r.returncode == 2, r.stderr
    assert "BCSERVE_DEVICE=cuda: no CUDA device in this worker" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "var").exists()  # nothing was started or created
    bad = run_cli(command, "--data-dir", str(tmp_path / "var"), timeout=60, BCSERVE_DEVICE="gpu")
    assert bad.returncode == 2 and "BCSERVE_DEVICE: must be auto, cpu, cuda or cuda:N" in bad.stderr
