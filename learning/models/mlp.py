"""Networks: a batched ensemble MLP and the policy network around it (normalisation, head).

An ensemble of E MLPs is one module whose weights are stacked along a leading member axis
and evaluated with one ``baddbmm`` per layer. Training does not use autograd: an MLP's
backward pass is a handful of batched matmuls, and writing it out (``EnsembleMLP.backward``)
removes the autograd engine's per-node overhead, which dominates small networks on a CPU.
``tests/learning/test_networks.py`` checks it against autograd.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import pairwise
from typing import NamedTuple

import torch
from torch import Tensor, nn

from learning.data.demonstrations import ActionSpec
from learning.train.config import ACTIVATIONS

_aten = torch.ops.aten


def _activate_(z: Tensor, name: str) -> Tensor:
    """Activation applied in place (autograd still works: each op backpropagates from its result)."""
    if name == "relu":
        return z.relu_()
    if name == "tanh":
        return z.tanh_()
    return nn.functional.elu_(z)


def _activation_backward(grad: Tensor, result: Tensor, name: str) -> Tensor:
    """Gradient w.r.t. the pre-activation, from the gradient w.r.t. the activation `result`."""
    if name == "relu":
        return _aten.threshold_backward(grad, result, 0)
    if name == "tanh":
        return _aten.tanh_backward(grad, result)
    return _aten.elu_backward(grad, 1.0, 1, 1.0, True, result)


class EnsembleMLP(nn.Module):
    """E independent MLPs with stacked weights, evaluated in one batched pass.

    Hidden layer k has ``weights[k]`` (E, in, out); the output layer is stored transposed,
    (E, out, in), because MKL's batched GEMM is several times faster with a thin output
    operand in that layout (forward and backward). ``biases[k]`` is (E, 1, out).
    Members differ by initialisation (PyTorch's ``nn.Linear`` uniform scheme, one draw per
    member); ``train_bc`` also gives each its own bootstrap resample.
    """

    def __init__(
        self,
        *,
        ensemble_size: int,
        input_dim: int,
        output_dim: int,
        hidden_dims: Sequence[int],
        activation: str = "relu",
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation: must be {' | '.join(ACTIVATIONS)}, got {activation!r}")
        self.ensemble_size = ensemble_size
        self.activation = activation
        dims = [input_dim, *hidden_dims, output_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for k, (fan_in, fan_out) in enumerate(pairwise(dims)):
            last = k == len(dims) - 2
            shape = (ensemble_size, fan_out, fan_in) if last else (ensemble_size, fan_in, fan_out)
            bound = 1.0 / math.sqrt(fan_in)
            w = torch.empty(shape).uniform_(-bound, bound, generator=generator)
            b = torch.empty(ensemble_size, 1, fan_out).uniform_(-bound, bound, generator=generator)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))

    @property
    def num_layers(self) -> int:
        return len(self.weights)

    def operands(self) -> Operands:
        """Views of the parameters in the layouts the batched matmuls take.

        They stay valid while the parameters are updated in place, so a training loop
        builds them once instead of indexing ``ParameterList`` and transposing every step.
        """
        weights, last = list(self.weights), self.num_layers - 1
        return Operands(
            biases=list(self.biases),
            forward=[w.transpose(1, 2) if k == last else w for k, w in enumerate(weights)],
            backward=[w if k == last else w.transpose(1, 2) for k, w in enumerate(weights)],
        )

    def forward(
        self,
        x: Tensor,
        *,
        dropout_masks: Sequence[Tensor] | None = None,
        cache: tuple[list[Tensor], list[Tensor]] | None = None,
        operands: Operands | None = None,
    ) -> Tensor:
        """(E, B, in) or (B, in) shared by all members -> (E, B, out).

        ``dropout_masks[k]`` (E, B, hidden_k), already scaled by 1/(1-p), multiplies the
        activation of hidden layer k. ``cache`` = (layer_inputs, activations) lists that
        ``backward`` needs; they are filled when given.
        """
        ops = operands or self.operands()
        if x.dim() == 2:
            x = x.expand(self.ensemble_size, *x.shape)  # (E, B, in), no copy
        h = x
        last = len(ops.forward) - 1
        for k in range(last):
            a = _activate_(torch.baddbmm(ops.biases[k], h, ops.forward[k]), self.activation)
            if cache is not None:
                cache[0].append(h)
                cache[1].append(a)
            h = a if dropout_masks is None else a * dropout_masks[k]  # (E, B, hidden_k)
        if cache is not None:
            cache[0].append(h)
        return torch.baddbmm(ops.biases[last], h, ops.forward[last])  # (E, B, out)

    def backward(
        self,
        grad_out: Tensor,
        cache: tuple[list[Tensor], list[Tensor]],
        weight_grads: Sequence[Tensor],
        bias_grads: Sequence[Tensor],
        dropout_masks: Sequence[Tensor] | None = None,
        operands: Operands | None = None,
    ) -> None:
        """Write d(loss)/d(parameters) into ``weight_grads``/``bias_grads`` (overwritten).

        ``grad_out`` (E, B, out) is d(loss)/d(output) of the ``forward`` that filled ``cache``
        with the same ``dropout_masks``. No gradient is computed for the network input.
        """
        ops = operands or self.operands()
        inputs, activations = cache
        g = grad_out  # (E, B, out)
        last = len(ops.backward) - 1
        for k in range(last, -1, -1):
            h = inputs[k]  # (E, B, in_k)
            if k == last:
                torch.bmm(g.transpose(1, 2), h, out=weight_grads[k])  # (E, out, in)
            else:
                torch.bmm(h.transpose(1, 2), g, out=weight_grads[k])  # (E, in, out)
            torch.sum(g, dim=1, keepdim=True, out=bias_grads[k])  # (E, 1, out)
            if k == 0:
                break
            g = torch.bmm(g, ops.backward[k])  # (E, B, in_k) = d(loss)/d(h)
            if dropout_masks is not None:
                g = g.mul_(dropout_masks[k - 1])
            g = _activation_backward(g, activations[k - 1], self.activation)


class Operands(NamedTuple):
    """Per-layer matmul operands of an ``EnsembleMLP`` (views of its parameters)."""

    biases: list[Tensor]
    """(E, 1, out) per layer."""
    forward: list[Tensor]
    """(E, in, out) per layer: the right operand of the forward ``baddbmm``."""
    backward: list[Tensor]
    """(E, out, in) per layer: the right operand of the input-gradient ``bmm``."""


class PolicyNetwork(nn.Module):
    """Observation (+ goal) -> per-member actions (continuous) or logits (discrete).

    Inside: the kept-observation index (``observation_mask`` removed), the goal indices,
    input standardisation, the ``EnsembleMLP``, and for continuous actions the
    de-standardisation of outputs or the tanh squashing into [low, high].
    """

    observation_index: Tensor  # (kept,) int64
    goal_index: Tensor  # (goal_dim,) int64
    input_mean: Tensor  # (input_dim,)
    input_std: Tensor  # (input_dim,)
    action_mean: Tensor  # (act_dim,), continuous only
    action_std: Tensor  # (act_dim,), continuous only
    action_low: Tensor  # (act_dim,), bounded only
    action_high: Tensor  # (act_dim,), bounded only

    def __init__(
        self,
        *,
        observation_dim: int,
        action: ActionSpec,
        hidden_dims: Sequence[int],
        activation: str = "relu",
        ensemble_size: int = 1,
        goal_dims: Sequence[int] = (),
        observation_mask: Sequence[int] = (),
        bound_actions: bool = False,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if action.type not in ("continuous", "discrete"):
            raise ValueError(f"action.type: must be continuous | discrete, got {action.type!r}")
        self.discrete = action.type == "discrete"
        self.bounded = bound_actions and not self.discrete
        masked = set(observation_mask)
        kept = [i for i in range(observation_dim) if i not in masked]
        self.register_buffer("observation_index", torch.tensor(kept, dtype=torch.int64))
        self.register_buffer("goal_index", torch.tensor(list(goal_dims), dtype=torch.int64))
        self.goal_dim = len(goal_dims)
        self.input_dim = len(kept) + self.goal_dim
        self.output_dim = int(action.num_actions or 0) if self.discrete else action.dim
        if self.input_dim < 1 or self.output_dim < 1:
            raise ValueError("observation_mask: no input features left, or no action outputs")
        self.register_buffer("input_mean", torch.zeros(self.input_dim))
        self.register_buffer("input_std", torch.ones(self.input_dim))
        if not self.discrete:
            self.register_buffer("action_mean", torch.zeros(self.output_dim))
            self.register_buffer("action_std", torch.ones(self.output_dim))
        if self.bounded:
            self.register_buffer("action_low", torch.tensor(action.low, dtype=torch.float32))
            self.register_buffer("action_high", torch.tensor(action.high, dtype=torch.float32))
        self.mlp = EnsembleMLP(
            ensemble_size=ensemble_size,
            input_dim=self.input_dim,
            output_dim=self.output_dim,
            hidden_dims=hidden_dims,
            activation=activation,
            generator=generator,
        )

    @property
    def goal_conditioned(self) -> bool:
        return self.goal_dim > 0

    def normalize_inputs(self, observations: Tensor, goals: Tensor | None = None) -> Tensor:
        """(B, obs_dim) observations and (B, goal_dim) goals -> (B, input_dim) network input."""
        x = observations.index_select(1, self.observation_index)  # (B, kept)
        if self.goal_conditioned:
            assert goals is not None, "goal-conditioned network needs goals"
            x = torch.cat([x, goals], dim=1)  # (B, kept + goal_dim)
        return (x - self.input_mean) / self.input_std

    def standardized_actions(self, z: Tensor) -> tuple[Tensor, Tensor | None]:
        """Continuous head in standardised action units, for the loss.

        Returns s (E, B, act_dim) and ds/dz (same shape) when actions are tanh-bounded,
        else None (s is z itself).
        """
        if not self.bounded:
            return z, None
        half = (self.action_high - self.action_low) / (2 * self.action_std)  # (act_dim,)
        offset = ((self.action_high + self.action_low) / 2 - self.action_mean) / self.action_std
        t = torch.tanh(z)
        return offset + half * t, half * (1 - t * t)

    def head(self, z: Tensor) -> Tensor:
        """Raw MLP output (E, B, out) -> actions in env units (continuous) or logits (discrete)."""
        if self.discrete:
            return z
        if self.bounded:
            mid = (self.action_high + self.action_low) / 2
            half = (self.action_high - self.action_low) / 2
            return mid + half * torch.tanh(z)
        return z * self.action_std + self.action_mean

    def forward(self, observations: Tensor, goals: Tensor | None = None) -> Tensor:
        """(B, obs_dim) [+ (B, goal_dim)] -> (E, B, act_dim) actions or (E, B, num_actions) logits."""
        return self.head(self.mlp(self.normalize_inputs(observations, goals)))


def reduce_ensemble(out: Tensor, discrete: bool) -> dict[str, Tensor]:
    """Members' outputs (E, B, A) -> the served prediction, as named tensors.

    Continuous: ``actions`` = mean, ``std`` across members (0 for one member).
    Discrete: ``probabilities`` averaged over members, ``actions`` = their argmax,
    ``entropy`` of the averaged distribution, ``agreement`` = fraction of members whose
    own argmax is the ensemble's action.
    """
    if not discrete:
        mean = out.mean(dim=0)  # (B, A)
        std = (out - mean).square().mean(dim=0).sqrt()  # (B, A), population std
        return {"actions": mean, "std": std}
    probs = torch.softmax(out, dim=-1).mean(dim=0)  # (B, K)
    actions = probs.argmax(dim=-1)  # (B,)
    entropy = -(probs * torch.log(probs.clamp_min(1e-30))).sum(dim=-1)  # (B,)
    agreement = (out.argmax(dim=-1) == actions).to(out.dtype).mean(dim=0)  # (B,)
    return {"actions": actions, "probabilities": probs, "entropy": entropy, "agreement": agreement}
