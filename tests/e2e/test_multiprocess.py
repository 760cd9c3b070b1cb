"""Several API processes: a moved alias is seen by the very next predict call in each, and
any process's /metrics counts the predictions of all of them."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest

from app.db.migrate import upgrade
from app.db.registry import add_policy_version
from app.db.session import make_engine, make_sessionmaker
from app.storage import open_store
from bcserve_client import Client
from bcserve_client.transport import tls_context
from learning.algos.bc import train_bc
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.train.config import TrainConfig
from tests.e2e.conftest import ROOT, _free_port

pytestmark = pytest.mark.slow


def register_versions(database_url: str, artifact_url: str, count: int) -> None:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(200, 3)).astype(np.float32)
    demos = Demonstrations(obs, (obs[:, 0] > 0).astype(np.int64), np.repeat(np.arange(10), 20),
                           action_spec=ActionSpec("discrete", 1, 2))
    store = open_store(artifact_url)
    engine = make_engine(database_url)
    for seed in range(count):
        policy = train_bc(TrainConfig(hidden_dims=(8,), epochs=1, seed=seed), demos).policy
        weights, config_json = policy.to_files()
        with make_sessionmaker(engine).begin() as session:
            add_policy_version(
                session, policy_name="multi", algorithm="bc", config={}, observation_dim=3,
                action=policy.spec.action.to_dict(), goal_dims=[], ensemble_size=1, metrics={},
                weights_sha256=store.put_bytes(weights),
                config_sha256=store.put_bytes(config_json.encode()),
            )
    engine.dispose()


def start_api(tmp_path, processes: int = 2) -> tuple[str, subprocess.Popen]:
    """``bcserve api --processes N`` on two registered versions of policy ``multi``."""
    data_dir = tmp_path / "var"
    database_url = f"sqlite:///{tmp_path / 'multi.db'}"
    upgrade(database_url)
    register_versions(database_url, f"file://{data_dir / 'artifacts'}", 2)
    port = _free_port()
    env = {**os.environ, "BCSERVE_DATA_DIR": str(data_dir), "BCSERVE_DATABASE_URL": database_url,
           "OMP_NUM_THREADS": "1"}
    env.pop("PROMETHEUS_MULTIPROC_DIR", None)
    api = subprocess.Popen([sys.executable, "-m", "app.cli", "api", "--port", str(port),
                            "--processes", str(processes)], cwd=ROOT, env=env, start_new_session=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    for _ in range(300):  # a liveness probe: this API has no broker of its own to be ready with
        try:
            if httpx.get(f"{url}/healthz", timeout=1, verify=tls_context()).status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.1)
    return url, api


def stop_api(api: subprocess.Popen) -> None:
    os.killpg(api.pid, signal.SIGTERM)
    api.wait(20)


FRESH = {"Connection": "close"}
"""A new connection each time: any process may answer."""


def ask(url: str) -> int:
    """The version that answers a predict call on a new connection (a new client)."""
    with Client(url) as client:
        return client.policies.predict("multi", [0.1, 0.2, 0.3]).version


def test_every_process_sees_alias_moves_and_metrics_count_every_process(tmp_path):
    """One ``--processes 2`` API (each start imports torch twice: one test, not two)."""
    from prometheus_client.mmap_dict import MmapedDict
    from prometheus_client.parser import text_string_to_metric_families

    url, api = start_api(tmp_path)
    cached: set[float] = set()
    try:
        def versions_seen(n: int) -> set[int]:
            return {ask(url) for _ in range(n)}

        assert versions_seen(20) == {2}  # latest, every process has it cached now
        for target in (1, 2, 1):
            with Client(url) as client:
                client.policies.set_alias("multi", "production", target)
            assert versions_seen(20) == {target}

        for _ in range(8):  # predictions: 20 + 20 of version 2, 40 of version 1
            text = httpx.get(f"{url}/metrics", headers=FRESH, verify=tls_context()).text
            samples = {(s.name, tuple(sorted(s.labels.items()))): s.value
                       for family in text_string_to_metric_families(text) for s in family.samples}
            for version, count in (("1", 40), ("2", 40)):
                labels = (("policy", "multi"), ("version", version))
                assert samples[("bcserve_predictions_total", labels)] == count
            assert samples[("bcserve_predict_duration_seconds_count", (("policy", "multi"),))] == 80
            assert any(name == "bcserve_build_info" for name, _ in samples)
            cached.add(samples[("bcserve_policy_cache_policies", ())])
        # every process keeps its own cache (of versions 1 and 2); any process reports the sum
        per_process = [value for path in (tmp_path / "var" / "prometheus").glob("gauge_livesum_*.db")
                       for _, value, _, _ in MmapedDict.read_all_values_from_file(str(path))]
        assert len(per_process) == 2 and set(per_process) <= {0.0, 1.0, 2.0}, per_process
        assert cached == {sum(per_process)} and sum(per_process) >= 2, (cached, per_process)
    finally:
        stop_api(api)
