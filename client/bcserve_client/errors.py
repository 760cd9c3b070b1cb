"""Errors: one base class; HTTP errors carry the server's problem+json, one subclass per status."""

from __future__ import annotations

from typing import Any


class BcserveError(Exception):
    """Anything the client raises on purpose."""


class ConnectionFailed(BcserveError):
    """The server could not be reached (or the connection broke) after every retry."""


class ApiError(BcserveError):
    """The server answered with an error status; ``problem`` is its problem+json body."""

    status: int = 0

    def __init__(self, status: int, problem: dict[str, Any], *, method: str = "", url: str = "") -> None:
        self.status = status
        self.problem = problem
        self.method, self.url = method, url
        self.title: str = str(problem.get("title") or "")
        self.detail: str = str(problem.get("detail") or problem.get("error") or "")
        self.errors: list[dict[str, Any]] = list(problem.get("errors") or [])
        super().__init__(f"{status} {self.title}: {self.detail}".replace(" :", ":"))


class ClientError(ApiError):
    """4xx: the request was refused; sending it again unchanged will not help."""


class BadRequest(ClientError):
    status = 400


class Unauthorized(ClientError):
    status = 401


class Forbidden(ClientError):
    status = 403


class NotFound(ClientError):
    status = 404


class Conflict(ClientError):
    status = 409


class PayloadTooLarge(ClientError):
    status = 413


class UnsupportedMediaType(ClientError):
    status = 415


class InvalidInput(ClientError):
    """422: a field is invalid; ``errors`` names it."""

    status = 422


class RateLimited(ClientError):
    status = 429


class ServerError(ApiError):
    """5xx: the server failed or is not ready."""


class ServiceUnavailable(ServerError):
    status = 503


BY_STATUS: dict[int, type[ApiError]] = {
    cls.status: cls
    for cls in (
        BadRequest, Unauthorized, Forbidden, NotFound, Conflict, PayloadTooLarge,
        UnsupportedMediaType, InvalidInput, RateLimited, ServiceUnavailable,
    )
}


def error_for(status: int, problem: dict[str, Any], *, method: str = "", url: str = "") -> ApiError:
    """The most specific error class for ``status`` (its family's class when none is specific)."""
    cls = BY_STATUS.get(status) or (ServerError if status >= 500 else ClientError)
    return cls(status, problem, method=method, url=url)
