"""Client verbs against a running server, through ``bcserve_client``."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer

from bcserve_client import ApiError, Client, ConnectionFailed

UrlOpt = Annotated[str | None, typer.Option("--url", envvar="BCSERVE_URL", help="Server URL.")]


@contextmanager
def _client(url: str | None) -> Iterator[Client]:
    """A client (key from ``BCSERVE_API_KEY``); its errors become a message and exit code 1."""
    try:
        with Client(url, timeout=60) as client:
            yield client
    except ConnectionFailed as exc:
        typer.echo(f"bcserve: {exc}", err=True)
        raise typer.Exit(1) from None
    except ApiError as exc:
        typer.echo(f"bcserve: {exc.title or exc.status}: {exc.detail}", err=True)
        raise typer.Exit(1) from None


def _print(obj: Any) -> None:
    typer.echo(json.dumps(obj, indent=2))


def _version(text: str | None) -> int | str | None:
    return int(text) if text is not None and text.isascii() and text.isdigit() else text


def upload(
    file: Path,
    name: Annotated[str, typer.Option()],
    env_id: Annotated[str | None, typer.Option()] = None,
    goal_dims: Annotated[str | None, typer.Option()] = None,
    url: UrlOpt = None,
) -> None:
    """Upload a demonstrations file (.npz, Minari/robomimic HDF5, JSON Lines)."""
    if not file.is_file():
        typer.echo(f"bcserve: {file} is not a file", err=True)
        raise typer.Exit(2)
    with _client(url) as client:
        _print(client.datasets.upload(file, name, env_id=env_id, goal_dims=goal_dims, progress=True).raw)


def train(
    dataset_id: str,
    policy: Annotated[str, typer.Option()],
    algorithm: Annotated[str, typer.Option()] = "bc",
    preset: Annotated[str | None, typer.Option()] = None,
    env_id: Annotated[str | None, typer.Option()] = None,
    config: Annotated[str, typer.Option(help="JSON object of config overrides")] = "{}",
    url: UrlOpt = None,
) -> None:
    """Start a training job."""
    with _client(url) as client:
        job = client.jobs.train(dataset_id, policy, algorithm=algorithm, preset=preset, env_id=env_id,
                                config=json.loads(config))
        _print(job.raw)


def jobs(
    status: Annotated[str | None, typer.Option()] = None,
    kind: Annotated[str | None, typer.Option()] = None,
    url: UrlOpt = None,
) -> None:
    """List jobs."""
    with _client(url) as client:
        for job in client.jobs.list(status=status, kind=kind):
            typer.echo(f"{job.id}  {job.kind:<9} {job.status:<10} {job.progress:.0%}")


def wait(job_id: str, url: UrlOpt = None) -> None:
    """Follow a job with a progress bar until it ends."""
    with _client(url) as client:
        job = client.jobs.wait(job_id, progress=True)
    _print({"id": job.id, "status": job.status, "error": job.error, "result": job.result})
    raise typer.Exit(0 if job.status == "succeeded" else 1)


def predict(
    policy: str,
    obs: Annotated[str, typer.Option(help="JSON list: one observation or a list of them")],
    version: Annotated[str | None, typer.Option()] = None,
    goal: Annotated[str | None, typer.Option(help="JSON list")] = None,
    url: UrlOpt = None,
) -> None:
    """Ask a served policy for actions."""
    with _client(url) as client:
        answer = client.policies.predict(policy, json.loads(obs), version=_version(version),
                                         goals=None if goal is None else json.loads(goal))
        _print(answer.raw)


def evaluate(
    policy: Annotated[str, typer.Argument(help="NAME or NAME@VERSION")],
    env: Annotated[str | None, typer.Option("--env")] = None,
    episodes: Annotated[int, typer.Option()] = 20,
    seed: Annotated[int, typer.Option()] = 0,
    url: UrlOpt = None,
) -> None:
    """Start an evaluation job for a policy version."""
    name, _, version = policy.partition("@")
    with _client(url) as client:
        job = client.evaluations.create(name, version=_version(version or None), env_id=env,
                                        episodes=episodes, seed=seed)
        _print(job.raw)


def collect(
    env: str,
    episodes: Annotated[int, typer.Option()] = 20,
    name: Annotated[str | None, typer.Option()] = None,
    seed: Annotated[int, typer.Option()] = 0,
    url: UrlOpt = None,
) -> None:
    """Start a job that records built-in expert demonstrations as a new dataset."""
    with _client(url) as client:
        _print(client.datasets.collect(env, episodes, name=name, seed=seed).raw)


VERBS: list[Callable[..., None]] = [upload, train, jobs, wait, predict, evaluate, collect]
