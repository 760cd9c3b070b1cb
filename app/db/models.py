"""Database models. Tables are created only by the Alembic migrations."""

from __future__ import annotations

import uuid
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    return datetime.now(UTC)


def new_id() -> str:
    return uuid.uuid4().hex


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON}


class UTCDateTime(TypeDecorator):
    """Timezone-aware UTC datetimes on every backend (SQLite stores them naive)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_result_value(self, value, dialect):  # type: ignore[no-untyped-def]
        if value is not None and value.tzinfo is None:
            value = value.replace(tzinfo=UTC)
        return value


Timestamp = UTCDateTime()


class Dataset(Base):
    __tablename__ = "datasets"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(200))
    env_id: Mapped[str | None] = mapped_column(String(100))
    format: Mapped[str] = mapped_column(String(20))
    num_episodes: Mapped[int] = mapped_column(Integer)
    num_transitions: Mapped[int] = mapped_column(Integer)
    observation_dim: Mapped[int] = mapped_column(Integer)
    """The state's size (0 for camera-only data)."""
    images: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    """Camera -> [H, W, C] of its uint8 frames (``images_<cam>`` in the canonical arrays); {} without."""
    action: Mapped[dict[str, Any]] = mapped_column(JSON)
    goal_dims: Mapped[list[Any]] = mapped_column(JSON, default=list)
    episode_return: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    stats: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    warnings: Mapped[list[Any]] = mapped_column(JSON, default=list)
    sha256: Mapped[str] = mapped_column(String(64), index=True)
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    arrays_sha256: Mapped[str] = mapped_column(String(64))
    """The canonical .npz the trainers read (the upload itself is kept for download)."""
    created_at: Mapped[datetime] = mapped_column(Timestamp, default=utcnow)

    @classmethod
    def from_description(cls, description: dict[str, Any], **fields: Any) -> Dataset:
        """A row from ``learning.data.quality.describe`` output plus the storage fields."""
        return cls(
            num_episodes=description["num_episodes"],
            num_transitions=description["num_transitions"],
            observation_dim=description["observation_dim"],
            images=description.get("images", {}),
            action=description["action"],
            episode_return=description["episode_return"],
            stats={k: v for k, v in description.items() if k.startswith("episode_length")},
            **fields,
        )


JOB_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")
"""Every status a job row can have; the last three are final."""
FINISHED_STATUSES = ("succeeded", "failed", "cancelled")
"""A job in one of these never changes again (the one list: API, metrics, worker)."""


class Job(Base):
    """The source of truth for a job's status, progress, attempts and cancellation."""

    __tablename__ = "jobs"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    kind: Mapped[str] = mapped_column(String(20), index=True)
    status: Mapped[str] = mapped_column(String(20), index=True, default="queued")
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    error: Mapped[str | None] = mapped_column(Text)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    checkpoint_sha256: Mapped[str | None] = mapped_column(String(64))
    lease: Mapped[str | None] = mapped_column(String(32))
    """Token of the delivery that owns the job now; writes by older deliveries are refused."""
    heartbeat_at: Mapped[datetime | None] = mapped_column(Timestamp)
    sent_at: Mapped[datetime | None] = mapped_column(Timestamp)
    """When the job reaper last re-sent the job's task (None: only the API sent it)."""
    worker: Mapped[str | None] = mapped_column(String(200))
    """``host:pid`` of the worker process that holds the lease."""
    created_at: Mapped[datetime] = mapped_column(Timestamp, default=utcnow, index=True)
    started_at: Mapped[datetime | None] = mapped_column(Timestamp)
    finished_at: Mapped[datetime | None] = mapped_column(Timestamp)


class Policy(Base):
    __tablename__ = "policies"

    name: Mapped[str] = mapped_column(String(200), primary_key=True)
    created_at: Mapped[datetime] = mapped_column(Timestamp, default=utcnow)


class PolicyVersion(Base):
    """An immutable trained policy; ``job_id`` is unique so a job creates at most one."""

    __tablename__ = "policy_versions"
    __table_args__ = (UniqueConstraint("policy_name", "version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    policy_name: Mapped[str] = mapped_column(ForeignKey("policies.name", ondelete="CASCADE"))
    version: Mapped[int] = mapped_column(Integer)
    job_id: Mapped[str | None] = mapped_column(String(32), unique=True)
    dataset_id: Mapped[str | None] = mapped_column(String(32), index=True)
    dataset_arrays_sha256: Mapped[str | None] = mapped_column(String(64))
    """The exact training data, kept in the store even if the dataset row is deleted."""
    algorithm: Mapped[str] = mapped_column(String(20))
    config: Mapped[dict[str, Any]] = mapped_column(JSON)
    observation_dim: Mapped[int] = mapped_column(Integer)
    action: Mapped[dict[str, Any]] = mapped_column(JSON)
    goal_dims: Mapped[list[Any]] = mapped_column(JSON, default=list)
    ensemble_size: Mapped[int] = mapped_column(Integer, default=1)
    env_id: Mapped[str | None] = mapped_column(String(100))
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    weights_sha256: Mapped[str] = mapped_column(String(64))
    config_sha256: Mapped[str] = mapped_column(String(64))
    reward_weights_sha256: Mapped[str | None] = mapped_column(String(64))
    """The learned reward's safetensors (AIRL/GAIL versions); None for the others."""
    reward_config_sha256: Mapped[str | None] = mapped_column(String(64))
    """The learned reward's JSON spec (``learning.irl.reward.RewardSpec``)."""
    description: Mapped[str | None] = mapped_column(Text)
    tags: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    """Free-form ``{key: value}`` labels (MLflow's model-version tags)."""
    created_at: Mapped[datetime] = mapped_column(Timestamp, default=utcnow)


class PolicyAlias(Base):
    __tablename__ = "policy_aliases"

    policy_name: Mapped[str] = mapped_column(
        ForeignKey("policies.name", ondelete="CASCADE"), primary_key=True
    )
    alias: Mapped[str] = mapped_column(String(64), primary_key=True)
    version: Mapped[int] = mapped_column(Integer)
    updated_at: Mapped[datetime] = mapped_column(Timestamp, default=utcnow)


class AliasChange(Base):
    """Append-only history of alias moves; written in the transaction that moves the alias."""

    __tablename__ = "alias_changes"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    policy_name: Mapped[str] = mapped_column(
        ForeignKey("policies.name", ondelete="CASCADE"), index=True
    )
    alias: Mapped[str] = mapped_column(String(64))
    version: Mapped[int | None] = mapped_column(Integer)
    """The version the alias points at after the change; None when it was deleted."""
    previous_version: Mapped[int | None] = mapped_column(Integer)
    changed_at: Mapped[datetime] = mapped_column(Timestamp, default=utcnow)
    key_name: Mapped[str | None] = mapped_column(String(200))
    """The name of the API key that made the change; None without authentication."""


class Evaluation(Base):
    __tablename__ = "evaluations"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    policy_version_id: Mapped[int] = mapped_column(
        ForeignKey("policy_versions.id", ondelete="CASCADE"), index=True
    )
    job_id: Mapped[str] = mapped_column(String(32), unique=True)
    env_id: Mapped[str] = mapped_column(String(100))
    episodes: Mapped[int] = mapped_column(Integer)
    seed: Mapped[int] = mapped_column(Integer)
    result: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(Timestamp, default=utcnow)


class ApiKeyRow(Base):
    """API keys kept in the database, stored as sha256 hashes only."""

    __tablename__ = "api_keys"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    key_sha256: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[str] = mapped_column(String(10))
    name: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(Timestamp, default=utcnow)
