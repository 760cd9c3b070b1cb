"""While the database is away the API answers 503 problem+json (never a bare 500), stores
nothing, and serves again as soon as it is back, without a restart. A private PostgreSQL
server (never the shared one) is stopped and started under a running app."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.db.migrate import upgrade
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.train.config import TrainConfig
from tests.app.test_durability import npz
from tests.helpers import assert_problem, register_version
from tests.live import committing_app
from tests.private_postgres import PrivatePostgres, free_port, private_postgres

OBSERVATION = [0.1, 0.0, 0.0, 0.0]


def assert_unavailable(client: TestClient) -> None:
    """Reads, writes, uploads and predict: 503 problem+json, nothing stored, nothing staged."""
    store = client.app.state.store
    stored = store.total_bytes()
    answers = {
        "list": client.get("/v1/datasets"),
        "job": client.get("/v1/jobs/abc"),
        "upload": client.post("/v1/datasets", files={"file": ("d.npz", npz(7))}, data={"name": "away"}),
        "json_upload": client.post("/v1/datasets", json={"name": "away", "episodes": [
            {"observations": [[0.0], [1.0]]}]}),
        "key": client.post("/v1/keys", json={"name": "away"}),
        "predict": client.post("/v1/predict", json={"policy": "p", "observation": OBSERVATION}),
        "alias": client.put("/v1/policies/p/aliases/production", json={"version": 1}),
    }
    for what, response in answers.items():
        assert response.status_code == 503, (what, response.status_code, response.text)
        assert_problem(response, 503, "database")
        assert response.headers["retry-after"] == "1"
    assert_problem(client.get("/readyz"), 503, "database")
    assert store.total_bytes() == stored and list(store.tmp_dir.iterdir()) == []


class TestUnreachable:
    def test_closed_port_is_503_everywhere(self, tmp_path):
        app = committing_app(tmp_path, f"postgresql+psycopg://postgres@127.0.0.1:{free_port()}/none")
        with TestClient(app, raise_server_exceptions=False) as client:
            assert_unavailable(client)


@pytest.fixture(scope="module")
def postgres() -> Iterator[PrivatePostgres]:
    with private_postgres() as server:
        upgrade(server.url)
        yield server


class TestRestarted:
    @pytest.mark.parametrize("mode", ["fast", "immediate"])
    def test_503_while_away_then_serves_without_a_restart(self, postgres, tmp_path, mode):
        app = committing_app(tmp_path, postgres.url)
        obs = np.random.default_rng(0).normal(size=(40, 4)).astype(np.float32)
        demos = Demonstrations(obs, (obs[:, 0] > 0).astype(np.int64), np.repeat(np.arange(4), 10),
                               action_spec=ActionSpec("discrete", 1, 2))
        config = TrainConfig(hidden_dims=(8,), epochs=1)
        _, version = register_version(app, name="p", demos=demos, config=config)
        with TestClient(app, raise_server_exceptions=False) as client:
            before = client.post("/v1/datasets", files={"file": ("d.npz", npz(mode == "fast"))},
                                 data={"name": "before"})
            assert before.status_code == 201, before.text
            served = client.post("/v1/predict", json={"policy": "p", "observation": OBSERVATION})
            assert served.status_code == 200, served.text
            postgres.stop(mode)  # pooled connections die with it
            try:
                assert_unavailable(client)
            finally:
                postgres.start()
            listed = client.get("/v1/datasets?limit=500")
            assert listed.status_code == 200, listed.text
            assert before.json()["id"] in [d["id"] for d in listed.json()["data"]]
            after = client.post("/v1/datasets", files={"file": ("d.npz", npz(99))}, data={"name": "after"})
            assert after.status_code == 201, after.text
            served = client.post("/v1/predict", json={"policy": "p", "observation": OBSERVATION})
            assert served.status_code == 200 and served.json()["version"] == version.version
            assert client.get("/readyz").status_code == 200
        app.state.engine.dispose()
