"""Chunk execution in rollouts: receding horizon, ACT temporal ensembling, history."""

import numpy as np
import pytest

from learning.envs.chunk_execution import ChunkExecutor, Execution
from learning.envs.experts import get_expert
from learning.envs.rollout import evaluate


class StepCountingPolicy:
    """A chunked policy whose chunk k-th action is (call_step + k): what was executed is readable."""

    def __init__(self, chunk_size: int, history: int = 0):
        self.chunk_size, self.history = chunk_size, history
        self.histories: list[np.ndarray | None] = []

    def __call__(self, observations: np.ndarray, history: np.ndarray | None) -> np.ndarray:
        self.histories.append(None if history is None else history.copy())
        step = observations[:, :1]  # (n, 1): the test feeds the step number as observation
        return step[:, None, :] + np.arange(self.chunk_size, dtype=np.float32)[None, :, None]  # (n, C, 1)


def run(executor: ChunkExecutor, steps: int, episodes=(0,)) -> np.ndarray:
    ids = np.array(episodes)
    out = []
    for t in range(steps):
        obs = np.full((len(ids), 1), 100.0 * t, dtype=np.float32) + ids[:, None]
        out.append(executor.act_episodes(obs, ids))
    return np.stack(out)  # (steps, n, 1)


class TestRecedingHorizon:
    def test_executes_n_actions_of_each_chunk_then_replans(self):
        policy = StepCountingPolicy(chunk_size=4)
        executor = ChunkExecutor(policy, chunk_size=4, history=0, execution=Execution(execute_steps=3))
        actions = run(executor, 7)[:, 0, 0]
        # chunks asked at steps 0, 3, 6 (observation 100 t); each executes its first 3 actions
        assert actions.tolist() == [0, 1, 2, 300, 301, 302, 600]
        assert executor.policy_calls == 3

    def test_episodes_keep_their_own_queues(self):
        policy = StepCountingPolicy(chunk_size=2)
        executor = ChunkExecutor(policy, chunk_size=2, history=0, execution=Execution(execute_steps=2))
        actions = run(executor, 3, episodes=(0, 5))[:, :, 0]
        assert actions.tolist() == [[0, 5], [1, 6], [200, 205]]

    @pytest.mark.parametrize(("field", "execution"), [
        ("execute_steps", Execution(execute_steps=0)),
        ("execute_steps", Execution(execute_steps=5)),
        ("temporal_ensemble", Execution(temporal_ensemble=-1.0)),
    ])
    def test_refuses_settings_that_do_not_fit(self, field, execution):
        with pytest.raises(ValueError, match=field):
            ChunkExecutor(StepCountingPolicy(4), chunk_size=4, history=0, execution=execution)


class TestTemporalEnsembling:
    def test_weighted_average_of_covering_chunks_oldest_weighted_most(self):
        m, chunk = 0.5, 3
        executor = ChunkExecutor(
            StepCountingPolicy(chunk), chunk_size=chunk, history=0, execution=Execution(temporal_ensemble=m)
        )
        actions = run(executor, 4)[:, 0, 0]
        # step t is covered by the chunks of steps max(0, t-2)..t; chunk s says 100 s + (t - s) for step t
        for t in range(4):
            starts = list(range(max(0, t - chunk + 1), t + 1))
            values = np.array([100.0 * s + (t - s) for s in starts])
            weights = np.exp(-m * np.arange(len(starts)))
            assert actions[t] == pytest.approx((weights * values).sum() / weights.sum())
        assert executor.policy_calls == 4  # asks at every step


class TestHistory:
    def test_history_is_the_previous_observations_padded_with_the_first(self):
        policy = StepCountingPolicy(chunk_size=1, history=2)
        executor = ChunkExecutor(policy, chunk_size=1, history=2, execution=Execution())
        run(executor, 4)
        seen = [h[0, :, 0].tolist() for h in policy.histories]
        assert seen == [[0, 0], [0, 0], [0, 100], [100, 200]]


def test_chunks_of_the_expert_executed_in_a_real_env_keep_its_return():
    """An open-loop chunk of 1 (the expert's own action) is the expert; the episodic path is
    the same rollout loop as plain evaluation."""
    expert = get_expert("Pendulum-v1")
    executor = ChunkExecutor(
        lambda obs, _h: expert(obs)[:, None, :], chunk_size=1, history=0, execution=Execution()
    )
    assert evaluate(executor, "Pendulum-v1", episodes=3, seed=0).returns == evaluate(
        expert, "Pendulum-v1", episodes=3, seed=0
    ).returns
