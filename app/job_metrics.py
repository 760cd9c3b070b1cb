"""Job metrics read from the jobs table at scrape time.

Workers write job rows, not metrics: reading the table when ``/metrics`` is scraped makes
one scrape of any API process enough, however many workers and API processes there are,
and survives restarts. Every figure is an aggregate query (GROUP BY kind), so a scrape
costs a few indexed queries whatever the number of jobs.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from datetime import UTC, datetime
from typing import Any

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily
from prometheus_client.registry import Collector
from sqlalchemy import ColumnElement, Connection, case, func, select

from app.db.models import FINISHED_STATUSES, Job

log = logging.getLogger(__name__)

DURATION_BUCKETS = (1, 5, 15, 30, 60, 120, 300, 600, 1800, 3600, 7200, 14400, 28800, 86400)
"""Seconds: from a one-second collection to a day-long training run."""


def seconds_between(conn: Connection, start: Any, end: Any) -> ColumnElement[float]:
    """``end - start`` in seconds, in the database's own date arithmetic."""
    if conn.dialect.name == "sqlite":
        return (func.julianday(end) - func.julianday(start)) * 86400.0
    return func.extract("epoch", end - start)  # type: ignore[return-value]


def _histogram(
    conn: Connection, name: str, doc: str, seconds: ColumnElement[float], where: Any, labels: list
) -> HistogramMetricFamily:
    """A Prometheus histogram computed by one GROUP BY query (cumulative bucket counts)."""
    columns = [func.sum(case((seconds <= b, 1), else_=0)) for b in DURATION_BUCKETS]
    query = (
        select(*labels, func.count(), func.coalesce(func.sum(seconds), 0.0), *columns)
        .where(where)
        .group_by(*labels)
    )
    family = HistogramMetricFamily(name, doc, labels=[c.key for c in labels])
    for row in conn.execute(query):
        label_values = [str(v) for v in row[: len(labels)]]
        count, total, *cumulative = row[len(labels):]
        buckets = [(str(float(b)), int(c or 0)) for b, c in zip(DURATION_BUCKETS, cumulative, strict=True)]
        family.add_metric(label_values, [*buckets, ("+Inf", int(count))], float(total))
    return family


def _timestamp(value: datetime | str | None) -> float | None:
    if value is None:
        return None
    if isinstance(value, str):  # SQLite hands back text from aggregate functions
        value = datetime.fromisoformat(value)
    if value.tzinfo is None:
        value = value.replace(tzinfo=UTC)
    return value.timestamp()


def job_families(conn: Connection) -> Iterator[Any]:
    """Every job metric family, from the rows as they are now."""
    by_status = select(Job.kind, Job.status, func.count()).group_by(Job.kind, Job.status)
    counts: dict[tuple[str, str], int] = {(kind, status): n for kind, status, n in conn.execute(by_status)}
    submitted = CounterMetricFamily("bcserve_jobs_submitted", "Jobs submitted", labels=["kind"])
    per_kind: dict[str, int] = {}
    for (kind, _), n in counts.items():
        per_kind[kind] = per_kind.get(kind, 0) + n
    for kind, n in sorted(per_kind.items()):
        submitted.add_metric([kind], n)
    yield submitted

    finished = CounterMetricFamily("bcserve_jobs_finished", "Jobs finished", labels=["kind", "status"])
    queued = GaugeMetricFamily("bcserve_jobs_queued", "Jobs waiting for a worker", labels=["kind"])
    running = GaugeMetricFamily("bcserve_jobs_running", "Jobs being run by a worker", labels=["kind"])
    for (kind, status), n in sorted(counts.items()):
        if status in FINISHED_STATUSES:
            finished.add_metric([kind, status], n)
    for kind in sorted(per_kind):
        queued.add_metric([kind], counts.get((kind, "queued"), 0))
        running.add_metric([kind], counts.get((kind, "running"), 0))
    yield from (finished, queued, running)

    yield _histogram(
        conn, "bcserve_job_queue_wait_seconds", "Time from submission to a worker starting the job",
        seconds_between(conn, Job.created_at, Job.started_at), Job.started_at.is_not(None), [Job.kind],
    )
    yield _histogram(
        conn, "bcserve_job_run_duration_seconds", "Time from start to end of finished jobs",
        seconds_between(conn, Job.started_at, Job.finished_at),
        Job.started_at.is_not(None) & Job.finished_at.is_not(None) & Job.status.in_(FINISHED_STATUSES),
        [Job.kind, Job.status],
    )

    last = GaugeMetricFamily(
        "bcserve_job_last_success_timestamp_seconds", "When a job of this kind last succeeded (Unix time)",
        labels=["kind"],
    )
    query = select(Job.kind, func.max(Job.finished_at)).where(Job.status == "succeeded").group_by(Job.kind)
    for kind, when in conn.execute(query):
        if (stamp := _timestamp(when)) is not None:
            last.add_metric([kind], stamp)
    yield last


class JobsCollector(Collector):
    """Yields the job families on each scrape; a database outage shows as ``database_up 0``."""

    def __init__(self, connect: Callable[[], AbstractContextManager[Connection]]) -> None:
        self.connect = connect

    def collect(self) -> Iterator[Any]:
        up = GaugeMetricFamily("bcserve_database_up", "Whether /metrics could read the jobs table")
        try:
            with self.connect() as conn:
                families = list(job_families(conn))
        except Exception as exc:  # the scrape must still answer, and say the database is down
            log.warning("job metrics unavailable: %s", exc)
            up.add_metric([], 0)
            yield up
            return
        up.add_metric([], 1)
        yield up
        yield from families

    def describe(self) -> list:
        return []  # no query at registration time
