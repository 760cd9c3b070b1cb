"""The CLI's pieces that need no service: tables, job summaries, alias rollback, argument checks.
(The verbs against a real service: test_cli_verbs.py.)"""

from __future__ import annotations

import base64
import json
import threading
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from app.cli import cli
from app.cli.registry import alias_stack
from app.cli.summaries import describe, finish, summary
from app.cli.tables import duration, table
from bcserve_client import AliasChange, Job
from bcserve_client.types import build

T0 = datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC)


def job(kind: str, **fields) -> Job:
    return build(Job, build_job("a" * 32, kind=kind, **fields))


def build_job(job_id: str, **fields) -> dict:
    """A job's JSON as the API answers it: succeeded after 12.34 s unless ``fields`` say otherwise."""
    base = {
        "id": job_id,
        "kind": "train",
        "status": "succeeded",
        "progress": 1.0,
        "created_at": T0.isoformat(),
        "started_at": T0.isoformat(),
        "finished_at": (T0 + timedelta(seconds=12.34)).isoformat(),
    }
    return {**base, **fields}


class TestTable:
    def test_columns_line_up_and_numbers_align_right(self):
        out = table(["name", "latest", "loss"], [["cartpole", 3, 0.123456], ["pendulum-long-name", 12, None]])
        assert out.splitlines() == [
            "NAME                LATEST    LOSS",
            "cartpole                 3  0.1235",
            "pendulum-long-name      12       -",
        ]

    def test_text_columns_stay_left_aligned(self):
        out = table(["id", "what"], [["x", "cartpole@3"], ["yy", "-"]])
        assert out.splitlines() == ["ID  WHAT", "x   cartpole@3", "yy  -"]


class TestSummaries:
    def test_train(self):
        done = job(
            "train",
            result={"policy": "cartpole", "version": 3},
            metrics={"epoch": 50, "best_epoch": 41, "best_val_loss": 0.0123456},
        )
        assert summary(done) == "cartpole@3, kept epoch 41 of 50, best val loss 0.01235, 12.3 s"
        assert describe(done) == "cartpole@3"

    def test_irl_train_counts_env_steps_and_its_bar_shows_the_last_round(self):
        from app.cli.summaries import irl_progress

        row = {"env_steps": 30000, "disc_accuracy": 0.61234, "learned_return": -3.5, "true_return": None}
        done = job("train", result={"policy": "pend", "version": 2},
                   metrics={"best_epoch": 0, "best_val_loss": None, "env_steps": 30000, "irl": [row]})
        assert summary(done) == "pend@2, 30,000 env steps, 12.3 s"
        shown = {"env_steps": "30000", "disc_acc": "0.6123", "learned_return": "-3.5"}
        assert irl_progress(done.metrics) == shown
        assert irl_progress({"irl": "not rows"}) == {}

    def test_evaluate(self):
        result = {
            "policy": "cartpole",
            "version": 3,
            "env_id": "CartPole-v1",
            "episodes": 20,
            "mean_return": 487.5,
            "std_return": 12.25,
            "success_rate": 0.9,
            "normalized_score": 0.97531,
        }
        assert summary(job("evaluate", result=result)) == (
            "cartpole@3 on CartPole-v1, 20 episodes: return 487.5 +- 12.2, success rate 90%, "
            "normalised score 0.975, 12.3 s"
        )

    def test_evaluate_without_an_expert_score(self):
        result = {
            "policy": "p",
            "version": 1,
            "env_id": "Swimmer-v5",
            "episodes": 2,
            "mean_return": -3.0,
            "std_return": 0.5,
            "success_rate": None,
            "normalized_score": None,
        }
        assert "success rate -, normalised score -" in summary(job("evaluate", result=result))

    def test_collect(self):
        done = job(
            "collect",
            params={"name": "demos", "env_id": "Pendulum-v1", "episodes": 10},
            result={"dataset_id": "d" * 32, "mean_return": -151.25},
        )
        assert (
            summary(done)
            == f"dataset {'d' * 32} (demos): 10 episodes of Pendulum-v1, mean return -151.2, 12.3 s"
        )
        assert describe(done) == f"Pendulum-v1 x10 -> {'d' * 32}"

    def test_a_queued_train_job_is_described_by_its_params(self):
        queued = job("train", status="queued", params={"policy_name": "cartpole", "algorithm": "dagger"})
        assert describe(queued) == "cartpole (dagger)"

    @pytest.mark.parametrize(
        ("seconds", "shown"), [(0.04, "0.0 s"), (59.9, "59.9 s"), (125, "2 min 05 s"), (3725, "1 h 02 min")]
    )
    def test_duration(self, seconds, shown):
        assert duration(T0, T0 + timedelta(seconds=seconds)) == shown


class TestFinish:
    """How a waited-for job ends the command: its summary or JSON, and the exit code."""

    def test_succeeded_prints_the_summary_and_exits_0(self, capsys):
        with pytest.raises(typer.Exit) as ended:
            finish(job("collect", result={"dataset_id": "d" * 32, "mean_return": 1.0}), as_json=False)
        assert ended.value.exit_code == 0
        assert capsys.readouterr().out.startswith(f"dataset {'d' * 32} ")

    @pytest.mark.parametrize("status", ["failed", "cancelled"])
    def test_failed_or_cancelled_exits_1_with_the_error_on_one_line(self, capsys, status):
        ended_job = job("train", status=status, error="ValueError: observations: NaN\nin row 3")
        with pytest.raises(typer.Exit) as ended:
            finish(ended_job, as_json=False)
        assert ended.value.exit_code == 1
        printed = capsys.readouterr()
        assert printed.out == ""
        assert printed.err == f"bcserve: job {'a' * 32} {status}: ValueError: observations: NaN in row 3\n"

    def test_json_is_the_job_whatever_its_end(self, capsys):
        ended_job = job("evaluate", status="failed", error="boom")
        with pytest.raises(typer.Exit) as ended:
            finish(ended_job, as_json=True)
        assert ended.value.exit_code == 1
        assert json.loads(capsys.readouterr().out) == ended_job.raw


def moves(*versions: int | None, alias: str = "production") -> list[AliasChange]:
    changes, previous = [], None
    for i, version in enumerate(versions):
        changes.append(AliasChange(alias, version, previous, T0 + timedelta(minutes=i)))
        previous = version
    return changes


class TestAliasStack:
    def test_promotions_stack_up(self):
        assert alias_stack(moves(1, 2, 3), "production") == [1, 2, 3]

    def test_a_rollback_undoes_the_last_promotion_so_the_next_goes_further_back(self):
        assert alias_stack(moves(1, 2, 3, 2), "production") == [1, 2]
        assert alias_stack(moves(1, 2, 3, 2, 1), "production") == [1]

    def test_a_promotion_after_a_rollback_stacks_again(self):
        assert alias_stack(moves(1, 2, 3, 2, 4), "production") == [1, 2, 4]

    def test_deleting_the_alias_forgets_its_past(self):
        assert alias_stack(moves(1, 2, None), "production") == []
        assert alias_stack(moves(1, 2, None, 3), "production") == [3]

    def test_other_aliases_do_not_count(self):
        history = sorted(moves(1, 2) + moves(5, 6, alias="staging"), key=lambda c: c.changed_at)
        assert alias_stack(history, "production") == [1, 2]
        assert alias_stack(history, "canary") == []


class TestArguments:
    """Refused before any request: exit code 2 and one line (no server is listening)."""

    URL = "http://127.0.0.1:9"

    @pytest.mark.parametrize(
        ("args", "message"),
        [
            (["predict", "p"], "give --obs and/or --image"),
            (["predict", "p", "--obs", "[1,"], "--obs is not valid JSON"),
            (["predict", "p", "--image", "top"], "--image 'top': expected CAMERA=FILE"),
            (["predict", "p", "--image", "top=/nonexistent.png"], "cannot read /nonexistent.png"),
            (["train", "d", "--policy", "p", "--config", "[1"], "--config is not valid JSON"),
            (["export", "p@1", "--format", "pt"], "--format must be one of onnx, safetensors, config"),
            (["version", "@1"], "'@1': expected POLICY or POLICY@VERSION"),
        ],
    )
    def test_refused(self, args, message):
        result = CliRunner().invoke(cli, [*args, "--url", self.URL])
        assert result.exit_code == 2, result.output
        assert result.output.startswith("bcserve: ") and message in result.output
        assert result.output.count("\n") == 1

    def test_an_image_that_is_not_png_or_jpeg(self, tmp_path):
        (tmp_path / "frame.bmp").write_bytes(b"BM" + bytes(60))
        result = CliRunner().invoke(
            cli, ["predict", "p", "--image", f"top={tmp_path / 'frame.bmp'}", "--url", self.URL]
        )
        assert result.exit_code == 2 and "is not a PNG or JPEG file" in result.output


class Recorder(ThreadingHTTPServer):
    """Answers POST /v1/predict with a fixed prediction and keeps each request's JSON body, to see
    the request ``bcserve predict`` builds (the verb against a real service: test_cli_verbs.py);
    answers GET /v1/jobs/ID with a running job, and goes away after ``vanish_after`` of those."""

    def __init__(self) -> None:
        self.bodies: list[dict] = []
        self.vanish_after = 0
        recorder = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                job_id = self.path.rsplit("/", 1)[1]
                self.answer(build_job(job_id, status="running", progress=0.25, finished_at=None))
                recorder.vanish_after -= 1
                if recorder.vanish_after == 0:
                    threading.Thread(target=lambda: (recorder.shutdown(), recorder.server_close())).start()

            def do_POST(self) -> None:
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                recorder.bodies.append({"path": self.path, **body})
                rows = len(body.get("observations") or next(iter(body["images"].values())))
                answer = {"policy": body["policy"], "version": 4}
                answer.update({"action": 1} if "observation" in body else {"actions": [1] * rows})
                self.answer(answer)

            def answer(self, answer: dict) -> None:
                data = json.dumps(answer).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args: object) -> None:
                pass

        super().__init__(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server_address[1]}"


@pytest.fixture
def recorder() -> Iterator[Recorder]:
    server = Recorder()
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server
    server.shutdown()
    server.server_close()


def image_file(path: Path, fmt: str, seed: int) -> bytes:
    from PIL import Image

    pixels = np.random.default_rng(seed).integers(0, 256, size=(8, 6, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(path, format=fmt)
    return path.read_bytes()


class TestPredictImages:
    def test_one_frame_per_camera_is_sent_as_the_files_bytes_in_base64(self, recorder, tmp_path):
        top = image_file(tmp_path / "top.png", "PNG", 0)
        wrist = image_file(tmp_path / "wrist.jpg", "JPEG", 1)
        result = CliRunner().invoke(
            cli,
            [
                "predict",
                "cam",
                "--obs",
                "[0.5, 1.0]",
                "--image",
                f"top={tmp_path / 'top.png'}",
                "--image",
                f"wrist={tmp_path / 'wrist.jpg'}",
                "--url",
                recorder.url,
            ],
        )
        assert result.exit_code == 0, result.output
        assert result.output == "cam@4: action 1\n"
        (body,) = recorder.bodies
        assert body == {
            "path": "/v1/predict",
            "policy": "cam",
            "observation": [0.5, 1.0],
            "images": {"top": [base64.b64encode(top).decode()], "wrist": [base64.b64encode(wrist).decode()]},
        }

    def test_a_camera_given_twice_is_two_rows_and_state_may_be_left_out(self, recorder, tmp_path):
        first = image_file(tmp_path / "a.png", "PNG", 2)
        second = image_file(tmp_path / "b.png", "PNG", 3)
        result = CliRunner().invoke(
            cli,
            [
                "predict",
                "pixels",
                "--image",
                f"side={tmp_path / 'a.png'}",
                "--image",
                f"side={tmp_path / 'b.png'}",
                "--version",
                "production",
                "--json",
                "--url",
                recorder.url,
            ],
        )
        assert result.exit_code == 0, result.output
        assert json.loads(result.output) == {"policy": "pixels", "version": 4, "actions": [1, 1]}
        (body,) = recorder.bodies
        assert body == {
            "path": "/v1/predict",
            "policy": "pixels",
            "version": "production",
            "images": {"side": [base64.b64encode(first).decode(), base64.b64encode(second).decode()]},
        }


def test_a_server_gone_while_waiting_is_one_line_naming_the_job(recorder):
    recorder.vanish_after = 2
    result = CliRunner().invoke(cli, ["wait", "b" * 32, "--url", recorder.url])
    assert result.exit_code == 1, result.output
    said = result.output.splitlines()[-1]
    assert said.startswith(f"bcserve: cannot reach {recorder.url}")
    assert said.endswith(
        f"; job {'b' * 32} was running (bcserve wait {'b' * 32} follows it again, "
        f"bcserve cancel {'b' * 32} stops it)"
    )
