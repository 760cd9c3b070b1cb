"""Client verbs on policies: listings, one version, evaluations, aliases, export, predict."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from app.cli.common import (
    JsonOpt,
    UrlOpt,
    connect,
    default_version,
    fail,
    json_arg,
    listing,
    policy_ref,
    print_json,
    version_arg,
    version_number,
    write_file,
)
from app.cli.tables import (
    action_text,
    alias_list,
    cameras,
    compact,
    fields,
    indent,
    metric_text,
    percent,
    plus_minus,
    table,
    text,
    when,
    when_iso,
)
from bcserve_client import AliasChange, PolicyVersion

ARTIFACT_SUFFIX = {"onnx": "onnx", "safetensors": "safetensors", "config": "json"}


def policies(as_json: JsonOpt = False, url: UrlOpt = None) -> None:
    """List policies with their latest version and aliases."""
    with connect(url) as client:
        found = client.policies.list()
    if as_json:
        print_json([p.raw for p in found])
        return
    rows = [[p.name, p.latest_version, alias_list(p.aliases)] for p in found]
    listing("policies", ["name", "latest", "aliases"], rows)


def versions(policy: str, as_json: JsonOpt = False, url: UrlOpt = None) -> None:
    """A policy's versions: algorithm, family, kept epoch, loss, last evaluation, aliases."""
    with connect(url) as client:
        found = client.policies.versions(policy)
        aliases = client.policies.get(policy).aliases if found else {}
    if as_json:
        print_json([v.raw for v in found])
        return
    rows = []
    for v in found:
        last = v.evaluations[-1] if v.evaluations else {}
        rows.append(
            [
                v.version,
                when(v.created_at),
                v.algorithm,
                v.policy_type,
                v.env_id,
                v.metrics.get("best_epoch"),
                v.metrics.get("best_val_loss"),
                last.get("mean_return"),
                alias_list({a: n for a, n in aliases.items() if n == v.version}),
            ]
        )
    headers = [
        "version",
        "created",
        "algorithm",
        "type",
        "env",
        "kept epoch",
        "best val loss",
        "eval return",
        "aliases",
    ]
    listing(f"versions of {policy!r}", headers, rows)


def version(
    ref: Annotated[str, typer.Argument(metavar="POLICY@VERSION", help="VERSION: a number or an alias")],
    as_json: JsonOpt = False,
    url: UrlOpt = None,
) -> None:
    """One version: where it came from, its config, metrics, evaluations and aliases."""
    name, wanted = policy_ref(ref)
    with connect(url) as client:
        found = client.policies.version(name, default_version(client, name, wanted))
        aliases = client.policies.get(name).aliases
    if as_json:
        print_json(found.raw)
        return
    mine = {a: n for a, n in aliases.items() if n == found.version}
    typer.echo(
        fields(
            [
                ("version", f"{found.policy}@{found.version}"),
                ("aliases", alias_list(mine) if mine else None),
                ("created", when(found.created_at)),
                ("algorithm", found.algorithm),
                ("type", found.policy_type),
                ("env", found.env_id),
                ("dataset", found.dataset_id),
                ("job", found.job_id),
                ("observation", found.observation_dim),
                ("cameras", cameras(found.raw.get("images")) if found.raw.get("images") else None),
                ("action", action_text(found.action)),
                ("goal dims", found.goal_dims or None),
                ("ensemble", found.ensemble_size),
                ("description", found.description),
                ("tags", found.tags or None),
            ]
        )
    )
    config = [
        (k, compact(v) if v is None or isinstance(v, list | dict) else text(v))
        for k, v in sorted(found.config.items())
    ]
    typer.echo("\nconfig\n" + indent(fields(config)) if config else "\nconfig  defaults")
    metrics = fields([(k, metric_text(v)) for k, v in sorted(found.metrics.items())])
    if metrics:
        typer.echo("\nmetrics\n" + indent(metrics))
    typer.echo("\nevaluations\n" + indent(_evaluation_table([found])))


def evaluations(policy: str, as_json: JsonOpt = False, url: UrlOpt = None) -> None:
    """Every evaluation of a policy's versions, oldest first (--json: the versions' ``evaluations``)."""
    with connect(url) as client:
        found = client.policies.versions(policy)
    if as_json:
        print_json([e for v in found for e in v.evaluations])
        return
    typer.echo(_evaluation_table(found))


def _evaluation_table(found: list[PolicyVersion]) -> str:
    rows = [
        [
            v.version,
            e.get("env_id"),
            e.get("episodes"),
            e.get("seed"),
            plus_minus(e.get("mean_return"), e.get("std_return")),
            percent(e.get("success_rate")),
            e.get("normalized_score"),
            e.get("job_id"),
            when_iso(e.get("created_at")),
        ]
        for v in found
        for e in v.evaluations
    ]
    if not rows:
        return "no evaluations yet"
    headers = ["version", "env", "episodes", "seed", "return", "success", "normalised", "job", "created"]
    return table(headers, rows)


def promote(
    policy: str,
    to: Annotated[str, typer.Argument(metavar="VERSION", help="a version number, or an alias to copy")],
    alias: Annotated[str, typer.Option(help="the alias to move")] = "production",
    as_json: JsonOpt = False,
    url: UrlOpt = None,
) -> None:
    """Point an alias (default production) at a version; the next predict uses it."""
    with connect(url) as client:
        target = version_arg(to)
        number = target if isinstance(target, int) else client.policies.version(policy, to).version
        before = client.policies.get(policy).aliases.get(alias)
        moved = client.policies.set_alias(policy, alias, number)
    if as_json:
        print_json(moved.raw)
    else:
        typer.echo(f"{policy}: {alias} -> {moved.version}" + ("" if before is None else f" (was {before})"))


def rollback(
    policy: str,
    alias: Annotated[str, typer.Option(help="the alias to move back")] = "production",
    as_json: JsonOpt = False,
    url: UrlOpt = None,
) -> None:
    """Undo an alias's last promotion (read from its history); again goes one further back."""
    with connect(url) as client:
        stack = alias_stack(client.policies.alias_history(policy), alias)
        if not stack:
            fail(f"alias {alias!r} of policy {policy!r} is not set")
        if len(stack) < 2:
            fail(
                f"alias {alias!r} of policy {policy!r} has no earlier version to roll back to "
                f"(it is at {stack[-1]})"
            )
        moved = client.policies.set_alias(policy, alias, stack[-2])
    if as_json:
        print_json(moved.raw)
    else:
        typer.echo(f"{policy}: {alias} -> {moved.version} (rolled back from {stack[-1]})")


def alias_stack(history: list[AliasChange], alias: str) -> list[int]:
    """The versions ``alias`` was promoted through, oldest first, its current one last; a move
    back to the one before the current one (a rollback) undoes the last promotion, so
    rolling back again goes further back. Empty when the alias is not set."""
    stack: list[int] = []
    for change in history:
        if change.alias != alias:
            continue
        if change.version is None:
            stack = []
        elif len(stack) >= 2 and stack[-2] == change.version:
            stack.pop()
        elif not stack or stack[-1] != change.version:
            stack.append(change.version)
    return stack


def export(
    ref: Annotated[str, typer.Argument(metavar="POLICY@VERSION", help="VERSION: a number or an alias")],
    fmt: Annotated[str, typer.Option("--format", help="onnx, safetensors or config (JSON)")] = "onnx",
    output: Annotated[Path | None, typer.Option("-o", "--output", help="file to write")] = None,
    url: UrlOpt = None,
) -> None:
    """Download a version's weights (safetensors), its JSON config, or an ONNX export."""
    if fmt not in ARTIFACT_SUFFIX:
        fail(f"--format must be one of {', '.join(ARTIFACT_SUFFIX)}, not {fmt!r}", 2)
    name, wanted = policy_ref(ref)
    with connect(url) as client:
        chosen = version_number(client, name, wanted)
        data = client.policies.artifact(name, chosen, format=fmt)
    path = output or Path(f"{name}-v{chosen}.{ARTIFACT_SUFFIX[fmt]}")
    write_file(path, data)
    typer.echo(f"wrote {name}@{chosen} ({fmt}, {len(data):,} bytes) to {path}")


def predict(
    policy: str,
    obs: Annotated[str | None, typer.Option(help="JSON list: one observation or a list of them")] = None,
    image: Annotated[
        list[str] | None,
        typer.Option(help="CAMERA=FILE, a PNG or JPEG frame; repeat for more cameras (and for more rows)"),
    ] = None,
    version: Annotated[str | None, typer.Option()] = None,
    goal: Annotated[str | None, typer.Option(help="JSON list")] = None,
    seed: Annotated[int | None, typer.Option(help="for the families that sample")] = None,
    as_json: JsonOpt = False,
    url: UrlOpt = None,
) -> None:
    """Ask a served policy for actions, for a state (--obs) and/or camera frames (--image)."""
    if obs is None and not image:
        fail("give --obs and/or --image", 2)
    observations = None if obs is None else json_arg("--obs", obs)
    goals = None if goal is None else json_arg("--goal", goal)
    frames = read_images(image or [])
    with connect(url) as client:
        answer = client.policies.predict(
            policy,
            observations,
            version=version_arg(version),
            goals=goals,
            seed=seed,
            images=frames or None,
        )
    if as_json:
        print_json(answer.raw)
        return
    typer.echo(_prediction(answer.raw))


def _prediction(body: dict[str, Any]) -> str:
    """``cartpole@3: action 1`` for one observation, a table of rows for a batch."""
    single = "action" in body
    actions = [body["action"]] if single else body.get("actions") or []
    uncertainty = body.get("uncertainty") or {}
    std = uncertainty.get("std")
    agreement = uncertainty.get("agreement")
    which = f"{body['policy']}@{body['version']}"
    if single:
        extra = [f"{k} {text(v)}" for k, v in (("std", std), ("agreement", agreement)) if v is not None]
        return f"{which}: action {text(body['action'])}" + (f" ({', '.join(extra)})" if extra else "")
    headers, columns = ["row", "action"], [actions]
    for name, values in (("std", std), ("agreement", agreement)):
        if values is not None:
            headers.append(name)
            columns.append(values)
    rows = [[i, *(col[i] for col in columns)] for i in range(len(actions))]
    return f"{which}\n{table(headers, rows)}"


def read_images(specs: list[str]) -> dict[str, list[bytes]]:
    """``["top=a.png", "top=b.png", "wrist=c.jpg"]`` -> ``{"top": [a's bytes, b's], "wrist": [c's]}``
    (the client sends each file as it is, base64): a camera given more than once gets one frame
    per row, in order."""
    frames: dict[str, list[bytes]] = {}
    for spec in specs:
        camera, sep, file = spec.partition("=")
        if not sep or not camera or not file:
            fail(f"--image {spec!r}: expected CAMERA=FILE", 2)
        path = Path(file)
        try:
            data = path.read_bytes()
        except OSError as exc:
            fail(f"--image {spec!r}: cannot read {path}: {exc.strerror or exc}", 2)
        if not data.startswith((b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff")):
            fail(f"--image {spec!r}: {path} is not a PNG or JPEG file", 2)
        frames.setdefault(camera, []).append(data)
    return frames
