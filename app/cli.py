"""The ``bcserve`` command: run the service, and talk to a running one."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer

cli = typer.Typer(
    help="bcserve: Behavioral Cloning training and inference service.",
    no_args_is_help=True,
    add_completion=False,
)

UrlOpt = Annotated[str, typer.Option("--url", envvar="BCSERVE_URL", help="Server URL.")]
DEFAULT_URL = "http://127.0.0.1:8000"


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


@cli.command()
def migrate(data_dir: Annotated[Path | None, typer.Option()] = None) -> None:
    """Apply pending database migrations."""
    settings = _settings(_env(data_dir))
    settings.ensure_dirs()
    from app.db.migrate import upgrade

    upgrade(settings.database_url)
    typer.echo("database is at the newest schema")


def _metrics_dir(directory: Path) -> None:
    """A fresh folder where each API process keeps its metric values, so /metrics sums them."""
    shutil.rmtree(directory, ignore_errors=True)
    directory.mkdir(parents=True)
    os.environ["PROMETHEUS_MULTIPROC_DIR"] = str(directory)  # read by the spawned processes


@cli.command()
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


@cli.command()
def worker(
    concurrency: Annotated[int, typer.Option(help="jobs run at once")] = 1,
    data_dir: Annotated[Path | None, typer.Option()] = None,
    queues: Annotated[
        str, typer.Option(help="comma-separated queues to take jobs from: train, evaluate, collect")
    ] = "",
) -> None:
    """Start one Celery worker (it also runs the job reaper, see worker.reaper)."""
    settings = _settings(_env(data_dir))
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


@cli.command()
def up(
    host: Annotated[str, typer.Option()] = "127.0.0.1",
    port: Annotated[int, typer.Option()] = 8000,
    data_dir: Annotated[Path, typer.Option()] = Path("./var"),
    workers: Annotated[int, typer.Option(help="worker processes")] = 1,
) -> None:
    """Migrate, then run the API and worker(s) in the foreground; Ctrl-C stops all."""
    env = _env(data_dir, host, port)
    settings = _settings(env)
    settings.ensure_dirs()
    from app.db.migrate import upgrade

    upgrade(settings.database_url)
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


keys_cli = typer.Typer(help="API keys kept (hashed) in the database.", no_args_is_help=True)
cli.add_typer(keys_cli, name="keys")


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


# --- client verbs ---------------------------------------------------------------------


def _client(url: str):  # type: ignore[no-untyped-def]
    import httpx

    headers = {}
    if key := os.environ.get("BCSERVE_API_KEY"):
        headers["Authorization"] = f"Bearer {key}"
    return httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=60)


def _call(url: str, method: str, path: str, **kwargs: Any) -> Any:
    import httpx

    try:
        with _client(url) as client:
            response = client.request(method, path, **kwargs)
    except httpx.HTTPError as exc:
        typer.echo(f"bcserve: cannot reach {url}: {exc}", err=True)
        raise typer.Exit(1) from None
    if response.status_code >= 400:
        try:
            body = response.json()
            typer.echo(f"bcserve: {body.get('title')}: {body.get('detail')}", err=True)
        except ValueError:
            typer.echo(f"bcserve: HTTP {response.status_code}: {response.text}", err=True)
        raise typer.Exit(1)
    return response.json()


def _print(obj: Any) -> None:
    typer.echo(json.dumps(obj, indent=2))


@cli.command()
def upload(
    file: Path,
    name: Annotated[str, typer.Option()],
    env_id: Annotated[str | None, typer.Option()] = None,
    goal_dims: Annotated[str | None, typer.Option()] = None,
    url: UrlOpt = DEFAULT_URL,
) -> None:
    """Upload a demonstrations file (.npz, Minari/robomimic HDF5, JSON Lines)."""
    data = {
        "name": name,
        **({"env_id": env_id} if env_id else {}),
        **({"goal_dims": goal_dims} if goal_dims else {}),
    }
    from tqdm import tqdm

    if not file.is_file():
        typer.echo(f"bcserve: {file} is not a file", err=True)
        raise typer.Exit(2)
    with file.open("rb") as f, tqdm(total=file.stat().st_size, unit="B", unit_scale=True,
                                     desc=f"upload {file.name}", disable=None) as bar:
        reader = _ProgressReader(f, bar)
        _print(_call(url, "POST", "/v1/datasets", data=data, files={"file": (file.name, reader)}))


class _ProgressReader:
    """A file object that advances a progress bar as httpx streams it."""

    def __init__(self, f, bar) -> None:  # type: ignore[no-untyped-def]
        self.f, self.bar = f, bar

    def read(self, size: int = -1) -> bytes:
        chunk = self.f.read(size)
        self.bar.update(len(chunk))
        return chunk

    def __getattr__(self, name: str):  # type: ignore[no-untyped-def]
        return getattr(self.f, name)


@cli.command()
def train(
    dataset_id: str,
    policy: Annotated[str, typer.Option()],
    algorithm: Annotated[str, typer.Option()] = "bc",
    preset: Annotated[str | None, typer.Option()] = None,
    env_id: Annotated[str | None, typer.Option()] = None,
    config: Annotated[str, typer.Option(help="JSON object of config overrides")] = "{}",
    url: UrlOpt = DEFAULT_URL,
) -> None:
    """Start a training job."""
    body = {
        "dataset_id": dataset_id,
        "policy_name": policy,
        "algorithm": algorithm,
        "config": json.loads(config),
    }
    if preset:
        body["preset"] = preset
    if env_id:
        body["env_id"] = env_id
    _print(_call(url, "POST", "/v1/training-jobs", json=body))


@cli.command()
def jobs(
    status: Annotated[str | None, typer.Option()] = None,
    kind: Annotated[str | None, typer.Option()] = None,
    url: UrlOpt = DEFAULT_URL,
) -> None:
    """List jobs."""
    params = {k: v for k, v in {"status": status, "kind": kind}.items() if v}
    for job in _call(url, "GET", "/v1/jobs", params=params)["data"]:
        typer.echo(f"{job['id']}  {job['kind']:<9} {job['status']:<10} {job['progress']:.0%}")


@cli.command()
def wait(job_id: str, url: UrlOpt = DEFAULT_URL) -> None:
    """Follow a job with a progress bar until it ends."""
    from tqdm import tqdm

    with tqdm(total=100, unit="%", desc=job_id[:8]) as bar:
        while True:
            job = _call(url, "GET", f"/v1/jobs/{job_id}")
            bar.n = round(job["progress"] * 100)
            losses = job["metrics"].get("val_loss") or []
            bar.set_postfix(status=job["status"], **({"val_loss": f"{losses[-1]:.4g}"} if losses else {}))
            bar.refresh()
            if job["status"] in ("succeeded", "failed", "cancelled"):
                break
            time.sleep(1)
    _print({k: job[k] for k in ("id", "status", "error", "result")})
    raise typer.Exit(0 if job["status"] == "succeeded" else 1)


@cli.command()
def predict(
    policy: str,
    obs: Annotated[str, typer.Option(help="JSON list: one observation or a list of them")],
    version: Annotated[str | None, typer.Option()] = None,
    goal: Annotated[str | None, typer.Option(help="JSON list")] = None,
    url: UrlOpt = DEFAULT_URL,
) -> None:
    """Ask a served policy for actions."""
    observation = json.loads(obs)
    batched = bool(observation) and isinstance(observation[0], list)
    body: dict[str, Any] = {
        "policy": policy,
        ("observations" if batched else "observation"): observation,
    }
    if version is not None:
        body["version"] = int(version) if version.isdigit() else version
    if goal is not None:
        body["goals" if batched else "goal"] = json.loads(goal)
    _print(_call(url, "POST", "/v1/predict", json=body))


@cli.command()
def evaluate(
    policy: Annotated[str, typer.Argument(help="NAME or NAME@VERSION")],
    env: Annotated[str | None, typer.Option("--env")] = None,
    episodes: Annotated[int, typer.Option()] = 20,
    seed: Annotated[int, typer.Option()] = 0,
    url: UrlOpt = DEFAULT_URL,
) -> None:
    """Start an evaluation job for a policy version."""
    name, _, version = policy.partition("@")
    body: dict[str, Any] = {"policy": name, "episodes": episodes, "seed": seed}
    if version:
        body["version"] = int(version) if version.isdigit() else version
    if env:
        body["env_id"] = env
    _print(_call(url, "POST", "/v1/evaluations", json=body))


@cli.command()
def collect(
    env: str,
    episodes: Annotated[int, typer.Option()] = 20,
    name: Annotated[str | None, typer.Option()] = None,
    seed: Annotated[int, typer.Option()] = 0,
    url: UrlOpt = DEFAULT_URL,
) -> None:
    """Start a job that records built-in expert demonstrations as a new dataset."""
    body = {"name": name or f"{env}-expert", "env_id": env, "episodes": episodes, "seed": seed}
    _print(_call(url, "POST", "/v1/datasets/collect", json=body))


def main() -> None:
    cli()


if __name__ == "__main__":
    main()
