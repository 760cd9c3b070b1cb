"""Liveness and readiness."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from sqlalchemy import text

from app.db.migrate import schema_problem
from app.errors import problem
from app.openapi import problems
from app.schemas.operations import Health, Ready
from app.volumes import below_floor, full_volume, human, is_no_space, no_space_message

router = APIRouter(tags=["operations"])


@router.get("/healthz", response_model=Health)
def healthz() -> dict:
    return {"status": "ok"}


def _check_database(request: Request) -> None:
    with request.app.state.connect() as conn:
        conn.execute(text("SELECT 1"))
        if problem_text := schema_problem(conn):
            raise RuntimeError(problem_text)


def _check_broker(request: Request) -> None:
    with request.app.state.celery.connection_for_write() as conn:
        conn.ensure_connection(max_retries=1, timeout=2)


class Degraded(Exception):
    """Reachable and serving, but refusing writes (a volume below its floor, or full)."""


def _check_store(request: Request) -> None:
    state = request.app.state
    try:
        state.store.check()
    except OSError as exc:
        if not is_no_space(exc):
            raise
        raise Degraded(no_space_message(full_volume(exc, state.volumes))) from None
    volume = below_floor(state.volumes, int(state.settings.min_free_mb * 2**20))
    if volume is not None:
        raise Degraded(
            f"{human(volume.free_bytes())} free on {volume.mount} ({volume.name}), below "
            f"BCSERVE_MIN_FREE_MB={state.settings.min_free_mb:g}: uploads and new jobs are refused"
        )


@router.get("/readyz", response_model=Ready, responses=problems(503))
def readyz(request: Request) -> dict | JSONResponse:
    """``ready``; ``degraded`` (200) while a full volume refuses writes; 503 if something is away."""
    checks = {"database": _check_database, "broker": _check_broker, "artifact_store": _check_store}
    failed, degraded = {}, {}
    for name, check in checks.items():
        try:
            check(request)
        except Degraded as exc:
            degraded[name] = str(exc)
        except Exception as exc:  # readiness reports every failure, whatever its type
            failed[name] = f"{type(exc).__name__}: {exc}"
    if failed:
        detail = "; ".join(f"{k} unreachable ({v})" for k, v in failed.items())
        return problem(503, "Not ready", detail, errors=[{"loc": [k], "msg": v} for k, v in failed.items()])
    return {
        "status": "degraded" if degraded else "ready",
        "checks": {name: "degraded" if name in degraded else "ok" for name in checks},
        "degraded": degraded,
    }
