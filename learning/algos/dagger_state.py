"""DAgger's checkpoint: where a run stands after a finished iteration, so it resumes there.

One safetensors file (no pickle): the aggregated dataset that iteration trained on, as
arrays (camera frames as ``data.images.<cam>`` uint8); the iteration's policy (its own
safetensors bytes, as a uint8 array, with its JSON config in the metadata); the loop's
plain state (iteration, rollout returns, the kept result's figures) as JSON metadata; and
a fingerprint of the run's inputs, so a checkpoint only resumes the same run.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

import numpy as np
import safetensors.numpy
from safetensors import SafetensorError

from learning.algos.bc import TrainResult
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.serving.policy import Policy
from learning.tensor_files import safetensors_metadata
from learning.train.config import TrainConfig

FORMAT = "bcserve-dagger-checkpoint"
VERSION = "1"
ARRAYS = (
    "observations", "actions", "episode_ids", "rewards", "terminals", "truncations", "next_observations"
)


@dataclass(frozen=True)
class DaggerState:
    """The run after iteration ``iteration`` finished training."""

    iteration: int
    """The last finished iteration (0 = the plain BC on the demonstrations)."""
    dataset: Demonstrations
    """The aggregate that iteration trained on (the next one appends to it)."""
    result: TrainResult
    """That iteration's training result (its ``history`` is not kept)."""
    returns: list[float]
    """Mean return of the rollouts of iterations 1..iteration."""


def fingerprint(config: TrainConfig, demos: Demonstrations, env_id: str, options: dict[str, Any]) -> str:
    """SHA-256 of everything that decides a DAgger run: config, env, options, demonstrations."""
    h = hashlib.sha256(json.dumps([config.to_dict(), env_id, options], sort_keys=True).encode())
    for arr in (demos.observations, demos.actions, demos.episode_ids):
        h.update(np.ascontiguousarray(arr).tobytes())
    for cam in sorted(demos.images):
        h.update(cam.encode())
        h.update(np.ascontiguousarray(demos.images[cam]).data)
    return h.hexdigest()


def encode(state: DaggerState, fingerprint: str) -> bytes:
    arrays = {
        f"data.{name}": np.ascontiguousarray(getattr(state.dataset, name))
        for name in ARRAYS
        if getattr(state.dataset, name) is not None
    }
    arrays.update({f"data.images.{cam}": np.ascontiguousarray(f) for cam, f in state.dataset.images.items()})
    weights, policy_config = state.result.policy.to_files()
    arrays["policy.weights"] = np.frombuffer(weights, dtype=np.uint8)
    result = state.result
    plain = {
        "iteration": state.iteration,
        "returns": state.returns,
        "action_spec": state.dataset.action_spec.to_dict(),
        "policy_config": policy_config,
        "best_val_loss": result.best_val_loss,
        "best_epoch": result.best_epoch,
        "steps": result.steps,
        "notes": list(result.notes),
    }
    meta = {"format": FORMAT, "version": VERSION, "fingerprint": fingerprint, "state": json.dumps(plain)}
    return safetensors.numpy.save(arrays, metadata=meta)


def decode(data: bytes, fingerprint: str) -> DaggerState:
    """The state in ``encode`` output; ValueError unless it is one, written for ``fingerprint``."""
    meta = safetensors_metadata(data, "resume")
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise ValueError("resume: not a bcserve DAgger checkpoint of this version")
    if meta.get("fingerprint") != fingerprint:
        raise ValueError("resume: the checkpoint belongs to a different DAgger run")
    try:
        plain = json.loads(meta["state"])
        arrays = safetensors.numpy.load(bytes(data))
    except (KeyError, ValueError, SafetensorError) as e:
        raise ValueError(f"resume: the DAgger checkpoint is unreadable ({e})") from None
    columns = {name: arrays.get(f"data.{name}") for name in ARRAYS}
    prefix = "data.images."
    images = {key.removeprefix(prefix): a for key, a in arrays.items() if key.startswith(prefix)}
    dataset = Demonstrations(
        **columns,  # type: ignore[arg-type]
        action_spec=ActionSpec.from_dict(plain["action_spec"]),
        images=images,
    )
    policy = Policy.from_files(arrays["policy.weights"].tobytes(), plain["policy_config"])
    result = TrainResult(
        policy=policy,
        history=[],
        best_val_loss=plain["best_val_loss"],
        best_epoch=plain["best_epoch"],
        steps=plain["steps"],
        notes=tuple(plain["notes"]),
    )
    return DaggerState(plain["iteration"], dataset, result, list(plain["returns"]))


def resume_point(data: bytes) -> int:
    """The last finished iteration recorded in a DAgger checkpoint (no other check)."""
    return int(json.loads(safetensors_metadata(data, "resume")["state"])["iteration"])
