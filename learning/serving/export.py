"""ONNX export of the full served computation of a ``Policy``."""

from __future__ import annotations

import contextlib
import io
import warnings
from collections.abc import Iterator

import onnx
import torch
from onnx import numpy_helper
from torch import Tensor, nn

from learning.models.base import PolicyModel
from learning.serving.policy import Policy

OPSET = 17


class _Served(nn.Module):
    """The named inputs, in ``input_names`` order -> the named outputs of the model's ``serve``."""

    def __init__(self, model: PolicyModel, input_names: list[str]) -> None:
        super().__init__()
        self.model = model
        self.input_names = input_names
        self.names: list[str] = []

    def outputs(self, *inputs: Tensor) -> dict[str, Tensor]:
        named = dict(zip(self.input_names, inputs, strict=True))
        images = {n.partition(".")[2]: t for n, t in named.items() if n.startswith("images.")}
        past = {n.partition(".")[2]: t for n, t in named.items() if n.startswith("image_history.")}
        return self.model.serve(named["observations"], named.get("goals"), named.get("history"), None,
                                images or None, past or None)

    def forward(self, *inputs: Tensor) -> tuple[Tensor, ...]:
        out = self.outputs(*inputs)
        return tuple(out[name] for name in self.names)


def _example_inputs(policy: Policy) -> dict[str, Tensor]:
    """One example of each input the exported graph takes (batch 2), by name."""
    spec, steps = policy.spec, policy.model.history
    inputs = {"observations": torch.zeros(2, spec.observation_dim)}
    if policy.goal_conditioned:
        inputs["goals"] = torch.zeros(2, len(spec.goal_dims))
    if steps:
        inputs["history"] = torch.zeros(2, steps, spec.observation_dim)
    for camera, shape in sorted(spec.images.items()):
        inputs[f"images.{camera}"] = torch.zeros(2, *shape, dtype=torch.uint8)
    if steps:
        for camera, shape in sorted(spec.images.items()):
            inputs[f"image_history.{camera}"] = torch.zeros(2, steps, *shape, dtype=torch.uint8)
    return inputs


def to_onnx(policy: Policy) -> bytes:
    """ONNX model bytes with the same outputs as ``Policy.predict``.

    Inputs: ``observations`` (batch, obs_dim) float32 (obs_dim may be 0 for a camera policy),
    for a goal-conditioned policy ``goals`` (batch, goal_dim), for one that takes a history
    ``history`` (batch, H, obs_dim); for each camera ``images.<cam>`` (batch, height, width,
    channels) uint8 and, with a history, ``image_history.<cam>`` (batch, H, height, width,
    channels) uint8, oldest first. Outputs: those of its ``serve``: ``actions`` and ``std``
    (continuous), or ``actions`` (int64), ``probabilities``, ``entropy``, ``agreement``
    (discrete); plus ``mode_weights`` (``gmm``) and ``action_chunks`` (``act``). The batch axis
    is dynamic. Normalisation, the observation mask, the image encoders, every ensemble member
    and the ensemble reduction are inside the graph. ``diffusion`` (a sampling loop) raises
    ValueError: safetensors only.
    """
    if not policy.model.exports_onnx:
        raise ValueError(f"format: {policy.spec.policy_type} policies are offered as safetensors only")
    named = _example_inputs(policy)
    input_names = list(named)
    inputs = tuple(named.values())
    served = _Served(policy.model, input_names).eval()
    with torch.no_grad():
        served.names = list(served.outputs(*inputs))
    dynamic = {name: {0: "batch"} for name in input_names + served.names}
    buffer = io.BytesIO()
    # The TorchScript exporter (dynamo=False) needs no onnxscript; it warns that it is legacy.
    # The transformer's inference fast path is one fused op ONNX does not have: off while
    # tracing (a process-wide switch; predicts meanwhile only run the unfused, same-result ops).
    fast_path = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    with torch.no_grad(), warnings.catch_warnings(), _restore_fast_path(fast_path):
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)  # history shape checks
        torch.onnx.export(
            served,
            inputs,
            buffer,  # type: ignore[arg-type]  # file-like objects are accepted
            dynamo=False,
            input_names=input_names,
            output_names=served.names,
            dynamic_axes=dynamic,
            opset_version=OPSET,
        )
    state = {f"model.{name}": tensor for name, tensor in served.model.state_dict().items()}
    return _untie_empty_initializers(buffer.getvalue(), state)


def _untie_empty_initializers(model_bytes: bytes, state: dict[str, Tensor]) -> bytes:
    """Give back their own initializers to the empty buffers the exporter tied together.

    Its initializer de-duplication compares values only, so a policy without state (its empty
    float ``input_mean``/``input_std`` and empty int64 ``observation_index``) comes out with
    ``input_mean = Identity(observation_index)``: an int64 tensor where a float is expected,
    which onnxruntime refuses. Each such Identity becomes an initializer of the buffer itself.
    """
    model = onnx.load_from_string(model_bytes)
    graph = model.graph
    initializers = {i.name: i for i in graph.initializer}
    tied = [n for n in graph.node if n.op_type == "Identity" and n.input[0] in initializers
            and n.output[0] in state and state[n.output[0]].numel() == 0]
    if not tied:
        return model_bytes
    for node in tied:
        graph.node.remove(node)
        graph.initializer.append(numpy_helper.from_array(state[node.output[0]].numpy(), name=node.output[0]))
    return model.SerializeToString()


@contextlib.contextmanager
def _restore_fast_path(enabled: bool) -> Iterator[None]:
    try:
        yield
    finally:
        torch.backends.mha.set_fastpath_enabled(enabled)
