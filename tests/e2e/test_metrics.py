"""One scrape of the API after real jobs run by a real worker: job, predict and build metrics."""

from __future__ import annotations

import json
import re
import time

import pytest
from prometheus_client.parser import text_string_to_metric_families

from tests.e2e.conftest import ROOT
from tests.e2e.test_service import collect, evaluate, train

pytestmark = pytest.mark.slow


def scrape(service) -> dict[tuple[str, tuple], float]:
    with service.http() as http:
        text = http.get("/metrics").text
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def value(samples, name: str, **labels) -> float:
    return samples.get((name, tuple(sorted(labels.items()))), 0.0)


@pytest.mark.parametrize("backend", ["embedded_service", "redis_service"])
def test_scrape_after_real_jobs(request, backend):
    service = request.getfixturevalue(backend)
    before = scrape(service)
    started = time.time()
    dataset = collect(service, "CartPole-v1", episodes=3, seed=5)
    job = train(service, dataset.id, f"metered-{backend}", epochs=3, hidden_dims=[32, 32])
    assert job.status == "succeeded", job
    policy = job.result["policy"]
    with service.client() as client:
        client.policies.set_alias(policy, "production", 1)
        for _ in range(3):
            client.policies.predict(policy, [0, 0, 0, 0])
        history = client.policies.alias_history(policy)
    evaluate(service, policy, episodes=2)
    after = scrape(service)

    assert [(h.alias, h.version, h.previous_version) for h in history] == [("production", 1, None)]
    for kind in ("collect", "train", "evaluate"):
        assert value(after, "bcserve_jobs_submitted_total", kind=kind) - value(
            before, "bcserve_jobs_submitted_total", kind=kind) == 1
        done = {"kind": kind, "status": "succeeded"}
        assert value(after, "bcserve_jobs_finished_total", **done) - value(
            before, "bcserve_jobs_finished_total", **done) == 1
        assert value(after, "bcserve_job_run_duration_seconds_count", **done) - value(
            before, "bcserve_job_run_duration_seconds_count", **done) == 1
        assert value(after, "bcserve_job_queue_wait_seconds_count", kind=kind) > 0
        last = value(after, "bcserve_job_last_success_timestamp_seconds", kind=kind)
        assert started - 1 <= last <= time.time() + 1
        assert value(after, "bcserve_jobs_running", kind=kind) == 0
    ran = {"kind": "train", "status": "succeeded"}
    train_sum = value(after, "bcserve_job_run_duration_seconds_sum", **ran) - value(
        before, "bcserve_job_run_duration_seconds_sum", **ran)
    assert 0 < train_sum < 300
    assert value(after, "bcserve_predictions_total", policy=policy, version="1") == 3
    assert value(after, "bcserve_predict_duration_seconds_count", policy=policy) == 3
    assert value(after, "bcserve_policy_cache_policies") >= 1
    assert value(after, "bcserve_database_up") == 1
    assert any(name == "bcserve_build_info" for name, _ in after)

    # the shipped Grafana dashboard asks only for series this scrape serves
    dashboard = json.loads((ROOT / "deploy" / "grafana" / "bcserve.json").read_text())
    asked = {m for p in dashboard["panels"] for t in p.get("targets", ())
             for m in re.findall(r"bcserve_\w+", t["expr"])}
    assert asked and asked <= {name for name, _ in after}, asked - {name for name, _ in after}
