"""The types every room of the learning core shares, below the families that use them.

``PolicySpec`` (what rebuilds a policy's network; its JSON is the artifact's config) and
``TrainingTerms`` (the training options a model reads) live here, so that the families,
data preparation, the loop and serving all import them and imports run one way:
``spec`` <- ``models`` <- ``train`` / ``serving``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any, Protocol

from learning.data.demonstrations import ActionSpec

FORMAT = "bcserve-policy"
FORMAT_VERSION = 3
"""2 added ``policy_type`` and ``options`` (and nests the normaliser's tensors under
``normalizer.``); 3 added ``images`` and ``image_encoder``. Version-1 artifacts load as
``mlp`` policies; versions 1 and 2 as state-only ones."""
READABLE_VERSIONS = (1, 2, 3)
ACTIVATIONS: tuple[str, ...] = ("relu", "tanh", "elu")
"""Hidden-layer non-linearities."""
MAX_ENSEMBLE_SIZE = 64
DEFAULT_POLICY_TYPE = "mlp"
IMAGE_ENCODERS: tuple[str, ...] = ("conv", "resnet18")
"""Per-camera image encoders (``learning.models.vision``)."""
CAMERA_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
MAX_IMAGE_SIDE = 512


class TrainingTerms(Protocol):
    """What a family's model reads of the training config while training (``TrainConfig``
    has these fields; a served model gets None)."""

    @property
    def dropout(self) -> float: ...

    @property
    def action_reg_coef(self) -> float: ...


@dataclass(frozen=True)
class PolicySpec:
    """Everything needed to rebuild a policy's network; its JSON is the artifact's config file."""

    observation_dim: int
    """Length of the raw state vector the policy takes (0: cameras only)."""
    action: ActionSpec
    """Kind, size and bounds of the actions it returns."""
    hidden_dims: tuple[int, ...]
    """Hidden-layer widths of every member."""
    activation: str = "relu"
    """Hidden-layer non-linearity."""
    ensemble_size: int = 1
    """Number of members."""
    goal_dims: tuple[int, ...] = ()
    """Observation indices that formed the goal in training; non-empty = goal-conditioned."""
    observation_mask: tuple[int, ...] = ()
    """Observation indices the network ignores."""
    bound_actions: bool = False
    """Continuous actions are tanh-squashed into [action.low, action.high]."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Free-form JSON stored alongside (e.g. the training config); not used for prediction."""
    policy_type: str = DEFAULT_POLICY_TYPE
    """The policy family (``learning.models.registry``)."""
    options: dict[str, Any] = field(default_factory=dict)
    """The family's options (its ``FamilyConfig.to_dict()``)."""
    images: dict[str, tuple[int, int, int]] = field(default_factory=dict)
    """Cameras the policy sees: name -> (H, W, C) of its uint8 frames; {} for state only."""
    image_encoder: str = "conv"
    """The per-camera encoder (``learning.models.vision``); unused without cameras."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "policy_type": self.policy_type,
            "options": self.options,
            "observation_dim": self.observation_dim,
            "images": {cam: list(shape) for cam, shape in self.images.items()},
            "image_encoder": self.image_encoder,
            "action": self.action.to_dict(),
            "goal_dims": list(self.goal_dims),
            "observation_mask": list(self.observation_mask),
            "hidden_dims": list(self.hidden_dims),
            "activation": self.activation,
            "bound_actions": self.bound_actions,
            "ensemble_size": self.ensemble_size,
            "extra": self.extra,
        }

    @classmethod
    def from_dict(cls, d: Any) -> PolicySpec:
        """Parse and check a config dict's structure; any problem is a ValueError saying which
        field. The family's options are checked by ``learning.models.registry.spec_from_dict``."""
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise ValueError(f"policy config: not a {FORMAT} config")
        version = d.get("format_version")
        if version not in READABLE_VERSIONS:
            raise ValueError(
                f"policy config: format_version {version!r} is not supported "
                f"(readable: {', '.join(map(str, READABLE_VERSIONS))})"
            )
        try:
            images = _images(d.get("images") or {}) if version >= 3 else {}
            spec = cls(
                observation_dim=_int(d["observation_dim"], "observation_dim", 0 if images else 1),
                action=ActionSpec.from_dict(d["action"]),
                hidden_dims=tuple(_int(v, "hidden_dims", 1) for v in d["hidden_dims"]),
                activation=d["activation"],
                ensemble_size=_int(d["ensemble_size"], "ensemble_size", 1, MAX_ENSEMBLE_SIZE),
                goal_dims=tuple(_int(v, "goal_dims", 0) for v in d["goal_dims"]),
                observation_mask=tuple(_int(v, "observation_mask", 0) for v in d["observation_mask"]),
                bound_actions=bool(d["bound_actions"]),
                extra=dict(d.get("extra") or {}),
                policy_type=DEFAULT_POLICY_TYPE if version == 1 else d["policy_type"],
                options={} if version == 1 else dict(d["options"]),
                images=images,
                image_encoder=d.get("image_encoder", "conv") if version >= 3 else "conv",
            )
        except (KeyError, TypeError, AttributeError) as e:
            raise ValueError(f"policy config: missing or malformed field ({e!r})") from None
        if spec.activation not in ACTIVATIONS:
            raise ValueError(f"policy config: activation {spec.activation!r} is not supported")
        if spec.image_encoder not in IMAGE_ENCODERS:
            raise ValueError(f"policy config: image_encoder {spec.image_encoder!r} is not supported")
        if any(i >= spec.observation_dim for i in spec.goal_dims + spec.observation_mask):
            raise ValueError("policy config: goal_dims/observation_mask exceed observation_dim")
        if spec.action.type == "discrete" and not (spec.action.num_actions or 0) >= 1:
            raise ValueError("policy config: discrete action without num_actions")
        if spec.action.type == "continuous" and spec.action.dim < 1:
            raise ValueError("policy config: continuous action without dim")
        return spec


def check_image_shape(name: str, shape: Any) -> tuple[int, int, int]:
    """(H, W, C) with C 1 or 3 and sides in [1, MAX_IMAGE_SIDE]; ValueError naming ``name``."""
    if not isinstance(shape, list | tuple) or len(shape) != 3 or not all(_is_int(v) for v in shape):
        raise ValueError(f"{name}: must be [H, W, C], got {shape!r}")
    h, w, c = (int(v) for v in shape)
    if not (1 <= h <= MAX_IMAGE_SIDE and 1 <= w <= MAX_IMAGE_SIDE) or c not in (1, 3):
        raise ValueError(f"{name}: must be [H, W, C], sides 1..{MAX_IMAGE_SIDE}, C 1 or 3, got {shape!r}")
    return h, w, c


def check_camera_name(name: Any) -> str:
    if not isinstance(name, str) or not CAMERA_NAME.fullmatch(name):
        raise ValueError(f"images: camera name {name!r} must match {CAMERA_NAME.pattern}")
    return name


def _images(d: Any) -> dict[str, tuple[int, int, int]]:
    if not isinstance(d, dict):
        raise ValueError("policy config: images must be an object of camera -> [H, W, C]")
    return {check_camera_name(cam): check_image_shape(f"images.{cam}", s) for cam, s in sorted(d.items())}


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _int(v: Any, name: str, low: int, high: int | None = None) -> int:
    if not _is_int(v) or v < low or (high is not None and v > high):
        raise ValueError(f"policy config: {name} has an invalid value {v!r}")
    return v
