"""The predict path's kept read connections (``app.db.session.KeptConnections``) on committing
databases: every call reads afresh (an alias moved on another connection is seen by the next
predict), no transaction stays open between calls, and a broken connection is not kept."""

from __future__ import annotations

import numpy as np
from fastapi.testclient import TestClient

from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.train.config import TrainConfig
from tests.helpers import register_version
from tests.live import committing_app

OBSERVATION = [0.1, 0.0, 0.0, 0.0]


def demos() -> Demonstrations:
    obs = np.random.default_rng(0).normal(size=(40, 4)).astype(np.float32)
    return Demonstrations(obs, (obs[:, 0] > 0).astype(np.int64), np.repeat(np.arange(4), 10),
                          action_spec=ActionSpec("discrete", 1, 2))


def idle(conn) -> bool:  # type: ignore[no-untyped-def]
    """No transaction open, neither SQLAlchemy's nor the driver's own."""
    driver = conn.connection.dbapi_connection
    if hasattr(driver, "in_transaction"):  # sqlite3
        return not conn.in_transaction() and not driver.in_transaction
    return not conn.in_transaction() and driver.info.transaction_status == 0  # psycopg: IDLE


class TestKeptConnections:
    def test_alias_moves_are_seen_by_the_next_predict(self, tmp_path, database_url):
        app = committing_app(tmp_path, database_url)
        config = TrainConfig(hidden_dims=(8,), epochs=1)
        for _ in range(2):
            register_version(app, name="p", demos=demos(), config=config)
        with TestClient(app, raise_server_exceptions=False) as client:
            ask = {"policy": "p", "observation": OBSERVATION}
            assert client.post("/v1/predict", json=ask).json()["version"] == 2
            kept = app.state.serving_connections
            assert len(kept._free) == 1 and idle(kept._free[0])
            for version in (1, 2, 1):  # moved through the main engine: another connection commits
                moved = client.put("/v1/policies/p/aliases/production", json={"version": version})
                assert moved.status_code == 200, moved.text
                assert client.post("/v1/predict", json=ask).json()["version"] == version
                assert len(kept._free) == 1 and idle(kept._free[0])
            assert client.get("/readyz").status_code == 200  # SQLAlchemy reads on it too
            assert len(kept._free) == 1 and idle(kept._free[0])

    def test_broken_connections_are_dropped(self, tmp_path, database_url):
        app = committing_app(tmp_path, database_url)
        kept = app.state.serving_connections
        with kept() as first:
            pass
        assert list(kept._free) == [first]
        with kept() as again:
            assert again is first
            again.invalidate()
        assert list(kept._free) == []
        with kept() as a, kept() as b:
            assert a is not b
        assert len(kept._free) == 2
        kept.close()
        assert list(kept._free) == []
        app.state.engine.dispose()
        app.state.serving_engine.dispose()
