"""A policy version's files as downloads: its weights, JSON config, an ONNX export of the served
policy, its learned reward (safetensors with the spec in its metadata, or the spec)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from app.db.models import PolicyVersion
from app.errors import InvalidInput
from app.services.policies import PolicyCache
from app.services.rewards import require_reward, with_config
from app.storage import ArtifactStore
from learning.serving.export import to_onnx

OCTETS = "application/octet-stream"


@dataclass(frozen=True)
class Download:
    content: bytes
    media_type: str
    filename: str | None = None
    """Sent as an attachment under this name; None: shown inline (JSON)."""


def version_artifact(
    *, store: ArtifactStore, policies: PolicyCache, row: PolicyVersion,
    format: Literal["safetensors", "onnx", "config"],
) -> Download:
    """The weights, the config, or an ONNX export (InvalidInput for a family that does not export)."""
    stem = f"{row.policy_name}-v{row.version}"
    if format == "config":
        return Download(store.read_bytes(row.config_sha256), "application/json")
    if format == "safetensors":
        return Download(store.read_bytes(row.weights_sha256), OCTETS, f"{stem}.safetensors")
    policy = policies.get(row)
    if not policy.model.exports_onnx:
        problem = f"policy_type {policy.spec.policy_type} is offered as safetensors only (no ONNX export)"
        raise InvalidInput(problem, errors=[{"loc": ["query", "format"], "msg": problem}])
    return Download(to_onnx(policy), OCTETS, f"{stem}.onnx")


def reward_download(
    *, store: ArtifactStore, row: PolicyVersion, format: Literal["safetensors", "json"]
) -> Download:
    """The version's learned reward (NotFound without one): one safetensors file whose metadata
    carries the JSON spec under ``bcserve_reward_config`` (``LearnedReward.from_files``), or the spec."""
    require_reward(row)
    assert row.reward_weights_sha256 and row.reward_config_sha256
    config = store.read_bytes(row.reward_config_sha256)
    if format == "json":
        return Download(config, "application/json")
    weights = with_config(store.read_bytes(row.reward_weights_sha256), config.decode())
    return Download(weights, OCTETS, f"{row.policy_name}-v{row.version}-reward.safetensors")
