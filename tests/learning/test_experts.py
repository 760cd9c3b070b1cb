"""Built-in experts: each reaches its mark on seeds 0..19; batched, bounded actions."""

import numpy as np
import pytest

from learning.envs.experts import NoExpertError, dlqr, get_expert, has_expert, mujoco_linearization
from learning.envs.registry import action_spec, make_env
from learning.envs.rollout import evaluate

MARKS = {
    # env id: mean return over 20 episodes (seeds 0..19) the expert must reach
    "CartPole-v1": 475.0,
    "Pendulum-v1": -200.0,
    "InvertedPendulum-v5": 950.0,
    "Reacher-v5": -4.0,
    "InvertedDoublePendulum-v5": 9000.0,
    "MountainCar-v0": -130.0,
    "MountainCarContinuous-v0": 85.0,
    "Acrobot-v1": -100.0,
}
EXPERT_IDS = list(MARKS)


@pytest.mark.parametrize("env_id", EXPERT_IDS)
def test_expert_reaches_its_mark(env_id):
    result = evaluate(get_expert(env_id), env_id, episodes=20, seed=0)
    print(
        f"\n{env_id}: mean return {result.mean_return:.2f} ± {result.std_return:.2f} "
        f"(min {result.min_return:.2f}), success rate {result.success_rate}, "
        f"mark {MARKS[env_id]}"
    )
    assert result.mean_return >= MARKS[env_id]
    assert result.success_rate is not None and result.success_rate >= 0.95


@pytest.mark.parametrize("env_id", EXPERT_IDS)
def test_actions_are_batched_typed_and_in_the_box(env_id):
    env = make_env(env_id)
    spec = action_spec(env_id)
    obs = np.stack([env.reset(seed=s)[0] for s in range(5)]).astype(np.float32)  # (5, d)
    obs[0] *= 50.0  # far from anything the controller expects: must still be clipped
    actions = get_expert(env_id).act(obs)
    if spec.type == "discrete":
        assert actions.shape == (5,) and actions.dtype == np.int64
        assert actions.min() >= 0 and actions.max() < spec.num_actions
    else:
        assert actions.shape == (5, spec.dim) and actions.dtype == np.float32
        assert np.all(actions >= np.float32(spec.low)) and np.all(actions <= np.float32(spec.high))
    rows = np.concatenate([get_expert(env_id).act(obs[i : i + 1]) for i in range(5)])
    np.testing.assert_array_equal(rows, actions)  # a row's action ignores the rest of the batch


def test_has_expert():
    assert all(has_expert(env_id) for env_id in EXPERT_IDS)
    assert not has_expert("HalfCheetah-v5")


def test_no_expert_error_lists_the_experts():
    with pytest.raises(NoExpertError, match="HalfCheetah-v5") as excinfo:
        get_expert("HalfCheetah-v5")
    assert "CartPole-v1" in str(excinfo.value) and isinstance(excinfo.value, ValueError)


def test_expert_is_built_once():
    assert get_expert("CartPole-v1") is get_expert("CartPole-v1")


class TestDlqr:
    def test_scalar_system_matches_the_closed_form(self):
        # x' = a x + b u, cost q x^2 + r u^2: p solves p = q + a^2 p r / (r + b^2 p)
        a, b, q, r = 1.2, 0.5, 1.0, 2.0
        k = dlqr(np.array([[a]]), np.array([[b]]), np.array([[q]]), np.array([[r]]))
        c2 = b * b / r
        s = q * c2 + a * a - 1  # c2 p^2 - s p - q = 0 with c2 = b^2 / r
        p = (s + np.sqrt(s * s + 4 * c2 * q)) / (2 * c2)
        assert k[0, 0] == pytest.approx(a * b * p / (r + b * b * p))

    def test_closed_loop_is_stable(self):
        a, b = mujoco_linearization("InvertedPendulum-v5")
        k = dlqr(a, b, np.eye(4), np.eye(1))
        assert np.max(np.abs(np.linalg.eigvals(a))) > 1.0  # upright is unstable open-loop
        assert np.max(np.abs(np.linalg.eigvals(a - b @ k))) < 1.0


def test_linearisation_has_the_env_step_shape():
    a, b = mujoco_linearization("InvertedDoublePendulum-v5")
    assert a.shape == (6, 6) and b.shape == (6, 1)
    assert np.abs(b).sum() > 0  # the cart force moves the state within one env step


class TestReacher:
    """The IK expert's action is a continuous function of the observation (clonable)."""

    STEPS = 20_001
    """Points per full-circle sweep: 3.1e-4 rad apart."""
    MAX_JUMP = 0.01
    """Largest action change allowed between neighbouring points (a flip is about 1.5)."""

    @staticmethod
    def _observations(joints: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Reacher-v5 observations (n, 10) at rest; fingertip-target slots left at zero."""
        obs = np.zeros((len(joints), 10))
        obs[:, 0:2], obs[:, 2:4], obs[:, 4:6] = np.cos(joints), np.sin(joints), targets
        return obs.astype(np.float32)

    def _largest_jump(self, joints: np.ndarray, targets: np.ndarray) -> float:
        actions = get_expert("Reacher-v5").act(self._observations(joints, targets))
        return float(np.abs(np.diff(actions, axis=0)).max())

    @pytest.mark.parametrize("radius", [0.03, 0.07, 0.12, 0.19])
    @pytest.mark.parametrize("arm", [(0.0, 0.0), (0.05, -0.08), (1.0, 2.0), (-2.0, -1.5)])
    def test_continuous_as_the_target_goes_round_the_arm(self, radius, arm):
        # passes behind the arm, where the two elbow solutions tie
        bearing = np.linspace(-np.pi, np.pi, self.STEPS)
        targets = radius * np.stack([np.cos(bearing), np.sin(bearing)], axis=1)
        assert self._largest_jump(np.tile(arm, (self.STEPS, 1)), targets) < self.MAX_JUMP

    @pytest.mark.parametrize("radius", [0.03, 0.12, 0.19])
    @pytest.mark.parametrize("elbow", [0.0, 1.5, -2.5])
    def test_continuous_as_the_shoulder_goes_round(self, radius, elbow):
        # crosses the shoulder error's wrap at +-pi for both elbow solutions
        shoulder = np.linspace(-np.pi, np.pi, self.STEPS)
        joints = np.stack([shoulder, np.full(self.STEPS, elbow)], axis=1)
        assert self._largest_jump(joints, np.tile([radius, 0.0], (self.STEPS, 1))) < self.MAX_JUMP

    def test_rests_on_either_ik_solution(self):
        rng = np.random.default_rng(0)
        radius, bearing = np.sqrt(rng.uniform(0.02**2, 0.2**2, 500)), rng.uniform(-np.pi, np.pi, 500)
        targets = radius[:, None] * np.stack([np.cos(bearing), np.sin(bearing)], axis=1)
        expert = get_expert("Reacher-v5")
        for solution in expert._ik_solutions(targets):
            assert np.abs(expert.act(self._observations(solution, targets))).max() < 0.01
