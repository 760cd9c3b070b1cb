"""Celery tasks: thin wrappers that load by id, call the learning core, save, set status.

Task names equal job kinds. Each task is idempotent: a redelivered job resumes from its
checkpoint and finishes once (see ``worker.runner``).
"""

from __future__ import annotations

from celery import Task

from learning.algos.registry import ALGORITHMS
from worker.celery_app import celery_app, resources, settings
from worker.handlers import collect_demos, evaluate_policy, train_policy
from worker.runner import Handler, run_job

HANDLERS: dict[str, Handler] = {
    **{algorithm.job_kind: train_policy for algorithm in ALGORITHMS.values()},  # train, dagger
    "evaluate": evaluate_policy,
    "collect": collect_demos,
}


def _register(kind: str, handler: Handler) -> Task:
    @celery_app.task(name=kind, acks_late=True, reject_on_worker_lost=True)
    def task(job_id: str) -> None:
        factory, store = resources()
        run_job(job_id, handler, factory=factory, store=store, settings=settings)

    return task


TASKS = {kind: _register(kind, handler) for kind, handler in HANDLERS.items()}
