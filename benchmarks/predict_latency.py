"""Predict latency and throughput of a running bcserve API on loopback.

Starts an API process on a temporary SQLite database, registers policies trained
in-process (a single network and a 5-member ensemble, obs 17 -> 6 actions, [256, 256],
and the ``act`` and ``diffusion`` families at their default options),
then prints, in one run: p50/p99 latency of single-observation predict for each (with a
minimal keep-alive socket client; the single one with ``bcserve_client`` too), requests/s
with 32 concurrent clients, observations/s for batches of 1024 through ``/v1/predict``
(JSON) and the Open Inference Protocol (``/v2``, JSON and binary tensors), and the
in-process forward of the same networks, so the service's overhead is a ratio.

The camera section serves a policy with a 6-value state and one 64 x 64 RGB camera ``top``
(the default conv encoder) and prints single-observation p50 for the frame sent as a base64
PNG and as a nested list through ``/v1/predict``, through ``bcserve_client`` (PNG), and as
binary UINT8 through OIP, next to the state-only policy's single-observation p50, all taking
turns request by request (target: one 64 x 64 frame over HTTP <= 3 ms). ``--section images``
runs only that section.

    python benchmarks/predict_latency.py [--requests 2000] [--threads 1] [--section all|images]
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import io
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from app.db.migrate import upgrade  # noqa: E402
from app.db.registry import add_policy_version  # noqa: E402
from app.db.session import make_engine, make_sessionmaker  # noqa: E402
from app.storage import LocalArtifactStore  # noqa: E402
from bcserve_client import Client  # noqa: E402
from learning.algos.bc import train_bc  # noqa: E402
from learning.data.demonstrations import ActionSpec, Demonstrations  # noqa: E402
from learning.runtime import configure_torch  # noqa: E402
from learning.train.config import TrainConfig  # noqa: E402

OBS_DIM, ACT_DIM = 17, 6
JSON = "Content-Type: application/json\r\n"


def trained_policy(ensemble_size: int = 1, **family: object):
    """A policy trained one epoch on synthetic data; ``family`` = policy_type and its options."""
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(2000, OBS_DIM)).astype(np.float32)
    actions = np.tanh(obs[:, :ACT_DIM]).astype(np.float32)
    demos = Demonstrations(obs, actions, np.repeat(np.arange(20), 100),
                           action_spec=ActionSpec("continuous", ACT_DIM, None, [-1] * ACT_DIM, [1] * ACT_DIM))
    config = TrainConfig.from_dict({"hidden_dims": [256, 256], "epochs": 1, "ensemble_size": ensemble_size,
                                    **family})
    return train_bc(config, demos).policy


FAMILIES = {"act": {"policy_type": "act"}, "diffusion": {"policy_type": "diffusion"}}
"""Chunked families at their default options (predict p50 targets: act < 5 ms, diffusion < 20 ms)."""


CAMERA_STATE, FRAME = 6, (64, 64, 3)
"""The camera policy: ReacherPixels-v0's sizes (arm state, camera ``top``)."""


def rendered_frames(n: int, seed: int = 0) -> np.ndarray:
    """(n, 64, 64, 3) uint8 frames like a rendered arena: a shaded floor and a red disc."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[: FRAME[0], : FRAME[1]]
    floor = np.stack([90 + xx, 110 + yy // 2, 130 + (xx + yy) // 4], axis=-1).astype(np.uint8)
    frames = np.repeat(floor[None], n, axis=0)
    for frame, (cy, cx) in zip(frames, rng.integers(8, 56, size=(n, 2)), strict=True):
        frame[(yy - cy) ** 2 + (xx - cx) ** 2 <= 9] = (255, 0, 0)
    return frames


def camera_policy():
    """A state + one-camera mlp policy (default conv encoder) trained a few steps."""
    rng = np.random.default_rng(0)
    frames = rendered_frames(400)
    obs = rng.normal(size=(400, CAMERA_STATE)).astype(np.float32)
    actions = np.tanh(obs[:, :2]).astype(np.float32)
    demos = Demonstrations(obs, actions, np.repeat(np.arange(4), 100), images={"top": frames},
                           action_spec=ActionSpec("continuous", 2, None, [-1, -1], [1, 1]))
    return train_bc(TrainConfig.from_dict({"hidden_dims": [256, 256], "max_steps": 20}), demos).policy


def register(database_url: str, store: LocalArtifactStore, name: str, policy) -> None:
    weights, config_json = policy.to_files()
    engine = make_engine(database_url)
    with make_sessionmaker(engine).begin() as session:
        add_policy_version(
            session, policy_name=name, algorithm="bc", config={}, observation_dim=policy.spec.observation_dim,
            action=policy.spec.action.to_dict(), goal_dims=[],
            ensemble_size=policy.spec.ensemble_size, metrics={},
            weights_sha256=store.put_bytes(weights),
            config_sha256=store.put_bytes(config_json.encode()),
        )
    engine.dispose()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_api(directory: Path, database_url: str, threads: int) -> tuple[subprocess.Popen, int]:
    port = free_port()
    env = {**os.environ, "BCSERVE_DATA_DIR": str(directory), "BCSERVE_DATABASE_URL": database_url,
           "BCSERVE_TORCH_THREADS": str(threads), "OMP_NUM_THREADS": str(threads)}
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "api", "--port", str(port)],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    with Client(f"http://127.0.0.1:{port}", timeout=1, retries=0) as probe:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if probe.ready():
                return proc, port
            time.sleep(0.1)
    proc.kill()
    raise RuntimeError("the API did not start")


class RawClient:
    """A minimal keep-alive HTTP/1.1 client, so the load generator costs little of the 2 cores."""

    def __init__(self, port: int) -> None:
        self.port = port

    async def __aenter__(self) -> RawClient:
        self.reader, self.writer = await asyncio.open_connection("127.0.0.1", self.port)
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.writer.close()

    async def post(self, path: str, body: bytes, headers: str = JSON) -> bytes:
        self.writer.write(
            f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n{headers}"
            f"Content-Length: {len(body)}\r\n\r\n".encode() + body
        )
        head = await self.reader.readuntil(b"\r\n\r\n")
        if not head.startswith(b"HTTP/1.1 200"):
            raise RuntimeError(head.decode(errors="replace"))
        length = int(head.lower().split(b"\r\ncontent-length:")[1].split(b"\r\n")[0])
        return await self.reader.readexactly(length)


async def latencies(port: int, body: bytes, n: int) -> np.ndarray:
    out = np.empty(n)
    async with RawClient(port) as client:
        for _ in range(100):
            await client.post("/v1/predict", body)
        for i in range(n):
            start = time.perf_counter()
            await client.post("/v1/predict", body)
            out[i] = time.perf_counter() - start
    return out


async def concurrent_rps(port: int, body: bytes, clients: int, seconds: float) -> float:
    done = 0
    deadline = time.perf_counter() + seconds

    async def one() -> None:
        nonlocal done
        async with RawClient(port) as client:
            while time.perf_counter() < deadline:
                await client.post("/v1/predict", body)
                done += 1

    start = time.perf_counter()
    await asyncio.gather(*(one() for _ in range(clients)))
    return done / (time.perf_counter() - start)


async def batch_throughput(port: int, path: str, body: bytes, batch: int, n: int, headers: str = "") -> float:
    async with RawClient(port) as client:
        for _ in range(5):
            await client.post(path, body, *([headers] if headers else []))
        start = time.perf_counter()
        for _ in range(n):
            await client.post(path, body, *([headers] if headers else []))
        return n * batch / (time.perf_counter() - start)


def history_of(policy, batch: np.ndarray) -> np.ndarray | None:
    """The (B, H, obs_dim) history a policy that takes one needs (the observation repeated)."""
    steps = policy.model.history
    return np.repeat(batch[:, None], steps, axis=1) if steps else None


def client_latencies(port: int, observation: np.ndarray, n: int) -> np.ndarray:
    """Single-observation predict through ``bcserve_client`` (httpx, one keep-alive connection)."""
    out = np.empty(n)
    with Client(f"http://127.0.0.1:{port}") as client:
        for _ in range(100):
            client.policies.predict("single", observation)
        for i in range(n):
            start = time.perf_counter()
            client.policies.predict("single", observation)
            out[i] = time.perf_counter() - start
    return out


def oip_bodies(batch: np.ndarray) -> tuple[bytes, bytes, str]:
    """An OIP infer request for ``batch`` as JSON tensors, and as binary tensors (+ its headers)."""
    shape, want = list(batch.shape), [{"name": "actions"}, {"name": "std"}]
    as_json = json.dumps({"inputs": [{"name": "observations", "shape": shape, "datatype": "FP32",
                                      "data": batch.ravel().tolist()}], "outputs": want}).encode()
    head = json.dumps({
        "inputs": [{"name": "observations", "shape": shape, "datatype": "FP32",
                    "parameters": {"binary_data_size": batch.nbytes}}],
        "outputs": [{**o, "parameters": {"binary_data": True}} for o in want],
    }).encode()
    headers = f"Content-Type: application/octet-stream\r\nInference-Header-Content-Length: {len(head)}\r\n"
    return as_json, head + batch.tobytes(), headers


def in_process_seconds(policy, batch: np.ndarray, repeats: int, **inputs: object) -> float:
    history = history_of(policy, batch)
    for _ in range(20):
        policy.predict(batch, history=history, **inputs)
    start = time.perf_counter()
    for _ in range(repeats):
        policy.predict(batch, history=history, **inputs)
    return (time.perf_counter() - start) / repeats


def png_base64(frame: np.ndarray) -> str:
    buffer = io.BytesIO()
    Image.fromarray(frame).save(buffer, format="PNG")
    return base64.b64encode(buffer.getvalue()).decode()


def camera_oip_body(state: np.ndarray, frame: np.ndarray) -> tuple[bytes, str]:
    """An OIP request with the state and one frame as binary tensors (+ its headers)."""
    head = json.dumps({
        "inputs": [
            {"name": "observations", "shape": list(state.shape), "datatype": "FP32",
             "parameters": {"binary_data_size": state.nbytes}},
            {"name": "images.top", "shape": [1, *frame.shape], "datatype": "UINT8",
             "parameters": {"binary_data_size": frame.nbytes}},
        ],
        "outputs": [{"name": "actions", "parameters": {"binary_data": True}}],
    }).encode()
    headers = f"Content-Type: application/octet-stream\r\nInference-Header-Content-Length: {len(head)}\r\n"
    return head + state.tobytes() + frame.tobytes(), headers


class BlockingClient:
    """``RawClient`` without asyncio, so several ways of asking can take turns request by request."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.file = self.sock.makefile("rb")

    def close(self) -> None:
        self.file.close()
        self.sock.close()

    def post(self, path: str, body: bytes, headers: str = JSON) -> bytes:
        self.sock.sendall(f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n{headers}"
                          f"Content-Length: {len(body)}\r\n\r\n".encode() + body)
        status, length = self.file.readline(), 0
        while (line := self.file.readline()) not in (b"\r\n", b""):
            if line.lower().startswith(b"content-length:"):
                length = int(line.split(b":")[1])
        if not status.startswith(b"HTTP/1.1 200"):
            raise RuntimeError((status + self.file.read(length)).decode(errors="replace"))
        return self.file.read(length)


def run_images(port: int, policy, requests: int) -> None:
    """One 64 x 64 frame (+ 6 state values) a request, each way it can be sent, and the
    state-only policy's single observation: the ways take turns, request by request, so a
    shared machine's load falls on all of them alike."""
    rng = np.random.default_rng(2)
    state = rng.normal(size=(1, CAMERA_STATE)).astype(np.float32)
    frame = rendered_frames(1, seed=3)[0]
    forward = in_process_seconds(policy, state, 500, images={"top": frame[None]})
    print(f"camera policy: state {CAMERA_STATE} + top {FRAME[0]}x{FRAME[1]}x{FRAME[2]} "
          f"({policy.spec.image_encoder} encoder) -> 2 actions; in-process forward {forward * 1e3:.3f} ms")
    observation = state[0].tolist()
    camera = {"policy": "camera", "observation": observation}
    oip_body, oip_headers = camera_oip_body(state, frame)
    raw = BlockingClient(port)
    ways: dict[str, tuple] = {
        "state-only policy (obs 17)": ("/v1/predict", json.dumps(
            {"policy": "single", "observation": [0.1] * OBS_DIM}).encode(), JSON),
        "/v1/predict JSON, base64 PNG": ("/v1/predict", json.dumps(
            {**camera, "images": {"top": [png_base64(frame)]}}).encode(), JSON),
        "/v1/predict JSON, nested list": ("/v1/predict", json.dumps(
            {**camera, "images": {"top": [frame.tolist()]}}).encode(), JSON),
        "/v2 OIP binary UINT8": ("/v2/models/camera/infer", oip_body, oip_headers),
    }
    client = Client(f"http://127.0.0.1:{port}")
    asks = {name: (lambda w=way: raw.post(*w)) for name, way in ways.items()}
    single = np.full(OBS_DIM, 0.1, dtype=np.float32)
    asks["bcserve_client, state-only"] = lambda: client.policies.predict("single", single)
    asks["bcserve_client (PNG, httpx)"] = lambda: client.policies.predict("camera", state[0],
                                                                          images={"top": frame})
    lat = {name: np.empty(requests) for name in asks}
    try:
        for i in range(-100, requests):  # 100 warm-up rounds
            for name, ask in asks.items():
                start = time.perf_counter()
                ask()
                if i >= 0:
                    lat[name][i] = time.perf_counter() - start
    finally:
        raw.close()
        client.close()
    for name, values in lat.items():
        size = f"  ({len(ways[name][1]):,} bytes)" if name in ways else ""
        print(f"  {name:<31} p50 {np.percentile(values, 50) * 1e3:6.3f} ms  p99 "
              f"{np.percentile(values, 99) * 1e3:6.3f} ms{size}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=2000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--section", choices=("all", "images"), default="all")
    args = parser.parse_args()
    configure_torch(args.threads)
    print(f"predict latency: obs {OBS_DIM} -> {ACT_DIM} actions, [256, 256], torch threads {args.threads}")
    policies = {"single": trained_policy(1)}
    if args.section == "all":
        policies |= {"ensemble5": trained_policy(5)}
        policies |= {name: trained_policy(**family) for name, family in FAMILIES.items()}
    camera = camera_policy()
    with tempfile.TemporaryDirectory() as tmp:
        directory = Path(tmp)
        database_url = f"sqlite:///{directory / 'bench.db'}"
        upgrade(database_url)
        store = LocalArtifactStore(directory / "artifacts")
        for name, policy in {**policies, "camera": camera}.items():
            register(database_url, store, name, policy)
        api, port = start_api(directory, database_url, args.threads)
        try:
            if args.section == "all":
                run(port, policies, args.requests)
            run_images(port, camera, args.requests)
        finally:
            api.terminate()
            api.wait(10)


def run(port: int, policies: dict, requests: int) -> None:
    rng = np.random.default_rng(1)
    one = rng.normal(size=(1, OBS_DIM)).astype(np.float32)
    batch = rng.normal(size=(1024, OBS_DIM)).astype(np.float32)
    p50 = {}
    for name, policy in policies.items():
        request = {"policy": name, "observation": one[0].tolist()}
        if policy.model.history:
            request["history"] = history_of(policy, one)[0].tolist()
        body = json.dumps(request).encode()
        lat = asyncio.run(latencies(port, body, requests))
        forward = in_process_seconds(policy, one, 2000)
        p50[name] = np.percentile(lat, 50)
        print(f"  {name:<9} single obs: p50 {p50[name] * 1e3:6.3f} ms  p99 "
              f"{np.percentile(lat, 99) * 1e3:6.3f} ms   in-process forward "
              f"{forward * 1e3:6.3f} ms   service/in-process {p50[name] / forward:5.1f}x")
    print(f"  ensemble5 p50 / single p50: {p50['ensemble5'] / p50['single']:.2f}x")
    for name in FAMILIES:
        model, options = policies[name].model, policies[name].spec.options
        sizes = f"chunk {model.chunk_size}, history {model.history}"
        if name == "diffusion":
            sizes += f", {options['sampling_steps']} DDIM steps x {options['num_samples']} samples"
        print(f"  {name} ({sizes}) p50 / single mlp p50: {p50[name] / p50['single']:.2f}x")
    lat = client_latencies(port, one[0], requests)
    print(f"  single    via bcserve_client (httpx keep-alive): p50 {np.percentile(lat, 50) * 1e3:6.3f} ms  "
          f"p99 {np.percentile(lat, 99) * 1e3:6.3f} ms")
    body = json.dumps({"policy": "single", "observation": one[0].tolist()}).encode()
    rps = asyncio.run(concurrent_rps(port, body, 32, 5.0))
    print(f"  32 concurrent clients, single policy: {rps:,.0f} requests/s")
    forward = len(batch) / in_process_seconds(policies["single"], batch, 200)
    print(f"  batches of 1024, in-process forward: {forward:,.0f} obs/s")
    body = json.dumps({"policy": "single", "observations": batch.tolist(),
                       "return_uncertainty": True}).encode()
    as_json, as_binary, binary_headers = oip_bodies(batch)
    for name, path, payload, headers in [
        ("/v1/predict JSON", "/v1/predict", body, ""),
        ("/v2 OIP JSON", "/v2/models/single/infer", as_json, ""),
        ("/v2 OIP binary", "/v2/models/single/infer", as_binary, binary_headers),
    ]:
        served = asyncio.run(batch_throughput(port, path, payload, len(batch), 50, headers))
        print(f"    {name:<17} {served:10,.0f} obs/s   service/in-process {served / forward:.2f}x")


if __name__ == "__main__":
    main()
