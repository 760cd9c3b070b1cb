"""Evaluation rollouts, success rules, random baselines and demonstration collection."""

import math

import numpy as np
import pytest

from learning.data.demonstrations import Demonstrations
from learning.envs.experts import get_expert
from learning.envs.observed import Observed
from learning.envs.registry import SUCCESS_RULES, UnknownEnvError, action_spec
from learning.envs.rollout import (
    Episode,
    EvalResult,
    _success,
    collect,
    collect_episodes,
    episode_policy,
    evaluate,
    normalized_score,
    random_baseline,
    run_episodes,
)


def wobbly_cartpole(obs: np.ndarray) -> np.ndarray:
    """A deterministic, mediocre CartPole policy whose episode lengths vary by seed."""
    return (obs[:, 2] + 0.1 * obs[:, 3] + obs[:, 0] > 0).astype(np.int64)  # (B,)


class RecordingPolicy:
    """Wraps a policy and remembers the batch size of every call."""

    def __init__(self, act):
        self.act = act
        self.batch_sizes: list[int] = []

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        assert obs.dtype == np.float32 and obs.ndim == 2
        self.batch_sizes.append(len(obs))
        return self.act(obs)


class TestEvaluate:
    @pytest.mark.parametrize(
        ("act", "env_id"),
        [(wobbly_cartpole, "CartPole-v1"), (get_expert("Pendulum-v1"), "Pendulum-v1")],
    )
    def test_same_seed_same_result_whatever_num_envs(self, act, env_id):
        results = [evaluate(act, env_id, episodes=7, seed=3, num_envs=n).to_dict() for n in (1, 3, 8, 16)]
        assert len(set(results[0]["returns"])) > 1  # episodes really differ
        assert all(r == results[0] for r in results[1:])

    def test_episode_i_uses_seed_plus_i(self):
        whole = evaluate(wobbly_cartpole, "CartPole-v1", episodes=6, seed=10)
        tail = evaluate(wobbly_cartpole, "CartPole-v1", episodes=3, seed=13)
        assert whole.returns[3:] == tail.returns

    def test_different_seeds_differ(self):
        a = evaluate(wobbly_cartpole, "CartPole-v1", episodes=6, seed=0)
        b = evaluate(wobbly_cartpole, "CartPole-v1", episodes=6, seed=100)
        assert a.returns != b.returns

    def test_one_call_per_vector_step_with_the_active_envs_only(self):
        policy = RecordingPolicy(get_expert("CartPole-v1"))
        evaluate(policy, "CartPole-v1", episodes=5, num_envs=3, max_steps=10)
        # 3 episodes of 10 steps side by side, then the last 2 side by side
        assert policy.batch_sizes == [3] * 10 + [2] * 10

    def test_max_steps_caps_episodes_as_truncation(self):
        result = evaluate(get_expert("CartPole-v1"), "CartPole-v1", episodes=4, max_steps=25)
        assert result.lengths == [25] * 4 and result.returns == [25.0] * 4
        assert result.successes == [True] * 4  # survived to the (shortened) limit

    def test_max_steps_does_not_extend_the_time_limit(self):
        result = evaluate(get_expert("CartPole-v1"), "CartPole-v1", episodes=2, max_steps=900)
        assert result.lengths == [500, 500]

    def test_progress_reports_each_finished_episode(self):
        seen: list[float] = []
        evaluate(wobbly_cartpole, "CartPole-v1", episodes=4, num_envs=3, on_progress=seen.append)
        assert seen == [0.25, 0.5, 0.75, 1.0]

    def test_continuous_actions_may_come_flat_and_are_clipped(self):
        policy = RecordingPolicy(lambda obs: np.full(len(obs), 100.0))  # (B,) not (B, 1)
        demos = collect(policy, "Pendulum-v1", episodes=1, max_steps=5)
        np.testing.assert_array_equal(demos.actions, np.full((5, 1), 2.0, dtype=np.float32))

    @pytest.mark.parametrize(
        ("env_id", "bad_act", "message"),
        [
            ("CartPole-v1", lambda obs: np.zeros((len(obs), 2), dtype=np.int64), "shape"),
            ("CartPole-v1", lambda obs: np.full(len(obs), 2), "outside"),
            ("CartPole-v1", lambda obs: np.full(len(obs), 0.5), "non-integer"),
            ("Pendulum-v1", lambda obs: np.full((len(obs), 1), np.nan), "NaN"),
            ("Pendulum-v1", lambda obs: np.zeros((len(obs), 3)), "shape"),
        ],
    )
    def test_bad_policy_actions_are_rejected(self, env_id, bad_act, message):
        with pytest.raises(ValueError, match=message):
            evaluate(bad_act, env_id, episodes=1)

    def test_unknown_env(self):
        with pytest.raises(UnknownEnvError):
            evaluate(wobbly_cartpole, "NoSuchEnv-v0", episodes=1)

    @pytest.mark.parametrize("field", ["episodes", "num_envs", "max_steps"])
    def test_counts_must_be_positive(self, field):
        kwargs = {"episodes": 2, field: 0}
        with pytest.raises(ValueError, match=field):
            evaluate(wobbly_cartpole, "CartPole-v1", **kwargs)


class TestEvalResult:
    def test_summary_and_dict(self):
        result = EvalResult(returns=[1.0, 3.0], lengths=[10, 20], successes=[True, False])
        assert result.to_dict() == {
            "mean_return": 2.0,
            "std_return": 1.0,
            "min_return": 1.0,
            "max_return": 3.0,
            "mean_length": 15.0,
            "success_rate": 0.5,
            "returns": [1.0, 3.0],
            "lengths": [10, 20],
            "successes": [True, False],
        }

    def test_no_rule_no_success_rate(self):
        assert EvalResult([1.0], [5], None).success_rate is None


class TestSuccessRules:
    def test_cartpole_failing_policy_never_succeeds(self):
        always_left = lambda obs: np.zeros(len(obs), dtype=np.int64)  # noqa: E731
        assert evaluate(always_left, "CartPole-v1", episodes=3).successes == [False] * 3

    @pytest.mark.parametrize("env_id", ["MountainCar-v0", "Acrobot-v1", "Reacher-v5"])
    def test_experts_succeed(self, env_id):
        result = evaluate(get_expert(env_id), env_id, episodes=3)
        assert result.success_rate == 1.0

    def test_random_policy_fails_the_goal_rules(self):
        assert random_baseline("MountainCar-v0", episodes=2).success_rate == 0.0

    def test_env_without_rule_has_no_success_rate(self):
        result = random_baseline("Swimmer-v5", episodes=1, max_steps=5)
        assert result.successes is None and result.success_rate is None

    def test_pendulum_needs_the_last_tenth_upright(self):
        rule = SUCCESS_RULES["Pendulum-v1"].decide
        angles = np.zeros(100)  # (L,)
        upright = np.stack([np.cos(angles), np.sin(angles), np.zeros(100)], axis=1)  # (L, 3)
        assert rule(upright, False, True)
        late_fall = upright.copy()
        late_fall[95] = [np.cos(0.3), np.sin(0.3), 0.0]  # in the last 10%
        assert not rule(late_fall, False, True)
        early_fall = upright.copy()
        early_fall[50] = [-1.0, 0.0, 0.0]  # hanging down, before the last 10%
        assert rule(early_fall, False, True)

    def test_reacher_checks_the_final_distance(self):
        rule = SUCCESS_RULES["Reacher-v5"].decide
        obs = np.zeros((3, 10))
        obs[:, 8:10] = [0.015, 0.0]
        assert rule(obs, False, True)
        obs[-1, 8:10] = [0.015, 0.015]  # ~0.021 away
        assert not rule(obs, False, True)

    def test_info_is_success_wins_over_the_rule(self):
        episode = Episode(
            index=0,
            observations=np.zeros((2, 4), np.float32),
            actions=np.zeros(2, np.int64),
            rewards=np.ones(2),
            next_observations=np.zeros((2, 4), np.float32),
            terminated=True,
            truncated=False,
            info={"is_success": True},
        )
        assert _success(episode, "CartPole-v1") is True
        assert _success(episode, "HalfCheetah-v5") is True
        assert _success(Episode(**{**episode.__dict__, "info": {}}), "CartPole-v1") is False

    def test_a_pixel_env_is_judged_on_its_privileged_observations(self):
        near, far = np.zeros((1, 10), np.float32), np.zeros((1, 10), np.float32)
        far[0, 8:10] = 0.1  # fingertip 14 cm from the target
        arm = np.zeros((1, 6), np.float32)  # the state shows no target
        episode = Episode(0, arm, np.zeros((1, 2), np.float32), np.ones(1), arm, False, True, {},
                          privileged_observations=far, privileged_next_observations=near)  # fmt: skip
        assert _success(episode, "bcserve/ReacherPixels-v0") is True
        moved_away = Episode(**{**episode.__dict__, "privileged_next_observations": far})
        assert _success(moved_away, "bcserve/ReacherPixels-v0") is False


class TestPixelRollouts:
    def test_collected_episodes_carry_frames_and_privileged_observations_evaluations_keep_none(self):
        env_id = "bcserve/ReacherPixels-v0"
        kept: list[Episode] = []
        run_episodes(episode_policy(get_expert(env_id)), env_id, episodes=2, seed=0, max_steps=4, num_envs=2,
                     on_episode=kept.append, keep_images=False)  # fmt: skip
        assert all(e.images == {} and e.privileged_observations.shape == (4, 10) for e in kept)
        [episode] = collect_episodes(get_expert(env_id), env_id, episodes=1, seed=0, max_steps=4)
        assert episode.images["top"].shape == (4, 64, 64, 3) and episode.observations.shape == (4, 6)
        np.testing.assert_array_equal(episode.observations, episode.full_observations[:, [0, 1, 2, 3, 6, 7]])
        np.testing.assert_array_equal(episode.full_observations[1:], episode.full_next_observations[:-1])
        assert episode.privileged_observations is not None and kept[0].privileged_observations is not None
        np.testing.assert_array_equal(episode.privileged_observations, kept[0].privileged_observations)

    def test_random_baseline_and_plain_act_functions_run_on_pixel_envs(self):
        env_id = "bcserve/InvertedPendulumPixels-v0"
        seen = []

        def act(states: np.ndarray) -> np.ndarray:  # a plain act function gets the (empty) states
            seen.append(states.shape)
            return np.zeros((len(states), 1), np.float32)

        assert len(evaluate(act, env_id, episodes=2, max_steps=3, num_envs=2).returns) == 2
        assert seen[0] == (2, 0)
        a = random_baseline(env_id, episodes=3, seed=1, max_steps=20, num_envs=1)
        assert a == random_baseline(env_id, episodes=3, seed=1, max_steps=20, num_envs=3)
        assert a == random_baseline("InvertedPendulum-v5", episodes=3, seed=1, max_steps=20)  # same physics

    def test_without_frames_the_pixel_env_renders_nothing(self):
        env_id, seen = "bcserve/ReacherPixels-v0", []

        def look(observed: Observed) -> np.ndarray:
            seen.append(int(observed.images["top"].max()))
            return np.zeros((len(observed.episode_ids), 2), np.float32)

        for frames in (True, False):
            run_episodes(look, env_id, episodes=1, seed=0, max_steps=2, num_envs=1, on_episode=lambda e: None,
                         frames=frames)  # fmt: skip
        assert seen[0] > 0 and seen[2:] == [0, 0]  # rendered, then black


class TestRandomBaseline:
    def test_cartpole_scores_about_twenty(self):
        result = random_baseline("CartPole-v1", episodes=20)
        print(f"\nrandom CartPole-v1: {result.mean_return:.2f}")
        assert 15.0 <= result.mean_return <= 30.0

    @pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
    def test_deterministic_whatever_num_envs(self, env_id):
        a = random_baseline(env_id, episodes=5, seed=2, num_envs=1, max_steps=50)
        b = random_baseline(env_id, episodes=5, seed=2, num_envs=4, max_steps=50)
        assert a == b

    def test_random_is_far_below_the_reacher_expert(self):
        random = random_baseline("Reacher-v5", episodes=5).mean_return
        expert = evaluate(get_expert("Reacher-v5"), "Reacher-v5", episodes=5).mean_return
        assert random < -30.0 < -6.0 < expert


class TestNormalizedScore:
    def test_scale(self):
        assert normalized_score(20.0, 20.0, 500.0) == 0.0
        assert normalized_score(500.0, 20.0, 500.0) == 1.0
        assert normalized_score(260.0, 20.0, 500.0) == pytest.approx(0.5)

    def test_negative_returns(self):
        assert normalized_score(-6.0, -43.0, -4.0) == pytest.approx(37 / 39)

    def test_tie_is_undefined(self):
        assert normalized_score(1.0, 5.0, 5.0) is None


class TestCollect:
    @pytest.mark.parametrize(
        ("env_id", "max_steps"),
        [("CartPole-v1", None), ("Pendulum-v1", None), ("Reacher-v5", None), ("Acrobot-v1", 60)],
    )
    def test_consistent_with_evaluate(self, env_id, max_steps):
        expert = get_expert(env_id)
        demos = collect(expert, env_id, episodes=4, seed=5, max_steps=max_steps, num_envs=3)
        result = evaluate(expert, env_id, episodes=4, seed=5, max_steps=max_steps)
        assert isinstance(demos, Demonstrations)
        assert demos.num_episodes == 4
        assert demos.episode_lengths().tolist() == result.lengths
        np.testing.assert_allclose(demos.episode_returns(), result.returns, rtol=1e-5, atol=1e-4)
        assert demos.action_spec == action_spec(env_id)
        check_layout(demos)

    def test_records_terminations(self):
        demos = collect(get_expert("MountainCar-v0"), "MountainCar-v0", episodes=2)
        ends = [s.stop - 1 for s in demos.episode_slices()]
        assert demos.terminals[ends].all() and not demos.truncations.any()

    def test_accepts_a_plain_act_function(self):
        demos = collect(wobbly_cartpole, "CartPole-v1", episodes=3)
        check_layout(demos)
        np.testing.assert_array_equal(demos.actions, wobbly_cartpole(demos.observations))

    def test_progress(self):
        seen: list[float] = []
        collect(wobbly_cartpole, "CartPole-v1", episodes=2, on_progress=seen.append)
        assert seen == [0.5, 1.0]


def check_layout(demos: Demonstrations) -> None:
    """Dtypes, shapes, contiguous episode ids, flags only at episode ends, obs chaining."""
    t = demos.num_transitions
    spec = demos.action_spec
    assert demos.observations.dtype == np.float32 and demos.observations.shape[0] == t
    assert demos.next_observations.shape == demos.observations.shape
    if spec.type == "discrete":
        assert demos.actions.dtype == np.int64 and demos.actions.shape == (t,)
    else:
        assert demos.actions.dtype == np.float32 and demos.actions.shape == (t, spec.dim)
    assert demos.rewards.dtype == np.float32 and demos.rewards.shape == (t,)
    ids = demos.episode_ids
    assert ids.dtype == np.int64 and ids[0] == 0 and set(np.diff(ids)) <= {0, 1}
    ended = demos.terminals | demos.truncations  # (T,)
    ends = np.flatnonzero(ended)
    assert ends.tolist() == [s.stop - 1 for s in demos.episode_slices()]
    assert not (demos.terminals & demos.truncations).any()
    within = ~ended[:-1]  # rows whose successor is the same episode's next step
    np.testing.assert_array_equal(demos.next_observations[:-1][within], demos.observations[1:][within])
    assert math.isfinite(float(demos.rewards.sum()))
