"""Pixel environments: MuJoCo tasks seen through cameras, rendered headless.

Observation convention, the same for every pixel env: a ``gymnasium.spaces.Dict``

    {"state": Box(-inf, inf, (state_dim,), float32),           # state_dim may be 0
     "images": Dict({camera: Box(0, 255, (H, W, 3), uint8)})}

and ``info[PRIVILEGED]``, at reset and after every step, holds the underlying env's full
observation ((P,) float64): what the built-in experts act on and the success rules read,
never shown to a policy. Rewards, termination and time limits are the underlying env's.

- ``bcserve/ReacherPixels-v0``: Reacher-v5; state = the arm (cos q1, cos q2, sin q1, sin q2,
  qdot1, qdot2); camera ``top``, 64 x 64 RGB from straight above with the whole arena
  (walls at +-0.3 m) in view. The target is only in the picture, drawn larger (2 cm radius:
  the success distance) and pure red so it spans ~12 pixels; its size is a rendering change
  only (the target has no collision and never moves within an episode).
- ``bcserve/InvertedPendulumPixels-v0``: InvertedPendulum-v5; no state; camera ``side``,
  64 x 64 RGB along the y axis, the whole rail (+-1 m) and the pole in view. Its expert's
  demonstrations are collected under executed-action noise (``demonstration_noise`` 0.5, DART:
  ``learning.envs.experts.NoisyDemonstrations``): the clean LQR holds the pole so still that
  its frames never show a recovery.

Frames come from ``mujoco.Renderer`` on a copy of the env's model (so visual changes leave
the physics alone), rendered at twice the size without MSAA and averaged 2 x 2: the same
anti-aliasing as 4x MSAA at under half its cost with Mesa's software EGL (1.3 vs 3.0 ms a
64 x 64 frame on this machine). The envs of one thread share one renderer per task. A
process forked after its parent rendered cannot render (a RuntimeError, not a hang).
``MUJOCO_GL`` defaults to ``egl``, or ``osmesa`` where no libEGL is installed; it is set
here, before MuJoCo is first imported (``learning.envs`` imports this module first).
"""

from __future__ import annotations

import copy
import ctypes.util
import os
import threading

if "MUJOCO_GL" not in os.environ:  # read by mujoco at import: set before anything imports it
    os.environ["MUJOCO_GL"] = "egl" if ctypes.util.find_library("EGL") else "osmesa"

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

PRIVILEGED = "privileged_observation"
"""``info`` key of the underlying env's full observation."""
SUPERSAMPLE = 2
"""Frames render at this multiple of their size and are box-averaged down (anti-aliasing;
``_downsampled`` is written for 2)."""


@dataclass(frozen=True)
class Camera:
    """A fixed free camera (``mujoco.MjvCamera``): where it looks from."""

    lookat: tuple[float, float, float]
    distance: float
    azimuth: float
    elevation: float
    height: int = 64
    width: int = 64

    def mjv(self) -> mujoco.MjvCamera:
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = self.lookat
        cam.distance, cam.azimuth, cam.elevation = self.distance, self.azimuth, self.elevation
        return cam


@dataclass(frozen=True)
class PixelTask:
    """One pixel env: its underlying env, the state it shows and its cameras."""

    env_id: str
    base_id: str
    state_indices: tuple[int, ...]
    """Entries of the underlying observation that form the state (empty: no state)."""
    cameras: dict[str, Camera]
    restyle: Callable[[mujoco.MjModel], None] = field(default=lambda model: None)
    """Visual-only changes to the rendering copy of the model."""
    demonstration_noise: float = 0.0
    """Std of the noise on the executed actions when the built-in expert's demonstrations are
    collected (``learning.envs.experts.NoisyDemonstrations``: DART); 0: none. The pendulum's
    0.5 (1/12 of its action range) is about the most its LQR takes: 30 of 30 InvertedPendulum-v5
    episodes still balanced 1000 steps, the pole angle spread 0.047 rad (0.0005 without noise),
    at 0.6 5 of 30 fell. act with history 1 (5 such episodes, 1500 steps of 64) scored a mean
    return of 826 of 1000 on 5 evaluation episodes at 0.5, 133 at 0.3 and 25 without noise."""


def _bright(model: mujoco.MjModel) -> None:
    """A brighter headlight without glare, and spheres and capsules of 16 x 8 facets instead
    of 28 x 16 (0.5 vs 0.8 ms a ReacherPixels frame; 64 x 64 frames differ by 0.16 on average)."""
    model.vis.headlight.ambient[:] = 0.4
    model.vis.headlight.diffuse[:] = 0.6
    model.vis.headlight.specular[:] = 0.0
    model.vis.quality.numslices = 16
    model.vis.quality.numstacks = 8


def _reacher_style(model: mujoco.MjModel) -> None:
    _bright(model)
    target = model.geom("target").id
    model.geom_size[target, 0] = 0.02
    model.geom_rgba[target] = (1.0, 0.0, 0.0, 1.0)


PIXEL_TASKS: dict[str, PixelTask] = {
    task.env_id: task
    for task in (
        PixelTask(
            "bcserve/ReacherPixels-v0",
            "Reacher-v5",
            state_indices=(0, 1, 2, 3, 6, 7),
            cameras={"top": Camera(lookat=(0.0, 0.0, 0.0), distance=0.8, azimuth=90.0, elevation=-90.0)},
            restyle=_reacher_style,
        ),
        PixelTask(
            "bcserve/InvertedPendulumPixels-v0",
            "InvertedPendulum-v5",
            state_indices=(),
            cameras={"side": Camera(lookat=(0.0, 0.0, 0.25), distance=2.8, azimuth=90.0, elevation=0.0)},
            restyle=_bright,
            demonstration_noise=0.5,
        ),
    )
}
"""Every pixel env, by id."""


def is_pixel_env(env_id: str) -> bool:
    return env_id in PIXEL_TASKS


class _Rig:
    """A renderer on a restyled copy of one task's model, with its cameras and frame buffer."""

    def __init__(self, task: PixelTask, model: mujoco.MjModel) -> None:
        global _rendering_pid
        _check_headless()
        _check_not_forked()
        sizes = {(c.height, c.width) for c in task.cameras.values()}
        if len(sizes) != 1:
            raise ValueError(f"{task.env_id}: the cameras of one env share one frame size")
        ((height, width),) = sizes
        self.view = copy.copy(model)  # a deep copy: restyling it leaves the physics alone
        task.restyle(self.view)
        self.view.vis.quality.offsamples = 0
        self.view.vis.global_.offheight = SUPERSAMPLE * height
        self.view.vis.global_.offwidth = SUPERSAMPLE * width
        self.renderer = mujoco.Renderer(self.view, SUPERSAMPLE * height, SUPERSAMPLE * width)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
            self.renderer.scene.flags[flag] = 0
        self.cameras = {name: cam.mjv() for name, cam in task.cameras.items()}
        self.buffer = np.empty((SUPERSAMPLE * height, SUPERSAMPLE * width, 3), dtype=np.uint8)
        _rendering_pid = os.getpid()

    def frames(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """Every camera's view of ``data``, {camera: (H, W, 3) uint8} (new arrays)."""
        _check_not_forked()
        frames = {}
        for name, cam in self.cameras.items():
            self.renderer.update_scene(data, camera=cam)
            frames[name] = _downsampled(self.renderer.render(out=self.buffer))
        return frames


def _downsampled(big: np.ndarray) -> np.ndarray:
    """(2H, 2W, 3) uint8 -> (H, W, 3) uint8, each pixel the rounded mean of its 2 x 2 block
    (strided sums: a reshape-and-sum over two axes costs 6x more)."""
    total = big[0::2, 0::2].astype(np.uint16)
    total += big[1::2, 0::2]
    total += big[0::2, 1::2]
    total += big[1::2, 1::2]
    total += 2
    total >>= 2
    return total.astype(np.uint8)


def _check_headless() -> None:
    """RuntimeError, instead of GLFW aborting the process, where MuJoCo picked a windowed GL."""
    from mujoco.rendering.classic import gl_context

    backend = getattr(getattr(gl_context, "GLContext", None), "__module__", "none")
    if backend == "mujoco.glfw" and not os.environ.get("DISPLAY"):
        raise RuntimeError(
            "pixel envs render headless: MuJoCo was imported with MUJOCO_GL unset before "
            "learning.envs set it; set MUJOCO_GL=egl (or osmesa) or import learning.envs first"
        )


_rendering_pid: int | None = None
"""The process whose GL state the renderers live in (set by the first one)."""


def _check_not_forked() -> None:
    """RuntimeError in a child forked after its parent rendered: EGL (and Mesa's rasteriser
    threads) do not survive fork, and rendering there would hang forever."""
    if _rendering_pid is not None and _rendering_pid != os.getpid():
        raise RuntimeError(
            "pixel envs cannot render in a process forked after its parent rendered (GL state does "
            "not survive fork); render only in the child, or start it with the 'spawn' method"
        )


_rigs = threading.local()


def _rig(task: PixelTask, model: mujoco.MjModel, key: str) -> _Rig:
    """This thread's rig for envs built alike (``key``): every env of a rollout shares one GL
    context (making one costs ~100 ms with software EGL), and a context stays in its thread."""
    rigs = _rigs.__dict__.setdefault("by_key", {})
    if key not in rigs:
        rigs[key] = _Rig(task, model)
    return rigs[key]  # type: ignore[no-any-return]


class PixelObservation(gym.Wrapper):
    """The underlying MuJoCo env observed as the module docstring says.

    ``blind`` True skips rendering and shows black frames, for a rollout whose policy never
    looks (the random baseline): ``env.set_wrapper_attr("blind", True, force=False)``.
    """

    def __init__(self, env: gym.Env, task: PixelTask, rig: _Rig) -> None:
        super().__init__(env)
        self.task, self._rig = task, rig
        self.blind = False
        self._shapes = {name: (c.height, c.width, 3) for name, c in task.cameras.items()}
        self._state = list(task.state_indices)
        base = env.observation_space
        assert isinstance(base, gym.spaces.Box)
        self.observation_space = gym.spaces.Dict(
            {
                "state": gym.spaces.Box(
                    base.low[self._state].astype(np.float32),
                    base.high[self._state].astype(np.float32),
                    dtype=np.float32,
                ),
                "images": gym.spaces.Dict(
                    {
                        name: gym.spaces.Box(0, 255, (cam.height, cam.width, 3), dtype=np.uint8)
                        for name, cam in task.cameras.items()
                    }
                ),
            }
        )

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        return self._observe(obs, info)

    def step(self, action: Any) -> tuple[dict, Any, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        observation, info = self._observe(obs, info)
        return observation, reward, terminated, truncated, info

    def render_frames(self) -> dict[str, np.ndarray]:
        """Every camera's current frame, {camera: (H, W, 3) uint8}."""
        return self._rig.frames(self.env.unwrapped.data)  # type: ignore[attr-defined]

    def _observe(self, obs: np.ndarray, info: dict) -> tuple[dict, dict]:
        state = np.asarray(obs, dtype=np.float32)[self._state]
        if self.blind:
            images = {name: np.zeros(shape, np.uint8) for name, shape in self._shapes.items()}
        else:
            images = self.render_frames()
        return {"state": state, "images": images}, {**info, PRIVILEGED: obs}


def make_pixel_env(env_id: str, **kwargs: Any) -> gym.Env:
    """The bare pixel env (``gym.make`` adds the time limit and the usual wrappers)."""
    task = PIXEL_TASKS[env_id]
    base: Any = gym.make(task.base_id, **kwargs).unwrapped  # a MujocoEnv: .model, .data
    rig = _rig(task, base.model, f"{env_id} {sorted(kwargs.items())!r}")
    return PixelObservation(base, task, rig)


def register() -> None:
    """Register every pixel env with Gymnasium (once; the entry points build them here)."""
    for env_id, task in PIXEL_TASKS.items():
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point=f"{__name__}:make_pixel_env",
                max_episode_steps=gym.spec(task.base_id).max_episode_steps,
                kwargs={"env_id": env_id},
            )


register()
