"""ONNX export of camera policies: uint8 ``images.<cam>`` inputs; onnxruntime answers as Policy.predict."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from learning.algos.bc import train_bc
from learning.serving.export import to_onnx
from tests.app.test_predict_images import ACT_HISTORY, CAMERAS, STATE, camera_config, camera_demos

FAMILIES = {
    "mlp": {},
    "mlp ensemble": {"ensemble_size": 2},
    "gmm": {"policy_type": "gmm"},
    "act": {"policy_type": "act", "chunk_size": 2, "d_model": 16, "feedforward_dim": 32},
    "act history": ACT_HISTORY,
}


@pytest.mark.parametrize("options", FAMILIES.values(), ids=FAMILIES.keys())
@pytest.mark.parametrize("state", [STATE, 0], ids=["state", "no state"])
def test_onnx_with_cameras_matches_predict(options, state):
    policy = train_bc(camera_config(**options), camera_demos(state=state)).policy
    model = to_onnx(policy)
    onnx.checker.check_model(onnx.load_from_string(model))
    session = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    steps = policy.model.history
    names = ["observations", *(["history"] if steps else []), "images.top", "images.wrist",
             *(["image_history.top", "image_history.wrist"] if steps else [])]
    assert [i.name for i in session.get_inputs()] == names
    assert {i.name: i.type for i in session.get_inputs()}["images.top"] == "tensor(uint8)"
    rng = np.random.default_rng(3)
    for batch in (1, 5):  # traced at 2: the batch axis is dynamic
        obs = rng.normal(size=(batch, state)).astype(np.float32)
        images = {c: rng.integers(0, 256, size=(batch, *s), dtype=np.uint8) for c, s in CAMERAS.items()}
        past = {c: rng.integers(0, 256, size=(batch, steps, *s), dtype=np.uint8) for c, s in CAMERAS.items()}
        history = rng.normal(size=(batch, steps, state)).astype(np.float32)
        feeds = {"observations": obs, **{f"images.{c}": f for c, f in images.items()}}
        extra = {}
        if steps:
            feeds |= {"history": history, **{f"image_history.{c}": f for c, f in past.items()}}
            extra = {"history": history, "image_history": past}
        want = policy.predict(obs, images=images, **extra)
        outputs = [o.name for o in session.get_outputs()]
        for name, value in zip(outputs, session.run(None, feeds), strict=True):
            expected = getattr(want, name)
            assert value.shape == expected.shape and value.dtype == expected.dtype, name
            np.testing.assert_allclose(value, expected, rtol=1e-4, atol=1e-5, err_msg=name)
