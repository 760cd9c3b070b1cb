"""Dataset schemas."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class ActionPublic(BaseModel):
    type: str
    dim: int
    num_actions: int | None = None
    low: list[float] | None = None
    high: list[float] | None = None


class ReturnStats(BaseModel):
    mean: float
    std: float
    min: float
    max: float


class DatasetPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: str
    name: str
    env_id: str | None
    format: str
    num_episodes: int
    num_transitions: int
    observation_dim: int = Field(description="The state's size (0 when the observations are cameras only).")
    images: dict[str, list[int]] = Field(
        default_factory=dict, description="Camera -> [H, W, C] of its uint8 frames; {} without cameras."
    )
    action: ActionPublic
    goal_dims: list[int]
    episode_return: ReturnStats | None
    sha256: str
    size_bytes: int
    created_at: datetime
    warnings: list[str]
    stats: dict[str, Any] = Field(default_factory=dict)


class DatasetsPublic(BaseModel):
    data: list[DatasetPublic]
    count: int


class EpisodeIn(BaseModel):
    observations: list[Any] | None = Field(
        default=None, description="One state row per step; may be left out when the episode has images."
    )
    actions: list[Any] | None = None
    rewards: list[float] | None = None
    images: dict[str, list[str]] | None = Field(
        default=None,
        description="Camera -> one base64 PNG or JPEG frame per step (every episode has the same cameras).",
    )


class DatasetCreate(BaseModel):
    """The JSON form of an upload: episodes as in JSON Lines."""

    name: str = Field(min_length=1, max_length=200)
    env_id: str | None = None
    goal_dims: list[int] | str | None = None
    episodes: list[EpisodeIn] = Field(min_length=1)


class DatasetDeleted(BaseModel):
    id: str
    deleted: bool
    artifact_kept: bool
    detail: str
