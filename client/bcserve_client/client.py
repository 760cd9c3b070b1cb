"""``Client``: the entry point, holding one keep-alive connection pool."""

from __future__ import annotations

import os

import httpx

from bcserve_client.resources import Datasets, Envs, Evaluations, Jobs, Keys, Policies, Rewards
from bcserve_client.transport import Transport

DEFAULT_URL = "http://127.0.0.1:8000"


class Client:
    """A bcserve server: ``Client(url=None, api_key=None)``, else ``BCSERVE_URL`` / ``BCSERVE_API_KEY``.

    ``timeout`` (seconds, or an ``httpx.Timeout``) bounds each request; idempotent calls are
    retried ``retries`` times with jittered exponential backoff from ``backoff`` seconds on
    connection errors, 429 and 503. Use it as a context manager, or call ``close()``.
    """

    def __init__(
        self,
        url: str | None = None,
        api_key: str | None = None,
        *,
        timeout: float | httpx.Timeout = 30.0,
        retries: int = 3,
        backoff: float = 0.25,
    ) -> None:
        self.url = (url or os.environ.get("BCSERVE_URL") or DEFAULT_URL).rstrip("/")
        key = api_key if api_key is not None else os.environ.get("BCSERVE_API_KEY")
        self.transport = Transport(self.url, key, timeout=timeout, retries=retries, backoff=backoff)
        self.datasets = Datasets(self)
        self.jobs = Jobs(self)
        self.policies = Policies(self)
        self.rewards = Rewards(self)
        self.evaluations = Evaluations(self)
        self.envs = Envs(self)
        self.keys = Keys(self)

    def ready(self) -> bool:
        """Whether ``/readyz`` says database, broker and artifact store are reachable."""
        try:
            return self.transport.http.get("/readyz").status_code == 200
        except httpx.HTTPError:
            return False

    def close(self) -> None:
        self.transport.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Client({self.url!r})"
