"""Typed responses: dataclasses built from the server's JSON (unknown fields are kept in ``raw``)."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any, Generic, TypeVar

import numpy as np

T = TypeVar("T")
TERMINAL = ("succeeded", "failed", "cancelled")
_TIMES = ("created_at", "started_at", "finished_at", "changed_at", "updated_at")


def build(cls: type[T], data: dict[str, Any], **extra: Any) -> T:
    """``cls`` from a JSON object: known fields, times parsed, the whole object in ``raw``."""
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    values = {k: v for k, v in data.items() if k in names}
    for key in _TIMES:
        if isinstance(values.get(key), str):
            values[key] = datetime.fromisoformat(values[key].replace("Z", "+00:00"))
    return cls(**values, **extra, raw=data)  # type: ignore[call-arg]


@dataclass
class Dataset:
    id: str
    name: str
    env_id: str | None
    format: str
    num_episodes: int
    num_transitions: int
    observation_dim: int
    action: dict[str, Any]
    goal_dims: list[int]
    episode_return: dict[str, float] | None
    sha256: str
    size_bytes: int
    created_at: datetime
    warnings: list[str]
    stats: dict[str, Any] = field(default_factory=dict)
    images: dict[str, list[int]] = field(default_factory=dict)
    """Cameras: ``{camera: [H, W, C]}`` ({} without)."""
    raw: dict[str, Any] = field(default_factory=dict, repr=False)


@dataclass
class Job:
    """A job; ``wait``, ``refresh`` and ``cancel`` talk to the server it came from."""

    id: str
    kind: str
    status: str
    progress: float
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    error: str | None = None
    metrics: dict[str, Any] = field(default_factory=dict)
    result: dict[str, Any] | None = None
    attempts: int = 0
    params: dict[str, Any] = field(default_factory=dict)
    raw: dict[str, Any] = field(default_factory=dict, repr=False)
    client: Any = field(default=None, repr=False, compare=False)

    @property
    def done(self) -> bool:
        return self.status in TERMINAL

    def refresh(self) -> Job:
        return self.client.jobs.get(self.id)

    def cancel(self) -> Job:
        return self.client.jobs.cancel(self.id)

    def wait(self, *, timeout: float | None = None, poll: float = 1.0, progress: bool = False) -> Job:
        """The job once it has ended (``JobTimeout`` after ``timeout`` s); optionally a progress bar."""
        return self.client.jobs.wait(self.id, timeout=timeout, poll=poll, progress=progress)


@dataclass
class Page(Generic[T]):
    """One page of a listing; iterate it for its items."""

    data: list[T]
    count: int
    """How many items match, over all pages."""
    limit: int
    offset: int

    def __iter__(self) -> Iterator[T]:
        return iter(self.data)

    def __len__(self) -> int:
        return len(self.data)


@dataclass
class Policy:
    name: str
    latest_version: int | None
    aliases: dict[str, int]
    raw: dict[str, Any] = field(default_factory=dict, repr=False)


@dataclass
class PolicyVersion:
    policy: str
    version: int
    created_at: datetime
    job_id: str | None
    dataset_id: str | None
    algorithm: str
    config: dict[str, Any]
    observation_dim: int
    action: dict[str, Any]
    goal_dims: list[int]
    ensemble_size: int
    policy_type: str = "mlp"
    """The policy family: mlp, gmm, act or diffusion."""
    images: dict[str, list[int]] = field(default_factory=dict)
    """Cameras the policy expects in ``predict``: ``{camera: [H, W, C]}`` ({} for state only)."""
    env_id: str | None = None
    metrics: dict[str, Any] = field(default_factory=dict)
    evaluations: list[dict[str, Any]] = field(default_factory=list)
    description: str | None = None
    tags: dict[str, str] = field(default_factory=dict)
    reward: dict[str, Any] | None = None
    """The learned reward stored with the version (airl, gail): ``{"kind", "state_only",
    "observation_dim", "action", "env_id", "shaped"}``; None without."""
    raw: dict[str, Any] = field(default_factory=dict, repr=False)


@dataclass
class Alias:
    policy: str
    alias: str
    version: int
    raw: dict[str, Any] = field(default_factory=dict, repr=False)


@dataclass
class AliasChange:
    """One alias move; ``version`` is None when the alias was deleted."""

    alias: str
    version: int | None
    previous_version: int | None
    changed_at: datetime
    key_name: str | None = None
    raw: dict[str, Any] = field(default_factory=dict, repr=False)


@dataclass
class ApiKey:
    """A key stored in the database; ``key`` itself only in the answer that created it."""

    id: int
    name: str | None
    role: str
    created_at: datetime
    key: str | None = None
    raw: dict[str, Any] = field(default_factory=dict, repr=False)


@dataclass
class Env:
    id: str
    observation: dict[str, Any]
    action: dict[str, Any]
    max_episode_steps: int | None = None
    has_expert: bool = False
    success_rule: str | None = None
    images: dict[str, list[int]] = field(default_factory=dict)
    """Cameras of a pixel env: name -> [H, W, C]; {} for a state env."""
    raw: dict[str, Any] = field(default_factory=dict, repr=False)


@dataclass
class Prediction:
    """``/v1/predict``'s answer as arrays; batched (leading B) unless one observation was sent."""

    policy: str
    version: int
    actions: np.ndarray
    std: np.ndarray | None = None
    probabilities: np.ndarray | None = None
    entropy: np.ndarray | None = None
    agreement: np.ndarray | None = None
    action_chunks: np.ndarray | None = None
    """(B, chunk, act_dim) for chunked families; ``actions`` is the first step of each chunk."""
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> Prediction:
        actions = body["actions"] if "actions" in body else body["action"]
        arr = np.asarray(actions)
        arr = arr.astype(np.int64 if arr.dtype.kind in "iu" else np.float32)
        uncertainty = body.get("uncertainty") or {}

        def array(value: Any, dtype: type) -> np.ndarray | None:
            return None if value is None else np.asarray(value, dtype=dtype)

        return cls(
            policy=body["policy"],
            version=body["version"],
            actions=arr,
            std=array(uncertainty.get("std"), np.float32),
            probabilities=array(uncertainty.get("probabilities"), np.float32),
            entropy=array(uncertainty.get("entropy"), np.float32),
            agreement=array(uncertainty.get("agreement"), np.float32),
            action_chunks=array(body.get("action_chunks"), arr.dtype.type),
            raw=body,
        )


@dataclass
class RewardScores:
    """``/v1/rewards``' answer as arrays: one learned reward per row (and AIRL's shaped one)."""

    policy: str
    version: int
    rewards: np.ndarray
    shaped: np.ndarray | None = None
    """AIRL's f(s, a, s') per row, when next observations were sent."""
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> RewardScores:
        shaped = body.get("shaped")
        return cls(
            policy=body["policy"], version=body["version"],
            rewards=np.asarray(body["rewards"], dtype=np.float32),
            shaped=None if shaped is None else np.asarray(shaped, dtype=np.float32), raw=body,
        )
