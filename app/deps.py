"""Annotated dependencies that keep the handlers short."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from celery import Celery
from fastapi import Depends, Query, Request
from sqlalchemy.orm import Session

from app.config import Settings
from app.db.session import Transaction
from app.storage import ArtifactStore
from app.volumes import require_free


def get_session(request: Request) -> Iterator[Session]:
    """One transaction per request, committed *before* the response is sent.

    ``SessionDep`` uses ``scope="function"``: FastAPI leaves this generator as soon as the
    handler has returned (and its result is serialised), so a failed commit becomes the
    error response and a 2xx means committed. With the default request scope, FastAPI 0.16x
    would run the commit after the response had gone out."""
    state = request.app.state
    factory = state.read_sessionmaker if request.method in ("GET", "HEAD") else state.sessionmaker
    with Transaction(factory) as session:
        yield session


def get_settings_dep(request: Request) -> Settings:
    return request.app.state.settings


def get_store(request: Request) -> ArtifactStore:
    return request.app.state.store


def get_celery(request: Request) -> Celery:
    return request.app.state.celery


def require_space(request: Request) -> None:
    """507 before anything is written when a volume is below ``BCSERVE_MIN_FREE_MB``, or an
    upload's declared Content-Length would take it below (route dependency of the uploads and
    of the routes that start jobs)."""
    state = request.app.state
    declared = request.headers.get("content-length", "")
    need = int(declared) if declared.isascii() and declared.isdigit() else 0
    upload = request.url.path.endswith("/datasets")
    what = "the upload" if upload else "a new job"
    require_free(state.volumes, state.settings.min_free_mb, what, need if upload else 0)


Limit = Annotated[int, Query(ge=1, le=500, description="items per page")]
Offset = Annotated[int, Query(ge=0, le=2**31 - 1, description="items to skip")]
SessionDep = Annotated[Session, Depends(get_session, scope="function")]
SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
StoreDep = Annotated[ArtifactStore, Depends(get_store)]
CeleryDep = Annotated[Celery, Depends(get_celery)]
