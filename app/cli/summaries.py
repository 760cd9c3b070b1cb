"""What a job did, in a line, and following one to its end with a progress bar (``--wait``)."""

from __future__ import annotations

import json
import time
from typing import Any

import typer

from app.cli.tables import duration, percent, plus_minus, text
from bcserve_client import Client, ConnectionFailed, Job, ProgressBar

POLL_S = 0.5
INTERRUPTED = 130
"""The shell's exit code for a command stopped by Ctrl-C (128 + SIGINT)."""


def describe(job: Job) -> str:
    """What the job is about, for listings: ``cartpole@3``, ``cartpole@3 on CartPole-v1``..."""
    params, result = job.params or {}, job.result or {}
    if job.kind in ("train", "dagger"):
        if "version" in result:
            return f"{result.get('policy')}@{result['version']}"
        return f"{params.get('policy_name', '?')} ({params.get('algorithm', job.kind)})"
    if job.kind == "evaluate":
        return f"{params.get('policy', '?')}@{params.get('version', '?')} on {params.get('env_id', '?')}"
    if job.kind == "collect":
        made = f" -> {result['dataset_id']}" if result.get("dataset_id") else ""
        return f"{params.get('env_id', '?')} x{params.get('episodes', '?')}{made}"
    return ""


def summary(job: Job) -> str:
    """One line on what a succeeded job made (train, evaluate, collect); its result otherwise."""
    result, metrics = job.result or {}, job.metrics or {}
    took = duration(job.started_at, job.finished_at)
    if job.kind in ("train", "dagger") and "version" in result:
        epochs = metrics.get("epoch")
        kept = metrics.get("best_epoch")
        parts = [
            f"{result.get('policy')}@{result['version']}",
            None if not kept else f"kept epoch {kept}" + (f" of {epochs}" if epochs else ""),  # IRL: 0
            None if metrics.get("best_val_loss") is None else f"best val loss {metrics['best_val_loss']:.4g}",
            None if not isinstance(metrics.get("env_steps"), int) else f"{metrics['env_steps']:,} env steps",
            took,
        ]
        return ", ".join(p for p in parts if p)
    if job.kind == "evaluate" and "mean_return" in result:
        score = result.get("normalized_score")
        return (
            f"{result.get('policy')}@{result.get('version')} on {result.get('env_id')}, "
            f"{result.get('episodes', len(result.get('returns') or []))} episodes: "
            f"return {plus_minus(result['mean_return'], result.get('std_return'))}, "
            f"success rate {percent(result.get('success_rate'))}, "
            f"normalised score {'-' if score is None else f'{score:.3f}'}" + (f", {took}" if took else "")
        )
    if job.kind == "collect" and "dataset_id" in result:
        mean = result.get("mean_return")
        return (
            f"dataset {result['dataset_id']} ({(job.params or {}).get('name', '')}): "
            f"{(job.params or {}).get('episodes', '?')} episodes of {(job.params or {}).get('env_id', '?')}, "
            f"mean return {'-' if mean is None else f'{mean:.4g}'}" + (f", {took}" if took else "")
        )
    return f"job {job.id} {job.status}: {text(result)}"


def finish(job: Job, as_json: bool) -> None:
    """Print the ended job (its JSON, or its summary) and exit: 0 succeeded, 1 failed or cancelled."""
    if as_json:
        typer.echo(json.dumps(job.raw, indent=2))
    elif job.status == "succeeded":
        typer.echo(summary(job))
    if job.status != "succeeded":
        reason = f": {job.error}" if job.error else ""
        typer.echo(f"bcserve: job {job.id} {job.status}{reason}".replace("\n", " "), err=True)
        raise typer.Exit(1)
    raise typer.Exit(0)


def follow(client: Client, job: Job, as_json: bool) -> None:
    """Draw a progress bar until the job ends, then ``finish``. Ctrl-C stops only the waiting:
    the job goes on, and the message says how to pick it up again (exit code 130); so does a
    server that stops answering while we wait (exit code 1)."""
    bar = ProgressBar(100, desc=f"{job.kind} {job.id[:8]}")
    again = f"bcserve wait {job.id} follows it again, bcserve cancel {job.id} stops it"
    try:
        while True:
            _draw(bar, job)
            if job.done:
                break
            time.sleep(POLL_S)
            job = client.jobs.get(job.id)
    except KeyboardInterrupt:
        bar.close()
        typer.echo(
            f"bcserve: stopped waiting; job {job.id} is still {job.status} on the server ({again})", err=True
        )
        raise typer.Exit(INTERRUPTED) from None
    except ConnectionFailed as exc:
        bar.close()
        typer.echo(f"bcserve: {exc}; job {job.id} was {job.status} ({again})".replace("\n", " "), err=True)
        raise typer.Exit(1) from None
    bar.close()
    finish(job, as_json)


def _draw(bar: ProgressBar, job: Job) -> None:
    metrics: dict[str, Any] = job.metrics or {}
    extra = {}
    if metrics.get("epoch") is not None:
        extra["epoch"] = metrics["epoch"]
    losses = metrics.get("val_loss") or []
    if losses and losses[-1] is not None:
        extra["val_loss"] = f"{losses[-1]:.4g}"
    extra.update(irl_progress(metrics))
    bar.set(round(job.progress * 100), status=job.status, **extra)


def irl_progress(metrics: dict[str, Any]) -> dict[str, str]:
    """An IRL job's (airl, gail, rl) last round: env steps, discriminator accuracy, returns."""
    rows = metrics.get("irl")
    last = rows[-1] if isinstance(rows, list) and rows and isinstance(rows[-1], dict) else {}
    shown = {"env_steps": last.get("env_steps"), "disc_acc": last.get("disc_accuracy"),
             "learned_return": last.get("learned_return"), "true_return": last.get("true_return")}
    return {k: f"{v:.4g}" if isinstance(v, float) else str(v) for k, v in shown.items() if v is not None}
