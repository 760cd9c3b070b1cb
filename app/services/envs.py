"""Environment checks shared by training, evaluation and collection requests."""

from __future__ import annotations

from typing import Any

from app.errors import InvalidInput
from learning.envs.experts import has_expert
from learning.envs.registry import UnknownEnvError, describe_env


def require_env(
    env_id: str, *, observation_dim: int | None = None, action: dict[str, Any] | None = None
) -> dict:
    """The env's description; 422 when it is unknown or its spaces do not match."""
    try:
        env = describe_env(env_id)
    except UnknownEnvError as exc:
        raise InvalidInput(str(exc), errors=[{"loc": ["body", "env_id"], "msg": str(exc)}]) from None
    if observation_dim is not None and env["observation"]["dim"] != observation_dim:
        raise InvalidInput(
            f"{env_id} observations have {env['observation']['dim']} dimensions, "
            f"the data/policy has {observation_dim}",
            errors=[{"loc": ["body", "env_id"], "msg": "observation dimension mismatch"}],
        )
    if action is not None:
        want, have = env["action"], action
        if (
            want["type"] != have["type"]
            or (want["type"] == "continuous" and want["dim"] != have["dim"])
            or (want["type"] == "discrete" and (have.get("num_actions") or 0) > want["num_actions"])
        ):
            raise InvalidInput(
                f"{env_id} takes {want['type']} actions ({_shape(want)}), "
                f"the data/policy has {have['type']} actions ({_shape(have)})",
                errors=[{"loc": ["body", "env_id"], "msg": "action space mismatch"}],
            )
    return env


def _shape(action: dict[str, Any]) -> str:
    if action["type"] == "discrete":
        return f"{action.get('num_actions')} choices"
    return f"dim {action.get('dim')}"


def require_expert(env_id: str | None) -> None:
    if not env_id or not has_expert(env_id):
        raise InvalidInput(
            f"{env_id or 'no env'} has no built-in expert; see GET /v1/envs for those that do",
            errors=[{"loc": ["body", "env_id"], "msg": "needs a built-in expert"}],
        )
