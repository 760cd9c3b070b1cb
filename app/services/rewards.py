"""Learned rewards (AIRL/GAIL versions): stored with their policy version, summarised, loaded,
cached, downloaded and scored (``GET .../reward``, ``POST /v1/rewards``, ``rl`` jobs)."""

from __future__ import annotations

import json
import struct
import threading
from collections import OrderedDict
from typing import Any

import numpy as np

from app.db.models import PolicyVersion
from app.errors import InvalidInput, NotFound, ServiceError
from app.storage import ArtifactNotFound, ArtifactStore
from learning.irl.reward import LearnedReward, RewardSpec

CONFIG_METADATA_KEY = "bcserve_reward_config"
"""The safetensors metadata key a downloaded reward carries its JSON spec under."""


class NoReward(NotFound):
    title = "No learned reward"


class RewardUnavailable(ServiceError):
    status, title = 503, "Reward unavailable"


def reward_files(store: ArtifactStore, reward: LearnedReward | None) -> dict[str, str | None]:
    """Store a reward's files; the PolicyVersion columns naming them (None without a reward)."""
    if reward is None:
        return {"reward_weights_sha256": None, "reward_config_sha256": None}
    weights, config_json = reward.to_files()
    return {
        "reward_weights_sha256": store.put_bytes(weights),
        "reward_config_sha256": store.put_bytes(config_json.encode()),
    }


def require_reward(version: PolicyVersion) -> None:
    """NoReward (404) naming the version when it carries no learned reward."""
    if version.reward_weights_sha256 is None or version.reward_config_sha256 is None:
        raise NoReward(
            f"policy {version.policy_name!r} version {version.version} has no learned reward "
            f"(algorithm {version.algorithm}; airl and gail versions have one)"
        )


_SUMMARIES: dict[str, dict[str, Any]] = {}
"""Summaries by config sha256: a stored config never changes."""


def reward_summary(store: ArtifactStore | None, version: PolicyVersion) -> dict[str, Any] | None:
    """The version's ``reward`` field: None without one; its spec's main fields (``kind`` None
    when the stored spec cannot be read)."""
    sha = version.reward_config_sha256
    if sha is None or version.reward_weights_sha256 is None:
        return None
    if sha in _SUMMARIES:
        return _SUMMARIES[sha]
    unreadable = {"kind": None, "state_only": None, "observation_dim": None, "action": None,
                  "env_id": None, "shaped": None}
    if store is None:
        return unreadable
    try:
        spec = json.loads(store.read_bytes(sha))
        summary = {
            "kind": str(spec["kind"]),
            "state_only": bool(spec["state_only"]),
            "observation_dim": int(spec["observation_dim"]),
            "action": dict(spec["action"]),
            "env_id": spec.get("env_id"),
            "shaped": spec["kind"] == "airl",
        }
    except (ArtifactNotFound, ValueError, TypeError, KeyError, AttributeError):
        return unreadable
    if len(_SUMMARIES) < 100_000:
        _SUMMARIES[sha] = summary
    return summary


def load_reward(store: ArtifactStore, version: PolicyVersion) -> LearnedReward:
    """The version's learned reward; NoReward without one, RewardUnavailable (503) when its
    files are missing or cannot be read."""
    require_reward(version)
    assert version.reward_weights_sha256 and version.reward_config_sha256
    where = f"the learned reward of policy {version.policy_name!r} version {version.version}"
    try:
        weights = store.read_bytes(version.reward_weights_sha256)
        config = store.read_bytes(version.reward_config_sha256).decode()
        return LearnedReward.from_files(weights, config)
    except ArtifactNotFound:
        raise RewardUnavailable(f"{where} is missing from the store") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise RewardUnavailable(f"{where} is corrupted: {exc}") from None


def training_reward_spec(store: ArtifactStore, version: PolicyVersion) -> RewardSpec:
    """The spec of the reward a job will train on (``rl``): 422 at ``body.reward`` when the
    version carries none, RewardUnavailable when its spec cannot be read."""
    try:
        require_reward(version)
    except NoReward as exc:
        errors = [{"loc": ["body", "reward"], "msg": "no learned reward"}]
        raise InvalidInput(exc.detail, errors=errors) from None
    assert version.reward_config_sha256
    where = f"the learned reward of policy {version.policy_name!r} version {version.version}"
    try:
        return RewardSpec.from_dict(json.loads(store.read_bytes(version.reward_config_sha256)))
    except ArtifactNotFound:
        raise RewardUnavailable(f"{where} is missing from the store") from None
    except (ValueError, TypeError, AttributeError) as exc:
        raise RewardUnavailable(f"{where} is corrupted: {exc}") from None


class RewardCache:
    """Loaded rewards by version id (versions are immutable), least recently used first out."""

    def __init__(self, store: ArtifactStore, capacity: int) -> None:
        self.store, self.capacity = store, max(capacity, 1)
        self._items: OrderedDict[int, LearnedReward] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, version: PolicyVersion) -> LearnedReward:
        with self._lock:
            if version.id in self._items:
                self._items.move_to_end(version.id)
                return self._items[version.id]
        reward = load_reward(self.store, version)
        with self._lock:
            self._items[version.id] = reward
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)
        return reward

    def __len__(self) -> int:
        return len(self._items)


def with_config(weights: bytes, config_json: str) -> bytes:
    """The safetensors ``weights`` with the JSON spec added to their metadata (under
    ``CONFIG_METADATA_KEY``): one self-contained file; the tensors' bytes are unchanged."""
    (size,) = struct.unpack("<Q", weights[:8])
    header = json.loads(weights[8 : 8 + size])
    header["__metadata__"] = {**(header.get("__metadata__") or {}), CONFIG_METADATA_KEY: config_json}
    encoded = json.dumps(header, separators=(",", ":")).encode()
    encoded += b" " * (-len(encoded) % 8)  # keep the tensor data 8-byte aligned
    return struct.pack("<Q", len(encoded)) + encoded + weights[8 + size :]


def _checked_rows(
    name: str, rows: list[list[float]] | None, width: int, count: int | None
) -> np.ndarray | None:
    """``rows`` as (N, width) float32; 422 naming the field and the first bad row."""
    if rows is None:
        return None
    if count is not None and len(rows) != count:
        raise _bad(name, None, f"got {len(rows)} rows for {count} observations (one per row)")
    for i, row in enumerate(rows):
        if len(row) != width:
            raise _bad(name, i, f"expected {width} numbers, got {len(row)}")
    with np.errstate(over="ignore"):  # beyond float32: inf, refused below
        array = np.asarray(rows, dtype=np.float32).reshape(len(rows), width)
    bad = np.flatnonzero(~np.isfinite(array).all(axis=1))
    if len(bad):
        raise _bad(name, int(bad[0]), "contains NaN or Inf (or a number beyond float32)")
    return array


def _bad(name: str, row: int | None, problem: str) -> InvalidInput:
    where = name if row is None else f"{name}[{row}]"
    loc = ["body", name] if row is None else ["body", name, row]
    return InvalidInput(f"{where}: {problem}", errors=[{"loc": loc, "msg": problem}])


def score_rows(
    reward: LearnedReward,
    observations: list[list[float]],
    actions: list[list[float]] | None = None,
    next_observations: list[list[float]] | None = None,
) -> dict[str, np.ndarray]:
    """``reward.score`` of request rows, each field checked first (422 naming field and row)."""
    spec = reward.spec
    if not observations:
        raise _bad("observations", None, "send at least one row")
    obs = _checked_rows("observations", observations, spec.observation_dim, None)
    n = len(observations)
    if actions is None and spec.needs_actions:
        raise _bad("actions", None, f"this {spec.kind} reward depends on actions; send one per row")
    act = _checked_rows("actions", actions, spec.action.dim, n)
    nxt = _checked_rows("next_observations", next_observations, spec.observation_dim, n)
    try:
        return reward.score(obs, act, nxt)
    except ValueError as exc:  # the core's own checks, should one above miss
        raise InvalidInput(str(exc)) from None
