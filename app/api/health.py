"""Liveness and readiness."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from sqlalchemy import text

from app.db.migrate import schema_problem
from app.errors import problem
from app.openapi import problems
from app.schemas.operations import Health, Ready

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


def _check_store(request: Request) -> None:
    request.app.state.store.check()


@router.get("/readyz", response_model=Ready, responses=problems(503))
def readyz(request: Request) -> dict | JSONResponse:
    checks = {"database": _check_database, "broker": _check_broker, "artifact_store": _check_store}
    failed = {}
    for name, check in checks.items():
        try:
            check(request)
        except Exception as exc:  # readiness reports every failure, whatever its type
            failed[name] = f"{type(exc).__name__}: {exc}"
    if failed:
        detail = "; ".join(f"{k} unreachable ({v})" for k, v in failed.items())
        return problem(503, "Not ready", detail, errors=[{"loc": [k], "msg": v} for k, v in failed.items()])
    return {"status": "ready", "checks": {name: "ok" for name in checks}}
