"""ONNX export: onnxruntime gives what Policy.predict gives, for any batch size."""

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from learning.serving.export import to_onnx
from tests.learning.test_policy import trained

CASES = [
    ("continuous", 1, {}),
    ("continuous", 3, {"observation_mask": (2, 5)}),
    ("continuous", 2, {"bound_actions": True, "activation": "tanh"}),
    ("discrete", 1, {}),
    ("discrete", 4, {"observation_mask": (0,), "activation": "elu"}),
]


def session(policy):
    model = to_onnx(policy)
    onnx.checker.check_model(onnx.load_from_string(model))
    return ort.InferenceSession(model, providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("kind,members,config", CASES)
@pytest.mark.parametrize("goal_dims", [(), (1, 4)])
def test_onnx_matches_predict(kind, members, config, goal_dims):
    policy, demos = trained(kind, members, goal_dims=goal_dims, **config)
    sess = session(policy)
    outputs = [o.name for o in sess.get_outputs()]
    expected_inputs = ["observations", "goals"] if goal_dims else ["observations"]
    assert [i.name for i in sess.get_inputs()] == expected_inputs
    rng = np.random.default_rng(0)
    for batch in (1, 5, 33):  # the export traced batch 2: the axis is dynamic
        obs = demos.observations[:batch] + rng.normal(size=(batch, 6)).astype(np.float32)
        feeds = {"observations": obs}
        goals = None
        if goal_dims:
            goals = rng.normal(size=(batch, len(goal_dims))).astype(np.float32)
            feeds["goals"] = goals
        got = dict(zip(outputs, sess.run(None, feeds), strict=True))
        want = policy.predict(obs, goals)
        for name, value in got.items():
            expected = getattr(want, name)
            assert value.shape == expected.shape and value.dtype == expected.dtype
            np.testing.assert_allclose(value, expected, atol=1e-5, err_msg=name)


def test_output_names():
    continuous, _ = trained("continuous", 2)
    discrete, _ = trained("discrete", 2)
    assert [o.name for o in session(continuous).get_outputs()] == ["actions", "std"]
    assert [o.name for o in session(discrete).get_outputs()] == [
        "actions",
        "probabilities",
        "entropy",
        "agreement",
    ]
