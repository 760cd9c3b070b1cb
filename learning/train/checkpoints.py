"""The file format of ``train_bc`` checkpoints (``TrainState.to_bytes``, ``resume``).

A checkpoint is one safetensors file: the trainer's tensors (weights, best weights, AdamW
moments and step, RNG state) plus JSON metadata holding the loop's plain state and the
fingerprint of the config and data it belongs to, so it resumes only the same training.
Which tensors and state a trainer saves is the trainer's business (``learning.algos.bc``).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from typing import Any

import numpy as np
import safetensors.torch
from torch import Tensor

from learning.data.demonstrations import Demonstrations
from learning.tensor_files import load_safetensors, safetensors_metadata
from learning.train.config import TrainConfig

CHECKPOINT_FORMAT = "bcserve-train-checkpoint"
CHECKPOINT_VERSION = 1


def training_fingerprint(config: TrainConfig, demos: Demonstrations, goal_dims: Sequence[int]) -> str:
    """SHA-256 of the config, the goal dims and the demonstrations' arrays (frames included)."""
    h = hashlib.sha256(json.dumps([config.to_dict(), list(goal_dims)], sort_keys=True).encode())
    for arr in (demos.observations, demos.actions, demos.episode_ids):
        h.update(np.ascontiguousarray(arr).tobytes())
    for cam in sorted(demos.images):
        h.update(cam.encode())
        h.update(np.ascontiguousarray(demos.images[cam]).data)
    return h.hexdigest()


def encode(tensors: dict[str, Tensor], state: dict[str, Any], fingerprint: str) -> bytes:
    """Checkpoint bytes of ``tensors`` and the JSON-serialisable ``state``."""
    state = {**state, "fingerprint": fingerprint}
    meta = {"format": CHECKPOINT_FORMAT, "version": str(CHECKPOINT_VERSION), "state": json.dumps(state)}
    return safetensors.torch.save(tensors, metadata=meta)


def decode(data: bytes, fingerprint: str) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """(tensors, state) of a checkpoint; ValueError unless it is one of this format and version
    written for ``fingerprint``."""
    meta = safetensors_metadata(data, "resume")
    if meta.get("format") != CHECKPOINT_FORMAT or meta.get("version") != str(CHECKPOINT_VERSION):
        raise ValueError("resume: not a bcserve training checkpoint of this version")
    try:
        state = json.loads(meta["state"])
    except (KeyError, ValueError):
        raise ValueError("resume: checkpoint metadata is unreadable") from None
    if state.get("fingerprint") != fingerprint:
        raise ValueError("resume: the checkpoint belongs to a different config or dataset")
    return load_safetensors(data, "resume"), state
