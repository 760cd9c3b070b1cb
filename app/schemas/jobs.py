"""Job schemas."""

from __future__ import annotations

from datetime import datetime
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict

from app.db.models import FINISHED_STATUSES
from learning.algos.registry import ALGORITHMS

TRAINING_KINDS: tuple[str, ...] = tuple(dict.fromkeys(a.job_kind for a in ALGORITHMS.values()))
"""The kinds of the jobs that train a policy version (``Algorithm.job_kind``: train, dagger)."""
if TYPE_CHECKING:
    JobKind = str
else:
    JobKind = Literal[tuple(dict.fromkeys(("train", "evaluate", "collect", *TRAINING_KINDS)))]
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
