"""Client verbs on jobs, datasets, environments and keys (policies: ``app.cli.registry``)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from app.cli import registry, summaries
from app.cli.common import (
    JsonOpt,
    LimitOpt,
    UrlOpt,
    WaitOpt,
    connect,
    fail,
    json_arg,
    listing,
    policy_ref,
    print_json,
    show,
    started,
)
from app.cli.tables import (
    action_space,
    action_text,
    cameras,
    compact,
    duration,
    fields,
    percent,
    plus_minus,
    space_text,
    text,
    when,
    when_iso,
)
from bcserve_client import requests

# --- jobs ---------------------------------------------------------------------------------


def collect(
    env: str,
    episodes: Annotated[int, typer.Option()] = 20,
    name: Annotated[str | None, typer.Option()] = None,
    seed: Annotated[int, typer.Option()] = 0,
    wait: WaitOpt = False,
    as_json: JsonOpt = False,
    url: UrlOpt = None,
) -> None:
    """Record built-in expert demonstrations as a new dataset (a collect job)."""
    with connect(url) as client:
        started(client, client.datasets.collect(env, episodes, name=name, seed=seed), wait, as_json)


def _keys(names: tuple[str, ...]) -> str:
    return ", ".join(names) or "none"


CONFIG_HELP = (
    "JSON object of config overrides (every key optional; see /docs). Common keys: "
    + _keys(requests.COMMON_OPTIONS)
    + ". policy_type "
    + " | ".join(requests.POLICY_TYPES)
    + " adds its own: "
    + "; ".join(f"{family}: {_keys(keys)}" for family, keys in requests.FAMILY_OPTIONS.items() if keys)
    + "."
)
"""``--config`` help, from the client's request types (generated from /openapi.json)."""
OPTIONS_HELP = "JSON object of algorithm options: " + "; ".join(
    f"{algorithm}: {_keys(keys)}" for algorithm, keys in requests.ALGORITHM_OPTIONS.items()
) + "."


def train(
    dataset_id: Annotated[str | None, typer.Argument(help="the demonstrations (rl takes none)")] = None,
    policy: Annotated[str, typer.Option()] = ...,  # type: ignore[assignment]
    algorithm: Annotated[str, typer.Option(help=" | ".join(requests.ALGORITHMS))] = "bc",
    preset: Annotated[str | None, typer.Option(help=" | ".join(requests.PRESETS))] = None,
    env_id: Annotated[str | None, typer.Option()] = None,
    config: Annotated[str, typer.Option(help=CONFIG_HELP)] = "{}",
    options: Annotated[str | None, typer.Option(help=OPTIONS_HELP)] = None,
    reward: Annotated[
        str | None, typer.Option(help="rl: NAME or NAME@VERSION, whose learned reward to train on")
    ] = None,
    wait: WaitOpt = False,
    as_json: JsonOpt = False,
    url: UrlOpt = None,
) -> None:
    """Start a training job; with --wait, end with the new version, its kept epoch and loss."""
    overrides = json_arg("--config", config)
    algorithm_options = None if options is None else json_arg("--options", options)
    with connect(url) as client:
        job = client.jobs.train(
            dataset_id,
            policy,
            algorithm=algorithm,
            preset=preset,
            env_id=env_id,
            config=overrides,
            options=algorithm_options,
            reward=None if reward is None else policy_ref(reward),
        )
        started(client, job, wait, as_json)


def evaluate(
    policy: Annotated[str, typer.Argument(help="NAME or NAME@VERSION")],
    env: Annotated[str | None, typer.Option("--env")] = None,
    episodes: Annotated[int, typer.Option()] = 20,
    seed: Annotated[int, typer.Option()] = 0,
    wait: WaitOpt = False,
    as_json: JsonOpt = False,
    url: UrlOpt = None,
) -> None:
    """Roll a policy version out in its environment; with --wait, end with return and score."""
    name, version = policy_ref(policy)
    with connect(url) as client:
        job = client.evaluations.create(name, version=version, env_id=env, episodes=episodes, seed=seed)
        started(client, job, wait, as_json)


def wait(job_id: str, as_json: JsonOpt = False, url: UrlOpt = None) -> None:
    """Follow a job with a progress bar; exit 0 if it succeeded, 1 if not, 130 on Ctrl-C."""
    with connect(url) as client:
        summaries.follow(client, client.jobs.get(job_id), as_json)


def cancel(job_id: str, as_json: JsonOpt = False, url: UrlOpt = None) -> None:
    """Cancel a job: a queued one at once, a running one at its next progress report."""
    with connect(url) as client:
        job = client.jobs.cancel(job_id)
    if as_json:
        print_json(job.raw)
    elif job.status == "cancelled":
        typer.echo(f"job {job.id} cancelled")
    else:
        typer.echo(
            f"job {job.id} is {job.status}: it stops at its next progress report (bcserve wait {job.id})"
        )


def jobs(
    status: Annotated[str | None, typer.Option(help="queued, running, succeeded, failed, cancelled")] = None,
    kind: Annotated[str | None, typer.Option(help="train, evaluate, collect, dagger")] = None,
    limit: LimitOpt = 50,
    as_json: JsonOpt = False,
    url: UrlOpt = None,
) -> None:
    """List jobs, newest first."""
    with connect(url) as client:
        page = client.jobs.list(status=status, kind=kind, limit=limit)
    if as_json:
        print_json({"data": [j.raw for j in page], "count": page.count})
        return
    rows = [
        [j.id, j.kind, j.status, percent(j.progress), when(j.created_at), summaries.describe(j)] for j in page
    ]
    listing("jobs", ["id", "kind", "status", "progress", "created", "what"], rows, page.count)


def job(job_id: str, as_json: JsonOpt = False, url: UrlOpt = None) -> None:
    """One job: its state, parameters, and what it made or why it failed."""
    with connect(url) as client:
        found = client.jobs.get(job_id)
    if as_json:
        print_json(found.raw)
        return
    params = {k: v for k, v in (found.params or {}).items() if k not in ("config", "options")}
    metrics = found.metrics or {}
    typer.echo(
        fields(
            [
                ("job", found.id),
                ("kind", found.kind),
                ("status", f"{found.status} ({percent(found.progress)})"),
                ("what", summaries.describe(found) or None),
                ("created", when(found.created_at)),
                ("started", None if found.started_at is None else when(found.started_at)),
                ("finished", None if found.finished_at is None else when(found.finished_at)),
                ("took", duration(found.started_at, found.finished_at)),
                ("attempts", found.attempts),
                ("params", params or None),
                ("config", compact((found.params or {}).get("config"))),
                ("epoch", metrics.get("epoch")),
                ("best epoch", metrics.get("best_epoch")),
                ("best val loss", metrics.get("best_val_loss")),
                ("error", found.error),
                ("summary", summaries.summary(found) if found.status == "succeeded" else None),
            ]
        )
    )


# --- datasets -----------------------------------------------------------------------------


def upload(
    file: Path,
    name: Annotated[str, typer.Option()],
    env_id: Annotated[str | None, typer.Option()] = None,
    goal_dims: Annotated[str | None, typer.Option()] = None,
    as_json: JsonOpt = False,
    url: UrlOpt = None,
) -> None:
    """Upload a demonstrations file (.npz, Minari/robomimic HDF5, JSON Lines, LeRobot archive)."""
    if not file.is_file():
        fail(f"{file} is not a file", 2)
    with connect(url) as client:
        made = client.datasets.upload(file, name, env_id=env_id, goal_dims=goal_dims, progress=True)
    show(made.raw, as_json, _show_dataset)


def datasets(limit: LimitOpt = 50, as_json: JsonOpt = False, url: UrlOpt = None) -> None:
    """List datasets, newest first."""
    with connect(url) as client:
        page = client.datasets.list(limit=limit)
    if as_json:
        print_json({"data": [d.raw for d in page], "count": page.count})
        return
    rows = [
        [
            d.id,
            d.name,
            d.env_id,
            d.format,
            d.num_episodes,
            d.num_transitions,
            d.observation_dim,
            action_space(d.action),
            cameras(d.raw.get("images")),
            _mean(d.episode_return),
            when(d.created_at),
        ]
        for d in page
    ]
    headers = [
        "id",
        "name",
        "env",
        "format",
        "episodes",
        "steps",
        "obs",
        "action",
        "cameras",
        "return",
        "created",
    ]
    listing("datasets", headers, rows, page.count)


def dataset(dataset_id: str, as_json: JsonOpt = False, url: UrlOpt = None) -> None:
    """One dataset: sizes, spaces, episode returns, warnings."""
    with connect(url) as client:
        found = client.datasets.get(dataset_id)
    show(found.raw, as_json, _show_dataset)


def _show_dataset(d: dict[str, Any]) -> None:
    ret = d.get("episode_return") or {}
    typer.echo(
        fields(
            [
                ("dataset", d["id"]),
                ("name", d.get("name")),
                ("env", d.get("env_id")),
                ("format", d.get("format")),
                ("episodes", d.get("num_episodes")),
                ("transitions", d.get("num_transitions")),
                ("observation", d.get("observation_dim")),
                ("cameras", cameras(d.get("images")) if d.get("images") else None),
                ("action", action_text(d.get("action") or {})),
                ("goal dims", d.get("goal_dims") or None),
                (
                    "return",
                    None
                    if not ret
                    else f"{plus_minus(ret.get('mean'), ret.get('std'))} "
                    f"(min {text(ret.get('min'))}, max {text(ret.get('max'))})",
                ),
                ("size", f"{d.get('size_bytes', 0):,} bytes"),
                ("sha256", d.get("sha256")),
                ("created", when_iso(d.get("created_at"))),
            ]
        )
    )
    for warning in d.get("warnings") or []:
        typer.echo(f"warning: {warning}")


# --- environments and keys ------------------------------------------------------------------


def envs(as_json: JsonOpt = False, url: UrlOpt = None) -> None:
    """The environments policies can be evaluated in, and which have a built-in expert."""
    with connect(url) as client:
        found = client.envs.list()
    if as_json:
        print_json([e.raw for e in found])
        return
    rows = [
        [
            e.id,
            space_text(e.observation),
            cameras(e.raw.get("images")),
            space_text(e.action),
            e.max_episode_steps,
            e.has_expert,
            e.success_rule,
        ]
        for e in found
    ]
    headers = ["id", "observation", "cameras", "action", "max steps", "expert", "success"]
    listing("environments", headers, rows)


def keys_list(as_json: JsonOpt = False, url: UrlOpt = None) -> None:
    """API keys stored in the database (admin key needed); the keys themselves are never shown."""
    with connect(url) as client:
        found = client.keys.list()
    if as_json:
        print_json([k.raw for k in found])
        return
    listing(
        "API keys",
        ["id", "name", "role", "created"],
        [[k.id, k.name, k.role, when(k.created_at)] for k in found],
    )


def keys_revoke(key_id: int, url: UrlOpt = None) -> None:
    """Delete a stored API key; the next request made with it is refused."""
    with connect(url) as client:
        client.keys.revoke(key_id)
    typer.echo(f"revoked API key {key_id}")


def _mean(episode_return: dict[str, float] | None) -> float | None:
    return None if not episode_return else episode_return.get("mean")


VERBS: list[Callable[..., None]] = [
    upload,
    collect,
    train,
    evaluate,
    wait,
    cancel,
    jobs,
    job,
    datasets,
    dataset,
    registry.policies,
    registry.versions,
    registry.version,
    registry.evaluations,
    registry.promote,
    registry.rollback,
    registry.export,
    registry.predict,
    envs,
]
KEY_VERBS: dict[str, Callable[..., None]] = {"list": keys_list, "revoke": keys_revoke}
"""``bcserve keys list|revoke``: next to ``keys add`` (server.py), which writes the database itself."""
