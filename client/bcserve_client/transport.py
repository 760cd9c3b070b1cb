"""One keep-alive httpx connection pool, error mapping and retries with backoff."""

from __future__ import annotations

import json
import random
import ssl
import time
from collections.abc import Callable
from functools import cache
from typing import Any

import httpx

from bcserve_client.errors import ConnectionFailed, error_for

RETRY_STATUSES = frozenset({429, 503})
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS", "PUT", "DELETE"})


@cache
def tls_context() -> ssl.SSLContext:
    """httpx's default verifying context (certifi, or SSL_CERT_FILE/SSL_CERT_DIR), made once
    per process: httpx otherwise loads the CA bundle for every client, plain http:// ones
    included (~100 ms of CPU each on a busy 2-core box)."""
    return httpx.create_ssl_context()


class Transport:
    """Sends requests; idempotent ones are retried on connection errors, 429 and 503."""

    def __init__(
        self,
        url: str,
        api_key: str | None,
        *,
        timeout: float | httpx.Timeout,
        retries: int,
        backoff: float,
        max_backoff: float = 8.0,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        headers = {"User-Agent": "bcserve-client"}
        if api_key:
            headers["Authorization"] = f"Bearer {api_key}"
        if not isinstance(timeout, httpx.Timeout):
            timeout = httpx.Timeout(timeout, connect=min(timeout, 10.0))
        self.url = url.rstrip("/")
        self.http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout, verify=tls_context())
        self.retries, self.backoff, self.max_backoff, self.sleep = retries, backoff, max_backoff, sleep

    def close(self) -> None:
        self.http.close()

    def delay(self, attempt: int, response: httpx.Response | None) -> float:
        """Seconds before retry ``attempt`` (1, 2, ...): Retry-After if sent, else jittered doubling."""
        if response is not None:
            try:
                return min(float(response.headers.get("retry-after", "")), self.max_backoff)
            except ValueError:
                pass
        return min(self.backoff * 2 ** (attempt - 1), self.max_backoff) * random.uniform(0.5, 1.0)

    def request(
        self,
        method: str,
        path: str,
        *,
        idempotent: bool | None = None,
        timeout: float | None = None,
        **kwargs: Any,
    ) -> httpx.Response:
        """The response of a 2xx answer; an ``ApiError`` subclass or ``ConnectionFailed`` otherwise.

        ``idempotent`` defaults to the method's own nature (GET, PUT, DELETE are; POST is not).
        A request that never reached the server (connect refused) is retried whatever its method.
        """
        retry_all = method in SAFE_METHODS if idempotent is None else idempotent
        if timeout is not None:
            kwargs["timeout"] = timeout
        attempt = 0
        while True:
            attempt += 1
            last = attempt > self.retries
            try:
                response = self.http.request(method, path, **kwargs)
            except (httpx.ConnectError, httpx.ConnectTimeout) as exc:
                if last:
                    raise ConnectionFailed(f"cannot reach {self.url}: {exc}") from exc
                self.sleep(self.delay(attempt, None))
                continue
            except httpx.TransportError as exc:
                if last or not retry_all:
                    raise ConnectionFailed(f"{method} {self.url}{path} failed: {exc!r}") from exc
                self.sleep(self.delay(attempt, None))
                continue
            if response.status_code < 400:
                return response
            if response.status_code in RETRY_STATUSES and retry_all and not last:
                self.sleep(self.delay(attempt, response))
                continue
            raise error_for(response.status_code, problem_of(response), method=method, url=str(response.url))

    def json(self, method: str, path: str, **kwargs: Any) -> Any:
        return self.request(method, path, **kwargs).json()


def problem_of(response: httpx.Response) -> dict[str, Any]:
    """The problem+json (or ``{"error"}``) body, or a stand-in built from the status and text."""
    try:
        body = response.json()
    except (ValueError, json.JSONDecodeError):
        body = None
    if isinstance(body, dict):
        return body
    return {"status": response.status_code, "title": response.reason_phrase, "detail": response.text[:500]}
