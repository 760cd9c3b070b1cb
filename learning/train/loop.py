"""The one training loop: every family, BCO's inverse model and DAgger's retraining.

Per step: ``loss, metrics = model.loss(batch)`` -> ``loss.backward()`` (the engine called
directly, :func:`learning.private_torch.backward`) -> one fused AdamW
step (``learning.train.optim``). Batches are slices of a per-epoch gathered permutation
(one member) or of one bootstrap draw per member, as rows or as sequence windows
(``learning.models.base.Batch``), with an optional moving average of the weights
(``ema_decay``). Metrics are reduced once per epoch (one sync); the best-validation weights
are kept (lowest validation ``"selection"`` where the family reports one, else lowest
validation loss), or the last (``keep_best`` false); the notes end with why training stopped.
``checkpoint``/``restore`` make training resumable bit for bit.

On another ``device`` (a CUDA GPU) the model, its optimiser state and the random draws of
the step (noise, dropout, shifts) live there, with their own generator; the dataset stays in
CPU memory (frames uint8) with the index permutations drawn on the CPU generator, and each
gathered block of rows (each batch of frames) is copied over as it is used. Checkpoints hold
CPU tensors, so they resume on either device (bit for bit on the same one).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field

import torch
from torch import Tensor

from learning.models.base import Batch, PolicyModel, loss_grad
from learning.models.vision import random_shift
from learning.private_torch import backward
from learning.runtime import device_generator
from learning.train import checkpoints
from learning.train.config import TrainConfig
from learning.train.optim import FusedAdamW
from learning.train.preparation import TrainingData, Windows

GATHER_BLOCK_FLOATS = 1 << 23
"""Training rows are gathered in blocks of at most this many floats (32 MiB) per member set."""
EVAL_CHUNK = 8192
"""Validation rows per forward pass."""
EVAL_CHUNK_FRAMES = 256
"""Validation rows per forward pass of a model with cameras (its encoders' activations)."""
EMA_WARMUP = 10
"""The weight average's decay at step n is min(ema_decay, (1 + n) / (EMA_WARMUP + n)): it
forgets the first weights quickly, and a short run averages over fewer of its last steps."""
STOP_REASONS = ("epochs", "max_steps", "early_stopping")
"""Why training ended: all ``epochs`` run, the ``max_steps`` budget spent, or
``early_stopping_patience`` epochs without a better validation selection."""


@dataclass(frozen=True)
class EpochMetrics:
    """Plain numbers after one epoch, ready to store (``to_dict``)."""

    epoch: int
    """1-based epoch number."""
    step: int
    """Gradient steps taken so far."""
    train_loss: float
    """Mean training loss over the epoch's steps and members (MSE on standardised actions, or
    cross-entropy in nats, for ``mlp``; the family's loss otherwise), without regularisers."""
    val_loss: float | None
    """Same loss on the validation split, averaged over members; None without validation."""
    best_val_loss: float | None
    """val_loss of the kept weights so far (the lowest val_loss for ``mlp``; families that
    select on a validation ``"selection"`` metric keep that metric's best epoch)."""
    samples_per_s: float
    """Training transitions per second of the epoch's gradient steps (per member)."""
    train_accuracy: float | None = None
    """Discrete only: fraction of training batch actions predicted, averaged over members."""
    val_accuracy: float | None = None
    """Discrete only: the same on the validation split."""
    best_epoch: int = 0
    """Epoch (1-based) whose weights are kept so far (the last one without validation)."""
    val_selection: float | None = None
    """The validation ``"selection"`` metric of families that report one (what the kept weights
    minimise, e.g. the served first action's error); None otherwise."""
    total_steps: int = 0
    """Gradient steps the run takes in all (``max_steps``, ``epochs`` or camera data's cap):
    the job's progress is ``step / total_steps``."""
    terms: dict[str, float] = field(default_factory=dict)
    """Any other metric the family reports (training means), stored as ``train_<name>``."""

    def to_dict(self) -> dict[str, float | int | None]:
        d = asdict(self)
        for key in ("train_accuracy", "val_accuracy", "val_selection"):
            if d[key] is None:
                del d[key]
        return d | {f"train_{k}": v for k, v in d.pop("terms").items()}


class TrainState:
    """Where training stands, handed to ``on_epoch``; ``to_bytes()`` snapshots it.

    Call ``to_bytes`` inside the callback (it reads the live trainer). ``checkpoint_due`` is
    True every ``checkpoint_every`` epochs and on the final epoch.
    """

    def __init__(self, trainer: Trainer, *, checkpoint_due: bool, finished: bool) -> None:
        self._trainer = trainer
        self.epoch = trainer.epoch
        self.step = trainer.step
        self.best_val_loss = trainer.best_val_loss
        self.checkpoint_due = checkpoint_due
        self.finished = finished

    def to_bytes(self) -> bytes:
        """Checkpoint: safetensors (weights, optimiser, best weights, RNG) + JSON metadata."""
        return self._trainer.checkpoint()


OnEpoch = Callable[[EpochMetrics, TrainState], None]


class Trainer:
    """The optimisation loop over prepared tensors, with its resumable state."""

    def __init__(
        self,
        config: TrainConfig,
        model: PolicyModel,
        data: TrainingData,
        generator: torch.Generator,
        fingerprint: str,
        *,
        device: torch.device | str = "cpu",
        step_generator: torch.Generator | None = None,
    ) -> None:
        self.config, self.model, self.data = config, model, data
        self.generator = generator
        """The CPU stream: index permutations and bootstrap draws (the data is in CPU memory)."""
        self.device = torch.device(device)
        self.on_cpu = self.device.type == "cpu"
        self.step_generator = (
            generator if self.on_cpu else step_generator or device_generator(self.device, config.seed)
        )
        """The stream of the step's draws on ``device`` (noise, dropout, shifts; ``Batch.generator``);
        on the CPU ``generator`` itself, so a CPU run draws exactly as before devices existed."""
        model.to(self.device)
        self._loss_grad = loss_grad(self.device)
        self.fingerprint = fingerprint
        self.members = config.ensemble_size
        n = data.train_x.shape[0]
        self.batch = min(config.batch_size, n)
        self.steps_per_epoch = n // self.batch
        self.total_steps = config.total_steps(self.steps_per_epoch, cameras=data.frames is not None)
        named = [(name, p) for name, p in model.named_parameters() if p.requires_grad]
        self.names = [name for name, _ in named]
        self.params = [p for _, p in named]
        self.optimizer = FusedAdamW(self.params, lr=config.lr, weight_decay=config.weight_decay)
        # Action ids get a trailing axis so batches gather straight into (E, B, 1).
        self.train_targets = data.train_y[:, None] if model.discrete else data.train_y
        self.best = [p.detach().clone() for p in self.params]
        self.ema = None if config.ema_decay is None else [p.detach().clone() for p in self.params]
        """The moving average of the weights (``ema_decay``), what ``best`` copies; None: off."""
        self._weights = [p.detach() for p in self.params]
        self._ema_updates = 0
        self.epoch = 0  # epochs completed
        self.step = 0
        self.best_val_loss: float | None = None
        self.best_selection: float | None = None
        """The kept epoch's validation ``"selection"`` metric (the family's, else its loss)."""
        self.best_epoch = 0
        self.epochs_since_best = 0
        self.history: list[dict] = []
        self.notes: list[str] = []
        self.stopped: str | None = None
        """Why training ended (``STOP_REASONS``); None while it runs."""
        if self.batch < config.batch_size:
            self.notes.append(f"batch_size capped at the {n} training transitions")
        if data.val_x is None and config.early_stopping_patience is not None:
            self.notes.append("no validation data: early stopping is off")

    # -- loop ---------------------------------------------------------------------------

    def run(self, on_epoch: OnEpoch | None, checkpoint_every: int) -> None:
        self.model.train()
        self._ema_updates = self.step
        while not self._done():
            started = time.perf_counter()
            steps = min(self.steps_per_epoch, self.total_steps - self.step)
            metrics: list[dict[str, Tensor]] = []
            for batch in self._batches(steps):
                metrics.append(self._train_step(batch))
            elapsed = time.perf_counter() - started
            self.step += steps
            self.epoch += 1
            epoch = self._end_epoch(steps, metrics, elapsed)
            self.history.append(epoch.to_dict())
            finished = self._done()
            if finished:
                self._note_stop()
            if on_epoch is not None:
                due = finished or self.epoch % checkpoint_every == 0
                on_epoch(epoch, TrainState(self, checkpoint_due=due, finished=finished))
        self.model.eval()

    def _train_step(self, batch: Batch) -> dict[str, Tensor]:
        loss, metrics = self.model.loss(self.model.encode(batch))
        # loss.backward() without its Python wrapper; no ones_like per step
        grad = self._loss_grad
        backward(loss, grad if loss.dtype == grad.dtype else torch.ones_like(loss))
        self.optimizer.step()
        if self.ema is not None:
            assert self.config.ema_decay is not None
            n = self._ema_updates  # steps averaged so far
            decay = min(self.config.ema_decay, (1 + n) / (EMA_WARMUP + n))
            self._ema_updates += 1
            for e, w in zip(self.ema, self._weights, strict=True):
                e.lerp_(w, 1.0 - decay)
        return metrics

    def _done(self) -> bool:
        return self.step >= self.total_steps or self._early_stopped()

    def _note_stop(self) -> None:
        """Set ``stopped`` and tell the user why training ended and which epoch is kept."""
        config = self.config
        if self._early_stopped():
            self.stopped = "early_stopping"
            why = (
                f"early stopping: no better validation {self._watched()} for "
                f"{config.early_stopping_patience} epochs (early_stopping_patience)"
            )
        elif config.max_steps is not None:
            self.stopped, why = "max_steps", f"the step budget (max_steps {config.max_steps})"
        elif self.total_steps < config.epochs * self.steps_per_epoch:
            self.stopped = "max_steps"
            why = f"the step budget of camera data (camera_max_steps {config.camera_max_steps})"
        else:
            self.stopped, why = "epochs", f"all {config.epochs} epochs"
        kept = f"epoch {self.best_epoch}" if config.keep_best else "the last epoch (keep_best false)"
        self.notes.append(f"stopped after epoch {self.epoch} (step {self.step}): {why}; kept {kept}")

    def _watched(self) -> str:
        """What the kept weights minimise: the family's selection metric, else the loss."""
        return "selection" if self.history and "val_selection" in self.history[-1] else "loss"

    def _early_stopped(self) -> bool:
        patience = self.config.early_stopping_patience
        return patience is not None and self.data.val_x is not None and self.epochs_since_best >= patience

    def _batches(self, steps: int) -> Iterator[Batch]:
        """Training batches: contiguous slices of gathered blocks of sampled rows.

        One member: a permutation (each transition once per epoch). Several: every member
        draws its own bootstrap resample; both are one gather per block of steps. Camera
        frames are gathered per batch (uint8) and randomly shifted.
        """
        n, batch, members = self.data.train_x.shape[0], self.batch, self.members
        if members == 1:
            index = torch.randperm(n, generator=self.generator)[None, : steps * batch]  # (1, S*B)
        else:
            index = torch.randint(n, (members, steps * batch), generator=self.generator)
        width = self.data.train_x.shape[1] * (self.model.history + 1)
        rows = max(batch, GATHER_BLOCK_FLOATS // (members * max(width, 1)) // batch * batch)
        data = self.data
        for start in range(0, steps * batch, rows):
            block = index[:, start : start + rows]  # (E, rows)
            xs, ys, mask, frames = self._gather(
                data.train_x, self.train_targets, data.train_windows, data.train_frames, block
            )
            xs, ys = self._to_device(xs), self._to_device(ys)
            mask = None if mask is None else self._to_device(mask)
            for s in range(0, block.shape[1], batch):
                x = self._inject_noise(xs[:, s : s + batch])
                m = None if mask is None else mask[:, s : s + batch]
                images = None if frames is None else self._images(frames[:, s : s + batch], shift=True)
                yield Batch(x, ys[:, s : s + batch], m, self.step_generator, images=images)

    def _to_device(self, t: Tensor) -> Tensor:
        """``t`` (on the CPU) on the training device: itself on the CPU."""
        return t if self.on_cpu else t.to(self.device)

    def _gather(
        self, x: Tensor, y: Tensor, windows: Windows | None, frames: Tensor | None, index: Tensor
    ) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
        """Rows ``index`` (E, R) of x/y as (E, R, ...) tensors; windows when the model takes them;
        the dataset rows (E, R[, h+1]) whose camera frames they have (None without cameras)."""
        flat, shape = index.reshape(-1), index.shape
        if windows is None:
            return (
                x.index_select(0, flat).view(*shape, *x.shape[1:]),  # (E, R, in)
                y.index_select(0, flat).view(*shape, *y.shape[1:]),  # (E, R, ...)
                None,
                None if frames is None else frames.index_select(0, flat).view(shape),
            )
        past = windows.history.index_select(0, flat)  # (E*R, h+1)
        xs = x.index_select(0, past.view(-1)).view(*shape, past.shape[1], x.shape[1])  # (E, R, h+1, in)
        frame_rows = None if frames is None else frames.index_select(0, past.view(-1)).view(*shape, -1)
        if self.model.history == 0:
            xs = xs.squeeze(2)  # (E, R, in)
            frame_rows = None if frame_rows is None else frame_rows.squeeze(2)
        ahead = windows.chunk.index_select(0, flat)  # (E*R, c)
        ys = y.index_select(0, ahead.view(-1)).view(*shape, ahead.shape[1], *y.shape[1:])  # (E, R, c, ...)
        mask = windows.mask.index_select(0, flat).view(*shape, ahead.shape[1])  # (E, R, c)
        if self.model.chunk_size == 1:
            return xs, ys.squeeze(2), None, frame_rows
        return xs, ys, mask, frame_rows

    def _images(self, rows: Tensor, *, shift: bool) -> dict[str, Tensor]:
        """Dataset rows (E, B[, h+1]) -> {cam: (E, B[, h+1], H, W, C) uint8} frames on the training
        device; ``shift``: random-shifted from the step's stream (training batches only)."""
        assert self.data.frames is not None
        flat = rows.reshape(-1)
        out = {}
        for cam, frames in self.data.frames.items():
            picked = self._to_device(frames.index_select(0, flat))  # (N, H, W, C), copied as uint8
            if shift:  # a window's frames (the last axis of rows) share one offset
                window = rows.shape[-1] if rows.dim() == 3 else 1
                picked = random_shift(picked, self.config.random_shift, self.step_generator, window)
            out[cam] = picked.view(*rows.shape, *frames.shape[1:])
        return out

    def _inject_noise(self, x: Tensor) -> Tensor:
        """Gaussian noise on the normalised observation columns (not the goal columns)."""
        std = self.config.noise_injection_std
        if std == 0:
            return x
        k = self.data.observation_features
        noise = torch.randn((*x.shape[:-1], k), generator=self.step_generator, device=x.device).mul_(std)
        if k == x.shape[-1]:
            return x + noise
        return torch.cat([x[..., :k] + noise, x[..., k:]], dim=-1)

    # -- evaluation and bookkeeping -----------------------------------------------------

    def _evaluate(self) -> dict[str, Tensor]:
        """Validation metrics: row-weighted means over chunks, all members."""
        x, y = self.data.val_x, self.data.val_y
        assert x is not None and y is not None
        y = y[:, None] if self.model.discrete else y
        sums: dict[str, Tensor] = {}
        chunk = EVAL_CHUNK if self.data.frames is None else EVAL_CHUNK_FRAMES
        with torch.no_grad():
            for start in range(0, x.shape[0], chunk):
                index = torch.arange(start, min(start + chunk, x.shape[0]))[None]  # (1, b)
                xs, ys, mask, rows = self._gather(x, y, self.data.val_windows, self.data.val_frames, index)
                xs, ys = self._to_device(xs), self._to_device(ys)
                mask = None if mask is None else self._to_device(mask)
                xs = xs.expand(self.members, *xs.shape[1:])  # (E, b, ...): every member
                ys = ys.expand(self.members, *ys.shape[1:])
                mask = None if mask is None else mask.expand(self.members, *mask.shape[1:])
                images = None if rows is None else self._images(rows, shift=False)  # (1, b, ...): shared
                batch = Batch(xs, ys, mask, None, training=False, images=images)
                _, metrics = self.model.loss(self.model.encode(batch))
                for name, value in metrics.items():
                    weighted = value.double() * index.shape[1]
                    sums[name] = sums[name] + weighted if name in sums else weighted
        return {name: total / x.shape[0] for name, total in sums.items()}

    def _end_epoch(self, steps: int, metrics: list[dict[str, Tensor]], elapsed: float) -> EpochMetrics:
        names = sorted(metrics[0]) if metrics else ["loss"]
        stats = [torch.stack([m[name] for m in metrics]).double().mean() for name in names]
        val_names: list[str] = []
        if self.data.val_x is not None:
            val = self._evaluate()
            val_names = sorted(val)
            stats.extend(val[name] for name in val_names)
        values = torch.stack(stats).tolist()  # the epoch's single sync
        train = dict(zip(names, values[: len(names)], strict=True))
        val_metrics = dict(zip(val_names, values[len(names) :], strict=True))
        train_loss = train.pop("loss")
        if not math.isfinite(train_loss):
            raise FloatingPointError(
                f"training diverged: loss {train_loss} at epoch {self.epoch}; try a lower lr"
            )
        val_loss = val_metrics.get("loss")
        if val_loss is not None and not math.isfinite(val_loss):
            raise FloatingPointError(f"validation loss is {val_loss} at epoch {self.epoch}")
        selection = val_metrics.get("selection", val_loss)
        last = not self.config.keep_best  # keep every epoch's weights: the last one stays
        if last or selection is None or self.best_selection is None or selection < self.best_selection:
            self.best_val_loss, self.best_epoch, self.epochs_since_best = val_loss, self.epoch, 0
            self.best_selection = selection
            for b, p in zip(self.best, self.ema or self._weights, strict=True):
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
            train_accuracy=train.pop("accuracy", None),
            val_accuracy=val_metrics.get("accuracy"),
            best_epoch=self.best_epoch,
            val_selection=val_metrics.get("selection"),
            total_steps=self.total_steps,
            terms=train,
        )

    def load_best(self) -> None:
        with torch.no_grad():
            for p, b in zip(self.params, self.best, strict=True):
                p.copy_(b)

    # -- checkpoints --------------------------------------------------------------------

    def checkpoint(self) -> bytes:
        opt = self.optimizer
        tensors: dict[str, Tensor] = {
            "rng": self.generator.get_state(),
            "adam.step": _host(opt.step_count.reshape(1)),
        }
        if self.step_generator is not self.generator:
            tensors["rng.device"] = self.step_generator.get_state()
        state_tensors = zip(self.names, self.params, self.best, opt.exp_avg, opt.exp_avg_sq, strict=True)
        for name, p, b, m, v in state_tensors:
            tensors[f"model.{name}"] = _host(p)
            tensors[f"best.{name}"] = _host(b)
            tensors[f"adam.exp_avg.{name}"] = _host(m)
            tensors[f"adam.exp_avg_sq.{name}"] = _host(v)
        for name, e in zip(self.names, self.ema or [], strict=False):
            tensors[f"ema.{name}"] = _host(e)
        state = {
            "epoch": self.epoch,
            "step": self.step,
            "best_val_loss": self.best_val_loss,
            "best_selection": self.best_selection,
            "best_epoch": self.best_epoch,
            "epochs_since_best": self.epochs_since_best,
            "history": self.history,
            "notes": self.notes,
            "stopped": self.stopped,
        }
        return checkpoints.encode(tensors, state, self.fingerprint)

    def restore(self, data: bytes) -> None:
        tensors, state = checkpoints.decode(data, self.fingerprint)
        opt = self.optimizer
        try:
            with torch.no_grad():
                for name, p, b, m, v in zip(
                    self.names, self.params, self.best, opt.exp_avg, opt.exp_avg_sq, strict=True
                ):
                    p.copy_(tensors[f"model.{name}"])
                    b.copy_(tensors[f"best.{name}"])
                    m.copy_(tensors[f"adam.exp_avg.{name}"])
                    v.copy_(tensors[f"adam.exp_avg_sq.{name}"])
                opt.step_count.copy_(tensors["adam.step"][0])
                for name, e in zip(self.names, self.ema or [], strict=False):
                    e.copy_(tensors[f"ema.{name}"])
            self.generator.set_state(tensors["rng"])
            if self.step_generator is not self.generator and "rng.device" in tensors:
                self.step_generator.set_state(tensors["rng.device"])  # else: a CPU run's, reseeded
            self.epoch, self.step = int(state["epoch"]), int(state["step"])
            self.best_val_loss, self.best_epoch = state["best_val_loss"], int(state["best_epoch"])
            self.best_selection = state.get("best_selection", self.best_val_loss)
            self.epochs_since_best = int(state["epochs_since_best"])
            self.history, self.notes = list(state["history"]), list(state["notes"])
            self.stopped = state.get("stopped")
        except (KeyError, RuntimeError, TypeError, ValueError) as e:
            raise ValueError(f"resume: checkpoint is incomplete or mismatched ({e!r})") from None


def _host(t: Tensor) -> Tensor:
    """A CPU copy of ``t`` for a checkpoint (a clone on the CPU)."""
    return t.detach().clone() if t.device.type == "cpu" else t.detach().cpu()
