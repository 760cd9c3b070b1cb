"""The OpenAPI document is the contract: auth holds on every operation it lists, and the
live service, fuzzed from it by schemathesis, never answers 5xx nor outside the schema."""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Iterator

import httpx
import pytest
import schemathesis
import torch
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, Phase, given, settings
from schemathesis import checks

from app.auth import READ_ONLY_WRITES
from tests.conftest import make_database
from tests.live import committing_app, serve

PUBLIC = {("GET", "/healthz"), ("GET", "/readyz"), ("GET", "/v2/health/live"), ("GET", "/v2/health/ready")}
"""Operations anyone may call (probes); every other documented operation needs a key."""


def assert_error_body(path: str, response) -> None:  # type: ignore[no-untyped-def]
    """problem+json on /v1; the Open Inference Protocol's ``{"error": ...}`` on /v2."""
    if path.startswith("/v2"):
        assert "error" in response.json(), (path, response.text)
    else:
        assert response.headers["content-type"].startswith("application/problem+json")
ADMIN_ONLY_READS = {"/v1/keys"}
ADMIN, READ = "adminkey", "readkey"


def operations(app) -> list[tuple[str, str]]:  # type: ignore[no-untyped-def]
    return [(m.upper(), path) for path, ops in app.openapi()["paths"].items() for m in ops]


def concrete(path: str) -> str:
    """A path with every ``{param}`` filled in (auth is checked before anything else)."""
    return re.sub(r"\{[^}]+\}", "a", path)


class TestAuthOnEveryRoute:
    @pytest.fixture
    def keyed(self, app_factory) -> Iterator[TestClient]:
        app = app_factory(api_keys=f"{ADMIN}:admin,{READ}:read")
        with TestClient(app, raise_server_exceptions=False) as c:
            yield c

    def test_every_documented_operation_needs_a_key(self, keyed):
        ops = operations(keyed.app)
        assert len(ops) > 20 and PUBLIC <= set(ops)
        for method, path in sorted(set(ops) - PUBLIC):
            for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": READ}):
                r = keyed.request(method, concrete(path), headers=headers)
                assert r.status_code == 401, (method, path, headers, r.status_code, r.text)
                assert_error_body(path, r)

    def test_read_keys_read_and_admin_keys_write(self, keyed):
        for method, path in sorted(set(operations(keyed.app)) - PUBLIC):
            url = concrete(path)
            read = keyed.request(method, url, headers={"Authorization": f"Bearer {READ}"})
            reading = method == "GET" and path not in ADMIN_ONLY_READS
            may_read = reading or (method, path) in READ_ONLY_WRITES
            if may_read:
                assert read.status_code not in (401, 403), (method, path, read.text)
            else:
                assert read.status_code == 403, (method, path, read.status_code, read.text)
                assert_error_body(path, read)
            admin = keyed.request(method, url, headers={"Authorization": f"Bearer {ADMIN}"})
            assert admin.status_code not in (401, 403), (method, path, admin.text)


# --- fuzzing the live service from its own /openapi.json ---------------------------------


@pytest.fixture(scope="module")
def live_url(tmp_path_factory) -> Iterator[str]:
    directory = tmp_path_factory.mktemp("fuzz")
    url, drop = make_database("sqlite", directory)
    app = committing_app(directory, url, max_upload_mb=1)
    with serve(app) as base:
        # something real to find: a dataset, and a policy trained on it would need a worker
        episode = {"observations": [[0.0, 1.0], [1.0, 0.0], [0.5, 0.5]], "actions": [0, 1, 0]}
        r = httpx.post(f"{base}/v1/datasets", json={"name": "fuzz", "episodes": [episode]})
        assert r.status_code == 201, r.text
        yield base
    app.state.engine.dispose()
    drop()


CHECKS = [
    checks.not_a_server_error,
    checks.status_code_conformance,
    checks.content_type_conformance,
    checks.response_schema_conformance,
    checks.response_headers_conformance,
]
EXAMPLES = 12
"""Generated requests per operation: bounded, and no shrinking, so the run stays short."""


@pytest.fixture
def subnormals_kept():
    """Hypothesis refuses to generate floats in a thread that flushes subnormals to zero
    (conftest flushes them, as every bcserve process does); the server's threads are not affected."""
    torch.set_flush_denormal(False)
    yield
    torch.set_flush_denormal(True)


def test_fuzzed_requests_get_documented_answers(live_url, subnormals_kept):
    """Every operation of the live /openapi.json, with generated requests, valid or not."""
    api = schemathesis.openapi.from_url(f"{live_url}/openapi.json")
    failures = []
    for result in api.get_all_operations():
        operation = result.ok()

        @given(case=operation.as_strategy())
        @settings(max_examples=EXAMPLES, deadline=None, phases=[Phase.explicit, Phase.generate],
                  suppress_health_check=list(HealthCheck), database=None)
        def fuzz(case) -> None:  # type: ignore[no-untyped-def]
            case.call_and_validate(checks=CHECKS, timeout=30)

        try:
            fuzz()
        except Exception as exc:  # collect them all: one report for the whole API
            failures.append(f"{operation.label}: {exc}")
    assert not failures, "\n\n".join(failures)


def test_fuzzed_training_configs_meet_the_learning_cores_checks(live_url, subnormals_kept):
    """Configs generated from the typed schema, sent for the real dataset (so they get past the
    404): each is queued or refused with a 422 naming a body field, never a 5xx."""
    dataset = httpx.get(f"{live_url}/v1/datasets").json()["data"][0]["id"]
    operation = schemathesis.openapi.from_url(f"{live_url}/openapi.json")["/v1/training-jobs"]["POST"]
    statuses: Counter[int] = Counter()

    @given(case=operation.as_strategy())
    @settings(max_examples=3 * EXAMPLES, deadline=None, phases=[Phase.explicit, Phase.generate],
              suppress_health_check=list(HealthCheck), database=None)
    def fuzz(case) -> None:  # type: ignore[no-untyped-def]
        config = case.body.get("config", {}) if isinstance(case.body, dict) else {}
        case.body = {"dataset_id": dataset, "policy_name": "fuzz", "config": config}
        response = case.call(timeout=30)
        statuses[response.status_code] += 1
        assert response.status_code in (202, 422), response.text
        if response.status_code == 422:
            loc = response.json()["errors"][0]["loc"]
            assert loc[:2] == ["body", "config"], response.text

    fuzz()
    assert statuses[202] > 0 and sum(statuses.values()) >= EXAMPLES, statuses
