"""Job schemas."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict

from app.db.models import FINISHED_STATUSES

JobKind = Literal["train", "evaluate", "collect", "dagger"]
JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]
TERMINAL = FINISHED_STATUSES


class JobPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: str
    kind: JobKind
    status: JobStatus
    progress: float
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    error: str | None
    metrics: dict[str, Any]
    result: dict[str, Any] | None
    attempts: int
    params: dict[str, Any]


class JobsPublic(BaseModel):
    data: list[JobPublic]
    count: int
