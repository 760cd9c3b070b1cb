"""What the algorithms that learn by acting in an env (``bco``, ``dagger``) share.

Both start from demonstrations for a Gymnasium env id, check them against the env, and
grow a dataset with the episodes they roll out.
"""

from __future__ import annotations

import numpy as np

from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.envs.compatibility import fit_demonstrations


def check_demonstrations(demos: Demonstrations, env_id: str) -> ActionSpec:
    """The env's action spec, once the demonstrations are not empty and fit the env
    (``learning.envs.compatibility``: the one rule)."""
    if demos.num_transitions == 0:
        raise ValueError("observations: the demonstrations are empty")
    return fit_demonstrations(demos, env_id)


def aggregate(dataset: Demonstrations, new: Demonstrations) -> Demonstrations:
    """``new``'s episodes appended after ``dataset``'s, their ids continuing its numbering.

    Optional arrays (rewards, end flags, next observations) survive only where both have them.
    Camera frames are joined camera by camera; both must have the same cameras (ValueError).
    """

    def joined(a: np.ndarray | None, b: np.ndarray | None) -> np.ndarray | None:
        return None if a is None or b is None else np.concatenate([a, b])

    assert dataset.actions is not None and new.actions is not None
    if dataset.image_shapes != new.image_shapes:
        raise ValueError(f"images: cannot join cameras {dataset.image_shapes} and {new.image_shapes}")
    return Demonstrations(
        observations=np.concatenate([dataset.observations, new.observations]),  # (T + N, obs_dim)
        actions=np.concatenate([dataset.actions, new.actions.astype(dataset.actions.dtype)]),
        episode_ids=np.concatenate([dataset.episode_ids, new.episode_ids + dataset.num_episodes]),
        rewards=joined(dataset.rewards, new.rewards),
        terminals=joined(dataset.terminals, new.terminals),
        truncations=joined(dataset.truncations, new.truncations),
        next_observations=joined(dataset.next_observations, new.next_observations),
        action_spec=dataset.action_spec,
        images={cam: np.concatenate([frames, new.images[cam]]) for cam, frames in dataset.images.items()},
    )
