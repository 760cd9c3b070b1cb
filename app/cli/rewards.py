"""``bcserve reward get|score``: a version's learned reward (airl, gail), downloaded or asked."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from app.cli.common import JsonOpt, UrlOpt, connect, fail, print_json, version_arg, version_number, write_file
from app.cli.tables import table

reward_cli = typer.Typer(help="Learned rewards (airl, gail versions): download one, score rows with it.",
                         no_args_is_help=True)
VersionOpt = Annotated[
    str | None, typer.Option(help="A number or an alias; default production, else latest.")
]
SUFFIX = {"safetensors": "safetensors", "json": "json"}


@reward_cli.command("get")
def get(
    name: str,
    version: VersionOpt = None,
    fmt: Annotated[
        str, typer.Option("--format", help="safetensors (spec in its metadata) or json")
    ] = "safetensors",
    output: Annotated[Path | None, typer.Option("-o", "--output", help="file to write")] = None,
    url: UrlOpt = None,
) -> None:
    """Download a version's learned reward: safetensors carrying its JSON spec, or the spec."""
    if fmt not in SUFFIX:
        fail(f"--format must be one of {', '.join(SUFFIX)}, not {fmt!r}", 2)
    with connect(url) as client:
        chosen = version_number(client, name, version_arg(version))
        data = client.policies.reward(name, chosen, format=fmt)
    path = output or Path(f"{name}-v{chosen}-reward.{SUFFIX[fmt]}")
    write_file(path, data)
    typer.echo(f"wrote the reward of {name}@{chosen} ({fmt}, {len(data):,} bytes) to {path}")


@reward_cli.command("score")
def score(
    name: str,
    observations: Annotated[str, typer.Option(help="rows to score: FILE.npy, FILE.json or a JSON list")],
    actions: Annotated[str | None, typer.Option(help="one action per row (same forms)")] = None,
    next_observations: Annotated[
        str | None, typer.Option(help="next states (same forms): adds AIRL's shaped reward")
    ] = None,
    version: VersionOpt = None,
    output: Annotated[Path | None, typer.Option("-o", "--output", help="write the rewards as .npy")] = None,
    as_json: JsonOpt = False,
    url: UrlOpt = None,
) -> None:
    """The learned reward of each row (and AIRL's shaped one with --next-observations)."""
    rows = {
        flag: None if value is None else read_rows(flag, value)
        for flag, value in (("--observations", observations), ("--actions", actions),
                            ("--next-observations", next_observations))
    }
    with connect(url) as client:
        answer = client.rewards.scores(
            name, rows["--observations"], rows["--actions"], rows["--next-observations"],
            version=version_arg(version),
        )
    if output is not None:
        try:
            np.save(output, answer.rewards, allow_pickle=False)
        except OSError as exc:
            fail(f"cannot write {output}: {exc.strerror or exc}")
    if as_json:
        print_json(answer.raw)
        return
    headers, columns = ["row", "reward"], [answer.rewards.tolist()]
    if answer.shaped is not None:
        headers.append("shaped")
        columns.append(answer.shaped.tolist())
    body = [[i, *(col[i] for col in columns)] for i in range(len(answer.rewards))]
    typer.echo(f"{answer.policy}@{answer.version}\n{table(headers, body)}")
    if output is not None:
        typer.echo(f"wrote {len(answer.rewards)} rewards to {output}")


def read_rows(flag: str, value: str) -> Any:
    """Rows from a .npy file (no pickles), a .json file, or JSON given inline; exit 2 otherwise."""
    path = Path(value)
    try:
        if value.endswith(".npy"):
            return np.load(path, allow_pickle=False)
        if value.endswith(".json"):
            return json.loads(path.read_text())
        return json.loads(value)
    except OSError as exc:
        fail(f"{flag}: cannot read {path}: {exc.strerror or exc}", 2)
    except ValueError as exc:
        fail(f"{flag}: {value!r} is not a .npy file, a .json file or a JSON list ({exc})", 2)
