"""The Celery configuration shared by the API (which only sends tasks, by name) and the worker."""

from __future__ import annotations

from typing import Any

from celery import Celery

from app.config import Settings
from app.embedded_broker import install as install_embedded_broker

QUEUE_OF_KIND = {"train": "train", "dagger": "train", "evaluate": "evaluate", "collect": "collect"}
"""Job kind -> the named queue its task goes to, so a short evaluation never waits behind a
long training on a worker that serves both (``bcserve worker --queues evaluate``)."""
QUEUES = ("train", "evaluate", "collect")


def parse_queues(text: str) -> list[str]:
    """Queue names from ``train,evaluate``; ValueError naming the unknown ones."""
    names = [q.strip() for q in text.split(",") if q.strip()]
    unknown = sorted(set(names) - set(QUEUES))
    if not names or unknown:
        got = ", ".join(unknown) or "nothing given"
        raise ValueError(f"--queues: {got}; choose from {', '.join(QUEUES)}")
    return list(dict.fromkeys(names))


def celery_config(settings: Settings) -> dict[str, Any]:
    transport_options: dict[str, Any] = {}
    if settings.broker_url.startswith(("redis://", "rediss://")):
        # Longer than the longest job, or Redis re-delivers a job that is still running.
        # A job whose worker died is re-sent by the job reaper long before (worker.reaper).
        transport_options["visibility_timeout"] = settings.job_visibility_timeout_s
    return {
        "broker_url": settings.broker_url,
        "result_backend": settings.result_backend_url,
        "task_ignore_result": True,  # the jobs table is the source of truth
        "task_serializer": "json",
        "result_serializer": "json",
        "accept_content": ["json"],
        "task_default_queue": "train",
        "task_routes": {kind: {"queue": queue} for kind, queue in QUEUE_OF_KIND.items()},
        "task_acks_late": True,
        "task_reject_on_worker_lost": True,
        "worker_prefetch_multiplier": 1,
        # A broker restart must not kill a running training: the jobs table, not the broker,
        # knows whether a job is alive, and a redelivered duplicate is dropped at claim.
        "worker_cancel_long_running_tasks_on_connection_loss": False,
        "broker_connection_retry_on_startup": True,
        "broker_transport_options": transport_options,
        "worker_hijack_root_logger": False,
    }


def make_celery(settings: Settings) -> Celery:
    install_embedded_broker()
    app = Celery("bcserve")
    app.conf.update(celery_config(settings))
    return app


def send_job(celery: Celery, kind: str, job_id: str) -> None:
    """Send the task for a committed job row to its kind's queue. Task names equal job kinds."""
    celery.send_task(kind, args=[job_id], queue=QUEUE_OF_KIND[kind])
