"""The one rule for whether data (or a policy) fits an environment.

``check_fit`` is what every caller uses: dataset upload (``fit_demonstrations``), the
training, evaluation and collection requests (``app.services.envs.require_env``), and
BCO/DAgger before they act. Only the supported envs (``learning.envs.registry``) fit
anything, so a dataset for an env bcserve cannot roll out is refused at upload instead
of by every algorithm later. Every refusal is a ``DataError`` naming the field.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.data.formats import DataError
from learning.envs.registry import UnknownEnvError, describe_env


def check_fit(
    env_id: object,
    *,
    observation_dim: int,
    action: ActionSpec | None,
    images: Mapping[str, tuple[int, ...]] | None = None,
) -> ActionSpec:
    """The env's action spec once ``observation_dim`` (the state's size), ``action`` (None or
    type "none": observation-only) and ``images`` (camera -> (H, W, C); None: not checked)
    fit ``env_id``. Continuous bounds: the env's, or the data's where the env's box is
    unbounded. Discrete ``action.num_actions`` is the number of ids used."""
    if not isinstance(env_id, str):
        raise DataError("env_id", f"{env_id!r} is not a Gymnasium environment id like CartPole-v1")
    try:
        env = describe_env(env_id)
    except UnknownEnvError as exc:
        raise DataError("env_id", str(exc)) from None
    want = ActionSpec.from_dict(env["action"])
    env_dim = env["observation"]["dim"]
    if observation_dim != env_dim:
        detail = f"have {observation_dim} dims but {env_id} observations have {env_dim}"
        raise DataError("observations", detail)
    if images is not None:
        _check_cameras(env_id, images, {cam: tuple(shape) for cam, shape in env["images"].items()})
    if action is None or action.type == "none":
        return want
    if want.type == "discrete":
        n = int(want.num_actions or 0)
        if action.type != "discrete":
            detail = f"are {action.type} but {env_id} has {n} discrete actions; store integer action ids"
            raise DataError("actions", detail)
        used = int(action.num_actions or 0)
        if used > n:
            raise DataError("actions", f"hold action id {used - 1} but {env_id} has {n} (ids 0 to {n - 1})")
        return want
    if action.type != "continuous":
        detail = f"are {action.type} ids but {env_id} has continuous {want.dim}-dim actions; store floats"
        raise DataError("actions", detail)
    if action.dim != want.dim:
        raise DataError("actions", f"have {action.dim} dims but {env_id} actions have {want.dim}")
    return ActionSpec(
        "continuous", want.dim, None, _finite(want.low, action.low), _finite(want.high, action.high)
    )


def fit_demonstrations(demos: Demonstrations, env_id: object) -> ActionSpec:
    """``check_fit`` for demonstrations, judged by the action ids and sizes they hold."""
    spec, cameras = demos.action_spec, demos.image_shapes
    if demos.actions is None or spec.type == "none":
        return check_fit(env_id, observation_dim=demos.observation_dim, action=None, images=cameras)
    if spec.type == "discrete":
        used = int(demos.actions.max()) + 1 if len(demos.actions) else 0
        held = ActionSpec("discrete", 1, used)
    else:
        dim = demos.actions.reshape(len(demos.actions), -1).shape[1]
        held = ActionSpec("continuous", dim, None, spec.low, spec.high)
    return check_fit(env_id, observation_dim=demos.observation_dim, action=held, images=cameras)


def _check_cameras(
    env_id: str, have: Mapping[str, tuple[int, ...]], want: Mapping[str, tuple[int, ...]]
) -> None:
    """DataError naming the camera that the data has and the env lacks, or the reverse, or
    whose frame shape differs."""
    if not want and have:
        raise DataError(f"images_{next(iter(have))}", f"{env_id} has no cameras (a state env)")
    for cam, shape in have.items():
        if cam not in want:
            raise DataError(f"images_{cam}", f"{env_id} has no camera {cam!r} (cameras: {', '.join(want)})")
        if tuple(shape) != want[cam]:
            raise DataError(f"images_{cam}", f"frames are {tuple(shape)} but {env_id}'s are {want[cam]}")
    missing = [cam for cam in want if cam not in have]
    if missing:
        raise DataError("images", f"{env_id} observes camera {missing[0]!r}, which the data does not have")


def _finite(env: list[float] | None, data: list[float] | None) -> list[float] | None:
    """The env's bounds, falling back to the data's where the env's box is unbounded."""
    if env is None:
        return data
    if all(math.isfinite(v) for v in env):
        return [float(v) for v in env]
    if data is None:
        return None
    return [float(e) if math.isfinite(e) else d for e, d in zip(env, data, strict=True)]
