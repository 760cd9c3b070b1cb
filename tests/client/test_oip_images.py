"""Camera policies served by a real API process: OIP ``images.<cam>`` through Triton's own HTTP client
(JSON and binary), ``bcserve_client``'s predict with numpy frames (sent as PNG), and RemotePolicy."""

from __future__ import annotations

import io
import os
from collections.abc import Iterator

import gymnasium as gym
import httpx
import numpy as np
import pytest
import tritonclient.http as triton
from PIL import Image
from tritonclient.utils import InferenceServerException

from app.db.migrate import upgrade
from bcserve_client import RemotePolicy
from bcserve_client.frames import encode_frames, png
from learning.algos.bc import train_bc
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.envs.registry import make_env
from learning.serving.policy import Policy
from tests.app.test_predict_images import ACT_HISTORY, CAMERAS, STATE, camera_config, camera_demos
from tests.client.conftest import ADMIN, READ, Server, register
from tests.e2e.conftest import _free_port

AUTH = {"Authorization": f"Bearer {READ}"}
RNG = np.random.default_rng(7)


@pytest.fixture(scope="module")
def policies() -> dict[str, Policy]:
    return {
        "cam": train_bc(camera_config(), camera_demos()).policy,
        "pixels": train_bc(camera_config(), camera_demos({"side": (16, 16, 3)}, state=0)).policy,
        "chunky": train_bc(camera_config(**ACT_HISTORY), camera_demos({"top": (16, 16, 3)})).policy,
        "pendulum": train_bc(camera_config(), pendulum_demos()).policy,
    }


def pendulum_demos() -> Demonstrations:
    """bcserve/InvertedPendulumPixels-v0's shapes: no state, camera side 64x64x3, 1 action in [-3, 3]."""
    rng = np.random.default_rng(4)
    return Demonstrations(np.zeros((40, 0), np.float32), rng.uniform(-3, 3, size=(40, 1)).astype(np.float32),
                          np.repeat(np.arange(2), 20),
                          images={"side": rng.integers(0, 256, size=(40, 64, 64, 3), dtype=np.uint8)},
                          action_spec=ActionSpec("continuous", 1, None, [-3.0], [3.0]))


@pytest.fixture(scope="module")
def server(tmp_path_factory, policies) -> Iterator[Server]:
    directory = tmp_path_factory.mktemp("camera-api")
    database_url = f"sqlite:///{directory / 'api.db'}"
    upgrade(database_url)
    for name, policy in policies.items():
        register(database_url, f"file://{directory / 'var' / 'artifacts'}", name, policy)
    port = _free_port()
    served = Server(url=f"http://127.0.0.1:{port}", env={
        **os.environ, "BCSERVE_DATA_DIR": str(directory / "var"), "BCSERVE_DATABASE_URL": database_url,
        "BCSERVE_BROKER_URL": f"redis://127.0.0.1:{_free_port()}/0",
        "BCSERVE_API_KEYS": f"{ADMIN}:admin,{READ}:read", "BCSERVE_PORT": str(port), "OMP_NUM_THREADS": "1",
    })
    served.start()
    try:
        served.wait_up()
        yield served
    finally:
        served.stop()


@pytest.fixture(scope="module")
def triton_client(server):
    client = triton.InferenceServerClient(url=server.url.removeprefix("http://"))
    yield client
    client.close()


def inputs(binary: bool, obs: np.ndarray | None = None, **frames: np.ndarray) -> list:
    made = []
    for name, array in ([("observations", obs)] if obs is not None else []) + list(frames.items()):
        tensor = triton.InferInput(name.replace("__", "."), list(array.shape),
                                   "FP32" if array.dtype == np.float32 else "UINT8")
        tensor.set_data_from_numpy(array, binary_data=binary)
        made.append(tensor)
    return made


def batch(n: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    obs = RNG.normal(size=(n, STATE)).astype(np.float32)
    return obs, {cam: RNG.integers(0, 256, size=(n, *shape), dtype=np.uint8)
                 for cam, shape in CAMERAS.items()}


def black(*shape: int, dtype=np.uint8) -> np.ndarray:  # type: ignore[no-untyped-def]
    return np.zeros(shape, dtype)


def close(got, expected) -> None:  # type: ignore[no-untyped-def]
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)


class TestOip:
    def test_metadata_lists_one_uint8_input_per_camera(self, triton_client):
        meta = triton_client.get_model_metadata("cam", headers=AUTH)
        assert meta["inputs"] == [
            {"name": "observations", "datatype": "FP32", "shape": [-1, STATE]},
            {"name": "images.top", "datatype": "UINT8", "shape": [-1, 16, 16, 3]},
            {"name": "images.wrist", "datatype": "UINT8", "shape": [-1, 8, 8, 1]},
        ]
        pixels = triton_client.get_model_metadata("pixels", headers=AUTH)
        assert pixels["inputs"] == [{"name": "images.side", "datatype": "UINT8", "shape": [-1, 16, 16, 3]}]
        chunky = triton_client.get_model_metadata("chunky", headers=AUTH)
        assert [(i["name"], i["shape"]) for i in chunky["inputs"]] == [
            ("observations", [-1, STATE]), ("history", [-1, 1, STATE]), ("images.top", [-1, 16, 16, 3]),
            ("image_history.top", [-1, 1, 16, 16, 3])]

    @pytest.mark.parametrize("binary", [False, True], ids=["json", "binary"])
    def test_same_actions_as_policy_predict(self, triton_client, policies, binary):
        obs, images = batch(5)
        result = triton_client.infer("cam", inputs(binary, obs, images__top=images["top"],
                                                   images__wrist=images["wrist"]), headers=dict(AUTH))
        close(result.as_numpy("actions"), policies["cam"].predict(obs, images=images).actions)
        side = RNG.integers(0, 256, size=(3, 16, 16, 3), dtype=np.uint8)
        result = triton_client.infer("pixels", inputs(binary, images__side=side), headers=dict(AUTH))
        close(result.as_numpy("actions"), policies["pixels"].predict(None, images={"side": side}).actions)

    def test_image_history(self, triton_client, policies):
        obs, images = batch(2)
        past = RNG.integers(0, 256, size=(2, 1, 16, 16, 3), dtype=np.uint8)
        history = obs[:, None].copy()
        tensors = inputs(True, obs, images__top=images["top"], image_history__top=past)
        tensors.append(triton.InferInput("history", list(history.shape), "FP32"))
        tensors[-1].set_data_from_numpy(history, binary_data=True)
        result = triton_client.infer("chunky", tensors, headers=dict(AUTH))
        expected = policies["chunky"].predict(obs, history=history, images={"top": images["top"]},
                                              image_history={"top": past})
        close(result.as_numpy("action_chunks"), expected.action_chunks)

    @pytest.mark.parametrize(("frames", "fragment"), [
        ({"images__top": black(2, 16, 16, 3)}, "input 'images.wrist' UINT8 [B, 8, 8, 1] is required"),
        ({"images__top": black(2, 16, 8, 3), "images__wrist": black(2, 8, 8, 1)},
         "input 'images.top' has shape [2, 16, 8, 3], expected [2, 16, 16, 3]"),
        ({"images__top": black(1, 16, 16, 3), "images__wrist": black(2, 8, 8, 1)}, "expected [2, 16, 16, 3]"),
        ({"images__top": black(2, 16, 16, 3, dtype=np.float32), "images__wrist": black(2, 8, 8, 1)},
         "input 'images.top' must be UINT8"),
        ({"images__side": black(2, 16, 16, 3)}, "unknown input 'images.side'; cameras are top, wrist"),
    ])
    def test_bad_camera_inputs_are_400_naming_the_camera(self, triton_client, frames, fragment):
        obs = np.zeros((2, STATE), np.float32)
        with pytest.raises(InferenceServerException) as caught:
            triton_client.infer("cam", inputs(True, obs, **frames), headers=dict(AUTH))
        assert caught.value.status() == "400" and fragment in caught.value.message(), caught.value.message()

    def test_a_state_policy_without_its_state(self, server):
        body = {"inputs": [{"name": "images.top", "shape": [1, 16, 16, 3], "datatype": "UINT8",
                            "data": [0] * 768}, {"name": "images.wrist", "shape": [1, 8, 8, 1],
                                                 "datatype": "UINT8", "data": [0] * 64}]}
        answer = httpx.post(f"{server.url}/v2/models/cam/infer", json=body, headers=AUTH)
        assert answer.status_code == 400
        assert "'observations' [B, 3] FP32 is required" in answer.json()["error"]
        for bad, fragment in [(300, "values outside 0..255 (UINT8)"), (-1, "outside 0..255"),
                              (1.5, "UINT8 whole numbers, not float64")]:
            body["inputs"][0]["data"] = [bad] * 768
            answer = httpx.post(f"{server.url}/v2/models/cam/infer", json=body, headers=AUTH)
            assert answer.status_code == 400, answer.text
            error = answer.json()["error"]
            assert "input 'images.top': 'data' " in error and fragment in error


def test_infer_past_fastapis_routing_keeps_auth_errors_and_route_labels(server):
    """``PredictShortcut`` answers OIP infer itself: the /v2 router's auth and errors still apply."""
    body = {"inputs": [{"name": "images.side", "shape": [1, 16, 16, 3], "datatype": "UINT8",
                        "data": [0] * 768}]}
    anonymous = httpx.post(f"{server.url}/v2/models/pixels/infer", json=body)
    assert anonymous.status_code == 401 and "Bearer" in anonymous.json()["error"]
    assert anonymous.headers["www-authenticate"] == "Bearer"
    assert httpx.post(f"{server.url}/v2/models/pixels/infer", json=body, headers=AUTH).status_code == 200
    versioned = httpx.post(f"{server.url}/v2/models/pixels/versions/1/infer", json=body, headers=AUTH)
    assert versioned.status_code == 200 and versioned.json()["model_version"] == "1"
    missing = httpx.post(f"{server.url}/v2/models/nosuch/versions/1/infer", json=body, headers=AUTH)
    assert missing.status_code == 404 and "nosuch" in missing.json()["error"]
    bad = httpx.post(f"{server.url}/v2/models/pixels/infer", content=b"{", headers=AUTH)
    assert bad.status_code == 400 and "not valid JSON" in bad.json()["error"]
    assert httpx.post(f"{server.url}/v2/models/pixels/infer/more", json=body, headers=AUTH).status_code == 404
    scraped = httpx.get(f"{server.url}/metrics", headers={"Authorization": f"Bearer {ADMIN}"}).text
    for route, status in [("/v2/models/{name}/infer", 401), ("/v2/models/{name}/infer", 200),
                          ("/v2/models/{name}/versions/{version}/infer", 200),
                          ("/v2/models/{name}/versions/{version}/infer", 404)]:
        assert f'bcserve_http_requests_total{{method="POST",route="{route}",status="{status}"}}' in scraped


class TestClient:
    def test_predict_with_numpy_frames(self, server, policies):
        obs, images = batch(4)
        with server.client(READ) as client:
            got = client.policies.predict("cam", obs, images=images)
            one = client.policies.predict("cam", obs[0], images={cam: f[0] for cam, f in images.items()})
            also = client.policies.predict("cam", obs[0], images={cam: f[:1] for cam, f in images.items()})
            side = images["top"]
            pixels = client.policies.predict("pixels", images={"side": side})
            assert client.policies.version("cam", 1).images == {"top": [16, 16, 3], "wrist": [8, 8, 1]}
        close(got.actions, policies["cam"].predict(obs, images=images).actions)
        close(one.actions, got.actions[0])
        close(also.actions, got.actions[0])
        close(pixels.actions, policies["pixels"].predict(None, images={"side": side}).actions)

    def test_remote_policy_passes_frames_and_their_history(self, server, policies):
        with server.client(READ) as client:
            remote = RemotePolicy(client, "chunky", execute_steps=1)
            obs, _ = batch(3)
            frames = [RNG.integers(0, 256, size=(3, 16, 16, 3), dtype=np.uint8) for _ in range(2)]
            first = remote({"state": obs, "images": {"top": frames[0]}})
            second = remote({"state": obs, "images": {"top": frames[1]}})
        policy = policies["chunky"]
        history = obs[:, None]
        close(first, policy.predict(obs, history=history, images={"top": frames[0]},
                                    image_history={"top": frames[0][:, None]}).actions)
        close(second, policy.predict(obs, history=history, images={"top": frames[1]},
                                     image_history={"top": frames[0][:, None]}).actions)
        assert remote.requests == 2

    @pytest.mark.parametrize("vector", [False, True], ids=["one env", "vector env"])
    def test_remote_policy_drives_a_pixel_env(self, server, policies, vector):
        env_id = "bcserve/InvertedPendulumPixels-v0"
        env = gym.vector.SyncVectorEnv([lambda: make_env(env_id)] * 2) if vector else make_env(env_id)
        observation, _ = env.reset(seed=0)
        with server.client(READ) as client:
            remote = RemotePolicy(client, "pendulum")
            for _ in range(3):
                action = remote(observation)
                frames = observation["images"]["side"]
                frames = frames if vector else frames[None]
                expected = policies["pendulum"].predict(None, images={"side": frames})
                close(action, expected.actions if vector else expected.actions[0])
                observation, *_ = env.step(action)
        env.close()
        assert remote.requests == 3 and action.shape == ((2, 1) if vector else (1,))

    def test_png_encoding_is_lossless(self):
        for shape in [(5, 7, 3), (6, 4, 1), (3, 9)]:
            frame = RNG.integers(0, 256, size=shape, dtype=np.uint8)
            decoded = np.asarray(Image.open(io.BytesIO(png(frame))))
            np.testing.assert_array_equal(decoded.reshape(frame.shape), frame)
        with pytest.raises(ValueError, match="uint8"):
            encode_frames(np.zeros((1, 4, 4, 3), np.float32), "images.top")
        with pytest.raises(ValueError, match=r"\(B, H, W, C\)"):
            encode_frames(np.zeros((4, 4, 3), np.uint8), "images.top")
