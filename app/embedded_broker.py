"""The embedded broker: kombu's SQLAlchemy transport, made safe for several processes.

kombu creates its tables, and a queue's row on first use, behind a lock that holds only within
one process: an API and a worker that first use a queue at the same moment (a fresh
``broker.db``) both insert it, and the loser's ``IntegrityError`` killed the worker at start.
Here the loser reads the winner's row (or tables) instead.
"""

from __future__ import annotations

from typing import Any

from kombu.transport import TRANSPORT_ALIASES
from kombu.transport.sqlalchemy import Channel as SQLAlchemyChannel
from kombu.transport.sqlalchemy import Transport as SQLAlchemyTransport
from sqlalchemy.exc import IntegrityError, OperationalError


class Channel(SQLAlchemyChannel):
    def _open(self) -> Any:
        try:
            return super()._open()
        except OperationalError:  # e.g. "table kombu_queue already exists": another process won
            return super()._open()  # the tables exist now; any other cause raises again

    def _get_or_create(self, queue: str) -> Any:
        try:
            return super()._get_or_create(queue)
        except IntegrityError:  # another process inserted it between our read and our insert
            self.session.rollback()
            return self.session.query(self.queue_cls).filter(self.queue_cls.name == queue).one()


class Transport(SQLAlchemyTransport):
    Channel = Channel


def install() -> None:
    """``sqla+…`` broker URLs use this transport (kombu resolves transports by alias)."""
    for alias in ("sqla", "sqlalchemy"):
        TRANSPORT_ALIASES[alias] = f"{__name__}:Transport"
