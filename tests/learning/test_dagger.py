"""DAgger: mixture rollouts, expert relabelling, aggregation, and beating BC on CartPole."""

import itertools
from dataclasses import replace

import numpy as np
import pytest
import torch

from learning.algos import dagger_state
from learning.algos.bc import train_bc
from learning.algos.dagger import DaggerOptions, MixturePolicy, aggregate, relabel, train_dagger
from learning.data.demonstrations import ActionSpec
from learning.envs.experts import get_expert
from learning.envs.rollout import collect, evaluate
from learning.train.config import TrainConfig

CARTPOLE = "CartPole-v1"
PENDULUM = "Pendulum-v1"
CONFIG = TrainConfig(hidden_dims=(64, 64), max_steps=400, batch_size=64)
"""A fixed step budget, so BC on 30 transitions is trained as long as each DAgger round."""
DAGGER_RETURN_MARK = 475.0
"""DAgger from one 30-step demonstration should reach (nearly) the expert's 500."""


@pytest.fixture(scope="module")
def few_demos():
    """One CartPole expert episode cut at 30 steps: too little for BC to generalise."""
    return collect(get_expert(CARTPOLE), CARTPOLE, episodes=1, seed=100, max_steps=30)


def act_of(policy):
    return lambda obs: policy.predict(obs).actions


class TestTrainDagger:
    def test_beats_plain_bc_from_few_demonstrations(self, few_demos):
        figures: list[dict] = []
        epochs: list[int] = []
        dagger = train_dagger(
            CONFIG,
            few_demos,
            CARTPOLE,
            DaggerOptions(iterations=4, episodes_per_iteration=4),
            on_iteration=figures.append,
            on_epoch=lambda metrics, state: epochs.append(metrics.epoch),
        )
        bc = train_bc(CONFIG, few_demos)
        bc_scores = evaluate(act_of(bc.policy), CARTPOLE, episodes=10, seed=0)
        dagger_scores = evaluate(act_of(dagger.policy), CARTPOLE, episodes=10, seed=0)
        print(f"\nCartPole from {few_demos.num_transitions} expert transitions, seeds 0..9:")
        print(f"  BC     mean {bc_scores.mean_return:.1f}, returns {bc_scores.returns}")
        print(f"  DAgger mean {dagger_scores.mean_return:.1f}, returns {dagger_scores.returns}")
        for f in figures:
            print("  ", f)
        assert dagger_scores.mean_return >= bc_scores.mean_return
        assert dagger_scores.mean_return >= DAGGER_RETURN_MARK

        assert [f["iteration"] for f in figures] == [0, 1, 2, 3]
        sizes = [f["transitions"] for f in figures]
        assert sizes[0] == few_demos.num_transitions
        assert all(a < b for a, b in itertools.pairwise(sizes))  # grows every iteration
        assert [f["episodes"] for f in figures] == [1, 5, 9, 13]
        assert figures[0]["mean_return"] is None
        assert all(f["mean_return"] > 0 for f in figures[1:])
        assert [f["beta"] for f in figures] == [1.0, 0.5, 0.25, 0.125]
        assert all(abs(f["expert_step_fraction"] - f["beta"]) < 0.1 for f in figures[1:])
        assert epochs.count(1) == 4  # on_epoch follows every iteration's training

    def test_one_iteration_is_plain_bc(self, few_demos):
        dagger = train_dagger(CONFIG, few_demos, CARTPOLE, DaggerOptions(iterations=1))
        bc = train_bc(CONFIG, few_demos)
        for a, b in zip(
            dagger.policy.model.state_dict().values(), bc.policy.model.state_dict().values(), strict=True
        ):
            torch.testing.assert_close(a, b, rtol=0, atol=0)

    def test_continuous_env(self):
        demos = collect(get_expert(PENDULUM), PENDULUM, episodes=1, seed=100, max_steps=20)
        figures: list[dict] = []
        result = train_dagger(
            replace(CONFIG, max_steps=50),
            demos,
            PENDULUM,
            DaggerOptions(iterations=2, episodes_per_iteration=2),
            on_iteration=figures.append,
        )
        assert [f["transitions"] for f in figures] == [20, 20 + 2 * 200]
        assert result.policy.predict(demos.observations[:3]).actions.shape == (3, 1)


class TestResume:
    OPTIONS = DaggerOptions(iterations=3, episodes_per_iteration=2)

    def run(self, demos, **kwargs):
        config = replace(CONFIG, max_steps=60)
        return train_dagger(config, demos, CARTPOLE, self.OPTIONS, **kwargs)

    def test_resumed_after_an_iteration_ends_as_the_uninterrupted_run(self, few_demos):
        checkpoints: list[bytes] = []
        whole = self.run(few_demos, on_checkpoint=checkpoints.append)
        assert [dagger_state.resume_point(c) for c in checkpoints] == [0, 1, 2]
        figures: list[dict] = []
        epochs: list[int] = []
        resumed = self.run(few_demos, resume=checkpoints[1], on_iteration=figures.append,
                           on_epoch=lambda metrics, state: epochs.append(metrics.epoch))
        assert [f["iteration"] for f in figures] == [2]  # iterations 0 and 1 are not rerun
        assert epochs.count(1) == 1
        for a, b in zip(whole.policy.model.state_dict().values(),
                        resumed.policy.model.state_dict().values(), strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        assert resumed.notes == whole.notes  # the dataset grew the same, same rollout returns

    def test_resumed_after_the_last_iteration_trains_nothing(self, few_demos):
        checkpoints: list[bytes] = []
        whole = self.run(few_demos, on_checkpoint=checkpoints.append)
        epochs: list[int] = []
        done = self.run(few_demos, resume=checkpoints[-1], on_epoch=lambda m, s: epochs.append(1))
        assert epochs == []
        obs = few_demos.observations
        assert (done.policy.predict(obs).actions == whole.policy.predict(obs).actions).all()

    def test_checkpoint_of_another_run_is_refused(self, few_demos):
        checkpoints: list[bytes] = []
        self.run(few_demos, on_checkpoint=checkpoints.append)
        with pytest.raises(ValueError, match="different DAgger run"):
            train_dagger(replace(CONFIG, max_steps=60), few_demos, CARTPOLE, self.OPTIONS, seed=1,
                         resume=checkpoints[0])
        with pytest.raises(ValueError, match="not a bcserve DAgger checkpoint"):
            self.run(few_demos, resume=b"\x08\x00\x00\x00\x00\x00\x00\x00{}      ")


class TestPieces:
    def test_mixture_extremes_and_share(self, few_demos):
        learner = train_bc(replace(CONFIG, max_steps=5), few_demos).policy
        expert = get_expert(CARTPOLE)
        obs = collect(get_expert(CARTPOLE), CARTPOLE, episodes=2, seed=7).observations  # (1000, 4)
        always = MixturePolicy(expert, learner, 1.0, np.random.default_rng(0))
        never = MixturePolicy(expert, learner, 0.0, np.random.default_rng(0))
        ids = np.arange(len(obs))  # one step of as many episodes
        np.testing.assert_array_equal(always.act_episodes(obs, ids), expert.act(obs))
        np.testing.assert_array_equal(never.act_episodes(obs, ids), learner.predict(obs).actions)
        half = MixturePolicy(expert, learner, 0.5, np.random.default_rng(0))
        half.act_episodes(obs, ids)
        assert always.expert_fraction == 1.0 and never.expert_fraction == 0.0
        assert 0.45 < half.expert_fraction < 0.55

    def test_relabel_and_aggregate_continue_episode_ids(self, few_demos):
        expert = get_expert(CARTPOLE)
        wobbly = collect(lambda obs: (obs[:, 0] > 0).astype(np.int64), CARTPOLE, episodes=3, seed=5)
        labelled = relabel(wobbly, expert)
        np.testing.assert_array_equal(labelled.actions, expert.act(wobbly.observations))
        merged = aggregate(few_demos, labelled)
        assert merged.num_transitions == few_demos.num_transitions + wobbly.num_transitions
        assert merged.num_episodes == 4
        np.testing.assert_array_equal(merged.episode_ids[few_demos.num_transitions :], wobbly.episode_ids + 1)
        assert merged.next_observations is not None and merged.rewards is not None


class TestRejects:
    def test_env_without_expert(self, few_demos):
        with pytest.raises(ValueError, match="env_id"):
            train_dagger(CONFIG, few_demos, "Swimmer-v5")

    def test_observation_only_demonstrations(self, few_demos):
        demos = replace(few_demos, actions=None, action_spec=ActionSpec("none"))
        with pytest.raises(ValueError, match="actions"):
            train_dagger(CONFIG, demos, CARTPOLE)

    def test_observations_of_another_env(self, few_demos):
        with pytest.raises(ValueError, match="observations"):
            train_dagger(CONFIG, few_demos, PENDULUM)  # 4 features vs Pendulum's 3

    def test_continuous_actions_for_a_discrete_env(self, few_demos):
        demos = replace(
            few_demos,
            actions=few_demos.actions.astype(np.float32)[:, None],
            action_spec=ActionSpec("continuous", dim=1),
        )
        with pytest.raises(ValueError, match="actions"):
            train_dagger(CONFIG, demos, CARTPOLE)

    def test_action_ids_out_of_range(self, few_demos):
        demos = replace(few_demos, actions=few_demos.actions + 2, action_spec=ActionSpec("discrete", 1, 4))
        with pytest.raises(ValueError, match="actions"):
            train_dagger(CONFIG, demos, CARTPOLE)

    @pytest.mark.parametrize(
        ("field", "value"),
        [("iterations", 0), ("iterations", 51), ("episodes_per_iteration", 0), ("beta", 1.5), ("beta", -0.1),
         ("beta", True)],
    )
    def test_bad_options(self, field, value):
        with pytest.raises(ValueError, match=field):
            DaggerOptions(**{field: value})
