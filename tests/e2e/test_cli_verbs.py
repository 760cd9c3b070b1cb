"""The everyday client verbs of ``bcserve`` against one real service (API + worker on the embedded
defaults), each run as the command a person types: its output, its ``--json`` (the API's answer
exactly) and its exit code. One small CartPole dataset and two small policy versions serve
every test; the module's tests run in file order and build on each other's jobs."""

from __future__ import annotations

import json
import re
import signal
import struct
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest

from tests.conftest import make_database
from tests.e2e.conftest import ROOT, Service, start_service, stop_service
from tests.e2e.test_cli import CLI, clean_env, run_cli

pytestmark = pytest.mark.slow

POLICY = "cli-cartpole"
SMALL = json.dumps({"epochs": 4, "hidden_dims": [16], "seed": 0})
ID = r"[0-9a-f]{32}"


@dataclass
class World:
    service: Service
    dataset_id: str
    collect_out: subprocess.CompletedProcess
    train_out: subprocess.CompletedProcess
    train_job: str

    def cli(self, *args: str) -> subprocess.CompletedProcess:
        return bcserve(self.service, *args)

    def api(self, path: str, **params: object):  # type: ignore[no-untyped-def]
        """The API's own answer, fetched over plain HTTP, to compare ``--json`` with."""
        with self.service.http() as http:
            response = http.get(path, params=params)
            response.raise_for_status()
            return response.json()


def bcserve(service: Service, *args: str) -> subprocess.CompletedProcess:
    """``bcserve ARGS`` against the service (its URL from ``BCSERVE_URL``)."""
    return run_cli(*args, timeout=120, BCSERVE_URL=service.url)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Iterator[World]:
    """A service, a collected CartPole dataset (``collect --wait``), version 1 (``train --wait``)."""
    directory = tmp_path_factory.mktemp("cli-verbs")
    database_url, drop = make_database("sqlite", directory)
    service = start_service(directory, database_url, f"sqla+sqlite:///{directory / 'broker.db'}")
    try:
        collected = bcserve(
            service, "collect", "CartPole-v1", "--episodes", "5", "--name", "cli-demos", "--wait"
        )
        assert collected.returncode == 0, f"{collected.stderr}\n{service.logs()}"
        dataset_id = collected.stdout.split()[1]
        trained = bcserve(service, "train", dataset_id, "--policy", POLICY, "--config", SMALL, "--wait")
        assert trained.returncode == 0, f"{trained.stderr}\n{service.logs()}"
        with service.client() as client:
            (job,) = client.jobs.list(kind="train")
        yield World(service, dataset_id, collected, trained, job.id)
    finally:
        stop_service(service)
        drop()


def table(out: str) -> list[dict[str, str]]:
    """An aligned table's rows as {HEADER: cell}; fails unless every cell lines up with its
    header (left-aligned: same start column; right-aligned numbers: same end column)."""
    lines = [ln for ln in out.splitlines() if ln.strip()]
    spans = [[m.span() for m in re.finditer(r"\S+(?: \S+)*", ln)] for ln in lines]
    headers = [lines[0][a:b] for a, b in spans[0]]
    rows = []
    for line, cells in zip(lines[1:], spans[1:], strict=True):
        assert len(cells) == len(headers), f"{line!r} against {headers}"
        for (hs, he), (cs, ce), name in zip(spans[0], cells, headers, strict=True):
            assert cs == hs or ce == he, f"{name}: {line[cs:ce]!r} is not aligned in {line!r}"
        rows.append({name: line[a:b] for name, (a, b) in zip(headers, cells, strict=True)})
    return rows


def one_line_error(result: subprocess.CompletedProcess, code: int = 1) -> str:
    assert result.returncode == code, (result.returncode, result.stdout, result.stderr)
    assert result.stdout == "" and result.stderr.count("\n") == 1, result.stderr
    assert result.stderr.startswith("bcserve: ") and "Traceback" not in result.stderr
    return result.stderr.strip()


class TestWaitAndSummaries:
    def test_collect_wait_ends_with_the_dataset(self, world):
        out = world.collect_out
        assert re.fullmatch(
            rf"dataset ({ID}) \(cli-demos\): 5 episodes of CartPole-v1, mean return 500, \d+\.\d s\n",
            out.stdout,
        ), out.stdout
        assert "collect" in out.stderr and "100%" in out.stderr and "status=succeeded" in out.stderr

    def test_train_wait_ends_with_the_version_its_epoch_and_loss(self, world):
        out = world.train_out
        match = re.fullmatch(
            rf"{POLICY}@1, kept epoch (\d) of 4, best val loss ([\d.]+), [\d.]+ s\n", out.stdout
        )
        assert match, out.stdout
        with world.service.client() as client:
            metrics = client.policies.version(POLICY, 1).metrics
        assert int(match[1]) == metrics["best_epoch"]
        assert float(match[2]) == pytest.approx(metrics["best_val_loss"], rel=1e-3)
        assert "epoch=4" in out.stderr and "val_loss=" in out.stderr  # the bar says how training goes

    def test_train_without_wait_says_how_to_follow_and_wait_summarises(self, world):
        started = world.cli("train", world.dataset_id, "--policy", POLICY, "--config", SMALL)
        assert started.returncode == 0, started.stderr
        job_id = re.fullmatch(rf"train job ({ID}) queued; follow it with: bcserve wait \1\n", started.stdout)[
            1
        ]
        waited = world.cli("wait", job_id)
        assert waited.returncode == 0, waited.stderr
        assert re.fullmatch(
            rf"{POLICY}@2, kept epoch \d of 4, best val loss [\d.]+, [\d.]+ s\n", waited.stdout
        )

    def test_evaluate_wait_ends_with_return_success_and_score(self, world):
        out = world.cli("evaluate", f"{POLICY}@1", "--episodes", "2", "--wait")
        assert out.returncode == 0, out.stderr
        match = re.fullmatch(
            rf"{POLICY}@1 on CartPole-v1, 2 episodes: return ([\d.]+) \+- ([\d.]+), success rate (\d+)%, "
            r"normalised score (-?[\d.]+), [\d.]+ s\n",
            out.stdout,
        )
        assert match, out.stdout
        with world.service.client() as client:
            (evaluation,) = client.policies.version(POLICY, 1).evaluations
        assert float(match[1]) == pytest.approx(evaluation["mean_return"], rel=1e-3)
        assert int(match[3]) == round(100 * evaluation["success_rate"])

    def test_wait_json_is_the_job_and_a_failed_start_is_one_line(self, world):
        out = world.cli("wait", world.train_job, "--json")
        assert out.returncode == 0
        assert json.loads(out.stdout) == world.api(f"/v1/jobs/{world.train_job}")
        error = one_line_error(world.cli("evaluate", f"{POLICY}@1", "--episodes", "0", "--wait"))
        assert error.startswith("bcserve: 422 ") and "episodes" in error


class TestListings:
    def test_datasets_and_dataset(self, world):
        out = world.cli("datasets")
        assert out.returncode == 0, out.stderr
        (row,) = table(out.stdout)
        assert (row["ID"], row["NAME"], row["ENV"], row["EPISODES"], row["STEPS"]) == (
            world.dataset_id,
            "cli-demos",
            "CartPole-v1",
            "5",
            "2500",
        )
        assert (row["OBS"], row["ACTION"], row["RETURN"]) == ("4", "discrete(2)", "500")
        shown = world.cli("dataset", world.dataset_id).stdout
        assert f"dataset      {world.dataset_id}" in shown and "episodes     5" in shown
        assert "return       500 +- 0 (min 500, max 500)" in shown

    def test_policies_versions_version(self, world):
        (row,) = [r for r in table(world.cli("policies").stdout) if r["NAME"] == POLICY]
        assert row["LATEST"] == "2"
        rows = table(world.cli("versions", POLICY).stdout)
        assert [r["VERSION"] for r in rows] == ["1", "2"]
        assert rows[0]["ALGORITHM"] == "bc" and rows[0]["TYPE"] == "mlp" and rows[0]["ENV"] == "CartPole-v1"
        assert rows[0]["EVAL RETURN"] != "-" and rows[1]["EVAL RETURN"] == "-"  # only v1 was evaluated
        shown = world.cli("version", f"{POLICY}@1").stdout
        assert re.search(rf"^version +{POLICY}@1$", shown, re.M)
        assert re.search(r"^  hidden_dims +\[16\]$", shown, re.M)  # config
        assert re.search(r"^  best_val_loss +[\d.]+$", shown, re.M)  # metrics
        assert re.search(r"^  val_loss +4 values, last [\d.]+$", shown, re.M)
        default = world.cli("version", POLICY).stdout  # no production alias yet: the latest
        assert re.search(rf"^version +{POLICY}@2$", default, re.M)
        evaluations = shown.split("\nevaluations\n")[1]
        (evaluation,) = table(evaluations)
        assert evaluation["ENV"] == "CartPole-v1" and evaluation["EPISODES"] == "2"

    def test_evaluations(self, world):
        (row,) = table(world.cli("evaluations", POLICY).stdout)
        assert row["VERSION"] == "1" and row["ENV"] == "CartPole-v1" and " +- " in row["RETURN"]
        assert re.fullmatch(ID, row["JOB"])

    def test_jobs_filtered_and_one_job(self, world):
        rows = table(world.cli("jobs", "--kind", "train", "--status", "succeeded").stdout)
        assert len(rows) == 2 and {r["KIND"] for r in rows} == {"train"}
        assert [r["WHAT"] for r in rows] == [f"{POLICY}@2", f"{POLICY}@1"]  # newest first
        assert {r["PROGRESS"] for r in rows} == {"100%"}
        every = table(world.cli("jobs").stdout)
        assert {r["KIND"] for r in every} == {"train", "collect", "evaluate"}
        first, more = world.cli("jobs", "--limit", "1").stdout.rsplit("\n", 2)[:2]
        assert table(first) == every[:1] and more == f"(1 of {len(every)}; --limit shows more)"
        shown = world.cli("job", world.train_job).stdout
        assert re.search(r"^status +succeeded \(100%\)$", shown, re.M)
        assert re.search(rf"^summary +{POLICY}@1, kept epoch", shown, re.M)
        assert re.search(r'^config +\{"hidden_dims": \[16\]', shown, re.M)

    def test_envs(self, world):
        rows = {r["ID"]: r for r in table(world.cli("envs").stdout)}
        cartpole = rows["CartPole-v1"]
        assert (cartpole["OBSERVATION"], cartpole["ACTION"], cartpole["MAX STEPS"], cartpole["EXPERT"]) == (
            "state 4",
            "discrete(2)",
            "500",
            "yes",
        )
        assert rows["HalfCheetah-v5"]["EXPERT"] == "no"
        pixels = rows["bcserve/InvertedPendulumPixels-v0"]
        assert (pixels["OBSERVATION"], pixels["CAMERAS"]) == ("-", "side 64x64x3")

    @pytest.mark.parametrize(
        ("args", "path", "params"),
        [
            (["datasets"], "/v1/datasets", {"limit": 50, "offset": 0}),
            (["dataset", "{dataset}"], "/v1/datasets/{dataset}", {}),
            (["policies"], "/v1/policies", {}),
            (["versions", POLICY], f"/v1/policies/{POLICY}/versions", {}),
            (["version", f"{POLICY}@1"], f"/v1/policies/{POLICY}/versions/1", {}),
            (["jobs", "--kind", "train"], "/v1/jobs", {"kind": "train", "limit": 50, "offset": 0}),
            (["job", "{job}"], "/v1/jobs/{job}", {}),
            (["envs"], "/v1/envs", {}),
            (["keys", "list"], "/v1/keys", {}),
        ],
    )
    def test_json_is_exactly_the_api_answer(self, world, args, path, params):
        values = {"dataset": world.dataset_id, "job": world.train_job}
        out = world.cli(*[a.format(**values) for a in args], "--json")
        assert out.returncode == 0, out.stderr
        assert json.loads(out.stdout) == world.api(path.format(**values), **params)

    def test_evaluations_json_is_the_versions_evaluations(self, world):
        versions = world.api(f"/v1/policies/{POLICY}/versions")
        out = world.cli("evaluations", POLICY, "--json")
        assert json.loads(out.stdout) == [e for v in versions for e in v["evaluations"]]
        assert len(json.loads(out.stdout)) == 1


class TestRegistry:
    def test_promote_predict_rollback(self, world):
        first = world.cli("promote", POLICY, "1")
        assert (first.returncode, first.stdout) == (0, f"{POLICY}: production -> 1\n"), first.stderr
        second = world.cli("promote", POLICY, "2")
        assert second.stdout == f"{POLICY}: production -> 2 (was 1)\n"
        predicted = world.cli("predict", POLICY, "--obs", "[0.0, 0.0, 0.1, 0.0]")
        assert re.fullmatch(rf"{POLICY}@2: action [01]\n", predicted.stdout), predicted.stdout
        back = world.cli("rollback", POLICY)
        assert back.stdout == f"{POLICY}: production -> 1 (rolled back from 2)\n", back.stderr
        batch = world.cli("predict", POLICY, "--obs", "[[0.0, 0.0, 0.1, 0.0], [0.0, 0.0, -0.1, 0.0]]")
        assert batch.stdout.splitlines()[0] == f"{POLICY}@1"  # the very next predict sees the rollback
        assert [r["ROW"] for r in table(batch.stdout.split("\n", 1)[1])] == ["0", "1"]
        nothing = one_line_error(world.cli("rollback", POLICY))  # 1 was production's first version
        assert "no earlier version to roll back to (it is at 1)" in nothing

    def test_promote_another_alias_as_json(self, world):
        out = world.cli("promote", POLICY, "2", "--alias", "staging", "--json")
        assert json.loads(out.stdout) == {"policy": POLICY, "alias": "staging", "version": 2}
        (row,) = [r for r in table(world.cli("policies").stdout) if r["NAME"] == POLICY]
        assert row["ALIASES"] == "production=1, staging=2"
        unset = one_line_error(world.cli("rollback", POLICY, "--alias", "canary"))
        assert unset == f"bcserve: alias 'canary' of policy '{POLICY}' is not set"

    def test_export_onnx_and_safetensors(self, world, tmp_path):
        import onnxruntime

        onnx_file = tmp_path / "cartpole.onnx"
        out = world.cli("export", f"{POLICY}@2", "--format", "onnx", "-o", str(onnx_file))
        assert out.returncode == 0, out.stderr
        assert re.fullmatch(
            rf"wrote {POLICY}@2 \(onnx, [\d,]+ bytes\) to {re.escape(str(onnx_file))}\n", out.stdout
        )
        session = onnxruntime.InferenceSession(str(onnx_file))
        assert session.get_inputs()[0].shape[-1] == 4
        weights = tmp_path / "w.safetensors"
        by_alias = world.cli("export", f"{POLICY}@production", "--format", "safetensors", "-o", str(weights))
        assert by_alias.stdout.startswith(f"wrote {POLICY}@1 (safetensors, ")  # production is 1
        data = weights.read_bytes()
        (length,) = struct.unpack("<Q", data[:8])
        assert isinstance(json.loads(data[8 : 8 + length]), dict)  # a safetensors header
        with world.service.client() as client:
            assert data == client.policies.artifact(POLICY, 1, "safetensors")  # production is 1
        assert one_line_error(world.cli("export", f"{POLICY}@1", "--format", "pickle"), 2).startswith(
            "bcserve: --format must be one of onnx, safetensors, config"
        )
        missing = one_line_error(world.cli("export", f"{POLICY}@9", "-o", str(tmp_path / "nine.onnx")))
        assert missing.startswith("bcserve: 404 ") and not (tmp_path / "nine.onnx").exists()


class TestErrors:
    def test_not_found_is_one_line(self, world):
        assert one_line_error(world.cli("version", "nosuch@1")) == (
            "bcserve: 404 Not found: policy 'nosuch' does not exist"
        )
        assert one_line_error(world.cli("job", "nosuchjob")).startswith("bcserve: 404 Not found: job")
        assert one_line_error(world.cli("dataset", "nosuch")).startswith("bcserve: 404 Not found: dataset")

    def test_bad_arguments_exit_2(self, world):
        bad_json = one_line_error(
            world.cli("train", world.dataset_id, "--policy", "p", "--config", "{bad"), 2
        )
        assert bad_json.startswith("bcserve: --config is not valid JSON")
        assert one_line_error(world.cli("predict", POLICY), 2) == "bcserve: give --obs and/or --image"


def test_camera_policy_upload_train_and_predict_with_image_files(world, tmp_path):
    """``upload`` of an .npz with a camera, a one-epoch camera policy, ``predict --image``."""
    from PIL import Image

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(60, 8, 8, 3), dtype=np.uint8)
    observations = rng.normal(size=(60, 2)).astype(np.float32)
    np.savez(
        tmp_path / "cams.npz",
        observations=observations,
        actions=(observations[:, 0] > 0).astype(np.int64),
        episode_ids=np.repeat(np.arange(6), 10),
        images_top=frames,
    )
    uploaded = world.cli("upload", str(tmp_path / "cams.npz"), "--name", "cams", "--json")
    assert uploaded.returncode == 0, uploaded.stderr
    dataset = json.loads(uploaded.stdout)
    assert dataset == world.api(f"/v1/datasets/{dataset['id']}") and dataset["images"] == {"top": [8, 8, 3]}
    assert re.search(r"^cameras +top 8x8x3$", world.cli("dataset", dataset["id"]).stdout, re.M)
    config = json.dumps({"epochs": 1, "hidden_dims": [8]})
    trained = world.cli("train", dataset["id"], "--policy", "cli-cams", "--config", config, "--wait")
    assert trained.returncode == 0, f"{trained.stderr}\n{world.service.logs()}"
    assert re.search(r"^cameras +top 8x8x3$", world.cli("version", "cli-cams@1").stdout, re.M)

    Image.fromarray(frames[0]).save(tmp_path / "f0.png")
    Image.fromarray(frames[1]).save(tmp_path / "f1.jpg", quality=95)
    one = world.cli("predict", "cli-cams", "--obs", "[0.5, 1.0]", "--image", f"top={tmp_path / 'f0.png'}")
    assert re.fullmatch(r"cli-cams@1: action [01]\n", one.stdout), one.stderr
    two = world.cli(
        "predict",
        "cli-cams",
        "--obs",
        json.dumps(observations[:2].tolist()),
        "--json",
        "--image",
        f"top={tmp_path / 'f0.png'}",
        "--image",
        f"top={tmp_path / 'f1.jpg'}",
    )
    assert two.returncode == 0, two.stderr
    with world.service.client() as client:  # the same frames sent as arrays by the client
        same = client.policies.predict("cli-cams", observations[:2], images={"top": frames[:2]})
    assert json.loads(two.stdout)["actions"][0] == same.actions.tolist()[0]  # the PNG is lossless
    missing = one_line_error(world.cli("predict", "cli-cams", "--obs", "[0.5, 1.0]"))
    assert missing == "bcserve: 422 Invalid input: images: missing camera 'top' (expected: top)"


def test_keys_list_and_revoke(world):
    with world.service.client() as client:
        key = client.keys.create("cli-test", role="read")
    rows = table(world.cli("keys", "list").stdout)
    assert [(r["ID"], r["NAME"], r["ROLE"]) for r in rows] == [(str(key.id), "cli-test", "read")]
    assert key.key not in world.cli("keys", "list").stdout  # only ever shown once, at creation
    revoked = world.cli("keys", "revoke", str(key.id))
    assert (revoked.returncode, revoked.stdout) == (0, f"revoked API key {key.id}\n")
    assert world.cli("keys", "list").stdout == "no API keys\n"
    assert one_line_error(world.cli("keys", "revoke", str(key.id))) == (
        f"bcserve: 404 Not found: API key {key.id} does not exist"
    )


def test_ctrl_c_leaves_the_job_running_and_cancel_stops_it(world, tmp_path):
    """Last in the module: a long training job that only ``bcserve cancel`` ends."""
    long = json.dumps({"epochs": 100000, "hidden_dims": [16]})
    started = world.cli("train", world.dataset_id, "--policy", "cli-long", "--config", long, "--json")
    job_id = json.loads(started.stdout)["id"]
    err = tmp_path / "wait.err"
    with err.open("w") as stderr:
        proc = subprocess.Popen(
            [*CLI, "wait", job_id],
            cwd=ROOT,
            env=clean_env(BCSERVE_URL=world.service.url),
            stdout=subprocess.PIPE,
            stderr=stderr,
            text=True,
            # as from a terminal: a suite started in the background (bash, no job control)
            # ignores SIGINT, and a child would inherit that and never see the Ctrl-C
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
    try:
        deadline = time.monotonic() + 90
        while "status=running epoch=" not in err.read_text():
            assert proc.poll() is None and time.monotonic() < deadline, err.read_text()
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(20) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
    said = err.read_text().splitlines()[-1]
    assert said == (
        f"bcserve: stopped waiting; job {job_id} is still running on the server (bcserve wait "
        f"{job_id} follows it again, bcserve cancel {job_id} stops it)"
    )
    assert proc.stdout.read() == ""
    with world.service.client() as client:
        assert client.jobs.get(job_id).status == "running"  # Ctrl-C stopped only the waiting

    cancelled = world.cli("cancel", job_id)
    assert cancelled.returncode == 0, cancelled.stderr
    assert cancelled.stdout in (
        f"job {job_id} cancelled\n",
        f"job {job_id} is running: it stops at its next progress report (bcserve wait {job_id})\n",
    )
    waited = world.cli("wait", job_id)
    assert waited.returncode == 1 and waited.stdout == ""
    assert waited.stderr.splitlines()[-1].startswith(f"bcserve: job {job_id} cancelled")
    again = one_line_error(world.cli("cancel", job_id))
    assert again == f"bcserve: 409 Conflict: job '{job_id}' is already cancelled"
