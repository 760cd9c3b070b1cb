"""Policy, version, alias and predict schemas."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, model_validator

from app.schemas.rewards import RewardSummary
from learning.models.registry import POLICY_TYPES

ALIAS = r"^[A-Za-z][A-Za-z0-9_-]{0,63}$"
TAG_KEY = r"^[A-Za-z0-9][A-Za-z0-9_.:/-]{0,63}$"
TagKey = Annotated[str, StringConstraints(pattern=TAG_KEY)]
TagValue = Annotated[str, StringConstraints(max_length=500)]


class PolicyPublic(BaseModel):
    name: str
    latest_version: int | None
    aliases: dict[str, int]


class PolicyVersionPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    policy: str
    version: int
    created_at: datetime
    job_id: str | None
    dataset_id: str | None
    algorithm: str
    policy_type: str = Field(description="The policy family: " + " | ".join(POLICY_TYPES) + ".")
    config: dict[str, Any]
    observation_dim: int = Field(description="Length of the state part of an observation (0: cameras only).")
    images: dict[str, list[int]] = Field(
        default_factory=dict,
        description="Cameras the policy expects in predict: ``{camera: [H, W, C]}`` ({} for state only).",
    )
    action: dict[str, Any]
    goal_dims: list[int]
    ensemble_size: int
    env_id: str | None
    metrics: dict[str, Any]
    description: str | None
    tags: dict[str, str]
    reward: RewardSummary | None = Field(
        default=None, description="The learned reward stored with the version (airl, gail); null without."
    )
    evaluations: list[dict[str, Any]]


class VersionUpdate(BaseModel):
    """``PATCH .../versions/{v}``: the fields sent replace the stored ones (null clears)."""

    model_config = ConfigDict(extra="forbid")

    description: str | None = Field(default=None, max_length=5000)
    tags: dict[TagKey, TagValue] | None = Field(
        default=None, max_length=50, description="Up to 50 `{key: value}` labels; replaces all tags."
    )

    @model_validator(mode="after")
    def _something_to_change(self) -> VersionUpdate:
        if not self.model_fields_set:
            raise ValueError("send 'description' and/or 'tags'")
        return self


class AliasChangePublic(BaseModel):
    """One alias move: ``version`` is null when the alias was deleted."""

    model_config = ConfigDict(from_attributes=True)

    alias: str
    version: int | None
    previous_version: int | None
    changed_at: datetime
    key_name: str | None


class AliasUpdate(BaseModel):
    version: int = Field(ge=1)


class AliasPublic(BaseModel):
    policy: str
    alias: str
    version: int


GREY_64X64_PNG = (
    "iVBORw0KGgoAAAANSUhEUgAAAEAAAABACAIAAAAlC+aJAAAATUlEQVR42u3PQQ0AAAgEIDX5RTeFDzdoQCepz6aeExAQEBAQEBAQEBAQ"
    "EBAQEBAQEBAQEBAQEBAQEBAQEBAQEBAQEBAQEBAQEBAQELi3oiwCAJt186UAAAAASUVORK5CYII="
)
"""A 64 x 64 RGB frame of one grey, base64 PNG: the camera example's frame."""

PREDICT_EXAMPLES: dict[str, Any] = {
    "one observation": {
        "summary": "One CartPole-v1 observation, the policy's production version (else latest)",
        "value": {"policy": "cartpole", "observation": [0.02, -0.01, 0.03, 0.01]},
    },
    "a batch at a version": {
        "summary": "A batch of observations at version 1, with ensemble uncertainty",
        "value": {
            "policy": "cartpole",
            "version": 1,
            "observations": [[0.02, -0.01, 0.03, 0.01], [-0.05, 0.2, -0.04, -0.3]],
            "return_uncertainty": True,
        },
    },
    "camera frames": {
        "summary": "A camera policy: state plus one 64x64 frame per row from camera 'top' (base64 PNG, "
                   "or an H x W x C list of 0..255)",
        "value": {
            "policy": "reacher-pixels",
            "observations": [[1.0, 1.0, 0.0, 0.0, 0.1, -0.2]],
            "images": {"top": [GREY_64X64_PNG]},
        },
    },
}

Frame = str | list[Any]
"""A base64 PNG/JPEG string (optionally a data: URL) or an H x W x C (H x W for C = 1) list of 0..255."""


class PredictRequest(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={"examples": [example["value"] for example in PREDICT_EXAMPLES.values()]}
    )

    policy: str = Field(description="Policy name.")
    version: int | str | None = Field(
        default=None, description="A version number or an alias; default production, else latest."
    )
    observation: list[float] | None = Field(default=None, description="One observation (obs_dim,).")
    observations: list[list[float]] | None = Field(
        default=None, description="A batch of observations (B, obs_dim): the normal case for rollouts."
    )
    goal: list[float] | None = Field(default=None, description="Goal-conditioned policies: one goal.")
    goals: list[list[float]] | None = Field(default=None, description="One goal per observation.")
    history: list[list[float]] | list[list[list[float]]] | None = Field(
        default=None,
        description="Past observations, oldest first, for policies that take a history: "
        "(B, history, obs_dim), or (history, obs_dim) with a single 'observation'.",
    )
    images: dict[str, list[Frame]] | None = Field(
        default=None,
        description="Camera policies: one frame per row for each camera the policy expects, "
        "``{camera: [frame, ...]}``; a frame is a base64 PNG or JPEG (optionally a data: URL) or an "
        "H x W x C list of integers 0..255 (H x W when C = 1). ``observations`` may be left out for a "
        "policy without state.",
    )
    image_history: dict[str, list[list[Frame]]] | None = Field(
        default=None,
        description="Past frames, oldest first, for camera policies that take a history: "
        "``{camera: [[frame x history] per row]}``; without it the current frame is repeated.",
    )
    seed: int | None = Field(
        default=None, ge=0, le=2**63 - 1, description="Seeds stochastic sampling (gmm samples)."
    )
    return_uncertainty: bool | None = Field(
        default=None, description="Default: true for ensembles, false for single policies."
    )


class Uncertainty(BaseModel):
    """Continuous: ``std`` per action dimension. Discrete: ``probabilities``, ``entropy``,
    ``agreement`` (of ensemble members). One value per observation for a batch."""

    std: list[float] | list[list[float]] | None = None
    probabilities: list[float] | list[list[float]] | None = None
    entropy: float | list[float] | None = None
    agreement: float | list[float] | None = None


class PredictResponse(BaseModel):
    """``action`` answers ``observation``; ``actions`` answers ``observations``."""

    policy: str
    version: int
    action: int | list[float] | None = None
    actions: list[int] | list[list[float]] | None = None
    uncertainty: Uncertainty | None = None
