"""BCO: inverse dynamics from random exploration, labelling, and cloning on real envs."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from learning.algos.bco import (
    BcoOptions,
    consecutive_pairs,
    explore,
    inverse_dynamics_config,
    label_demonstrations,
    random_actions,
    train_bco,
    train_inverse_dynamics,
)
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.envs.experts import get_expert
from learning.envs.registry import action_spec
from learning.envs.rollout import collect, evaluate
from learning.train.config import TrainConfig

CARTPOLE = "CartPole-v1"
PENDULUM = "Pendulum-v1"
CONFIG = TrainConfig(hidden_dims=(64, 64), epochs=20, batch_size=256)


def short_idm(config: TrainConfig) -> TrainConfig:
    """An inverse model on a tenth of its step budget: for tests of the flow, not of quality."""
    return replace(inverse_dynamics_config(config), max_steps=200)
EXPERT_RETURN_MARK = 450.0
"""BCO from 10 expert episodes should nearly match the expert (500) on CartPole."""


def observations_only(demos: Demonstrations, *, keep_next: bool = True) -> Demonstrations:
    return replace(
        demos,
        actions=None,
        action_spec=ActionSpec("none"),
        next_observations=demos.next_observations if keep_next else None,
    )


@pytest.fixture(scope="module")
def expert_demos() -> Demonstrations:
    """10 CartPole expert episodes (500 steps each), off the evaluation seeds 0..9."""
    return collect(get_expert(CARTPOLE), CARTPOLE, episodes=10, seed=100)


def weights(policy) -> list[torch.Tensor]:
    return [t.clone() for t in policy.model.state_dict().values()]


class TestInverseDynamics:
    @pytest.mark.parametrize(("env_id", "episodes"), [(CARTPOLE, 20), (PENDULUM, 5)])
    def test_recovers_expert_actions_from_random_exploration(self, env_id, episodes):
        spec = action_spec(env_id)
        explored = explore(random_actions(spec, np.random.default_rng(0)), env_id, episodes=episodes, seed=0)
        idm = train_inverse_dynamics(inverse_dynamics_config(CONFIG), explored)
        demos = collect(get_expert(env_id), env_id, episodes=2, seed=100)
        inferred = idm.infer(demos.observations, demos.next_observations)
        assert idm.transitions == explored.num_transitions
        if spec.type == "discrete":
            accuracy = float(np.mean(inferred == demos.actions))
            print(f"\n{env_id} IDM: val_accuracy {idm.val_accuracy:.3f}, on expert pairs {accuracy:.3f}")
            assert idm.val_accuracy >= 0.95
            assert accuracy >= 0.95
        else:
            error = float(np.mean(np.abs(inferred - demos.actions)))
            corr = float(np.corrcoef(inferred[:, 0], demos.actions[:, 0])[0, 1])
            print(
                f"\n{env_id} IDM: val_loss {idm.val_loss:.4f}, "
                f"on expert pairs |error| {error:.3f}, r {corr:.4f}"
            )
            assert idm.val_accuracy is None
            assert corr >= 0.98
            assert error <= 0.2  # torques span [-2, 2]

    def test_needs_actions_and_next_observations(self, expert_demos):
        with pytest.raises(ValueError, match="transitions"):
            train_inverse_dynamics(CONFIG, replace(expert_demos, next_observations=None))


class TestLabelling:
    def test_uses_next_observations_when_present(self, expert_demos):
        rows, next_obs = consecutive_pairs(expert_demos)
        assert len(rows) == expert_demos.num_transitions
        np.testing.assert_array_equal(next_obs, expert_demos.next_observations)

    def test_without_next_observations_drops_each_episodes_last_step(self):
        obs = np.arange(12, dtype=np.float32).reshape(6, 2)  # (6, 2)
        demos = Demonstrations(obs, None, episode_ids=np.array([0, 1, 1, 1, 2, 2]))
        rows, next_obs = consecutive_pairs(demos)
        np.testing.assert_array_equal(rows, [1, 2, 4])
        np.testing.assert_array_equal(next_obs, obs[[2, 3, 5]])

    def test_one_step_episodes_vanish_and_ids_are_renumbered(self):
        obs = np.arange(12, dtype=np.float32).reshape(6, 2)

        class Constant:  # stands in for an InverseDynamics
            def infer(self, s, s_next):
                return np.ones(len(s), dtype=np.int64)

        demos = Demonstrations(obs, None, episode_ids=np.array([0, 1, 1, 1, 2, 2]))
        labelled = label_demonstrations(demos, Constant(), ActionSpec("discrete", 1, 2))
        np.testing.assert_array_equal(labelled.episode_ids, [0, 0, 1])
        np.testing.assert_array_equal(labelled.observations, obs[[1, 2, 4]])
        assert labelled.action_spec.type == "discrete" and labelled.actions.tolist() == [1, 1, 1]


class TestTrainBCO:
    @pytest.mark.parametrize("keep_next", [True, False], ids=["next_observations", "next_rows"])
    def test_cartpole_reaches_expert_return(self, expert_demos, keep_next):
        epochs: list[int] = []
        result = train_bco(
            CONFIG,
            observations_only(expert_demos, keep_next=keep_next),
            CARTPOLE,
            on_epoch=lambda metrics, state: epochs.append(metrics.epoch),
        )
        scores = evaluate(lambda obs: result.policy.predict(obs).actions, CARTPOLE, episodes=10, seed=0)
        print(
            f"\nBCO CartPole ({'next_observations' if keep_next else 'next rows'}): "
            f"mean {scores.mean_return:.1f}, returns {scores.returns}"
        )
        print("notes:", result.notes)
        assert scores.mean_return >= EXPERT_RETURN_MARK
        assert result.policy.spec.action == action_spec(CARTPOLE)
        assert epochs == list(range(1, len(result.history) + 1))  # on_epoch reaches the final training
        assert any("inverse dynamics" in note and "val_accuracy" in note for note in result.notes)

    def test_resume_continues_the_final_training(self, expert_demos):
        demos = observations_only(expert_demos)
        config = replace(CONFIG, epochs=4)
        checkpoints: list[bytes] = []

        def keep_epoch_2(metrics, state):
            if metrics.epoch == 2:
                checkpoints.append(state.to_bytes())

        options = BcoOptions(exploration_episodes=10)
        idm = short_idm(config)
        whole = train_bco(config, demos, CARTPOLE, options, on_epoch=keep_epoch_2, idm_config=idm)
        resumed = train_bco(config, demos, CARTPOLE, options, resume=checkpoints[0], idm_config=idm)

        def without_speed(history):
            return [{k: v for k, v in epoch.items() if k != "samples_per_s"} for epoch in history]

        assert without_speed(resumed.history) == without_speed(whole.history)
        for a, b in zip(weights(whole.policy), weights(resumed.policy), strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)

    def test_alpha_iterations_explore_with_the_policy(self, expert_demos):
        demos = observations_only(expert_demos)
        config = replace(CONFIG, epochs=5)
        options = BcoOptions(exploration_episodes=4, iterations=2)
        result = train_bco(config, demos, CARTPOLE, options, idm_config=short_idm(config))
        note = next(n for n in result.notes if n.startswith("bco:"))
        print("\n" + note)
        assert "2 x 4 episodes" in note

    def test_continuous_env(self):
        demos = collect(get_expert(PENDULUM), PENDULUM, episodes=2, seed=100)
        config = replace(CONFIG, epochs=3)
        result = train_bco(
            config, observations_only(demos), PENDULUM, BcoOptions(exploration_episodes=3),
            idm_config=short_idm(config),
        )
        actions = result.policy.predict(demos.observations[:5]).actions
        assert actions.shape == (5, 1) and actions.dtype == np.float32
        assert any("val_loss" in note for note in result.notes)


class TestRejects:
    def test_demonstrations_with_actions(self, expert_demos):
        with pytest.raises(ValueError, match="actions"):
            train_bco(CONFIG, expert_demos, CARTPOLE)

    def test_observations_of_another_env(self, expert_demos):
        demos = observations_only(expert_demos)
        narrow = replace(demos, observations=demos.observations[:, :3], next_observations=None)
        with pytest.raises(ValueError, match="observations"):
            train_bco(CONFIG, narrow, CARTPOLE)

    def test_nothing_to_label(self):
        demos = Demonstrations(np.zeros((3, 4), np.float32), None, episode_ids=np.arange(3))
        with pytest.raises(ValueError, match="observations"):
            train_bco(CONFIG, demos, CARTPOLE, BcoOptions(exploration_episodes=2))

    @pytest.mark.parametrize(
        ("field", "value"),
        [("exploration_episodes", 0), ("iterations", 0), ("iterations", 51), ("iterations", 2.0)],
    )
    def test_options_out_of_bounds(self, field, value):
        with pytest.raises(ValueError, match=field):
            BcoOptions(**{field: value})

    def test_unknown_env(self, expert_demos):
        with pytest.raises(ValueError, match="unsupported environment"):
            train_bco(CONFIG, observations_only(expert_demos), "NoSuchEnv-v0")
