"""/metrics: job figures read from the jobs table, predict figures, cache and build info."""

from __future__ import annotations

from datetime import timedelta

import pytest
from prometheus_client.parser import text_string_to_metric_families

from app.db.models import Job, utcnow


def scrape(client) -> dict[tuple[str, tuple], float]:
    """Every sample of /metrics as {(name, sorted labels): value}."""
    r = client.get("/metrics")
    assert r.status_code == 200
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(r.text)
        for s in family.samples
    }


def add_job(client, kind: str, status: str, wait_s: float | None = None, run_s: float | None = None,
            ago_s: float = 100.0) -> None:
    created = utcnow() - timedelta(seconds=ago_s)
    started = created + timedelta(seconds=wait_s) if wait_s is not None else None
    finished = started + timedelta(seconds=run_s) if run_s is not None and started else None
    with client.app.state.sessionmaker.begin() as session:
        session.add(Job(kind=kind, status=status, created_at=created, started_at=started,
                        finished_at=finished))


class TestJobMetrics:
    def test_counts_gauges_histograms_and_last_success(self, client):
        add_job(client, "train", "queued")
        add_job(client, "train", "running", wait_s=2)
        add_job(client, "train", "succeeded", wait_s=3, run_s=4000, ago_s=5000)
        add_job(client, "train", "failed", wait_s=10, run_s=20)
        add_job(client, "evaluate", "succeeded", wait_s=0.5, run_s=7, ago_s=50)
        add_job(client, "collect", "cancelled")  # cancelled while queued: never started
        m = scrape(client)
        assert m[("bcserve_database_up", ())] == 1
        assert m[("bcserve_jobs_submitted_total", (("kind", "train"),))] == 4
        assert m[("bcserve_jobs_submitted_total", (("kind", "collect"),))] == 1
        finished = {k[1]: v for k, v in m.items() if k[0] == "bcserve_jobs_finished_total"}
        assert finished == {
            (("kind", "collect"), ("status", "cancelled")): 1,
            (("kind", "evaluate"), ("status", "succeeded")): 1,
            (("kind", "train"), ("status", "failed")): 1,
            (("kind", "train"), ("status", "succeeded")): 1,
        }
        assert m[("bcserve_jobs_queued", (("kind", "train"),))] == 1
        assert m[("bcserve_jobs_running", (("kind", "train"),))] == 1
        assert m[("bcserve_jobs_queued", (("kind", "evaluate"),))] == 0

        wait = "bcserve_job_queue_wait_seconds"
        assert m[(f"{wait}_count", (("kind", "train"),))] == 3  # started ones only
        assert m[(f"{wait}_sum", (("kind", "train"),))] == pytest.approx(15, abs=0.01)
        assert m[(f"{wait}_bucket", (("kind", "train"), ("le", "1.0")))] == 0
        assert m[(f"{wait}_bucket", (("kind", "train"), ("le", "5.0")))] == 2
        assert m[(f"{wait}_bucket", (("kind", "train"), ("le", "15.0")))] == 3
        assert m[(f"{wait}_bucket", (("kind", "evaluate"), ("le", "1.0")))] == 1

        run = "bcserve_job_run_duration_seconds"
        ok = (("kind", "train"), ("status", "succeeded"))
        assert m[(f"{run}_count", ok)] == 1
        assert m[(f"{run}_sum", ok)] == pytest.approx(4000, abs=0.01)
        assert m[(f"{run}_bucket", (*ok[:1], ("le", "3600.0"), *ok[1:]))] == 0
        assert m[(f"{run}_bucket", (*ok[:1], ("le", "7200.0"), *ok[1:]))] == 1
        assert m[(f"{run}_bucket", (*ok[:1], ("le", "+Inf"), *ok[1:]))] == 1

        last = m[("bcserve_job_last_success_timestamp_seconds", (("kind", "train"),))]
        expected = (utcnow() - timedelta(seconds=5000 - 3 - 4000)).timestamp()
        assert last == pytest.approx(expected, abs=5)
        assert ("bcserve_job_last_success_timestamp_seconds", (("kind", "collect"),)) not in m

    def test_no_id_labels(self, client):
        add_job(client, "train", "succeeded", wait_s=1, run_s=1)
        labels = {name for (_, pairs) in scrape(client) for name, _ in pairs}
        assert not {"id", "job_id", "dataset_id"} & labels

    def test_database_down_still_answers(self, app_factory):
        from fastapi.testclient import TestClient

        app = app_factory()

        def broken():
            raise ConnectionError("database is down")

        app.state.connect = broken
        with TestClient(app) as c:
            m = scrape(c)
        assert m[("bcserve_database_up", ())] == 0
        assert ("bcserve_build_info", ()) not in m  # labels always present
        assert any(k[0] == "bcserve_build_info" for k in m)


class TestServingMetrics:
    def test_build_info_and_cache(self, client):
        m = scrape(client)
        build = next(dict(k[1]) for k in m if k[0] == "bcserve_build_info")
        assert build["version"] == client.app.version and "torch" in build and "python" in build
        assert m[("bcserve_policy_cache_policies", ())] == 0
