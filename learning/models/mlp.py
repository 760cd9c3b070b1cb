"""The ``mlp`` family: a batched ensemble MLP and the policy model around it.

An ensemble of E MLPs is one module whose weights are stacked along a leading member axis
and evaluated with one ``baddbmm`` per layer. Its training step is a hand-written kernel:
an MLP's backward pass, with the loss (MSE on standardised actions or cross-entropy, and
the action regulariser), is a handful of batched matmuls, and writing it out removes the
autograd engine's per-node overhead, which dominates small networks on a CPU. The kernel
is one ``torch.autograd.Function`` (``MLPLoss``), so the training loop is plain autograd
(``loss.backward()`` fills every parameter's ``.grad``) and other families compose
``EnsembleMLP`` with ordinary autograd ops. ``tests/learning/test_networks.py`` checks
both against plain autograd.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import pairwise
from typing import TYPE_CHECKING, Any, NamedTuple

import torch
from torch import Tensor, nn

from learning.models.base import Batch, FamilyConfig, PolicyModel, is_loss_grad
from learning.models.normalizer import Normalizer
from learning.private_torch import apply
from learning.spec import ACTIVATIONS

if TYPE_CHECKING:
    from learning.spec import PolicySpec, TrainingTerms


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
        self._operands: Operands | None = None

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

    def cached_operands(self) -> Operands:
        """``operands()`` of detached parameters, built once (the training kernel's layouts)."""
        if self._operands is None:
            with torch.no_grad():
                self._operands = self.operands()
        return self._operands

    def _apply(self, fn, recurse=True):  # type: ignore[no-untyped-def]
        self._operands = None  # .double(), .to(): the parameters get new storage
        return super()._apply(fn, recurse)

    def backward(
        self,
        grad_out: Tensor,
        cache: tuple[list[Tensor], list[Tensor]],
        dropout_masks: Sequence[Tensor] | None = None,
        operands: Operands | None = None,
        *,
        input_grad: bool = False,
    ) -> tuple[list[Tensor], list[Tensor], Tensor | None]:
        """(weight grads, bias grads, input grad or None): d(loss)/d(parameters [, input]).

        ``grad_out`` (E, B, out) is d(loss)/d(output) of the ``forward`` that filled ``cache``
        with the same ``dropout_masks``. The input gradient is computed when ``input_grad``.
        """
        ops = operands or self.operands()
        inputs, activations = cache
        last = len(ops.backward) - 1
        weight_grads: list[Tensor] = [grad_out] * (last + 1)
        bias_grads: list[Tensor] = [grad_out] * (last + 1)
        g = grad_out  # (E, B, out)
        for k in range(last, -1, -1):
            h = inputs[k]  # (E, B, in_k)
            if k == last:
                weight_grads[k] = torch.bmm(g.transpose(1, 2), h)  # (E, out, in)
            else:
                weight_grads[k] = torch.bmm(h.transpose(1, 2), g)  # (E, in, out)
            bias_grads[k] = g.sum(dim=1, keepdim=True)  # (E, 1, out)
            if k == 0:
                break
            g = torch.bmm(g, ops.backward[k])  # (E, B, in_k) = d(loss)/d(h)
            if dropout_masks is not None:
                g = g.mul_(dropout_masks[k - 1])
            g = _activation_backward(g, activations[k - 1], self.activation)
        grad_x = torch.bmm(g, ops.backward[0]) if input_grad else None  # (E, B, in)
        return weight_grads, bias_grads, grad_x


class Operands(NamedTuple):
    """Per-layer matmul operands of an ``EnsembleMLP`` (views of its parameters)."""

    biases: list[Tensor]
    """(E, 1, out) per layer."""
    forward: list[Tensor]
    """(E, in, out) per layer: the right operand of the forward ``baddbmm``."""
    backward: list[Tensor]
    """(E, out, in) per layer: the right operand of the input-gradient ``bmm``."""


class MLPLoss(torch.autograd.Function):
    """The MLP family's training loss as one autograd node with a hand-written backward.

    ``MLPLoss.apply(model, x, y, dropout_masks, *parameters)`` -> (loss, fit[, hits]):
    ``loss`` is the members' summed mean losses (so each member gets its own mean's
    gradient) plus ``action_reg_coef`` * mean(prediction^2) per member; ``fit`` is the
    same sum without the regulariser (MSE on standardised actions, or cross-entropy in
    nats; ``loss`` itself when there is none); ``hits`` (E, B, 1) bool marks the ids
    predicted (discrete only), left for the loop's per-epoch mean to reduce.
    x (E, B, in), y (E, B, A) standardised actions or (E, B, 1) int64 ids.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, model: MLPPolicy, x: Tensor, y: Tensor, masks: list[Tensor] | None, *params: Tensor
    ) -> tuple[Tensor, ...]:
        # The metrics are non-differentiable: no zero gradients are made for them in backward.
        ctx.set_materialize_grads(False)
        ctx.model, ctx.masks = model, masks
        cache: tuple[list[Tensor], list[Tensor]] = ([], [])
        ctx.cache = cache
        z = model.mlp.forward(x, dropout_masks=masks, cache=cache, operands=model.mlp.cached_operands())
        members, batch, width = z.shape
        reg = model.train_config.action_reg_coef if model.train_config else 0.0
        weights, scale = model.loss_constants(members, batch, width, z.dtype, z.device)
        if model.discrete:
            logp = torch.log_softmax(z, dim=-1)  # (E, B, K)
            fit = torch.dot(logp.gather(-1, y).view(-1), weights)  # sum of the members' mean nll
            hits = z.argmax(dim=-1, keepdim=True) == y
            grad = logp.exp_().scatter_add_(-1, y, model.minus_ones(y, z.dtype))  # softmax - onehot
            if reg:
                grad.add_(z, alpha=2 * reg / width)
                penalty = torch.dot(z.view(-1), z.view(-1)) * (reg / (width * batch))
            ctx.grad = grad.mul_(scale)
            ctx.mark_non_differentiable(hits)
            return (fit + penalty, fit, hits) if reg else (fit, hits)
        s, ds_dz = model.normalizer.standardized(z)
        err = s - y  # (E, B, A)
        fit = torch.dot(err.view(-1), err.view(-1)) * weights  # sum of the members' MSE
        if reg:
            penalty = torch.dot(s.reshape(-1), s.reshape(-1)) * (reg / (batch * width))
            err.add_(s, alpha=reg)
        grad = err.mul_(scale)
        ctx.grad = grad if ds_dz is None else grad.mul_(ds_dz)
        return (fit + penalty, fit) if reg else (fit,)

    @staticmethod
    def backward(ctx: Any, grad_loss: Tensor | None, *_: Tensor | None) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        if grad_loss is None:  # not materialised: nothing flowed into the loss
            ctx.cache = ctx.grad = None
            return (None,) * (4 + 2 * ctx.model.mlp.num_layers)
        mlp = ctx.model.mlp
        weights, biases, grad_x = mlp.backward(
            ctx.grad if is_loss_grad(grad_loss) else ctx.grad.mul_(grad_loss),  # LOSS_GRAD is 1
            ctx.cache,
            ctx.masks,
            mlp.cached_operands(),
            input_grad=ctx.needs_input_grad[1],
        )
        ctx.cache = ctx.grad = None
        return (None, grad_x, None, None, *weights, *biases)


@dataclass(frozen=True)
class MLPConfig(FamilyConfig):
    """The ``mlp`` family has no options of its own: its sizes are the common ``hidden_dims``,
    ``activation`` and ``ensemble_size``; its loss options the common ``dropout`` and
    ``action_reg_coef``."""


class MLPPolicy(PolicyModel):
    """Observation (+ goal) -> per-member actions (continuous) or logits (discrete).

    The shared ``Normalizer`` in front, an ``EnsembleMLP`` behind it, and for continuous
    actions the de-standardisation of outputs or the tanh squashing into [low, high].
    Loss: MSE on standardised actions, or cross-entropy; ``action_reg_coef`` adds
    coef * mean(prediction^2) (standardised actions, or logits).
    """

    exports_onnx = True

    def __init__(
        self,
        spec: PolicySpec,
        *,
        train: TrainingTerms | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(spec, train=train, generator=generator)
        self.normalizer = Normalizer.of(spec, bound_actions=spec.bound_actions)
        self.mlp = EnsembleMLP(
            ensemble_size=spec.ensemble_size,
            input_dim=self.input_dim,
            output_dim=self.normalizer.output_dim,
            hidden_dims=spec.hidden_dims,
            activation=spec.activation,
            generator=generator,
        )
        self._params = [*self.mlp.weights, *self.mlp.biases]
        self._minus_ones: Tensor | None = None
        self._constants: tuple[tuple[Any, ...], tuple[Tensor, Tensor]] | None = None

    def _apply(self, fn, recurse=True):  # type: ignore[no-untyped-def]
        out = super()._apply(fn, recurse)
        self._params = [*self.mlp.weights, *self.mlp.biases]  # .to() may make new Parameters
        return out

    def loss(self, batch: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        if not batch.training:
            return self._validation_loss(batch.observations, batch.actions)
        masks = self._dropout_masks(batch)
        out = apply(MLPLoss, self, batch.observations, batch.actions, masks, *self._params)
        regularised = bool(self.train_config and self.train_config.action_reg_coef)
        loss, fit = out[0], (out[1] if regularised else out[0].detach())
        members = batch.observations.shape[0]
        metrics = {"loss": fit if members == 1 else fit / members}  # the members' mean
        if self.discrete:
            metrics["accuracy"] = out[-1]
        return loss, metrics

    def _validation_loss(self, x: Tensor, y: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        z = self.mlp(x)  # (E, b, out)
        if self.discrete:
            mean = -torch.log_softmax(z, dim=-1).gather(-1, y).mean()
            accuracy = (z.argmax(dim=-1, keepdim=True) == y).float().mean()
            return mean, {"loss": mean, "accuracy": accuracy}
        s, _ = self.normalizer.standardized(z)
        mean = (s - y).square().mean()
        return mean, {"loss": mean}

    def _dropout_masks(self, batch: Batch) -> list[Tensor] | None:
        """(E, B, hidden_k) per hidden layer, scaled by 1/(1-p), from the training stream."""
        p = self.train_config.dropout if self.train_config else 0.0
        if p == 0:
            return None
        members, size = batch.observations.shape[:2]
        device, generator = batch.observations.device, batch.generator
        return [
            torch.empty(members, size, h, device=device).bernoulli_(1 - p, generator=generator).div_(1 - p)
            for h in self.spec.hidden_dims
        ]

    def minus_ones(self, like: Tensor, dtype: torch.dtype) -> Tensor:
        """A cached tensor of -1 shaped like ``like`` (the one-hot subtraction)."""
        cached = self._minus_ones
        if cached is None or (cached.shape, cached.dtype, cached.device) != (like.shape, dtype, like.device):
            self._minus_ones = cached = torch.full(like.shape, -1.0, dtype=dtype, device=like.device)
        return cached

    def loss_constants(
        self, members: int, batch: int, width: int, dtype: torch.dtype, device: torch.device | None = None
    ) -> tuple[Tensor, Tensor]:
        """The loss's row weights and gradient scale, built once per shape.

        Cross-entropy: (-1/B per row (E*B,), 1/B), so that one ``dot`` with the targets'
        log-likelihoods is the members' summed mean nll. MSE: (1/(B*A), 2/(B*A)) as 0-dim
        tensors, the squared error's weight and the gradient's. An op with a Python number
        makes a tensor of it every call.
        """
        key = (members, batch, width, dtype, device)
        if self._constants is None or self._constants[0] != key:
            if self.discrete:
                weights = torch.full((members * batch,), -1.0 / batch, dtype=dtype, device=device)
                scale = torch.tensor(1.0 / batch, dtype=dtype, device=device)
            else:
                weights = torch.tensor(1.0 / (batch * width), dtype=dtype, device=device)
                scale = torch.tensor(2.0 / (batch * width), dtype=dtype, device=device)
            self._constants = (key, (weights, scale))
        return self._constants[1]

    def head(self, z: Tensor) -> Tensor:
        """Raw MLP output (E, B, out) -> actions in env units (continuous) or logits (discrete)."""
        return z if self.discrete else self.normalizer.to_env(z)

    def forward(
        self, observations: Tensor, goals: Tensor | None = None, images: dict[str, Tensor] | None = None
    ) -> Tensor:
        """(B, obs_dim) [+ (B, goal_dim), {cam: (B, H, W, C)}] -> (E, B, act_dim) actions or
        (E, B, num_actions) logits."""
        return self.head(self.mlp(self.inputs(observations, goals, images)))

    def serve(
        self,
        observations: Tensor,
        goals: Tensor | None = None,
        history: Tensor | None = None,
        generator: torch.Generator | None = None,
        images: dict[str, Tensor] | None = None,
        image_history: dict[str, Tensor] | None = None,
    ) -> dict[str, Tensor]:
        return reduce_ensemble(self(observations, goals, images), self.discrete)

    def load_v1_state(self, tensors: dict[str, Tensor]) -> dict[str, Tensor]:
        """Version 1 kept the normaliser's buffers at the top level, next to ``mlp.*``."""
        return {(k if k.startswith("mlp.") else f"normalizer.{k}"): v for k, v in tensors.items()}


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
