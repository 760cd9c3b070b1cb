"""ONNX export of the full served computation of a ``Policy``."""

from __future__ import annotations

import contextlib
import io
import warnings
from collections.abc import Iterator

import torch
from torch import Tensor, nn

from learning.models.base import PolicyModel
from learning.serving.policy import Policy

OPSET = 17


class _Served(nn.Module):
    """observations [, goals] [, history] -> the named outputs of the model's ``serve``, as a tuple."""

    def __init__(self, model: PolicyModel, goal_conditioned: bool) -> None:
        super().__init__()
        self.model = model
        self.goal_conditioned = goal_conditioned
        self.names: list[str] = []

    def outputs(self, observations: Tensor, *extra: Tensor) -> dict[str, Tensor]:
        goals = extra[0] if self.goal_conditioned else None
        history = extra[-1] if self.model.history else None
        return self.model.serve(observations, goals, history)

    def forward(self, observations: Tensor, *extra: Tensor) -> tuple[Tensor, ...]:
        out = self.outputs(observations, *extra)
        return tuple(out[name] for name in self.names)


def to_onnx(policy: Policy) -> bytes:
    """ONNX model bytes with the same outputs as ``Policy.predict``.

    Inputs: ``observations`` (batch, obs_dim) float32, for a goal-conditioned policy
    ``goals`` (batch, goal_dim), and for one that takes a history ``history`` (batch, H,
    obs_dim). Outputs: those of its ``serve``: ``actions`` and ``std`` (continuous), or
    ``actions`` (int64), ``probabilities``, ``entropy``, ``agreement`` (discrete); plus
    ``mode_weights`` (``gmm``) and ``action_chunks`` (``act``). The batch axis is dynamic.
    Normalisation, the observation mask, every ensemble member and the ensemble reduction
    are inside the graph. ``diffusion`` (a sampling loop) raises ValueError: safetensors only.
    """
    if not policy.model.exports_onnx:
        raise ValueError(f"format: {policy.spec.policy_type} policies are offered as safetensors only")
    obs = torch.zeros(2, policy.spec.observation_dim)
    inputs: tuple[Tensor, ...] = (obs,)
    input_names = ["observations"]
    if policy.goal_conditioned:
        inputs += (torch.zeros(2, len(policy.spec.goal_dims)),)
        input_names.append("goals")
    if policy.model.history:
        inputs += (torch.zeros(2, policy.model.history, policy.spec.observation_dim),)
        input_names.append("history")
    served = _Served(policy.model, policy.goal_conditioned).eval()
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
    return buffer.getvalue()


@contextlib.contextmanager
def _restore_fast_path(enabled: bool) -> Iterator[None]:
    try:
        yield
    finally:
        torch.backends.mha.set_fastpath_enabled(enabled)
