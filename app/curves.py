"""Learning curves of a training job as a PNG."""

from __future__ import annotations

import io
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def _plot(ax: Any, metrics: dict[str, Any], name: str) -> None:
    """Train and validation series of one metric (``loss`` or ``accuracy``) per epoch."""
    for split, label in (("train", "train"), ("val", "validation")):
        values = metrics.get(f"{split}_{name}") or []
        ax.plot(range(1, len(values) + 1), values, label=label)
    ax.set_xlabel("epoch")
    ax.set_ylabel(name)
    ax.legend()
    ax.grid(alpha=0.3)


def kept_epoch(metrics: dict[str, Any]) -> int | None:
    """The epoch (1-based) whose weights the job keeps: the stored ``best_epoch`` (families
    that select on a validation "selection" metric keep another epoch than the lowest
    val_loss), else, for jobs stored before it, the lowest val_loss; None without either."""
    val = metrics.get("val_loss") or []
    best = metrics.get("best_epoch")
    if type(best) is int and 1 <= best <= len(val):
        return best
    return min(range(len(val)), key=val.__getitem__) + 1 if val else None


def curves_figure(metrics: dict[str, Any], title: str) -> Figure:
    """Train/validation loss per epoch, and accuracy beside it for discrete actions, with the
    kept epoch marked (a matplotlib ``Figure``)."""
    # A Figure of its own, not pyplot's global state (requests run on several threads), imported
    # on first use: matplotlib would add a second to every API start.
    from matplotlib.figure import Figure

    has_accuracy = bool(metrics.get("val_accuracy") or metrics.get("train_accuracy"))
    fig = Figure(figsize=(10 if has_accuracy else 6, 4))
    axes = fig.subplots(1, 2 if has_accuracy else 1, squeeze=False)
    loss_ax = axes[0][0]
    _plot(loss_ax, metrics, "loss")
    if all(v > 0 for k in ("train_loss", "val_loss") for v in metrics.get(k) or []):
        loss_ax.set_yscale("log")
    if (best := kept_epoch(metrics)) is not None:
        for ax in axes[0]:
            ax.axvline(best, color="grey", linestyle="--", linewidth=1, label=f"kept (epoch {best})")
        loss_ax.legend()
    if has_accuracy:
        _plot(axes[0][1], metrics, "accuracy")
        axes[0][1].set_ylim(0, 1.02)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def render_curves(metrics: dict[str, Any], title: str) -> bytes:
    """``curves_figure`` as a PNG."""
    fig = curves_figure(metrics, title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return buf.getvalue()
