"""A chunked family's default execution chosen at the end of training (``learning.train.execution``):
smoothed where the demonstrations are not a function of the state, re-planning every step where
they are, the request's own setting kept, and the choice stored in the spec and the notes."""

import numpy as np
import pytest

from learning.algos.bc import train_bc
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.serving.actor import default_execution
from learning.serving.policy import Policy
from learning.train.config import TrainConfig
from learning.train.execution import SMOOTHING_THRESHOLD

SMALL = {
    "act": {"chunk_size": 4, "d_model": 16, "feedforward_dim": 32},
    "diffusion": {"horizon": 4, "sampling_steps": 4, "diffusion_steps": 20},
}


def demos(*, precise: bool) -> Demonstrations:
    """40 episodes of 25 steps; actions a smooth function of the state, or noise the state
    does not tell."""
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (1000, 2)).astype(np.float32)
    if precise:
        actions = (0.8 * x[:, :1] - 0.5 * x[:, 1:]).astype(np.float32)
    else:
        actions = rng.uniform(-1, 1, (1000, 1)).astype(np.float32)
    return Demonstrations(
        observations=x,
        actions=actions,
        episode_ids=np.arange(1000) // 25,
        action_spec=ActionSpec("continuous", 1, None, [-1.0], [1.0]),
    )


def train(policy_type, data, **extra):
    config = {"policy_type": policy_type, **SMALL[policy_type], "hidden_dims": [32, 32], **extra}
    return train_bc(TrainConfig.from_dict({"max_steps": 150, **config}), data)


@pytest.fixture(scope="module")
def precise():
    return demos(precise=True)


@pytest.fixture(scope="module")
def noisy():
    return demos(precise=False)


def chosen_note(result):
    [note] = [n for n in result.notes if n.startswith("execution:")]
    return note


@pytest.mark.parametrize("policy_type", ["act", "diffusion"])
def test_precise_demonstrations_replan_every_step(policy_type, precise):
    result = train(policy_type, precise)
    options = result.policy.spec.options
    assert (options["execute_steps"], options["temporal_ensemble"]) == (1, None)
    note = chosen_note(result)
    assert "re-plans every step" in note and f"(< {SMOOTHING_THRESHOLD}" in note
    assert result.notes[-1].startswith("stopped after")  # why training stopped stays last
    assert result.policy.spec.extra["train_config"]["execute_steps"] is None  # the request's


@pytest.mark.parametrize(("policy_type", "expected"), [("act", (1, 0.01)), ("diffusion", (4, None))])
def test_demonstrations_the_state_does_not_tell_get_smoothed_chunks(policy_type, expected, noisy):
    result = train(policy_type, noisy)
    spec = result.policy.spec
    assert (spec.options["execute_steps"], spec.options["temporal_ensemble"]) == expected
    assert f"(>= {SMOOTHING_THRESHOLD}" in chosen_note(result)
    loaded = Policy.from_files(*result.policy.to_files())  # stored in the artifact's spec
    execution = default_execution(loaded.spec.options)
    assert (execution.execute_steps, execution.temporal_ensemble) == expected


def test_diffusion_executes_at_most_its_horizon(noisy):
    spec = train("diffusion", noisy, horizon=2).policy.spec
    assert spec.options["execute_steps"] == 2


@pytest.mark.parametrize(
    ("extra", "expected"),
    [({"execute_steps": 2}, (2, None)), ({"temporal_ensemble": 0.1}, (1, 0.1))],
)
def test_the_requests_own_execution_wins(extra, expected, noisy):
    result = train("act", noisy, **extra)
    options = result.policy.spec.options
    assert (options["execute_steps"], options["temporal_ensemble"]) == expected
    assert not [n for n in result.notes if n.startswith("execution:")]


def test_without_validation_nothing_is_measured(noisy):
    result = train("act", noisy, val_split=0)
    assert result.policy.spec.options["execute_steps"] == 1
    assert result.policy.spec.options["temporal_ensemble"] is None
    assert "no validation episodes" in chosen_note(result)


def test_single_action_families_choose_nothing(noisy):
    result = train_bc(TrainConfig.from_dict({"max_steps": 20}), noisy)
    assert "execute_steps" not in result.policy.spec.options
    assert not [n for n in result.notes if n.startswith("execution:")]
