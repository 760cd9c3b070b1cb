"""A chunked family's default execution chosen at the end of training (``learning.train.execution``):
smoothed where the demonstrations are not a function of the state, re-planning every step where
they are, the request's own setting kept, and the choice stored in the spec and the notes."""

from dataclasses import replace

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
"""Small sizes: a few seconds of training."""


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


def test_precise_demonstrations_replan_every_step(precise):
    result = train("act", precise)
    options = result.policy.spec.options
    assert (options["execute_steps"], options["temporal_ensemble"]) == (1, None)
    note = chosen_note(result)
    assert "re-plans every step" in note and f"(< {SMOOTHING_THRESHOLD}" in note
    assert result.notes[-1].startswith("stopped after")  # why training stopped stays last
    assert result.policy.spec.extra["train_config"]["execute_steps"] is None  # the request's


def test_demonstrations_the_state_does_not_tell_get_temporal_ensembling(noisy):
    result = train("act", noisy)
    spec = result.policy.spec
    assert (spec.options["execute_steps"], spec.options["temporal_ensemble"]) == (1, 0.01)
    assert f"(>= {SMOOTHING_THRESHOLD}" in chosen_note(result)
    loaded = Policy.from_files(*result.policy.to_files())  # stored in the artifact's spec
    execution = default_execution(loaded.spec.options)
    assert (execution.execute_steps, execution.temporal_ensemble) == (1, 0.01)


def test_residual_is_one_minus_r2_of_the_served_first_action(precise, noisy):
    """Near 0 where the state tells the action, near 1 or more where it does not."""
    values = {}
    for name, data in (("precise", precise), ("noisy", noisy)):
        [note] = [n for n in train("act", data).notes if n.startswith("execution:")]
        values[name] = float(note.split("validation error is ")[1].split()[0])
    assert values["precise"] < 0.05 and values["noisy"] > 0.8


@pytest.mark.parametrize("data", ["precise", "noisy"])
def test_diffusion_keeps_its_fixed_default(data, request):
    result = train("diffusion", request.getfixturevalue(data))
    assert (result.policy.spec.options["execute_steps"], result.policy.spec.options["temporal_ensemble"]) == (
        1,
        None,
    )
    assert not [n for n in result.notes if n.startswith("execution:")]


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


def test_camera_data_replans_every_step(noisy):
    """The statistic was not measured on camera data: a pixel pendulum needs re-planning."""
    frames = np.random.default_rng(1).integers(0, 255, (1000, 8, 8, 3), dtype=np.uint8)
    result = train("act", replace(noisy, images={"cam": frames}), max_steps=10)
    assert (result.policy.spec.options["execute_steps"], result.policy.spec.options["temporal_ensemble"]) == (
        1,
        None,
    )
    assert "camera data" in chosen_note(result)
