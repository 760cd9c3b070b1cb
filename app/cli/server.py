"""Server commands: ``migrate``, ``fsck``, ``api``, ``worker``, ``up`` and ``keys``."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated

import typer

keys_cli = typer.Typer(help="API keys kept (hashed) in the database.", no_args_is_help=True)


def _env(data_dir: Path | None, host: str | None = None, port: int | None = None) -> dict:
    env = dict(os.environ)
    # OpenMP reads this once, for every thread: without it threadpool threads running torch
    # get one busy-waiting OpenMP thread per core, whatever torch.set_num_threads said.
    env.setdefault("OMP_NUM_THREADS", env.get("BCSERVE_TORCH_THREADS", "1"))
    if data_dir is not None:
        env["BCSERVE_DATA_DIR"] = str(data_dir)
    if host is not None:
        env["BCSERVE_HOST"] = host
    if port is not None:
        env["BCSERVE_PORT"] = str(port)
    return env


def _settings(env: dict):  # type: ignore[no-untyped-def]
    os.environ.update({k: v for k, v in env.items() if k.startswith("BCSERVE_") or k == "OMP_NUM_THREADS"})
    from pydantic import ValidationError

    from app.config import Settings

    try:
        return Settings()
    except ValidationError as exc:  # its str() echoes the input values, API keys included
        for error in exc.errors():
            where = f"BCSERVE_{'_'.join(map(str, error['loc'])).upper()}: " if error["loc"] else ""
            typer.echo(f"bcserve: {where}{error['msg'].removeprefix('Value error, ')}", err=True)
        raise typer.Exit(2) from None
    except ValueError as exc:
        typer.echo(f"bcserve: {exc}", err=True)
        raise typer.Exit(2) from None


def _check_device(settings) -> None:  # type: ignore[no-untyped-def]
    """Refuse to start workers whose ``BCSERVE_DEVICE`` names a CUDA device this machine lacks
    (``auto`` and ``cpu`` never fail, and need no torch here)."""
    if settings.device in ("auto", "cpu"):
        return
    from learning.runtime import DeviceUnavailable, resolve_device

    try:
        resolve_device(settings.device)  # CUDA is initialised in this process only: it execs or spawns
    except DeviceUnavailable as exc:
        typer.echo(f"bcserve: {exc}", err=True)
        raise typer.Exit(2) from None


def worker_command(concurrency: int, queues: str = "") -> list[str]:
    """The Celery worker command line; ``queues`` like ``train,evaluate`` (empty: all)."""
    from app.queue import QUEUES, parse_queues

    return [
        sys.executable,
        "-m",
        "celery",
        "-A",
        "worker.celery_app:celery_app",
        "worker",
        "--loglevel",
        "INFO",
        "--pool",
        "prefork",
        "--concurrency",
        str(concurrency),
        "-Q",
        ",".join(parse_queues(queues) if queues else QUEUES),
        "--without-gossip",
        "--without-mingle",
    ]


def migrate(data_dir: Annotated[Path | None, typer.Option()] = None) -> None:
    """Apply pending database migrations."""
    settings = _settings(_env(data_dir))
    settings.ensure_dirs()
    from app.db.migrate import upgrade

    upgrade(settings.database_url)
    typer.echo("database is at the newest schema")


def fsck(
    repair: Annotated[bool, typer.Option(help="remove orphans, tag versions whose files are gone")] = False,
    min_age_s: Annotated[
        float, typer.Option(help="an unreferenced artifact younger than this may be an upload in progress")
    ] = 600.0,
    data_dir: Annotated[Path | None, typer.Option()] = None,
) -> None:
    """Verify every stored artifact against its sha256 and every row's references; print a report.

    Exits 1 when something is missing, corrupted (it is quarantined) or orphaned."""
    settings = _settings(_env(data_dir))
    from app.db.session import Transaction, make_engine, make_sessionmaker
    from app.services.fsck import fsck as check
    from app.storage import open_store

    engine = make_engine(settings.database_url)
    store = open_store(settings.artifact_url, data_dir=settings.data_dir)
    with Transaction(make_sessionmaker(engine)) as session:
        report = check(session, store, repair=repair, min_age_s=min_age_s)
    engine.dispose()
    for line in report.lines():
        typer.echo(line)
    if not report.clean and not repair:
        raise typer.Exit(1)


def _metrics_dir(directory: Path) -> None:
    """A fresh folder where each API process keeps its metric values, so /metrics sums them."""
    shutil.rmtree(directory, ignore_errors=True)
    directory.mkdir(parents=True)
    os.environ["PROMETHEUS_MULTIPROC_DIR"] = str(directory)  # read by the spawned processes


def api(
    host: Annotated[str, typer.Option()] = "127.0.0.1",
    port: Annotated[int, typer.Option()] = 8000,
    data_dir: Annotated[Path | None, typer.Option()] = None,
    processes: Annotated[int, typer.Option(help="uvicorn worker processes")] = 1,
) -> None:
    """Start the HTTP API only."""
    settings = _settings(_env(data_dir, host, port))
    if not settings.parsed_api_keys():
        typer.echo(f"bcserve: no BCSERVE_API_KEYS: no authentication, bound to {host} only", err=True)
    if processes > 1 and "PROMETHEUS_MULTIPROC_DIR" not in os.environ:
        _metrics_dir(settings.data_dir / "prometheus")
    import gc

    import uvicorn

    import app.main  # noqa: F401  (torch, gymnasium, ...: imported once, alive for good)

    # Keep the collector off what lives as long as the process, or every large predict body
    # (thousands of lists) pays for scanning torch and friends: 3-4x faster body parsing.
    gc.collect()
    gc.freeze()
    uvicorn.run(
        "app.main:create_app",
        factory=True,
        host=host,
        port=port,
        workers=processes,
        log_level="info",
        access_log=False,
    )


def worker(
    concurrency: Annotated[int, typer.Option(help="jobs run at once")] = 1,
    data_dir: Annotated[Path | None, typer.Option()] = None,
    queues: Annotated[
        str, typer.Option(help="comma-separated queues to take jobs from: train, evaluate, collect")
    ] = "",
) -> None:
    """Start one Celery worker (it also runs the job reaper, see worker.reaper)."""
    settings = _settings(_env(data_dir))
    _check_device(settings)
    settings.ensure_dirs()
    try:
        command = worker_command(concurrency, queues)
    except ValueError as exc:
        typer.echo(f"bcserve: {exc}", err=True)
        raise typer.Exit(2) from None
    from sqlalchemy.exc import OperationalError

    from app.db.migrate import schema_problem
    from app.db.session import make_engine

    engine = make_engine(settings.database_url)
    try:
        with engine.connect() as conn:
            problem = schema_problem(conn)
    except OperationalError:  # not reachable yet: the worker retries its own connections
        problem = None
    finally:
        engine.dispose()
    if problem:
        typer.echo(f"bcserve: {problem}", err=True)
        raise typer.Exit(2)
    os.execvpe(sys.executable, command, _env(data_dir))


def up(
    host: Annotated[str, typer.Option()] = "127.0.0.1",
    port: Annotated[int, typer.Option()] = 8000,
    data_dir: Annotated[Path, typer.Option()] = Path("./var"),
    workers: Annotated[int, typer.Option(help="worker processes")] = 1,
) -> None:
    """Migrate (and create the embedded broker's tables), then run the API and worker(s) in the
    foreground; Ctrl-C stops all."""
    env = _env(data_dir, host, port)
    settings = _settings(env)
    _check_device(settings)
    settings.ensure_dirs()
    from app.db.migrate import upgrade

    upgrade(settings.database_url)
    if settings.broker_url.startswith("sqla+"):
        from app.embedded_broker import prepare

        prepare(settings.broker_url)
    me = [sys.executable, "-m", "app.cli"]
    children: list[subprocess.Popen] = []
    signalled = False

    def stop(*_: object) -> None:
        for child in children:
            if child.poll() is None:
                child.send_signal(signal.SIGTERM)

    def on_signal(*_: object) -> None:
        nonlocal signalled
        signalled = True
        stop()

    # Handlers first: a signal arriving while the children start must still stop them.
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    children.append(subprocess.Popen([*me, "api", "--host", host, "--port", str(port)], env=env))
    children += [subprocess.Popen(worker_command(1), env=env) for _ in range(workers)]
    if signalled:
        stop()
    typer.echo(f"bcserve: dashboard on http://{host}:{port}/ (API docs at /docs), {workers} worker(s)")
    names = ["the API"] + [f"worker {i + 1}" for i in range(workers)]
    exited: list[str] = []
    try:
        while not signalled and all(child.poll() is None for child in children):
            time.sleep(0.5)
        exited = [
            f"{n} (code {c.returncode})" for n, c in zip(names, children, strict=True) if c.poll() is not None
        ]
    finally:
        stop()
        deadline = time.monotonic() + 30
        for child in children:
            try:
                child.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                child.kill()
    if signalled:
        raise typer.Exit(0)
    typer.echo(f"bcserve: {', '.join(exited)} exited on its own; stopped the rest", err=True)
    raise typer.Exit(1)


@keys_cli.command("add")
def keys_add(
    name: Annotated[str, typer.Argument(help="who or what the key is for")],
    role: Annotated[str, typer.Option(help="admin or read")] = "read",
    data_dir: Annotated[Path | None, typer.Option()] = None,
) -> None:
    """Create a key; it is printed once and only its sha256 is stored."""
    if role not in ("admin", "read"):
        typer.echo("bcserve: --role must be admin or read", err=True)
        raise typer.Exit(2)
    from app.auth import create_key
    from app.db.session import make_engine, make_sessionmaker

    settings = _settings(_env(data_dir))
    engine = make_engine(settings.database_url)
    with make_sessionmaker(engine).begin() as session:
        _, key = create_key(session, name=name, role=role)
    engine.dispose()
    typer.echo(key)
