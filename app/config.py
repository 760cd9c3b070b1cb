"""Settings from ``BCSERVE_*`` environment variables, with embedded defaults under ./var."""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

Role = Literal["admin", "read"]


@dataclass(frozen=True)
class ApiKey:
    key: str
    role: Role


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Settings(BaseSettings):
    """Every setting the API, the worker and the CLI read. Empty means "derive from data_dir"."""

    model_config = SettingsConfigDict(env_prefix="BCSERVE_", extra="ignore")

    data_dir: Path = Path("./var")
    database_url: str = ""
    broker_url: str = ""
    result_backend_url: str = ""
    artifact_url: str = ""
    api_keys: str = Field(
        default="",
        description="Comma-separated KEY or KEY:admin / KEY:read. Empty: no auth, loopback only.",
    )
    host: str = "127.0.0.1"
    port: int = 8000
    max_upload_mb: float = 512.0
    min_free_mb: float = Field(default=64.0, ge=0)
    """Below this much free space on a volume bcserve writes to, uploads and new jobs are
    refused with 507 (an upload whose Content-Length would go below it too) and /readyz
    reports the store as degraded; 0 turns the floor off (a full disk is still a 507)."""
    max_predict_batch: int = 8192
    max_eval_episodes: int = 1000
    max_job_attempts: int = 3
    policy_cache_size: int = 32
    torch_threads: int = 1
    device: str = "auto"
    """Where training jobs run: ``auto`` (a CUDA device when the worker's torch sees one, else
    the CPU), ``cpu``, ``cuda`` or ``cuda:N``; an explicit CUDA device the worker does not have
    stops ``bcserve worker`` / ``bcserve up`` at start (and fails a training job that reaches
    such a worker anyway). Served policies always load and predict on the CPU."""
    job_visibility_timeout_s: int = 6 * 3600
    heartbeat_every_s: float = 5.0
    """A running job's heartbeat period (a thread in the worker, whatever the job does)."""
    stale_job_after_s: float = 30.0
    """A running job whose heartbeat is older than this has lost its worker: it is re-sent."""
    reap_every_s: float = 5.0
    """How often every worker's job reaper looks for stale running and unclaimed queued jobs."""
    queued_job_resend_after_s: float = 120.0
    """A queued job no worker claimed within this long is sent again (its message was lost)."""
    db_retry_s: float = 60.0
    """How long the worker retries its database writes through an outage before giving up."""
    checkpoint_every_s: float = 10.0
    sweep_orphans_after_s: float = 3600.0
    """At API start, temp files and unreferenced artifacts older than this are removed."""

    @field_validator("device")
    @classmethod
    def _device_setting(cls, value: str) -> str:
        kind, _, index = value.partition(":")
        if value in ("auto", "cpu", "cuda") or (kind == "cuda" and index.isdigit()):
            return value
        raise ValueError(f"must be auto, cpu, cuda or cuda:N, got {value!r}")

    @model_validator(mode="after")
    def _fill_defaults_and_refuse_unsafe(self) -> Settings:
        data = self.data_dir.resolve()
        if not self.database_url:
            self.database_url = f"sqlite:///{data / 'bcserve.db'}"
        if not self.broker_url:
            self.broker_url = f"sqla+sqlite:///{data / 'broker.db'}"
        if not self.result_backend_url:
            self.result_backend_url = f"db+sqlite:///{data / 'results.db'}"
        if not self.artifact_url:
            self.artifact_url = f"file://{data / 'artifacts'}"
        if not 0 < 2 * self.heartbeat_every_s <= self.stale_job_after_s:
            raise ValueError(
                f"BCSERVE_STALE_JOB_AFTER_S ({self.stale_job_after_s}) must be at least twice "
                f"BCSERVE_HEARTBEAT_EVERY_S ({self.heartbeat_every_s}), or live jobs look dead"
            )
        if not self.parsed_api_keys() and not is_loopback(self.host):
            raise ValueError(
                f"refusing to bind {self.host!r} without API keys: set BCSERVE_API_KEYS "
                "or bind a loopback address such as 127.0.0.1"
            )
        return self

    def parsed_api_keys(self) -> list[ApiKey]:
        keys = []
        for item in filter(None, (p.strip() for p in self.api_keys.split(","))):
            key, _, role = item.partition(":")
            role = role or "admin"
            if role not in ("admin", "read"):
                raise ValueError(f"BCSERVE_API_KEYS: role {role!r} must be 'admin' or 'read'")
            keys.append(ApiKey(key=key, role=role))  # type: ignore[arg-type]
        return keys

    @property
    def max_upload_bytes(self) -> int:
        return int(self.max_upload_mb * 1024 * 1024)

    def ensure_dirs(self) -> None:
        self.data_dir.mkdir(parents=True, exist_ok=True)


@lru_cache
def get_settings() -> Settings:
    return Settings()
