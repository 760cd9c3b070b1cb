"""``bcserve fsck [--repair]`` on a real store and database: missing, corrupted, orphaned."""

from __future__ import annotations

import io
import os
import time

import numpy as np
from fastapi.testclient import TestClient
from sqlalchemy import select
from typer.testing import CliRunner

from app.cli import cli
from app.db.models import PolicyVersion
from app.db.session import Transaction
from app.services.fsck import BROKEN_TAG
from app.storage import shard
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.train.config import TrainConfig
from tests.conftest import make_database
from tests.faults import flip_byte
from tests.helpers import register_version
from tests.live import committing_app


def _npz(seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    buf = io.BytesIO()
    np.savez(buf, observations=rng.normal(size=(20, 4)).astype(np.float32),
             actions=rng.integers(0, 2, size=20), episode_ids=np.repeat(np.arange(2), 10))
    return buf.getvalue()


def test_fsck_reports_and_repairs(tmp_path, monkeypatch):
    url, _ = make_database("sqlite", tmp_path)
    app = committing_app(tmp_path, url)
    monkeypatch.setenv("BCSERVE_DATA_DIR", str(tmp_path / "var"))
    monkeypatch.setenv("BCSERVE_DATABASE_URL", url)
    store = app.state.store
    runner = CliRunner()

    with TestClient(app) as client:
        datasets = [
            client.post("/v1/datasets", files={"file": ("d.npz", _npz(i))}, data={"name": f"d{i}"}).json()
            for i in range(2)
        ]
    obs = np.random.default_rng(0).normal(size=(40, 4)).astype(np.float32)
    demos = Demonstrations(obs, (obs[:, 0] > 0).astype(np.int64), np.repeat(np.arange(4), 10),
                           action_spec=ActionSpec("discrete", 1, 2))
    rows = [
        register_version(app, name="p", demos=demos, config=TrainConfig(hidden_dims=(8,), seed=s))[1]
        for s in (0, 1)
    ]

    clean = runner.invoke(cli, ["fsck"])
    assert clean.exit_code == 0, clean.output
    assert "clean" in clean.output.splitlines()[-1]

    flip_byte(store.root / shard(rows[0].weights_sha256))
    (store.root / shard(datasets[1]["sha256"])).unlink()
    orphan = store.put_bytes(b"nothing names me")
    old = time.time() - 3600
    os.utime(store.root / shard(orphan), (old, old))
    store.put_bytes(b"an upload in progress")  # unreferenced, but too recent to be an orphan

    found = runner.invoke(cli, ["fsck"])
    assert found.exit_code == 1, found.output
    out = found.output
    assert f"corrupted  {rows[0].weights_sha256}  policy p v1 (weights)" in out
    assert f"missing    {datasets[1]['sha256']}  dataset {datasets[1]['id']} 'd1' (file)" in out
    assert f"orphan     {orphan}" in out
    assert f"quarantined {rows[0].weights_sha256}" in out
    assert "1 unreferenced artifact(s) too recent" in out
    assert "1 missing, 1 corrupted, 1 orphaned" in out
    assert "policy p v2" not in out and datasets[0]["id"] not in out

    repaired = runner.invoke(cli, ["fsck", "--repair"])
    assert repaired.exit_code == 0, repaired.output
    assert "removed 1 orphan(s)" in repaired.output
    assert "marked     policy p v1 (bcserve.broken)" in repaired.output
    assert not store.exists(orphan)
    with Transaction(app.state.sessionmaker) as session:
        tags = {v.version: v.tags for v in session.scalars(select(PolicyVersion))}
    assert tags[1][BROKEN_TAG].startswith(f"weights corrupted ({rows[0].weights_sha256})")
    assert BROKEN_TAG not in tags[2]

    after = runner.invoke(cli, ["fsck"])
    assert "orphan " not in after.output and after.exit_code == 1  # what is gone stays reported
    app.state.engine.dispose()
