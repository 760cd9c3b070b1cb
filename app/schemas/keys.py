"""API key schemas."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class ApiKeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str | None = Field(None, max_length=200, description="who or what the key is for")
    role: Literal["admin", "read"] = "read"


class ApiKeyPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    name: str | None
    role: Literal["admin", "read"]
    created_at: datetime


class ApiKeyCreated(ApiKeyPublic):
    key: str = Field(description="the bearer key; shown only in this answer, only its sha256 is kept")
