"""Built-in experts: controllers derived from each environment's own model, no weights.

Every expert is batched: ``act`` maps observations (B, obs_dim) to actions, (B,) int64
for discrete envs or (B, act_dim) float32 clipped to the action box. A pixel env's expert
(``learning.envs.pixels``) is its underlying env's, acting on the privileged full
observation: ``act`` takes that, and ``act_observed`` picks it out of a rollout step; where the
pixel task has a ``demonstration_noise`` it is a ``NoisyDemonstrations`` (DART collection).
Array code sticks to element-wise products and row sums so a row's action does not depend on
the batch it came in (BLAS kernels may round differently for different batch sizes).
"""

from __future__ import annotations

import dataclasses
import functools
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from learning.envs.observed import Observed
from learning.envs.pixels import PIXEL_TASKS
from learning.envs.registry import make_env


class NoExpertError(ValueError):
    """There is no built-in expert for an environment id."""

    def __init__(self, env_id: str) -> None:
        self.env_id = env_id
        super().__init__(f"no built-in expert for {env_id!r}; experts exist for: {', '.join(_BUILDERS)}")


class Expert(ABC):
    """A batched, deterministic policy for one environment."""

    env_id: str

    @abstractmethod
    def act(self, observations: np.ndarray) -> np.ndarray:
        """(B, obs_dim) -> (B,) int64 or (B, act_dim) float32 within the action box."""

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        return self.act(observations)

    def act_observed(self, observed: Observed) -> np.ndarray:
        """``act`` on the env's full observation (a pixel env's privileged one)."""
        return self.act(observed.full)


def dlqr(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Gain K (nu, nx) of u = -K x for x' = A x + B u, by iterating the discrete Riccati map."""
    p = q
    for _ in range(100_000):
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)  # (nu, nx)
        p_next = q + a.T @ p @ (a - b @ k)  # (nx, nx)
        if np.allclose(p_next, p, rtol=1e-11, atol=1e-11):
            return k
        p = p_next
    raise RuntimeError("discrete Riccati iteration did not converge")


def _linear_feedback(gain: np.ndarray, states: np.ndarray) -> np.ndarray:
    """-K x row by row: gain (nu, nx), states (B, nx) -> (B, nu)."""
    return -(states[:, None, :] * gain[None, :, :]).sum(axis=-1)


def _unwrapped(env_id: str) -> Any:
    """The bare env, whose model constants (gravity, MuJoCo model, frame_skip) we read."""
    return make_env(env_id).unwrapped


def _box(env: gym.Env) -> tuple[np.ndarray, np.ndarray]:
    space = env.action_space
    assert isinstance(space, gym.spaces.Box)
    return space.low.astype(np.float32), space.high.astype(np.float32)


# --- classic control -----------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CartPoleLQR(Expert):
    """LQR on the cart-pole linearised at upright; the force's sign picks push left/right."""

    gain: np.ndarray
    """(1, 4) over (x, x_dot, theta, theta_dot)."""
    env_id: str = "CartPole-v1"

    def act(self, observations: np.ndarray) -> np.ndarray:
        force = _linear_feedback(self.gain, observations.astype(np.float64))[:, 0]  # (B,)
        return (force > 0).astype(np.int64)


def _cartpole() -> CartPoleLQR:
    env = _unwrapped("CartPole-v1")
    g, mp, total, half = env.gravity, env.masspole, env.total_mass, env.length
    # theta_acc = (g*theta - F/M) / (l * (4/3 - mp/M)), x_acc = F/M - mp*l*theta_acc/M
    denom = half * (4.0 / 3.0 - mp / total)
    a_cont = np.zeros((4, 4))
    a_cont[0, 1] = a_cont[2, 3] = 1.0
    a_cont[3, 2] = g / denom
    a_cont[1, 2] = -mp * half * a_cont[3, 2] / total
    b_cont = np.zeros((4, 1))
    b_cont[3, 0] = -1.0 / (total * denom)
    b_cont[1, 0] = 1.0 / total - mp * half * b_cont[3, 0] / total
    a = np.eye(4) + env.tau * a_cont  # gymnasium integrates with explicit Euler
    b = env.tau * b_cont
    return CartPoleLQR(dlqr(a, b, np.diag([1.0, 1.0, 10.0, 1.0]), np.eye(1)))


@dataclass(frozen=True, eq=False)
class PendulumSwingUp(Expert):
    """Energy-pumping swing-up at full torque, LQR once the pendulum is near upright."""

    gain: np.ndarray
    """(1, 2) over (theta, theta_dot), theta = 0 upright."""
    inertia: float
    """m l^2 / 3: kinetic energy is inertia * theta_dot^2 / 2."""
    gravity_torque: float
    """m g l / 2: potential energy is gravity_torque * (cos theta - 1)."""
    max_torque: float
    switch_angle: float = 0.6
    """|theta| below which LQR takes over (rad)."""
    env_id: str = "Pendulum-v1"

    def act(self, observations: np.ndarray) -> np.ndarray:
        obs = observations.astype(np.float64)
        theta = np.arctan2(obs[:, 1], obs[:, 0])  # (B,)
        theta_dot = obs[:, 2]  # (B,)
        energy = 0.5 * self.inertia * theta_dot**2 + self.gravity_torque * (obs[:, 0] - 1.0)
        direction = np.where(theta_dot >= 0, 1.0, -1.0)  # d(energy)/dt = torque * theta_dot
        pump = np.where(energy < 0, direction, -direction) * self.max_torque
        states = np.stack([theta, theta_dot], axis=1)  # (B, 2)
        hold = _linear_feedback(self.gain, states)[:, 0]
        torque = np.where(np.abs(theta) < self.switch_angle, hold, pump)
        return np.clip(torque, -self.max_torque, self.max_torque)[:, None].astype(np.float32)


def _pendulum() -> PendulumSwingUp:
    env = _unwrapped("Pendulum-v1")
    dt, g, m, length = env.dt, env.g, env.m, env.l
    # theta_dot' = theta_dot + dt*(alpha*theta + beta*u); theta' = theta + dt*theta_dot'
    alpha, beta = 3 * g / (2 * length), 3.0 / (m * length**2)
    a = np.array([[1 + dt * dt * alpha, dt], [dt * alpha, 1.0]])
    b = np.array([[dt * dt * beta], [dt * beta]])
    gain = dlqr(a, b, np.diag([1.0, 0.1]), np.array([[0.001]]))
    return PendulumSwingUp(
        gain,
        inertia=m * length**2 / 3,
        gravity_torque=m * g * length / 2,
        max_torque=float(env.max_torque),
    )


@dataclass(frozen=True, eq=False)
class MountainCarPump(Expert):
    """Push in the direction of motion: every swing adds energy until the car tops the hill."""

    continuous: bool
    env_id: str = "MountainCar-v0"

    def act(self, observations: np.ndarray) -> np.ndarray:
        forward = observations[:, 1] >= 0  # (B,)
        if self.continuous:
            return np.where(forward, 1.0, -1.0)[:, None].astype(np.float32)
        return np.where(forward, 2, 0).astype(np.int64)


@dataclass(frozen=True, eq=False)
class AcrobotPump(Expert):
    """Torque the elbow the way it is already turning: each swing pumps in energy."""

    env_id: str = "Acrobot-v1"

    def act(self, observations: np.ndarray) -> np.ndarray:
        return np.where(observations[:, 5] >= 0, 2, 0).astype(np.int64)


# --- MuJoCo --------------------------------------------------------------------------


def mujoco_linearization(env_id: str, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of one env step at qpos0 with zero velocity and ctrl, over x = (qpos, qvel).

    Central differences through ``mj_step`` with the model's own integrator, ``frame_skip``
    physics steps per env step. (``mjd_transitionFD`` would do one physics step, but it
    refuses the RK4 integrator these models use.) Needs nq == nv: hinge and slide joints.
    """
    env = _unwrapped(env_id)
    model, frame_skip = env.model, env.frame_skip
    if model.nq != model.nv or model.na:
        raise ValueError(f"{env_id}: linearisation needs hinge/slide joints and no activations")
    data = mujoco.MjData(model)

    def env_step(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        mujoco.mj_resetData(model, data)
        data.qpos[:], data.qvel[:], data.ctrl[:] = x[: model.nq], x[model.nq :], u
        mujoco.mj_step(model, data, nstep=frame_skip)
        return np.concatenate([data.qpos, data.qvel])  # (2 nv,)

    x0 = np.concatenate([model.qpos0, np.zeros(model.nv)])  # (nx,)
    u0 = np.zeros(model.nu)
    a = np.stack(
        [(env_step(x0 + eps * dx, u0) - env_step(x0 - eps * dx, u0)) / (2 * eps) for dx in np.eye(len(x0))],
        axis=1,
    )  # (nx, nx)
    b = np.stack(
        [(env_step(x0, u0 + eps * du) - env_step(x0, u0 - eps * du)) / (2 * eps) for du in np.eye(model.nu)],
        axis=1,
    )  # (nx, nu)
    return a, b


@dataclass(frozen=True, eq=False)
class MujocoLQR(Expert):
    """LQR on MuJoCo's own finite-difference linearisation at the upright equilibrium."""

    gain: np.ndarray
    """(nu, 2 * nv) over (qpos, qvel)."""
    state_of: Callable[[np.ndarray], np.ndarray]
    """Observations (B, obs_dim) -> states (B, 2 * nv)."""
    low: np.ndarray
    high: np.ndarray
    env_id: str

    def act(self, observations: np.ndarray) -> np.ndarray:
        states = self.state_of(observations.astype(np.float64))
        ctrl = _linear_feedback(self.gain, states)  # (B, nu)
        return np.clip(ctrl, self.low, self.high).astype(np.float32)


def _inverted_pendulum_state(obs: np.ndarray) -> np.ndarray:
    return obs  # obs is (qpos, qvel) already


def _double_pendulum_state(obs: np.ndarray) -> np.ndarray:
    # obs: x, sin(q1), sin(q2), cos(q1), cos(q2), qvel (3), constraint force
    angles = np.arctan2(obs[:, 1:3], obs[:, 3:5])  # (B, 2)
    return np.concatenate([obs[:, :1], angles, obs[:, 5:8]], axis=1)  # (B, 6)


def _mujoco_lqr(env_id: str, state_of: Callable, q_diag: list[float], r: float) -> MujocoLQR:
    a, b = mujoco_linearization(env_id)
    gain = dlqr(a, b, np.diag(q_diag), r * np.eye(b.shape[1]))
    low, high = _box(_unwrapped(env_id))
    return MujocoLQR(gain, state_of, low, high, env_id)


@dataclass(frozen=True, eq=False)
class ReacherIK(Expert):
    """Two-link inverse kinematics to the target, then a gentle joint-space PD.

    Reacher's reward charges |action|^2 at the same rate as distance, so low gains win:
    an operational-space (Jacobian-transpose) PD scored about -5.3 at its best gains,
    this about -3.5.

    The action is a continuous function of the observation, so that behavioural cloning
    (an MSE regression) can fit it. The IK has two solutions, elbow bent either way;
    picking the nearer one flips the torque wherever they tie (a target behind the arm),
    and a cloned network averages the two sides there into a stall. So the torque blends
    the PD toward both, weighted by a softmin (``branch_temperature``) of their joint-space
    L1 distances from where the arm will be ``lookahead`` seconds on (which makes the arm
    commit quickly once it moves). The shoulder error, taken the short way round, shrinks
    linearly to zero over the last ``wrap_taper`` rad before +-pi, so it is continuous on
    the circle too. (Only a target at the shoulder itself, whose bearing is undefined,
    is left discontinuous.)
    """

    link1: float
    """Shoulder-to-elbow length, from the model's body positions."""
    link2: float
    """Elbow-to-fingertip length."""
    kp: float
    kd: float
    low: np.ndarray
    high: np.ndarray
    branch_temperature: float = 0.4
    """Softmin temperature (rad of joint-space L1 distance) between the two IK solutions."""
    lookahead: float = 0.1
    """Seconds of the current joint velocity added before measuring those distances."""
    wrap_taper: float = 0.5
    """Width (rad) below +-pi over which the shoulder error tapers to zero."""
    branch: str = "blend"
    """``blend`` (the default expert) or ``up``/``down``: follow that IK solution only, as one
    mode of a bimodal demonstrator does (``learning.envs.demonstrators``)."""
    env_id: str = "Reacher-v5"

    def act(self, observations: np.ndarray) -> np.ndarray:
        obs = observations.astype(np.float64)
        joints = np.arctan2(obs[:, 2:4], obs[:, 0:2])  # (B, 2) q1, q2 in (-pi, pi]
        ahead = joints + self.lookahead * obs[:, 6:8]  # (B, 2)
        errors, distances = [], []
        for solution in self._ik_solutions(obs[:, 4:6]):  # elbow up, then elbow down
            # the shoulder turns freely; the elbow is limited to +-3 rad, so never wraps
            gap = solution - ahead
            gap[:, 0] = self._wrapped(gap[:, 0])
            distances.append(np.abs(gap).sum(axis=1))  # (B,)
            error = solution - joints
            error[:, 0] = self._tapered(self._wrapped(error[:, 0]))
            errors.append(error)  # (B, 2)
        # softmin weight of elbow up: sigmoid((d_down - d_up) / T), written with tanh
        up = 0.5 + 0.5 * np.tanh((distances[1] - distances[0]) / (2 * self.branch_temperature))  # (B,)
        if self.branch != "blend":
            up = np.full_like(up, 1.0 if self.branch == "up" else 0.0)
        error = up[:, None] * errors[0] + (1.0 - up[:, None]) * errors[1]
        torque = self.kp * error - self.kd * obs[:, 6:8]  # (B, 2)
        return np.clip(torque, self.low, self.high).astype(np.float32)

    @staticmethod
    def _wrapped(angle: np.ndarray) -> np.ndarray:
        """Angles mapped to [-pi, pi)."""
        return (angle + np.pi) % (2 * np.pi) - np.pi

    def _tapered(self, angle: np.ndarray) -> np.ndarray:
        """Angles in [-pi, pi), unchanged up to pi - wrap_taper, then linearly to 0 at +-pi."""
        edge = np.pi - self.wrap_taper
        size = np.abs(angle)
        return np.where(size <= edge, angle, np.sign(angle) * edge * (np.pi - size) / self.wrap_taper)

    def _ik_solutions(self, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Both joint-angle solutions (B, 2) that put the fingertip on target (B, 2)."""
        l1, l2 = self.link1, self.link2
        cos_elbow = (np.sum(target**2, axis=1) - l1**2 - l2**2) / (2 * l1 * l2)
        elbow = np.arccos(np.clip(cos_elbow, -1.0, 1.0))  # (B,) in [0, pi]
        bearing = np.arctan2(target[:, 1], target[:, 0])  # (B,)

        def solution(q2: np.ndarray) -> np.ndarray:
            q1 = bearing - np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2))
            return np.stack([q1, q2], axis=1)

        return solution(elbow), solution(-elbow)


def _reacher() -> ReacherIK:
    env = _unwrapped("Reacher-v5")
    model = env.model
    low, high = _box(env)
    return ReacherIK(
        link1=float(model.body("body1").pos[0]),
        link2=float(model.body("fingertip").pos[0]),
        kp=0.3,
        kd=0.05,
        low=low,
        high=high,
    )


_BUILDERS: dict[str, Callable[[], Expert]] = {
    "CartPole-v1": _cartpole,
    "Acrobot-v1": AcrobotPump,
    "MountainCar-v0": lambda: MountainCarPump(continuous=False),
    "MountainCarContinuous-v0": lambda: MountainCarPump(continuous=True, env_id="MountainCarContinuous-v0"),
    "Pendulum-v1": _pendulum,
    "InvertedPendulum-v5": lambda: _mujoco_lqr(
        "InvertedPendulum-v5", _inverted_pendulum_state, [1.0, 10.0, 0.1, 0.1], 1.0
    ),
    "InvertedDoublePendulum-v5": lambda: _mujoco_lqr(
        "InvertedDoublePendulum-v5",
        _double_pendulum_state,
        [1.0, 10.0, 10.0, 0.1, 0.1, 0.1],
        1.0,
    ),
    "Reacher-v5": _reacher,
}


@dataclass(frozen=True, eq=False)
class NoisyDemonstrations(Expert):
    """An expert demonstrated under executed-action noise (DART, Laskey et al. 2017).

    ``act`` is the expert's own (evaluations, DAgger labels); ``learning.envs.rollout.collect``
    gives the env that action plus Gaussian noise of std ``demonstration_noise`` and records the
    clean one. The episodes then wander around the expert's path, where a cloned policy's own
    errors take it, each state labelled with the expert's correction: a controller that holds
    its task still (the InvertedPendulum LQR: action std 0.002 over an episode) otherwise shows
    the same state a thousand times and never a recovery.
    """

    expert: Expert
    demonstration_noise: float
    """Std of the noise on the executed actions, in action units."""
    env_id: str

    def act(self, observations: np.ndarray) -> np.ndarray:
        return self.expert.act(observations)


def _pixel_expert(env_id: str) -> Expert:
    """A pixel env's expert: its underlying env's, acting on the privileged observation, and
    demonstrated under the task's ``demonstration_noise`` where it has one."""
    task = PIXEL_TASKS[env_id]
    expert = dataclasses.replace(get_expert(task.base_id), env_id=env_id)  # type: ignore[type-var]
    if task.demonstration_noise > 0:
        return NoisyDemonstrations(expert, task.demonstration_noise, env_id)
    return expert


_BUILDERS.update(
    {
        env_id: functools.partial(_pixel_expert, env_id)
        for env_id, task in PIXEL_TASKS.items()
        if task.base_id in _BUILDERS
    }
)


def has_expert(env_id: str) -> bool:
    """Whether ``get_expert(env_id)`` exists."""
    return env_id in _BUILDERS


@functools.cache
def get_expert(env_id: str) -> Expert:
    """The built-in expert for ``env_id`` (built once per process); ``NoExpertError`` if none."""
    if env_id not in _BUILDERS:
        raise NoExpertError(env_id)
    return _BUILDERS[env_id]()
