"""Errors as ``application/problem+json`` (RFC 9457): one hierarchy, one set of handlers."""

from __future__ import annotations

import logging
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy import exc as db
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger(__name__)
PROBLEM = "application/problem+json"


class ServiceError(Exception):
    """An error a client caused or can act on; carries its HTTP status."""

    status = 400
    title = "Bad request"
    type: str | None = None
    """The problem type's last path segment; the status when None."""

    def __init__(self, detail: str, *, title: str | None = None, errors: list[dict] | None = None) -> None:
        super().__init__(detail)
        self.detail = detail
        if title:
            self.title = title
        self.errors = errors


class InvalidInput(ServiceError):
    status, title = 422, "Invalid input"


class NotFound(ServiceError):
    status, title = 404, "Not found"


class Conflict(ServiceError):
    status, title = 409, "Conflict"


class PayloadTooLarge(ServiceError):
    status, title = 413, "Payload too large"


class UnsupportedMediaType(ServiceError):
    status, title = 415, "Unsupported media type"


class Unauthorized(ServiceError):
    status, title = 401, "Unauthorized"


class Forbidden(ServiceError):
    status, title = 403, "Forbidden"


class Unavailable(ServiceError):
    status, title = 503, "Service unavailable"


class InsufficientStorage(ServiceError):
    """A volume is full (ENOSPC, EDQUOT, SQLITE_FULL) or below ``BCSERVE_MIN_FREE_MB``."""

    status, title = 507, "Insufficient storage"


class CorruptedArtifact(ServiceError):
    """A stored artifact does not match its sha256 (``app.storage.ArtifactCorrupted``)."""

    status, title, type = 500, "Artifact corrupted", "artifact-corrupted"


def problem(
    status: int,
    title: str,
    detail: str,
    *,
    errors: list[dict] | None = None,
    headers: dict[str, str] | None = None,
    type: str | None = None,
) -> JSONResponse:
    body: dict[str, Any] = {
        "type": f"https://bcserve.dev/problems/{type or status}",
        "title": title,
        "status": status,
        "detail": detail,
    }
    if errors is not None:
        body["errors"] = errors
    return JSONResponse(body, status_code=status, media_type=PROBLEM, headers=headers)


def is_oip(request: Request) -> bool:
    """Open Inference Protocol routes answer ``{"error": ...}``, and 400 for any bad input."""
    path = request.url.path
    return path == "/v2" or path.startswith("/v2/")


def oip_error(status: int, detail: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": detail}, status_code=400 if status == 422 else status, headers=headers)


def _json_safe(errors: list[dict]) -> list[dict]:
    return [
        {"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": e.get("type", "")}
        for e in errors
    ]


def _volumes(request: Request) -> list:
    from app.volumes import volumes

    state = request.app.state
    if getattr(state, "volumes", None) is None:
        state.volumes = volumes(state.settings)
    return state.volumes


def no_space(request: Request, exc: BaseException) -> ServiceError | None:
    """InsufficientStorage (507) naming the full volume, if ``exc`` is a full disk."""
    from app.volumes import insufficient_storage, is_no_space

    if not is_no_space(exc):
        return None
    log.warning("no space left on %s %s: %s", request.method, request.url.path, exc)
    return insufficient_storage(exc, _volumes(request))


def corrupted(request: Request, exc: Exception) -> ServiceError:
    """CorruptedArtifact (500 artifact-corrupted) naming the artifact and the rows that use it."""
    from app.services.artifacts import users_of

    sha256 = exc.sha256  # type: ignore[attr-defined]
    try:
        with request.app.state.read_sessionmaker() as session:
            users = users_of(session, sha256)
    except Exception:  # the database is away: the artifact is still named
        users = []
    used_by = f" (used by {', '.join(users)})" if users else ""
    return CorruptedArtifact(
        f"artifact {sha256}{used_by} does not match its sha256: it was moved to quarantine and is "
        "not served; upload or train it again, or restore it from a backup",
        errors=[{"loc": ["artifact", sha256], "msg": "corrupted", "used_by": users}],
    )


def install_handlers(app: FastAPI) -> None:
    from app.storage import ArtifactCorrupted, StoreUnavailable

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
        if is_oip(request):
            return oip_error(exc.status, exc.detail, headers)
        return problem(exc.status, exc.title, exc.detail, errors=exc.errors, headers=headers, type=exc.type)

    @app.exception_handler(OSError)
    async def _os_error(request: Request, exc: OSError) -> JSONResponse:
        # ENOSPC/EDQUOT wherever a request writes: the same answer as a ServiceError
        full = no_space(request, exc)
        return await (_service_error(request, full) if full else _unexpected(request, exc))

    @app.exception_handler(StoreUnavailable)
    async def _store_unavailable(request: Request, exc: StoreUnavailable) -> JSONResponse:
        log.warning("artifact store unavailable on %s %s: %s", request.method, request.url.path, exc)
        detail = f"the artifact store is unavailable ({exc}); nothing was stored, retry shortly"
        return await _service_error(request, Unavailable(detail))

    @app.exception_handler(ArtifactCorrupted)
    async def _artifact_corrupted(request: Request, exc: ArtifactCorrupted) -> JSONResponse:
        log.error("corrupted artifact on %s %s: %s", request.method, request.url.path, exc)
        return await _service_error(request, corrupted(request, exc))

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = _json_safe(list(exc.errors()))
        where = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in errors[:5])
        if is_oip(request):
            return oip_error(400, where or "the request is invalid")
        return problem(422, "Invalid request", where or "the request is invalid", errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        title = HTTPStatus(exc.status_code).phrase
        detail = exc.detail if isinstance(exc.detail, str) else title
        if is_oip(request):
            return oip_error(exc.status_code, detail, getattr(exc, "headers", None))
        return problem(exc.status_code, title, detail, headers=getattr(exc, "headers", None))

    @app.exception_handler(db.OperationalError)
    @app.exception_handler(db.InterfaceError)
    @app.exception_handler(db.TimeoutError)
    async def _database_unavailable(request: Request, exc: Exception) -> JSONResponse:
        if full := no_space(request, exc):  # SQLite: "database or disk is full"
            return await _service_error(request, full)
        # Refused or dropped connections, a server shutting down, a locked SQLite file, an
        # exhausted pool: nothing was committed, and the same request may succeed later.
        log.warning("database unavailable on %s %s: %s", request.method, request.url.path, exc)
        return problem(
            503, "Service unavailable", "the database is unavailable; nothing was stored, retry shortly",
            headers={"Retry-After": "1"},
        )

    @app.exception_handler(db.SQLAlchemyError)
    async def _database_error(request: Request, exc: Exception) -> JSONResponse:
        if full := no_space(request, exc):
            return await _service_error(request, full)
        # e.g. a commit the database refuses: answered here, so the connection stays usable
        log.error("database error on %s %s", request.method, request.url.path, exc_info=exc)
        return problem(500, "Internal server error", "the database refused the change; nothing was stored")

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        if full := no_space(request, exc):  # e.g. wrapped by a library
            return await _service_error(request, full)
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        if is_oip(request):
            return oip_error(500, "an unexpected error occurred")
        return problem(500, "Internal server error", "an unexpected error occurred")
