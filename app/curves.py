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


IRL_PANELS: tuple[tuple[str, tuple[tuple[str, str], ...]], ...] = (
    ("discriminator accuracy", (("disc_accuracy", "accuracy"),)),
    ("loss", (("actor_loss", "actor"), ("critic_loss", "critic"), ("disc_loss", "discriminator"))),
    ("learned return", (("learned_return", "learned reward"),)),
    ("true return", (("true_return", "true reward"),)),
)
"""The panels of an IRL (airl, gail, rl) job: (y label, ((row key, line label), ...)); the
episode returns of the learned and the true reward side by side (their scales differ)."""


def irl_rows(metrics: dict[str, Any]) -> list[dict[str, Any]]:
    """The rows of ``metrics["irl"]`` (one per round, by ``env_steps``) that can be drawn."""
    rows = metrics.get("irl")
    if not isinstance(rows, list):
        return []
    return [r for r in rows if isinstance(r, dict) and isinstance(r.get("env_steps"), int | float)]


def _plot_irl(axes: Any, rows: list[dict[str, Any]]) -> None:
    """Each IRL panel against env steps; a series the job does not have (rl: no discriminator,
    an env without a reward: no true return) is left out, and so is an empty panel's legend."""
    for ax, (ylabel, series) in zip(axes, IRL_PANELS, strict=True):
        for key, label in series:
            points = [(r["env_steps"], r[key]) for r in rows if isinstance(r.get(key), int | float)]
            if points:
                ax.plot(*zip(*points, strict=True), label=label, marker="." if len(points) <= 60 else None)
        ax.set_xlabel("env steps")
        ax.set_ylabel(ylabel)
        if ax.get_lines():
            ax.legend()
        ax.grid(alpha=0.3)
    axes[0].set_ylim(0, 1.02)


def curves_figure(metrics: dict[str, Any], title: str) -> Figure:
    """Train/validation loss per epoch, and accuracy beside it for discrete actions, with the
    kept epoch marked; an IRL job's rounds (``metrics["irl"]``) against env steps: discriminator
    accuracy, actor/critic (and discriminator) loss, learned vs true episode return (a matplotlib
    ``Figure``)."""
    # A Figure of its own, not pyplot's global state (requests run on several threads), imported
    # on first use: matplotlib would add a second to every API start.
    from matplotlib.figure import Figure

    rows = irl_rows(metrics)
    if rows:
        fig = Figure(figsize=(18, 4))
        _plot_irl(fig.subplots(1, len(IRL_PANELS), squeeze=False)[0], rows)
        fig.suptitle(title)
        fig.tight_layout()
        return fig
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
