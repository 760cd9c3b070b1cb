"""What every client verb shares: the client and its errors, options, arguments, output.

Without ``--json`` people get tables and one-line summaries; with it, stdout is exactly the
API's answer (the last one for ``--wait``). Errors are one line on stderr, exit code 1; a
bad argument is exit code 2, Ctrl-C 130.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer

from app.cli import summaries
from app.cli.tables import table
from bcserve_client import ApiError, Client, ConnectionFailed, Job

UrlOpt = Annotated[str | None, typer.Option("--url", envvar="BCSERVE_URL", help="Server URL.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print the API's answer as JSON.")]
WaitOpt = Annotated[bool, typer.Option("--wait", help="Follow the job to its end, then summarise it.")]
LimitOpt = Annotated[int, typer.Option(min=1, max=1000, help="How many, newest first.")]


@contextmanager
def connect(url: str | None) -> Iterator[Client]:
    """A client (key from ``BCSERVE_API_KEY``); its errors become one line and exit code 1."""
    try:
        with Client(url, timeout=60) as client:
            yield client
    except (ConnectionFailed, ApiError) as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        typer.echo("bcserve: interrupted", err=True)
        raise typer.Exit(summaries.INTERRUPTED) from None


def fail(message: str, code: int = 1) -> NoReturn:
    typer.echo(f"bcserve: {message}".replace("\n", " "), err=True)
    raise typer.Exit(code)


def print_json(obj: Any) -> None:
    typer.echo(json.dumps(obj, indent=2))


def show(answer: Any, as_json: bool, for_people: Callable[[Any], None]) -> None:
    if as_json:
        print_json(answer)
    else:
        for_people(answer)


def json_arg(option: str, value: str) -> Any:
    try:
        return json.loads(value)
    except ValueError as exc:
        fail(f"{option} is not valid JSON: {exc}", 2)


def version_arg(text: str | None) -> int | str | None:
    return int(text) if text is not None and text.isascii() and text.isdigit() else text


def policy_ref(ref: str) -> tuple[str, int | str | None]:
    """``NAME@VERSION`` (a number or an alias) or ``NAME`` -> (name, version or None)."""
    name, _, version = ref.partition("@")
    if not name:
        fail(f"{ref!r}: expected POLICY or POLICY@VERSION", 2)
    return name, version_arg(version or None)


def default_version(client: Client, name: str, version: int | str | None) -> int | str:
    """The version asked for, else predict's default: alias ``production`` if set, else the latest."""
    if version is not None:
        return version
    policy = client.policies.get(name)
    chosen = policy.aliases.get("production") or policy.latest_version
    if chosen is None:
        fail(f"policy {name!r} has no versions yet")
    return chosen  # type: ignore[return-value]


def version_number(client: Client, name: str, version: int | str | None) -> int:
    """``default_version``, an alias taken by its number (downloads are named, and taken, by it)."""
    chosen = default_version(client, name, version)
    return client.policies.version(name, chosen).version if isinstance(chosen, str) else chosen


def write_file(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: never a half-written file under the name asked for."""
    partial = path.with_name(f".{path.name}.partial")
    try:
        partial.write_bytes(data)
        os.replace(partial, path)
    except OSError as exc:
        partial.unlink(missing_ok=True)
        fail(f"cannot write {path}: {exc.strerror or exc}")


def started(client: Client, job: Job, wait: bool, as_json: bool) -> None:
    """After a job was queued: follow it (``--wait``), or say how to."""
    if wait:
        summaries.follow(client, job, as_json)
    elif as_json:
        print_json(job.raw)
    else:
        typer.echo(f"{job.kind} job {job.id} {job.status}; follow it with: bcserve wait {job.id}")


def listing(what: str, headers: list[str], rows: list[list[Any]], count: int | None = None) -> None:
    if not rows:
        typer.echo(f"no {what}" + ("" if not count else f" on this page ({count} in all)"))
        return
    typer.echo(table(headers, rows))
    if count is not None and count > len(rows):
        typer.echo(f"({len(rows)} of {count}; --limit shows more)")
