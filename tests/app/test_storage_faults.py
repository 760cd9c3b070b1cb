"""Storage faults are answers: a full disk is a 507 naming the volume, a corrupted artifact a
500 ``artifact-corrupted`` that quarantines it; never a 500 from nowhere, a dropped connection
or something half stored. A live server on an 8 MB tmpfs data directory, SQLite on it too."""

from __future__ import annotations

import io
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from sqlalchemy import create_engine, func, select
from sqlalchemy.pool import NullPool

from app.db.models import Dataset, Job
from app.storage import shard
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.train.config import TrainConfig
from tests.conftest import make_database
from tests.faults import fill, flip_byte, free, tmpfs
from tests.helpers import assert_problem, register_version
from tests.live import committing_app, serve


def npz(rows: int, seed: int = 0) -> bytes:
    """A CartPole-shaped dataset of ``rows`` transitions (~30 bytes a row, random: no compression)."""
    rng = np.random.default_rng(seed)
    buf = io.BytesIO()
    np.savez(buf, observations=rng.normal(size=(rows, 4)).astype(np.float32),
             actions=rng.integers(0, 2, size=rows), episode_ids=np.repeat(np.arange(2), rows // 2))
    return buf.getvalue()


@dataclass
class Live:
    app: Any
    http: httpx.Client
    root: Path
    url: str

    def count(self, model: Any) -> int:
        engine = create_engine(self.url, poolclass=NullPool)
        with engine.connect() as conn:
            n = conn.scalar(select(func.count()).select_from(model))
        engine.dispose()
        return n

    def upload(self, body: bytes, name: str = "d") -> httpx.Response:
        return self.http.post("/v1/datasets", files={"file": ("d.npz", body)}, data={"name": name})

    def staged(self) -> list[Path]:
        return list((self.root / "var" / "artifacts" / "tmp").iterdir())

    def artifacts(self) -> list[Path]:
        return sorted((self.root / "var" / "artifacts").glob("??/??/*"))


@contextmanager
def live_on_tmpfs(tmp_path: Path, **settings: Any) -> Iterator[Live]:
    with tmpfs(tmp_path / "disk") as root:
        url, _ = make_database("sqlite", root)
        app = committing_app(root, url, **{"min_free_mb": 0, **settings})
        with serve(app) as base, httpx.Client(base_url=base, timeout=60) as http:
            yield Live(app, http, root, url)
        app.state.engine.dispose()
        app.state.serving_engine.dispose()


def _volume_named(body: dict, live: Live) -> None:
    assert str(live.root) in body["detail"] and "free" in body["detail"], body
    assert body["errors"][0]["loc"][0] == "volume"


class TestFullDisk:
    def test_arrays_that_do_not_fit_are_a_507_and_nothing_is_stored(self, tmp_path):
        with live_on_tmpfs(tmp_path) as live:
            assert live.upload(npz(100), "first").status_code == 201
            before = live.artifacts()
            body = npz(60_000, seed=1)  # 1.8 MB staged, then ~1.8 MB of canonical arrays
            fill(live.root, leave=len(body) + 600_000)
            r = live.upload(body, "too big")
            _volume_named(assert_problem(r, 507, "no space left"), live)
            assert live.count(Dataset) == 1 and live.artifacts() == before and live.staged() == []
            (live.root / "filler").unlink()  # space back: the same upload succeeds
            assert live.upload(body, "fits now").status_code == 201

    def test_a_body_filling_the_disk_while_it_streams_is_a_507(self, tmp_path):
        with live_on_tmpfs(tmp_path) as live:
            fill(live.root, leave=1_000_000)
            boundary = "b0undary"
            head = (f'--{boundary}\r\nContent-Disposition: form-data; name="name"\r\n\r\nd\r\n'
                    f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="d.npz"\r\n'
                    "Content-Type: application/octet-stream\r\n\r\n").encode()
            data = npz(60_000)

            def chunks() -> Iterator[bytes]:  # no Content-Length: refused only while it streams
                yield head
                for i in range(0, len(data), 65536):
                    yield data[i:i + 65536]
                yield f"\r\n--{boundary}--\r\n".encode()

            r = live.http.post("/v1/datasets", content=chunks(),
                               headers={"content-type": f"multipart/form-data; boundary={boundary}"})
            _volume_named(assert_problem(r, 507, "no space left"), live)
            assert live.count(Dataset) == 0 and live.staged() == []
            r = live.http.post("/v1/datasets", json={"name": "j", "episodes": [
                {"observations": [[0.0] * 4] * 5, "actions": [0] * 5}]})
            assert r.status_code in (201, 507), r.text  # answered either way: the connection holds

    def test_sqlite_full_is_a_507_not_a_503(self, tmp_path):
        with live_on_tmpfs(tmp_path) as live:
            dataset = live.upload(npz(100)).json()["id"]
            fill(live.root, leave=0)
            r = live.http.post("/v1/training-jobs", json={"dataset_id": dataset, "policy_name": "p"})
            _volume_named(assert_problem(r, 507, "no space left"), live)
            (live.root / "filler").unlink()
            assert live.count(Job) == 0
            assert live.http.post(
                "/v1/training-jobs", json={"dataset_id": dataset, "policy_name": "p"}
            ).status_code == 202


class TestFloor:
    def test_below_min_free_uploads_and_jobs_are_refused_up_front(self, tmp_path):
        with live_on_tmpfs(tmp_path, min_free_mb=4) as live:
            dataset = live.upload(npz(100)).json()["id"]
            ready = live.http.get("/readyz").json()
            assert ready["status"] == "ready" and ready["checks"]["artifact_store"] == "ok"
            # a declared length that would take the volume below the floor: refused unread
            r = live.upload(npz(150_000), "large")  # 4.8 MB of 8
            assert_problem(r, 507, "the upload of", "BCSERVE_MIN_FREE_MB=4", str(live.root))
            assert live.staged() == []
            fill(live.root, leave=3 << 20)
            for request in (
                lambda: live.upload(npz(10, seed=3), "small"),
                lambda: live.http.post("/v1/training-jobs", json={"dataset_id": dataset, "policy_name": "p"}),
                lambda: live.http.post("/v1/datasets/collect",
                                       json={"name": "c", "env_id": "CartPole-v1", "episodes": 1}),
            ):
                assert_problem(request(), 507, "BCSERVE_MIN_FREE_MB=4", str(live.root))
            assert live.count(Dataset) == 1 and live.count(Job) == 0
            ready = live.http.get("/readyz")
            assert ready.status_code == 200, ready.text
            body = ready.json()
            assert body["status"] == "degraded" and body["checks"]["artifact_store"] == "degraded"
            assert str(live.root) in body["degraded"]["artifact_store"]
            metrics = live.http.get("/metrics").text
            line = next(m for m in metrics.splitlines() if m.startswith("bcserve_volume_free_bytes{"))
            assert f'mount="{live.root}"' in line and abs(float(line.split()[-1]) - free(live.root)) < 1 << 20


def _cartpole() -> Demonstrations:
    obs = np.random.default_rng(0).normal(size=(40, 4)).astype(np.float32)
    return Demonstrations(obs, (obs[:, 0] > 0).astype(np.int64), np.repeat(np.arange(4), 10),
                          action_spec=ActionSpec("discrete", 1, 2))


class TestCorruptedArtifacts:
    def test_flipped_weights_are_never_served(self, tmp_path):
        with live_on_tmpfs(tmp_path) as live:
            _, row = register_version(live.app, name="p", demos=_cartpole(),
                                      config=TrainConfig(hidden_dims=(8,), epochs=1), env_id="CartPole-v1")
            weights = live.root / "var" / "artifacts" / shard(row.weights_sha256)
            flip_byte(weights)
            started = time.monotonic()
            for _ in range(2):  # the second finds it quarantined: still refused, never served
                r = live.http.post("/v1/predict", json={"policy": "p", "observations": [[0.0] * 4]})
                body = assert_problem(r, 500, row.weights_sha256, "policy p v1 (weights)", "quarantine")
                assert body["type"].endswith("/artifact-corrupted")
            for fmt in ("safetensors", "onnx"):
                r = live.http.get("/v1/policies/p/versions/1/artifact", params={"format": fmt})
                assert_problem(r, 500, row.weights_sha256)
            assert not weights.exists()
            assert (live.root / "var" / "artifacts" / "quarantine" / row.weights_sha256).is_file()
            metrics = live.http.get("/metrics").text
            assert "bcserve_artifacts_quarantined 1.0" in metrics
            assert any(m.startswith("bcserve_artifacts_corrupted_total") and float(m.split()[-1]) >= 1
                       for m in metrics.splitlines())
            assert time.monotonic() - started < 10

    def test_flipped_upload_is_not_downloaded(self, tmp_path):
        with live_on_tmpfs(tmp_path) as live:
            created = live.upload(npz(100)).json()
            assert live.http.get(f"/v1/datasets/{created['id']}/download").status_code == 200
            flip_byte(live.root / "var" / "artifacts" / shard(created["sha256"]), offset=200)
            r = live.http.get(f"/v1/datasets/{created['id']}/download")
            assert_problem(r, 500, created["sha256"], f"dataset {created['id']}", "(file)")


class TestEveryWriteRoute:
    def test_on_a_full_disk_every_write_route_answers_507_or_succeeds(self, tmp_path):
        with live_on_tmpfs(tmp_path) as live:
            dataset = live.upload(npz(100)).json()["id"]
            register_version(live.app, name="p", demos=_cartpole(),
                             config=TrainConfig(hidden_dims=(8,), epochs=1), env_id="CartPole-v1")
            job = live.http.post("/v1/training-jobs", json={"dataset_id": dataset, "policy_name": "q"}).json()
            fill(live.root, leave=0)
            requests = {
                "upload": lambda: live.upload(npz(10, seed=5), "x"),
                "upload json": lambda: live.http.post("/v1/datasets", json={"name": "j", "episodes": [
                    {"observations": [[0.0] * 4] * 5, "actions": [0] * 5}]}),
                "train": lambda: live.http.post("/v1/training-jobs",
                                                json={"dataset_id": dataset, "policy_name": "p"}),
                "evaluate": lambda: live.http.post(
                    "/v1/evaluations", json={"policy": "p", "env_id": "CartPole-v1", "episodes": 1}),
                "collect": lambda: live.http.post("/v1/datasets/collect",
                                                  json={"name": "c", "env_id": "CartPole-v1", "episodes": 1}),
                "cancel": lambda: live.http.post(f"/v1/jobs/{job['id']}/cancel"),
                "key": lambda: live.http.post("/v1/keys", json={"name": "k", "role": "read"}),
                "alias": lambda: live.http.put("/v1/policies/p/aliases/staging", json={"version": 1}),
                "describe": lambda: live.http.patch("/v1/policies/p/versions/1",
                                                    json={"description": "d" * 5000}),
                "delete alias": lambda: live.http.delete("/v1/policies/p/aliases/staging"),
                "delete dataset": lambda: live.http.delete(f"/v1/datasets/{dataset}"),
            }
            answers = {}
            for name, request in requests.items():
                r = request()
                answers[name] = r.status_code
                assert r.status_code < 500 or r.status_code == 507, (name, r.text)
                if r.status_code == 507:
                    _volume_named(assert_problem(r, 507, "free"), live)
            predict = live.http.post("/v1/predict", json={"policy": "p", "observations": [[0.0] * 4]})
            assert predict.status_code == 200, predict.text  # serving goes on
            assert {answers[k] for k in ("upload", "train", "evaluate", "collect")} == {507}, answers
