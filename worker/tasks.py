"""Celery tasks: thin wrappers that load by id, call the learning core, save, set status.

Task names equal job kinds. Each task is idempotent: a redelivered job resumes from its
checkpoint and finishes once (see ``worker.runner``).
"""

from __future__ import annotations

from typing import Any

from worker.celery_app import celery_app, resources, settings
from worker.handlers import collect_demos, evaluate_policy, train_policy
from worker.runner import Handler, run_job


def _run(job_id: str, handler: Handler) -> None:
    factory, store = resources()
    run_job(job_id, handler, factory=factory, store=store, settings=settings)


@celery_app.task(name="train", acks_late=True, reject_on_worker_lost=True)
def train(job_id: str) -> None:
    _run(job_id, train_policy)


@celery_app.task(name="dagger", acks_late=True, reject_on_worker_lost=True)
def dagger(job_id: str) -> None:
    _run(job_id, train_policy)


@celery_app.task(name="evaluate", acks_late=True, reject_on_worker_lost=True)
def evaluate(job_id: str) -> None:
    _run(job_id, evaluate_policy)


@celery_app.task(name="collect", acks_late=True, reject_on_worker_lost=True)
def collect(job_id: str) -> None:
    _run(job_id, collect_demos)


__all__: list[Any] = ["collect", "dagger", "evaluate", "train"]
