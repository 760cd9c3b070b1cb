"""A live HTTP server (uvicorn in a thread) for an app, and apps on committing databases.

``TestClient`` returns only when the whole ASGI call has finished, work after the response
included, so it cannot see a response that precedes its commit. Clients of a live server
get the response the moment it is sent, as real clients do.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import uvicorn


@contextmanager
def serve(app: Any) -> Iterator[str]:
    """Serve ``app`` (lifespan included) on a free loopback port; yields its base URL."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on", access_log=False))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("the live server did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(30)
        sock.close()


def committing_app(directory: Path, database_url: str, **overrides: Any) -> Any:
    """An app whose requests really commit (unlike ``app_factory``'s rolled-back ones)."""
    from app.config import Settings
    from app.main import create_app

    settings = Settings(
        data_dir=directory / "var",
        database_url=database_url,
        broker_url=f"sqla+sqlite:///{directory / 'broker.db'}",
        **overrides,
    )
    return create_app(settings)
