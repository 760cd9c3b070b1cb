"""The human-like demonstrators of the learning-quality proof: bimodal and pausing Reacher."""

import numpy as np

from learning.envs.demonstrators import BimodalReacher, pausing_reacher, reacher_hold
from learning.envs.rollout import collect, evaluate

EPISODES = 12


class TestBimodalReacher:
    def test_every_episode_keeps_its_elbow_and_reaches_the_target(self):
        demonstrator = BimodalReacher(seed=0)
        demos = collect(demonstrator, "Reacher-v5", episodes=EPISODES, seed=0)
        final = demos.observations[[s.stop - 1 for s in demos.episode_slices()]]
        elbow = np.arctan2(final[:, 3], final[:, 1])  # (E,) q2
        up = np.array([demonstrator.elbow_up(i) for i in range(EPISODES)])
        assert 0 < up.sum() < EPISODES  # both solutions are demonstrated
        assert np.all((elbow > 0) == up)  # elbow up is the positive IK solution, kept all episode
        result = evaluate(BimodalReacher(seed=0), "Reacher-v5", episodes=EPISODES, seed=0)
        assert result.success_rate == 1.0

    def test_same_episodes_whatever_the_batching(self):
        a = collect(BimodalReacher(0), "Reacher-v5", episodes=5, seed=3, num_envs=1)
        b = collect(BimodalReacher(0), "Reacher-v5", episodes=5, seed=3, num_envs=8)
        np.testing.assert_array_equal(a.actions, b.actions)


class TestPausingReacher:
    def test_waits_holds_still_and_still_reaches_the_target(self):
        demonstrator = pausing_reacher(seed=0)
        demos = collect(demonstrator, "Reacher-v5", episodes=EPISODES, seed=0)
        holds = 0
        for i, rows in enumerate(demos.episode_slices()):
            plan = demonstrator.schedule(i)[: rows.stop - rows.start]
            obs, actions = demos.observations[rows], demos.actions[rows]
            np.testing.assert_allclose(actions[plan], reacher_hold(obs[plan]), rtol=1e-6)
            holds += int(plan.sum())
        assert holds > EPISODES  # the set really hesitates
        assert evaluate(pausing_reacher(seed=0), "Reacher-v5", episodes=EPISODES, seed=0).success_rate == 1.0
