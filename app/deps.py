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


Limit = Annotated[int, Query(ge=1, le=500, description="items per page")]
Offset = Annotated[int, Query(ge=0, le=2**31 - 1, description="items to skip")]
SessionDep = Annotated[Session, Depends(get_session, scope="function")]
SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
StoreDep = Annotated[ArtifactStore, Depends(get_store)]
CeleryDep = Annotated[Celery, Depends(get_celery)]
