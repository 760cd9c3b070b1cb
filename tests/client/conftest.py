"""A real API process (SQLite, API keys) serving small policies registered straight into its database."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest

from app.db.migrate import upgrade
from app.db.registry import add_policy_version
from app.db.session import make_engine, make_sessionmaker
from app.services.rewards import reward_files
from app.storage import open_store
from bcserve_client import Client
from bcserve_client.transport import tls_context
from learning.algos.bc import train_bc
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.irl.reward import LearnedReward
from learning.serving.policy import Policy
from learning.train.config import TrainConfig
from tests.e2e.conftest import ROOT, _free_port

ADMIN, READ = "admin-test-key", "read-test-key"


def cartpole_policy(ensemble_size: int) -> Policy:
    """Pushes the cart toward the pole's lean (angle + angular velocity): balances CartPole."""
    rng = np.random.default_rng(0)
    obs = (rng.normal(size=(3000, 4)) * [1.0, 1.0, 0.1, 0.5]).astype(np.float32)
    actions = (obs[:, 2] + 0.5 * obs[:, 3] > 0).astype(np.int64)
    spec = ActionSpec("discrete", 1, 2)
    demos = Demonstrations(obs, actions, np.repeat(np.arange(30), 100), action_spec=spec)
    config = TrainConfig(hidden_dims=(32, 32), epochs=30, ensemble_size=ensemble_size, seed=0)
    return train_bc(config, demos).policy


def continuous_policy(ensemble_size: int) -> Policy:
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(1000, 5)).astype(np.float32)
    actions = np.tanh(obs[:, :2]).astype(np.float32)
    spec = ActionSpec("continuous", 2, None, [-1.0, -1.0], [1.0, 1.0])
    demos = Demonstrations(obs, actions, np.repeat(np.arange(10), 100), action_spec=spec)
    return train_bc(TrainConfig(hidden_dims=(32,), epochs=3, ensemble_size=ensemble_size), demos).policy


def act_policy() -> Policy:
    """A small ``act`` policy: chunks of 4 actions, one past observation, 2 steps executed."""
    rng = np.random.default_rng(2)
    obs = rng.normal(size=(600, 5)).astype(np.float32)
    actions = np.tanh(obs[:, :2]).astype(np.float32)
    spec = ActionSpec("continuous", 2, None, [-1.0, -1.0], [1.0, 1.0])
    demos = Demonstrations(obs, actions, np.repeat(np.arange(6), 100), action_spec=spec)
    config = TrainConfig.from_dict({"policy_type": "act", "chunk_size": 4, "history": 1, "execute_steps": 2,
                                    "hidden_dims": [16], "d_model": 16, "feedforward_dim": 32, "epochs": 2})
    return train_bc(config, demos).policy


def register(database_url: str, artifact_url: str, name: str, policy: Policy, *, lose_weights: bool = False,
             reward: LearnedReward | None = None):
    """``policy`` as the next version of ``name`` (with ``reward``'s files, as an airl job's)."""
    store = open_store(artifact_url)
    weights, config_json = policy.to_files()
    engine = make_engine(database_url)
    family = policy.spec.policy_type
    config = {} if family == "mlp" else {"policy_type": family, **policy.spec.options}  # as a train job's
    with make_sessionmaker(engine).begin() as session:
        add_policy_version(
            session, policy_name=name, algorithm="bc", config=config, env_id=None,
            observation_dim=policy.spec.observation_dim, action=policy.spec.action.to_dict(),
            goal_dims=list(policy.spec.goal_dims), ensemble_size=policy.spec.ensemble_size, metrics={},
            weights_sha256="0" * 64 if lose_weights else store.put_bytes(weights),
            config_sha256=store.put_bytes(config_json.encode()), **reward_files(store, reward),
        )
    engine.dispose()


def seen(condition, timeout: float = 10) -> None:
    """Until the session dependency commits before answering, a write may land just after its 2xx."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "the write was not seen"
        time.sleep(0.05)


@dataclass
class Server:
    url: str
    env: dict[str, str]
    proc: subprocess.Popen | None = None

    def start(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "api", "--port", self.env["BCSERVE_PORT"]], cwd=ROOT,
            env=self.env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )

    def wait_up(self, timeout: float = 60) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.url}/healthz", timeout=1, verify=tls_context()).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            assert self.proc is not None and self.proc.poll() is None, "the API exited"
            time.sleep(0.1)
        raise AssertionError(f"the API did not start within {timeout} s")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()

    def client(self, key: str | None = ADMIN, **options) -> Client:
        return Client(self.url, key or "", **options)


@pytest.fixture(scope="session")
def policies() -> dict[str, Policy]:
    return {"cartpole": cartpole_policy(3), "single": cartpole_policy(1), "arm": continuous_policy(3),
            "chunky": act_policy()}


def make_server(directory: Path, policies: dict[str, Policy]) -> Server:
    database_url = f"sqlite:///{directory / 'api.db'}"
    upgrade(database_url)
    artifact_url = f"file://{directory / 'var' / 'artifacts'}"
    for name, policy in policies.items():
        register(database_url, artifact_url, name, policy)
    register(database_url, artifact_url, "cartpole", policies["single"])  # cartpole v2: one member
    register(database_url, artifact_url, "lost", policies["arm"], lose_weights=True)
    port = _free_port()
    env = {
        **os.environ, "BCSERVE_DATA_DIR": str(directory / "var"), "BCSERVE_DATABASE_URL": database_url,
        "BCSERVE_BROKER_URL": f"redis://127.0.0.1:{_free_port()}/0",  # no broker: jobs get a 503
        "BCSERVE_API_KEYS": f"{ADMIN}:admin,{READ}:read", "BCSERVE_PORT": str(port),
        "BCSERVE_MAX_PREDICT_BATCH": "4096", "OMP_NUM_THREADS": "1",
    }
    return Server(url=f"http://127.0.0.1:{port}", env=env)


@pytest.fixture(scope="session")
def server(tmp_path_factory, policies) -> Iterator[Server]:
    """An API process serving cartpole (v1: 3 members, v2: one), single, arm, chunky (act) and
    lost (no weights)."""
    served = make_server(tmp_path_factory.mktemp("client-api"), policies)
    served.start()
    try:
        served.wait_up()
        yield served
    finally:
        served.stop()
