"""Behavioural cloning: supervised training of an (ensemble) policy on demonstrations.

``train_bc`` prepares the data once (episode split, hindsight goals, normalisation,
augmentation: ``learning.train.preparation``) as whole-dataset tensors, then runs ``_Trainer``:
batches are slices of a per-epoch gathered permutation (or one bootstrap draw per member),
the backward pass is ``EnsembleMLP.backward`` (no autograd) and the update is one fused
AdamW call. Checkpoints are written and read by ``learning.train.checkpoints``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, replace

import torch
from torch import Tensor

from learning.data.demonstrations import Demonstrations
from learning.models.mlp import MLPPolicy
from learning.serving.policy import Policy
from learning.train import checkpoints
from learning.train.config import TrainConfig
from learning.train.preparation import TrainingData, check_inputs, prepare

GATHER_BLOCK_FLOATS = 1 << 23
"""Training rows are gathered in blocks of at most this many floats (32 MiB) per member set."""
EVAL_CHUNK = 8192
"""Validation rows per forward pass."""


@dataclass(frozen=True)
class EpochMetrics:
    """Plain numbers after one epoch, ready to store (``to_dict``)."""

    epoch: int
    """1-based epoch number."""
    step: int
    """Gradient steps taken so far."""
    train_loss: float
    """Mean training loss over the epoch's steps and members (MSE on standardised actions, or
    cross-entropy in nats), without the action regulariser."""
    val_loss: float | None
    """Same loss on the validation split, averaged over members; None without validation."""
    best_val_loss: float | None
    """Lowest val_loss so far (the kept weights)."""
    samples_per_s: float
    """Training transitions per second of the epoch's gradient steps (per member)."""
    train_accuracy: float | None = None
    """Discrete only: fraction of training batch actions predicted, averaged over members."""
    val_accuracy: float | None = None
    """Discrete only: the same on the validation split."""

    def to_dict(self) -> dict[str, float | int | None]:
        d = asdict(self)
        for key in ("train_accuracy", "val_accuracy"):
            if d[key] is None:
                del d[key]
        return d


@dataclass(frozen=True)
class TrainResult:
    """The outcome of ``train_bc``."""

    policy: Policy
    """The policy with the best-validation-loss weights (the last ones without validation)."""
    history: list[dict]
    """``EpochMetrics.to_dict()`` of every epoch, in order."""
    best_val_loss: float | None
    """Validation loss of the kept weights; None without validation."""
    best_epoch: int
    """Epoch (1-based) whose weights were kept."""
    steps: int
    """Gradient steps taken."""
    notes: tuple[str, ...]
    """Decisions worth telling the user (split fallback, constant features, early stop...)."""


class TrainState:
    """Where training stands, handed to ``on_epoch``; ``to_bytes()`` snapshots it.

    Call ``to_bytes`` inside the callback (it reads the live trainer). ``checkpoint_due`` is
    True every ``checkpoint_every`` epochs and on the final epoch.
    """

    def __init__(self, trainer: _Trainer, *, checkpoint_due: bool, finished: bool) -> None:
        self._trainer = trainer
        self.epoch = trainer.epoch
        self.step = trainer.step
        self.best_val_loss = trainer.best_val_loss
        self.checkpoint_due = checkpoint_due
        self.finished = finished

    def to_bytes(self) -> bytes:
        """Checkpoint: safetensors (weights, optimiser, best weights, RNG) + JSON metadata."""
        return self._trainer.checkpoint()


def train_bc(
    config: TrainConfig,
    demos: Demonstrations,
    *,
    goal_dims: Sequence[int] = (),
    on_epoch: Callable[[EpochMetrics, TrainState], None] | None = None,
    resume: bytes | None = None,
    checkpoint_every: int = 1,
) -> TrainResult:
    """Train a BC policy on ``demos``; see the module docstring for how.

    ``goal_dims`` makes the policy goal-conditioned by hindsight relabelling: the goal of
    every transition is the observation at the LAST step of its episode, at ``goal_dims``
    (deterministic, so validation losses compare across epochs). ``on_epoch`` is called
    after every epoch; an exception it raises stops training and propagates. ``resume``
    takes ``TrainState.to_bytes()`` output of the same config and data and continues
    exactly where it stopped.
    """
    if not isinstance(checkpoint_every, int) or checkpoint_every < 1:
        raise ValueError(f"checkpoint_every: must be an integer >= 1, got {checkpoint_every!r}")
    goal_dims = check_inputs(config, demos, goal_dims)
    generator = torch.Generator().manual_seed(config.seed)
    spec, network, data = prepare(config, demos, goal_dims, generator)
    assert isinstance(network, MLPPolicy)
    fingerprint = checkpoints.training_fingerprint(config, demos, goal_dims)
    trainer = _Trainer(config, network, data, generator, fingerprint)
    if resume is not None:
        trainer.restore(resume)
    with torch.no_grad():
        trainer.run(on_epoch, checkpoint_every)
    trainer.load_best()
    notes = data.notes + tuple(trainer.notes)
    return TrainResult(
        policy=Policy(replace(spec, extra={"train_config": config.to_dict()}), network),
        history=list(trainer.history),
        best_val_loss=trainer.best_val_loss,
        best_epoch=trainer.best_epoch,
        steps=trainer.step,
        notes=notes,
    )


# ------------------------------------------------------------------------------- trainer


class _Trainer:
    """The optimisation loop over prepared tensors, with its resumable state."""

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

    def run(self, on_epoch: Callable[[EpochMetrics, TrainState], None] | None, checkpoint_every: int) -> None:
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
            if on_epoch is not None:
                due = finished or self.epoch % checkpoint_every == 0
                on_epoch(metrics, TrainState(self, checkpoint_due=due, finished=finished))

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
        self.mlp.backward(grad, cache, self.weight_grads, self.bias_grads, masks, self.operands)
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
        )

    def load_best(self) -> None:
        with torch.no_grad():
            for p, b in zip(self.params, self.best, strict=True):
                p.copy_(b)

    # -- checkpoints --------------------------------------------------------------------

    def checkpoint(self) -> bytes:
        tensors: dict[str, Tensor] = {
            "rng": self.generator.get_state(),
            "adam.step": self.adam_step.reshape(1).clone(),
        }
        for name, p, b, m, v in zip(
            self.names, self.params, self.best, self.exp_avg, self.exp_avg_sq, strict=True
        ):
            tensors[f"model.{name}"] = p.detach().clone()
            tensors[f"best.{name}"] = b.clone()
            tensors[f"adam.exp_avg.{name}"] = m.clone()
            tensors[f"adam.exp_avg_sq.{name}"] = v.clone()
        state = {
            "epoch": self.epoch,
            "step": self.step,
            "best_val_loss": self.best_val_loss,
            "best_epoch": self.best_epoch,
            "epochs_since_best": self.epochs_since_best,
            "history": self.history,
            "notes": self.notes,
        }
        return checkpoints.encode(tensors, state, self.fingerprint)

    def restore(self, data: bytes) -> None:
        tensors, state = checkpoints.decode(data, self.fingerprint)
        try:
            with torch.no_grad():
                for name, p, b, m, v in zip(
                    self.names, self.params, self.best, self.exp_avg, self.exp_avg_sq, strict=True
                ):
                    p.copy_(tensors[f"model.{name}"])
                    b.copy_(tensors[f"best.{name}"])
                    m.copy_(tensors[f"adam.exp_avg.{name}"])
                    v.copy_(tensors[f"adam.exp_avg_sq.{name}"])
                self.adam_step.copy_(tensors["adam.step"][0])
            self.generator.set_state(tensors["rng"])
            self.epoch, self.step = int(state["epoch"]), int(state["step"])
            self.best_val_loss, self.best_epoch = state["best_val_loss"], int(state["best_epoch"])
            self.epochs_since_best = int(state["epochs_since_best"])
            self.history, self.notes = list(state["history"]), list(state["notes"])
        except (KeyError, RuntimeError, TypeError, ValueError) as e:
            raise ValueError(f"resume: checkpoint is incomplete or mismatched ({e!r})") from None
