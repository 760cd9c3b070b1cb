"""Learning curves of a training job as a PNG."""

from __future__ import annotations

import io
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def render_curves(metrics: dict[str, Any], title: str) -> bytes:
    """Train/validation loss per epoch, and accuracy beside it for discrete actions."""
    has_accuracy = bool(metrics.get("val_accuracy") or metrics.get("train_accuracy"))
    fig, axes = plt.subplots(1, 2 if has_accuracy else 1, figsize=(10 if has_accuracy else 6, 4))
    axes = list(axes) if has_accuracy else [axes]
    loss_ax = axes[0]
    for key, label in (("train_loss", "train"), ("val_loss", "validation")):
        values = metrics.get(key) or []
        loss_ax.plot(range(1, len(values) + 1), values, label=label)
    loss_ax.set_xlabel("epoch")
    loss_ax.set_ylabel("loss")
    if all(v > 0 for k in ("train_loss", "val_loss") for v in metrics.get(k) or []):
        loss_ax.set_yscale("log")
    loss_ax.legend()
    loss_ax.grid(alpha=0.3)
    if has_accuracy:
        acc_ax = axes[1]
        for key, label in (("train_accuracy", "train"), ("val_accuracy", "validation")):
            values = metrics.get(key) or []
            acc_ax.plot(range(1, len(values) + 1), values, label=label)
        acc_ax.set_xlabel("epoch")
        acc_ax.set_ylabel("accuracy")
        acc_ax.set_ylim(0, 1.02)
        acc_ax.legend()
        acc_ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()
