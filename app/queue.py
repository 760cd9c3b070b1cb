"""The Celery configuration shared by the API (which only sends tasks, by name) and the worker."""

from __future__ import annotations

from typing import Any

from celery import Celery

from app.config import Settings

QUEUE = "bcserve"


def celery_config(settings: Settings) -> dict[str, Any]:
    transport_options: dict[str, Any] = {}
    if settings.broker_url.startswith(("redis://", "rediss://")):
        # Longer than the longest job, or Redis re-delivers a job that is still running.
        transport_options["visibility_timeout"] = settings.job_visibility_timeout_s
    return {
        "broker_url": settings.broker_url,
        "result_backend": settings.result_backend_url,
        "task_ignore_result": True,  # the jobs table is the source of truth
        "task_serializer": "json",
        "result_serializer": "json",
        "accept_content": ["json"],
        "task_default_queue": QUEUE,
        "task_acks_late": True,
        "task_reject_on_worker_lost": True,
        "worker_prefetch_multiplier": 1,
        "worker_cancel_long_running_tasks_on_connection_loss": True,
        "broker_connection_retry_on_startup": True,
        "broker_transport_options": transport_options,
        "worker_hijack_root_logger": False,
    }


def make_celery(settings: Settings) -> Celery:
    app = Celery("bcserve")
    app.conf.update(celery_config(settings))
    return app


def send_job(celery: Celery, kind: str, job_id: str) -> None:
    """Send the task for a committed job row. Task names equal job kinds."""
    celery.send_task(kind, args=[job_id], queue=QUEUE)
