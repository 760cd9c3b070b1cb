"""The ``bcserve`` command: server commands (``server``) and client verbs (``client``)."""

from __future__ import annotations

import typer

from app.cli import client, rewards, server

cli = typer.Typer(
    help="bcserve: Behavioral Cloning training and inference service.",
    no_args_is_help=True,
    add_completion=False,
)
for command in (server.migrate, server.fsck, server.api, server.worker, server.up, *client.VERBS):
    cli.command()(command)  # type: ignore[type-var]
for name, command in client.KEY_VERBS.items():
    server.keys_cli.command(name)(command)
cli.add_typer(server.keys_cli, name="keys")
cli.add_typer(rewards.reward_cli, name="reward")


def main() -> None:
    cli()
