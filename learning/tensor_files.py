"""safetensors files in and out, checked: what policies, checkpoints and DAgger state share."""

from __future__ import annotations

import json
import struct

import safetensors.torch
import torch
from safetensors import SafetensorError


def load_safetensors(data: bytes, what: str) -> dict[str, torch.Tensor]:
    """safetensors bytes -> tensors; anything unreadable is a ValueError."""
    try:
        return safetensors.torch.load(bytes(data))
    except (SafetensorError, ValueError, TypeError, RuntimeError, OverflowError) as e:
        raise ValueError(f"{what}: not a readable safetensors file ({e})") from None


def safetensors_metadata(data: bytes, what: str) -> dict[str, str]:
    """The ``__metadata__`` of safetensors bytes (the header is 8-byte length + JSON)."""
    try:
        (n,) = struct.unpack("<Q", bytes(data[:8]))
        header = json.loads(bytes(data[8 : 8 + n]))
        meta = header.get("__metadata__") or {}
        if not isinstance(meta, dict):
            raise ValueError("metadata is not an object")
        return meta
    except (struct.error, ValueError, AttributeError) as e:
        raise ValueError(f"{what}: not a readable safetensors file ({e})") from None


def load_state(module: torch.nn.Module, tensors: dict[str, torch.Tensor], what: str) -> None:
    """Copy tensors into ``module``'s state, insisting on the same names, shapes and finiteness."""
    state = module.state_dict()
    missing, unexpected = sorted(set(state) - set(tensors)), sorted(set(tensors) - set(state))
    if missing or unexpected:
        raise ValueError(
            f"{what}: tensors do not match the config (missing {missing}, unexpected {unexpected})"
        )
    for name, target in state.items():
        t = tensors[name]
        if t.shape != target.shape or t.dtype != target.dtype:
            raise ValueError(
                f"{what}: {name} is {t.dtype}{list(t.shape)}, expected {target.dtype}{list(target.shape)}"
            )
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise ValueError(f"{what}: {name} contains NaN or Inf")
        if not t.is_floating_point() and not torch.equal(t, target):
            raise ValueError(f"{what}: {name} does not match the config")
    with torch.no_grad():
        for name, target in state.items():
            target.copy_(tensors[name])
