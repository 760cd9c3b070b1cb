"""Camera observations through the real service: LeRobot uploads, pixel envs, frames in predict and OIP.

A real API process and a real ``bcserve worker`` (tests/e2e/conftest.py): LeRobotDataset v3.0 (AV1)
on the embedded broker and v2.1 (H.264) on Redis go upload -> train -> predict (PNG, nested lists,
OIP binary, the ONNX artifact); ReacherPixels and InvertedPendulumPixels go collect -> train
(DAgger too) -> evaluate -> predict; camera BC and DAgger jobs survive a SIGKILL of their process.
Datasets are tiny and training short: this is behaviour, not quality (benchmarks measure that).
"""

from __future__ import annotations

import base64
import io
import os
import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import tritonclient.http as triton
from PIL import Image

from app.db.models import Job as JobRow
from app.db.session import make_engine, make_sessionmaker
from bcserve_client import Dataset
from learning.algos import dagger_state
from tests.e2e.conftest import Service
from tests.e2e.test_service import evaluate, pool_children, running_at_epoch, train, wait_for
from tests.lerobot_fixtures import frame_level, lerobot_archive

SMALL = {"max_steps": 30, "hidden_dims": [32]}
"""Training that takes a second or two: every other option default (augmentation, conv encoder)."""
PIXELS = {**SMALL, "batch_size": 32}
"""SMALL for the pixel-env datasets (50 frames an episode): 256-frame batches took 5x as long."""


def collect(
    service: Service, env_id: str, episodes: int, seed: int = 0, max_steps: int | None = None
) -> Dataset:
    with service.client() as client:
        started = client.datasets.collect(env_id, episodes, seed=seed, max_steps=max_steps)
        job = service.wait_job(started.id, timeout=120)
        assert job.status == "succeeded", (job, service.logs())
        return client.datasets.get(job.result["dataset_id"])


def trained(service: Service, dataset_id: str, policy: str, **config) -> dict:
    """Train ``policy`` on the dataset; its version answer (raw JSON)."""
    job = train(service, dataset_id, policy, **config)
    assert job.status == "succeeded", (job, service.logs())
    assert job.result == {"policy": policy, "version": 1}
    with service.http() as http:
        answer = http.get(f"/v1/policies/{policy}/versions/1")
    assert answer.status_code == 200, answer.text
    return answer.json()


def upload_lerobot(service: Service, tmp_path: Path, name: str, **options) -> tuple[dict, np.ndarray]:
    """A LeRobot archive whose actions follow the frame brightness and the state, uploaded; the
    dataset answer and the state written."""
    rng = np.random.default_rng(1)
    episodes, length = 3, 10
    total = episodes * length
    state = rng.normal(size=(total, 4)).astype(np.float32)
    levels = np.array([frame_level(r) for r in range(total)], np.float32)
    actions = np.stack([(levels - 125) / 95, np.tanh(state[:, 0])], axis=1).astype(np.float32)
    path, data = lerobot_archive(
        tmp_path, episodes=episodes, length=length, state=state, actions=actions, **options
    )
    with service.http() as http:
        with path.open("rb") as f:
            answer = http.post("/v1/datasets", data={"name": name}, files={"file": (path.name, f)})
    assert answer.status_code == 201, answer.text
    body = answer.json()
    assert (body["num_episodes"], body["num_transitions"]) == (episodes, total)
    assert body["images"] == {"top": [64, 64, 3]} and body["observation_dim"] == 4
    assert data.state is not None
    return body, data.state


def stored_frame(
    service: Service, dataset_id: str, index: int, camera: str = "top"
) -> tuple[bytes, np.ndarray]:
    """The dataset's ``camera`` frame at row ``index`` from the frames endpoint: PNG bytes and pixels."""
    with service.http() as http:
        answer = http.get(f"/v1/datasets/{dataset_id}/frames", params={"camera": camera, "index": index})
    assert answer.status_code == 200, answer.text
    assert answer.headers["content-type"] == "image/png" and answer.content[:4] == b"\x89PNG"
    pixels = np.asarray(Image.open(io.BytesIO(answer.content)).convert("RGB"))
    assert pixels.shape == (64, 64, 3) and pixels.dtype == np.uint8
    return answer.content, pixels


def oip_actions(service: Service, policy: str, tensors: dict[str, np.ndarray]) -> np.ndarray:
    """``actions`` from OIP infer through tritonclient, every input as binary data."""
    client = triton.InferenceServerClient(url=service.url.removeprefix("http://"))
    try:
        listed = {i["name"]: i for i in client.get_model_metadata(policy)["inputs"]}
        inputs = []
        for name, array in tensors.items():
            datatype = "UINT8" if array.dtype == np.uint8 else "FP32"
            assert listed[name]["datatype"] == datatype and listed[name]["shape"][1:] == list(array.shape[1:])
            inputs.append(triton.InferInput(name, list(array.shape), datatype))
            inputs[-1].set_data_from_numpy(array, binary_data=True)
        result = client.infer(
            policy, inputs, outputs=[triton.InferRequestedOutput("actions", binary_data=True)]
        )
        return result.as_numpy("actions")
    finally:
        client.close()


def serve_lerobot(service: Service, tmp_path: Path, name: str, **options) -> None:
    """Upload -> train -> version lists the camera -> the same actions from PNG, nested lists and OIP."""
    dataset, state = upload_lerobot(service, tmp_path, name, **options)
    rows = [0, 7, 23]
    pngs, frames = zip(*(stored_frame(service, dataset["id"], r) for r in rows), strict=True)
    for row, pixels in zip(rows, frames, strict=True):  # the right frame on the right row, through the codec
        centre = pixels[32:, 32:].astype(float).mean()
        assert abs(centre - frame_level(row)) < 8, (row, centre, frame_level(row))
    version = trained(service, dataset["id"], name, **SMALL)
    assert version["images"] == {"top": [64, 64, 3]} and version["observation_dim"] == 4
    assert version["dataset_id"] == dataset["id"]
    observations = state[rows]
    as_png = {
        "policy": name,
        "observations": observations.tolist(),
        "images": {"top": [base64.b64encode(p).decode("ascii") for p in pngs]},
    }
    as_lists = {**as_png, "images": {"top": [f.tolist() for f in frames]}}
    with service.http() as http:
        answers = [http.post("/v1/predict", json=body) for body in (as_png, as_lists)]
    for answer in answers:
        assert answer.status_code == 200, answer.text
    png_actions, list_actions = (np.asarray(a.json()["actions"], np.float32) for a in answers)
    assert png_actions.shape == (len(rows), 2) and np.isfinite(png_actions).all()
    np.testing.assert_array_equal(png_actions, list_actions)
    oip = oip_actions(service, name, {"observations": observations, "images.top": np.stack(frames)})
    np.testing.assert_array_equal(oip, png_actions)
    with service.http() as http:
        onnx = http.get(f"/v1/policies/{name}/versions/1/artifact", params={"format": "onnx"})
    assert onnx.status_code == 200, onnx.text
    session = ort.InferenceSession(onnx.content, providers=["CPUExecutionProvider"])
    feeds = {"observations": observations, "images.top": np.stack(frames)}
    np.testing.assert_allclose(session.run(["actions"], feeds)[0], png_actions, rtol=1e-4, atol=1e-5)
    with service.http() as http:  # a frame missing from one camera's rows is a 422 naming it
        short = http.post("/v1/predict", json={**as_png, "images": {"top": as_png["images"]["top"][:2]}})
    assert short.status_code == 422 and "images.top" in short.text, short.text


@contextmanager
def checkpoints(service: Service) -> Iterator[Callable[[str], bytes | None]]:
    """``checkpoint_of(job_id)``: the job's stored checkpoint bytes (None before its first)."""
    engine = make_engine(service.env["BCSERVE_DATABASE_URL"])
    store = Path(service.env["BCSERVE_DATA_DIR"]) / "artifacts"

    def checkpoint_of(job_id: str) -> bytes | None:
        with make_sessionmaker(engine)() as session:
            sha = session.get(JobRow, job_id).checkpoint_sha256
        try:
            return None if sha is None else (store / sha[:2] / sha[2:4] / sha).read_bytes()
        except FileNotFoundError:  # replaced by a newer one meanwhile
            return None

    try:
        yield checkpoint_of
    finally:
        engine.dispose()


class TestEmbeddedBroker:
    def test_lerobot_v30_av1_tar_gz_upload_train_serve(self, embedded_service, tmp_path):
        serve_lerobot(embedded_service, tmp_path, "lerobot-v30", version="v3.0", codec="libsvtav1")


class TestRedisBroker:
    def test_lerobot_v21_h264_zip_upload_train_serve(self, redis_service, tmp_path):
        serve_lerobot(redis_service, tmp_path, "lerobot-v21", version="v2.1", codec="libx264", kind="zip")

    @pytest.mark.slow
    def test_camera_training_killed_mid_way_resumes_from_its_checkpoint(self, redis_service, tmp_path):
        dataset, _ = upload_lerobot(
            redis_service, tmp_path, "camera-survivor", version="v3.0", codec="libx264"
        )
        steps = 300  # one step an epoch (a batch holds every training row); ~10 s on 2 busy cores
        with redis_service.client() as client:
            job = client.jobs.train(dataset["id"], "camera-survivor", config={**SMALL, "max_steps": steps})
            wait_for(lambda: running_at_epoch(client, job.id, 40), what="40 epochs")
            for pid in pool_children(redis_service.workers[-1].pid):
                os.kill(pid, signal.SIGKILL)
        final = redis_service.wait_job(job.id, timeout=240)
        assert final.status == "succeeded", (final, redis_service.logs())
        assert final.attempts == 2 and final.metrics["epoch"] == steps
        (resumed_at,) = final.metrics["resumed_at_epoch"]
        assert 1 < resumed_at < steps  # from the checkpoint, frames and all
        print(f"\ncamera training killed after epoch 40+, resumed at epoch {resumed_at} of {steps}")
        with redis_service.client() as client:
            assert client.policies.version("camera-survivor", 1).images == {"top": [64, 64, 3]}

    def test_reacher_pixels_collect_train_evaluate_dagger(self, redis_service):
        env_id = "bcserve/ReacherPixels-v0"
        dataset = collect(redis_service, env_id, episodes=3)
        assert dataset.images == {"top": [64, 64, 3]} and dataset.observation_dim == 6
        assert dataset.num_transitions == 150  # Reacher's 50 steps an episode
        version = trained(redis_service, dataset.id, "reacher-pixels", **PIXELS)
        assert version["images"] == {"top": [64, 64, 3]}
        result = evaluate(redis_service, "reacher-pixels", episodes=2, seed=5)  # env: the dataset's
        assert 0 <= result["success_rate"] <= 1 and np.isfinite(result["normalized_score"]), result
        assert len(result["returns"]) == 2
        with redis_service.client() as client:
            started = client.jobs.train(
                dataset.id,
                "reacher-dagger",
                algorithm="dagger",
                env_id=env_id,
                config=PIXELS,
                options={"iterations": 2, "episodes_per_iteration": 1},
            )
        job = redis_service.wait_job(started.id, timeout=180)
        assert job.status == "succeeded", (job, redis_service.logs())
        rounds = job.metrics["dagger"]
        assert [r["iteration"] for r in rounds] == [0, 1]
        assert rounds[1]["transitions"] == rounds[0]["transitions"] + 50  # one relabelled episode aggregated
        with redis_service.client() as client:
            assert client.policies.version("reacher-dagger", 1).images == {"top": [64, 64, 3]}

    @pytest.mark.slow
    def test_reacher_pixels_dagger_killed_after_an_aggregating_round_resumes(self, redis_service):
        """The DAgger checkpoint holds the rolled-out frames: killed once iteration 1 (one relabelled
        episode aggregated) is checkpointed, the job goes on from iteration 2."""
        env_id = "bcserve/ReacherPixels-v0"
        one = collect(redis_service, env_id, episodes=1, seed=8)
        options = {"iterations": 4, "episodes_per_iteration": 1}
        with redis_service.client() as client, checkpoints(redis_service) as checkpoint_of:
            started = client.jobs.train(one.id, "dagger-survivor", algorithm="dagger", env_id=env_id,
                                        config=PIXELS, options=options)  # fmt: skip

            def iteration_1_checkpointed() -> bool:
                job = started.refresh()
                assert not job.done, job
                data = checkpoint_of(started.id)
                return data is not None and dagger_state.resume_point(data) >= 1

            wait_for(iteration_1_checkpointed, what="DAgger iteration 1 checkpointed")
        for pid in pool_children(redis_service.workers[-1].pid):
            os.kill(pid, signal.SIGKILL)
        job = redis_service.wait_job(started.id, timeout=180)
        assert job.status == "succeeded", (job, redis_service.logs())
        assert job.attempts == 2
        (resumed_at,) = job.metrics["resumed_at_iteration"]
        assert resumed_at >= 2, job.metrics
        rounds = job.metrics["dagger"]
        assert [r["iteration"] for r in rounds] == [0, 1, 2, 3]
        assert [r["transitions"] for r in rounds] == [50, 100, 150, 200]
        with redis_service.client() as client:
            assert client.policies.version("dagger-survivor", 1).images == {"top": [64, 64, 3]}

    def test_inverted_pendulum_pixels_act_history_without_state(self, redis_service):
        env_id = "bcserve/InvertedPendulumPixels-v0"
        dataset = collect(redis_service, env_id, episodes=2, max_steps=20)
        assert dataset.images == {"side": [64, 64, 3]} and dataset.observation_dim == 0
        version = trained(
            redis_service, dataset.id, "pendulum-pixels", policy_type="act", history=1, **PIXELS
        )
        assert version["images"] == {"side": [64, 64, 3]} and version["observation_dim"] == 0
        assert version["policy_type"] == "act" and version["config"]["history"] == 1
        result = evaluate(redis_service, "pendulum-pixels", episodes=2, env_id=env_id, seed=5, max_steps=20)
        assert len(result["returns"]) == 2 and np.isfinite(result["returns"]).all()
        assert 0 <= result["success_rate"] <= 1 and np.isfinite(result["normalized_score"]), result
        (png0, frame0), (png1, frame1) = (stored_frame(redis_service, dataset.id, r, "side") for r in (0, 1))
        now = {"side": [base64.b64encode(p).decode("ascii") for p in (png0, png1)]}
        past = {"side": [[now["side"][0]], [now["side"][0]]]}  # one past frame a row: row 0's
        with redis_service.http() as http:  # no observations: the policy has no state
            answers = [
                http.post("/v1/predict", json={"policy": "pendulum-pixels", "images": now, **extra})
                for extra in ({"image_history": past}, {})
            ]
        for answer in answers:
            assert answer.status_code == 200, answer.text
        with_past, repeated = (np.asarray(a.json()["actions"], np.float32) for a in answers)
        assert with_past.shape == (2, 1) and np.isfinite(with_past).all()
        np.testing.assert_array_equal(with_past[0], repeated[0])  # row 0's past is its own frame repeated
        frames, history = np.stack([frame0, frame1]), np.stack([frame0, frame0])[:, None]
        oip = oip_actions(
            redis_service, "pendulum-pixels", {"images.side": frames, "image_history.side": history}
        )
        np.testing.assert_array_equal(oip, with_past)
