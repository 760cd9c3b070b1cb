"""ONNX export of the full served computation of a ``Policy``."""

from __future__ import annotations

import io
import warnings

import torch
from torch import Tensor, nn

from learning.models.base import PolicyModel
from learning.serving.policy import Policy

OPSET = 17


class _Served(nn.Module):
    """observations [, goals] -> the named outputs of the model's ``serve``, as a tuple."""

    def __init__(self, model: PolicyModel, names: list[str]) -> None:
        super().__init__()
        self.model = model
        self.names = names

    def forward(self, observations: Tensor, goals: Tensor | None = None) -> tuple[Tensor, ...]:
        out = self.model.serve(observations, goals)
        return tuple(out[name] for name in self.names)


def to_onnx(policy: Policy) -> bytes:
    """ONNX model bytes with the same outputs as ``Policy.predict``.

    Inputs: ``observations`` (batch, obs_dim) float32 and, for a goal-conditioned policy,
    ``goals`` (batch, goal_dim). Outputs: ``actions`` and ``std`` (continuous), or
    ``actions`` (int64), ``probabilities``, ``entropy``, ``agreement`` (discrete). The batch
    axis is dynamic. Normalisation, the observation mask, every ensemble member and the
    ensemble reduction are inside the graph.
    """
    if not policy.model.exports_onnx:
        raise ValueError(f"format: {policy.spec.policy_type} policies are offered as safetensors only")
    obs = torch.zeros(2, policy.spec.observation_dim)
    inputs: tuple[Tensor, ...] = (obs,)
    input_names = ["observations"]
    if policy.goal_conditioned:
        inputs += (torch.zeros(2, len(policy.spec.goal_dims)),)
        input_names.append("goals")
    goals = inputs[1] if len(inputs) > 1 else None
    with torch.no_grad():
        names = list(policy.model.serve(obs, goals))
    served = _Served(policy.model, names).eval()
    dynamic = {name: {0: "batch"} for name in input_names + served.names}
    buffer = io.BytesIO()
    # The TorchScript exporter (dynamo=False) needs no onnxscript; it warns that it is legacy.
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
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
    return buffer.getvalue()
