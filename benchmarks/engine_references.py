"""Two references ``train_throughput.py`` measures the engine's loop against.

- ``train_previous``: the BC engine as it was before the one autograd loop (main at
  19f1138: ``_Trainer`` with its hand-written backward and direct fused AdamW, under
  ``torch.no_grad()``), kept frozen. Do not edit: it is a measurement baseline.
- ``train_plain_autograd``: the new loop (same preparation, same batching) with the
  textbook step instead of the kernel: the MLP's forward and the loss as plain autograd
  ops, and ``torch.optim.AdamW(fused=True)`` with ``zero_grad``.
Both train on the data ``learning.train.preparation`` prepares, as ``train_bc`` does.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Sequence

import torch
from torch import Tensor

from learning.data.demonstrations import Demonstrations
from learning.models.base import Batch
from learning.models.mlp import EnsembleMLP, MLPPolicy, Operands, _activation_backward
from learning.train.config import TrainConfig
from learning.train.loop import EpochMetrics, Trainer
from learning.train.preparation import TrainingData, check_inputs, prepare

GATHER_BLOCK_FLOATS = 1 << 23
EVAL_CHUNK = 8192


def train_previous(config: TrainConfig, demos: Demonstrations) -> tuple[int, list[float]]:
    """Train like ``train_bc`` did: (gradient steps, samples/s of each epoch's steps)."""
    goal_dims = check_inputs(config, demos, ())
    generator = torch.Generator().manual_seed(config.seed)
    _, model, data = prepare(config, demos, goal_dims, generator)
    assert isinstance(model, MLPPolicy)
    trainer = PreviousTrainer(config, model, data, generator, "")
    with torch.no_grad():
        trainer.run()
        trainer.load_best()
    return trainer.step, [h["samples_per_s"] for h in trainer.history]


def train_plain_autograd(config: TrainConfig, demos: Demonstrations) -> tuple[int, list[float]]:
    """The one loop with the textbook step: (gradient steps, samples/s of each epoch's steps)."""
    goal_dims = check_inputs(config, demos, ())
    generator = torch.Generator().manual_seed(config.seed)
    _, model, data = prepare(config, demos, goal_dims, generator)
    assert isinstance(model, MLPPolicy)
    trainer = PlainAutogradTrainer(config, model, data, generator, "")
    trainer.run(None, 1)
    trainer.load_best()
    return trainer.step, [h["samples_per_s"] for h in trainer.history]


class PlainAutogradTrainer(Trainer):
    """``learning.train.loop.Trainer`` whose step is plain autograd + ``torch.optim.AdamW``."""

    def __init__(self, config: TrainConfig, model: MLPPolicy, *args) -> None:  # type: ignore[no-untyped-def]
        super().__init__(config, model, *args)
        self.mlp_model = model
        self.torch_optimizer = torch.optim.AdamW(
            self.params, lr=config.lr, weight_decay=config.weight_decay, fused=True
        )

    def _train_step(self, batch: Batch) -> dict[str, Tensor]:
        model, x, y = self.mlp_model, batch.observations, batch.actions
        z = model.mlp(x)  # (E, B, out), autograd through every op
        size, width = z.shape[1], z.shape[2]
        if model.discrete:
            nll = torch.nn.functional.cross_entropy(z.reshape(-1, width), y.reshape(-1), reduction="sum")
            loss, metrics = nll / size, {"loss": nll.detach() / y.numel()}
        else:
            s, _ = model.normalizer.standardized(z)
            sse = torch.nn.functional.mse_loss(s, y, reduction="sum")
            loss, metrics = sse / (size * width), {"loss": sse.detach() / y.numel()}
        self.torch_optimizer.zero_grad()
        loss.backward()
        self.torch_optimizer.step()
        return metrics


class PreviousTrainer:
    """``learning.bc._Trainer`` at 19f1138, minus checkpoints (frozen; do not edit)."""

    def __init__(
        self,
        config: TrainConfig,
        network: MLPPolicy,
        data: TrainingData,
        generator: torch.Generator,
        fingerprint: str,
    ) -> None:
        self.config, self.network, self.data = config, network, data
        self.mlp = network.mlp
        self.generator = generator
        self.fingerprint = fingerprint
        self.members = config.ensemble_size
        n = data.train_x.shape[0]
        self.batch = min(config.batch_size, n)
        self.steps_per_epoch = n // self.batch
        self.total_steps = config.max_steps or config.epochs * self.steps_per_epoch
        self.names = [f"weights.{k}" for k in range(self.mlp.num_layers)] + [
            f"biases.{k}" for k in range(self.mlp.num_layers)
        ]
        self.params = [*self.mlp.weights, *self.mlp.biases]
        self.operands = self.mlp.operands()
        self.grads = [torch.zeros_like(p) for p in self.params]
        self.weight_grads = self.grads[: self.mlp.num_layers]
        self.bias_grads = self.grads[self.mlp.num_layers :]
        # Action ids get a trailing axis so batches gather straight into (E, B, 1).
        self.train_targets = data.train_y[:, None] if network.discrete else data.train_y
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]
        self.adam_step = torch.zeros(())
        self.adam_steps = [self.adam_step] * len(self.params)  # one counter shared by all
        self.best = [p.detach().clone() for p in self.params]
        self.epoch = 0  # epochs completed
        self.step = 0
        self.best_val_loss: float | None = None
        self.best_epoch = 0
        self.epochs_since_best = 0
        self.history: list[dict] = []
        self.notes: list[str] = []
        if self.batch < config.batch_size:
            self.notes.append(f"batch_size capped at the {n} training transitions")
        if data.val_x is None and config.early_stopping_patience is not None:
            self.notes.append("no validation data: early stopping is off")

    # -- loop ---------------------------------------------------------------------------

    def run(self) -> None:
        while not self._done():
            started = time.perf_counter()
            steps = min(self.steps_per_epoch, self.total_steps - self.step)
            losses: list[Tensor] = []
            hits: list[Tensor] = []
            for x, y in self._batches(steps):
                self._train_step(x, y, losses, hits)
            elapsed = time.perf_counter() - started
            self.step += steps
            self.epoch += 1
            metrics = self._end_epoch(steps, losses, hits, elapsed)
            self.history.append(metrics.to_dict())
            finished = self._done()
            if finished and self._early_stopped():
                self.notes.append(f"early stopping after epoch {self.epoch} (best epoch {self.best_epoch})")

    def _done(self) -> bool:
        return self.step >= self.total_steps or self._early_stopped()

    def _early_stopped(self) -> bool:
        patience = self.config.early_stopping_patience
        return patience is not None and self.data.val_x is not None and self.epochs_since_best >= patience

    def _batches(self, steps: int) -> Iterator[tuple[Tensor, Tensor]]:
        """(E, B, in) inputs and (E, B[, A]) targets: contiguous slices of gathered blocks.

        One member: a permutation (each transition once per epoch). Several: every member
        draws its own bootstrap resample; both are one gather per block of steps.
        """
        n, batch, members = self.data.train_x.shape[0], self.batch, self.members
        if members == 1:
            index = torch.randperm(n, generator=self.generator)[None, : steps * batch]  # (1, S*B)
        else:
            index = torch.randint(n, (members, steps * batch), generator=self.generator)
        width = self.data.train_x.shape[1]
        rows = max(batch, GATHER_BLOCK_FLOATS // (members * width) // batch * batch)
        for start in range(0, steps * batch, rows):
            block = index[:, start : start + rows]  # (E, rows)
            xs, ys = (
                t.index_select(0, block.reshape(-1)).view(*block.shape, *t.shape[1:])  # (E, rows, ...)
                for t in (self.data.train_x, self.train_targets)
            )
            for s in range(0, block.shape[1], batch):
                yield xs[:, s : s + batch], ys[:, s : s + batch]

    def _train_step(self, x: Tensor, y: Tensor, losses: list[Tensor], hits: list[Tensor]) -> None:
        x = self._inject_noise(x)
        masks = self._dropout_masks(x.shape[1])
        cache: tuple[list[Tensor], list[Tensor]] = ([], [])
        z = self.mlp.forward(x, dropout_masks=masks, cache=cache, operands=self.operands)
        grad = self._loss_and_grad(z, y, losses, hits)  # (E, B, out)
        mlp_backward(self.mlp, grad, cache, self.weight_grads, self.bias_grads, masks, self.operands)
        self._adamw_step()

    def _adamw_step(self) -> None:
        """One fused AdamW update of all parameters.

        Calls the kernel behind ``torch.optim.AdamW(fused=True)`` directly, with one shared
        step counter: ``Optimizer.step`` and the per-parameter counters cost more than the
        kernel itself on a small network.
        """
        self.adam_step.add_(1)
        torch._fused_adamw_(
            self.params,
            self.grads,
            self.exp_avg,
            self.exp_avg_sq,
            [],
            self.adam_steps,
            lr=self.config.lr,
            beta1=0.9,
            beta2=0.999,
            weight_decay=self.config.weight_decay,
            eps=1e-8,
            amsgrad=False,
            maximize=False,
        )

    def _inject_noise(self, x: Tensor) -> Tensor:
        std = self.config.noise_injection_std
        if std == 0:
            return x
        k = self.data.observation_features
        noise = torch.randn((*x.shape[:2], k), generator=self.generator).mul_(std)
        if k == x.shape[2]:
            return x + noise
        return torch.cat([x[..., :k] + noise, x[..., k:]], dim=-1)

    def _dropout_masks(self, batch: int) -> list[Tensor] | None:
        p = self.config.dropout
        if p == 0:
            return None
        return [
            torch.empty(self.members, batch, h).bernoulli_(1 - p, generator=self.generator).div_(1 - p)
            for h in self.config.hidden_dims
        ]

    def _loss_and_grad(self, z: Tensor, y: Tensor, losses: list[Tensor], hits: list[Tensor]) -> Tensor:
        """Gradient w.r.t. z (E, B, out) of the members' summed mean losses.

        Appends the batch's un-normalised loss terms (squared error, or log-likelihood of
        the target) to ``losses`` and, for discrete actions, the hits to ``hits``; they are
        reduced once per epoch. ``action_reg_coef`` adds coef * mean(prediction^2)
        (standardised actions, or logits).
        """
        batch, width, reg = z.shape[1], z.shape[2], self.config.action_reg_coef
        if self.network.discrete:  # y: (E, B, 1) action ids
            logp = torch.log_softmax(z, dim=-1)  # (E, B, K)
            losses.append(logp.gather(-1, y))
            hits.append(z.argmax(dim=-1, keepdim=True) == y)
            grad = logp.exp_().scatter_add_(-1, y, self._minus_ones(y))  # softmax - onehot
            if reg:
                grad.add_(z, alpha=2 * reg / width)
            return grad.mul_(1.0 / batch)
        s, ds_dz = self.network.normalizer.standardized(z)
        err = s - y  # (E, B, A)
        flat = err.view(-1)
        losses.append(torch.dot(flat, flat))
        if reg:
            err.add_(s, alpha=reg)
        grad = err.mul_(2.0 / (batch * width))
        return grad if ds_dz is None else grad.mul_(ds_dz)

    def _minus_ones(self, like: Tensor) -> Tensor:
        cached = getattr(self, "_neg", None)
        if cached is None or cached.shape != like.shape:
            self._neg = cached = torch.full(like.shape, -1.0)
        return cached

    # -- evaluation and bookkeeping -----------------------------------------------------

    def _evaluate(self) -> tuple[Tensor, Tensor]:
        """(summed loss, summed correct) over validation rows and members."""
        x, y = self.data.val_x, self.data.val_y
        assert x is not None and y is not None
        loss, correct = torch.zeros((), dtype=torch.float64), torch.zeros((), dtype=torch.int64)
        for start in range(0, x.shape[0], EVAL_CHUNK):
            xb, yb = x[start : start + EVAL_CHUNK], y[start : start + EVAL_CHUNK]
            z = self.mlp(xb)  # (E, b, out)
            if self.network.discrete:
                logp = torch.log_softmax(z, dim=-1)
                target = yb.expand(self.members, -1).unsqueeze(-1)  # (E, b, 1)
                loss -= logp.gather(-1, target).sum(dtype=torch.float64)
                correct += (z.argmax(dim=-1) == yb).sum()
            else:
                s, _ = self.network.normalizer.standardized(z)
                loss += (s - yb).square().sum(dtype=torch.float64) / z.shape[2]
        return loss, correct

    def _end_epoch(
        self, steps: int, losses: list[Tensor], hits: list[Tensor], elapsed: float
    ) -> EpochMetrics:
        members, discrete = self.members, self.network.discrete
        if discrete:
            loss_sum = -torch.cat([t.reshape(-1) for t in losses]).sum(dtype=torch.float64)
            correct = torch.cat([t.reshape(-1) for t in hits]).sum(dtype=torch.float64)
        else:
            loss_sum, correct = torch.stack(losses).sum(dtype=torch.float64), torch.zeros(())
        stats = [loss_sum, correct.double()]
        has_val = self.data.val_x is not None
        if has_val:
            stats.extend(t.double() for t in self._evaluate())
        values = torch.stack(stats).tolist()  # the epoch's single sync
        train_rows = steps * self.batch * members
        train_loss = values[0] / (train_rows * (1 if discrete else self.network.normalizer.output_dim))
        if not math.isfinite(train_loss):
            raise FloatingPointError(
                f"training diverged: loss {train_loss} at epoch {self.epoch}; try a lower lr"
            )
        val_loss = val_acc = None
        if has_val:
            n_val = self.data.val_x.shape[0] * members  # type: ignore[union-attr]
            val_loss, val_acc = values[2] / n_val, values[3] / n_val
            if not math.isfinite(val_loss):
                raise FloatingPointError(f"validation loss is {val_loss} at epoch {self.epoch}")
        if val_loss is None or self.best_val_loss is None or val_loss < self.best_val_loss:
            self.best_val_loss, self.best_epoch, self.epochs_since_best = val_loss, self.epoch, 0
            for b, p in zip(self.best, self.params, strict=True):
                b.copy_(p)
        else:
            self.epochs_since_best += 1
        return EpochMetrics(
            epoch=self.epoch,
            step=self.step,
            train_loss=train_loss,
            val_loss=val_loss,
            best_val_loss=self.best_val_loss,
            samples_per_s=steps * self.batch / max(elapsed, 1e-9),
            train_accuracy=values[1] / train_rows if discrete else None,
            val_accuracy=val_acc if discrete else None,
            best_epoch=self.best_epoch,
        )

    def load_best(self) -> None:
        for p, b in zip(self.params, self.best, strict=True):
            p.copy_(b)


def mlp_backward(
    self: EnsembleMLP,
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
