"""Environment checks shared by training, evaluation and collection requests."""

from __future__ import annotations

from typing import Any

from app.errors import InvalidInput
from learning.data.demonstrations import ActionSpec
from learning.data.formats import DataError
from learning.envs.compatibility import check_fit
from learning.envs.experts import has_expert
from learning.envs.registry import UnknownEnvError, describe_env


def require_env(
    env_id: str,
    *,
    observation_dim: int | None = None,
    action: dict[str, Any] | None = None,
    images: dict[str, list[int]] | None = None,
) -> dict:
    """The env's description; 422 when it is unknown or the data/policy does not fit it
    (``learning.envs.compatibility.check_fit``, the one rule; ``images`` None: cameras unchecked)."""
    try:
        env = describe_env(env_id)
        if observation_dim is not None:
            fits = None if action is None else ActionSpec.from_dict(action)
            cameras = None if images is None else {cam: tuple(shape) for cam, shape in images.items()}
            check_fit(env_id, observation_dim=observation_dim, action=fits, images=cameras)
    except (UnknownEnvError, DataError) as exc:
        detail = str(exc)
        if isinstance(exc, DataError):
            detail = f"{env_id}: the data/policy does not fit it ({exc})"
        raise InvalidInput(detail, errors=[{"loc": ["body", "env_id"], "msg": str(exc)}]) from None
    return env


def require_expert(env_id: str | None) -> None:
    if not env_id or not has_expert(env_id):
        raise InvalidInput(
            f"{env_id or 'no env'} has no built-in expert; see GET /v1/envs for those that do",
            errors=[{"loc": ["body", "env_id"], "msg": "needs a built-in expert"}],
        )
