"""The embedded broker: kombu's SQLAlchemy transport, made safe for several processes.

kombu creates its tables, and a queue's row on first use, behind a lock that holds only within
one process: an API and a worker that first use a queue at the same moment (a fresh
``broker.db``) both insert it, and the loser's ``IntegrityError`` killed the worker at start.
Here the loser reads the winner's row, or tries again to create the tables that are left.
"""

from __future__ import annotations

import time
from typing import Any

from kombu.transport import TRANSPORT_ALIASES
from kombu.transport.sqlalchemy import Channel as SQLAlchemyChannel
from kombu.transport.sqlalchemy import Transport as SQLAlchemyTransport
from sqlalchemy.exc import IntegrityError, OperationalError

OPEN_ATTEMPTS = 5
"""Tries at creating the tables: each process may lose the race once per table (two), and
SQLite may answer "database is locked" while another process holds its DDL lock."""


class Channel(SQLAlchemyChannel):
    def _open(self) -> Any:
        for attempt in range(1, OPEN_ATTEMPTS):
            try:
                return super()._open()
            except OperationalError:  # e.g. "table kombu_message already exists": another process won
                time.sleep(0.05 * attempt)  # create_all skips the tables that exist by now
        return super()._open()  # the last try raises what is not a race

    def _get_or_create(self, queue: str) -> Any:
        try:
            return super()._get_or_create(queue)
        except IntegrityError:  # another process inserted it between our read and our insert
            self.session.rollback()
            return self.session.query(self.queue_cls).filter(self.queue_cls.name == queue).one()


class Transport(SQLAlchemyTransport):
    Channel = Channel


def prepare(url: str) -> None:
    """Create the broker's tables now, before any API or worker uses them (``bcserve up``)."""
    from kombu import Connection

    install()
    with Connection(url) as connection:
        _ = connection.default_channel.session  # opening the session creates the tables


def install() -> None:
    """``sqla+…`` broker URLs use this transport (kombu resolves transports by alias)."""
    for alias in ("sqla", "sqlalchemy"):
        TRANSPORT_ALIASES[alias] = f"{__name__}:Transport"
