"""Environments: ``registry`` (the supported envs, their spaces and success rules),
``pixels`` (camera-observed MuJoCo envs, rendered headless), ``compatibility`` (whether
demonstrations fit an env), ``experts``, ``rollout`` (evaluate, collect), ``observed`` (what
a rollout shows its policy at one step),
``chunk_execution`` (how rollouts execute action chunks), ``demonstrators`` (human-like
bimodal and pausing demonstrators built from the experts) and ``interactive`` (what the
algorithms that act in an env share).
"""

from learning.envs import pixels as _pixels  # noqa: F401  first: picks MUJOCO_GL before MuJoCo loads
