"""bcserve_client against a real API process: typed answers, errors by status, retries, RemotePolicy."""

from __future__ import annotations

import threading
import time

import gymnasium as gym
import httpx
import numpy as np
import pytest

from bcserve_client import (
    ApiError,
    BcserveError,
    Client,
    ClientError,
    ConnectionFailed,
    Forbidden,
    InvalidInput,
    NotFound,
    Policy,
    PolicyVersion,
    Prediction,
    RateLimited,
    RemotePolicy,
    ServerError,
    ServiceUnavailable,
    Unauthorized,
)
from tests.client.conftest import READ, make_server, seen
from tests.e2e.conftest import _free_port


def counting(client: Client) -> list[str]:
    """Every request the client puts on the wire, as 'METHOD path'."""
    sent: list[str] = []
    client.transport.http.event_hooks["request"].append(lambda r: sent.append(f"{r.method} {r.url.path}"))
    return sent


class TestTypedAnswers:
    def test_policies_and_versions(self, server):
        with server.client() as client:
            listed = {p.name: p for p in client.policies.list()}
            assert isinstance(listed["cartpole"], Policy) and listed["cartpole"].latest_version == 2
            versions = client.policies.versions("cartpole")
            assert [v.version for v in versions] == [1, 2]
            assert all(isinstance(v, PolicyVersion) for v in versions)
            assert versions[0].ensemble_size == 3 and versions[0].created_at.year >= 2024
            assert versions[0].policy_type == "mlp"
            alias = client.policies.set_alias("cartpole", "staging", 1)
            assert (alias.alias, alias.version) == ("staging", 1)
            seen(lambda: "staging" in client.policies.get("cartpole").aliases)
            assert client.policies.version("cartpole", "staging").version == 1
            client.policies.delete_alias("cartpole", "staging")
            seen(lambda: "staging" not in client.policies.get("cartpole").aliases)
            history = client.policies.alias_history("cartpole")
            moves = [(c.alias, c.version, c.previous_version) for c in history]
            assert moves[-2:] == [("staging", 1, None), ("staging", None, 1)]
            updated = client.policies.update_version("cartpole", 2, description="one member", tags={"k": "v"})
            assert (updated.description, updated.tags) == ("one member", {"k": "v"})
            seen(lambda: client.policies.version("cartpole", 2).tags == {"k": "v"})
            cleared = client.policies.update_version("cartpole", 2, description=None)
            assert (cleared.description, cleared.tags) == (None, {"k": "v"})

    def test_predict_matches_the_in_process_policy(self, server, policies):
        obs = np.random.default_rng(3).normal(size=(6, 5)).astype(np.float32)
        with server.client(READ) as client:  # read keys may predict
            answer = client.policies.predict("arm", obs)
            one = client.policies.predict("arm", obs[0], version=1)
        expected = policies["arm"].predict(obs)
        assert isinstance(answer, Prediction) and answer.version == 1
        np.testing.assert_allclose(answer.actions, expected.actions, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(answer.std, expected.std, rtol=1e-5, atol=1e-6)
        assert one.actions.shape == (2,)
        np.testing.assert_allclose(one.actions, expected.actions[0], rtol=1e-5, atol=1e-6)

    def test_discrete_uncertainty(self, server):
        with server.client() as client:
            answer = client.policies.predict("cartpole", np.zeros((3, 4)), version=1)
        assert answer.actions.dtype == np.int64 and answer.actions.shape == (3,)
        assert answer.probabilities.shape == (3, 2) and answer.agreement.shape == (3,)

    def test_env_list(self, server):
        with server.client(READ) as client:
            envs = {e.id: e for e in client.envs.list()}
        assert envs["CartPole-v1"].has_expert and envs["CartPole-v1"].observation["dim"] == 4

    def test_pages(self, server):
        with server.client() as client:
            page = client.jobs.list(limit=5)
            assert page.count == len(page) == 0 and list(page) == []
            assert list(client.datasets.iter(page_size=2)) == []


class TestErrors:
    def test_not_found_carries_the_problem(self, server):
        with server.client() as client, pytest.raises(NotFound) as caught:
            client.policies.version("cartpole", 99)
        error = caught.value
        assert isinstance(error, ClientError) and issubclass(ClientError, ApiError)
        assert issubclass(ApiError, BcserveError)
        assert error.status == 404 and error.problem["status"] == 404 and "99" in error.detail

    def test_invalid_input_names_the_field(self, server):
        with server.client() as client, pytest.raises(InvalidInput) as caught:
            client.policies.predict("arm", np.zeros((2, 3)))
        assert caught.value.status == 422 and "observations" in caught.value.detail

    def test_auth(self, server):
        with server.client(key=None) as anonymous, pytest.raises(Unauthorized):
            anonymous.policies.list()
        with server.client(READ) as reader, pytest.raises(Forbidden) as caught:
            reader.policies.set_alias("cartpole", "production", 1)
        assert caught.value.status == 403 and "admin" in caught.value.detail

    def test_503_is_retried_for_reads(self, server):
        with server.client(retries=2, backoff=0.01) as client:
            sent = counting(client)
            with pytest.raises(ServiceUnavailable) as caught:
                client.policies.predict("lost", np.zeros((1, 5)))  # its weights are gone: 503
        assert isinstance(caught.value, ServerError) and "missing" in caught.value.detail
        assert sent == ["POST /v1/predict"] * 3  # predict has no side effect: tried 1 + 2 times

    def test_503_is_not_retried_for_writes(self, server):
        with server.client(retries=3, backoff=0.01) as client:
            sent = counting(client)
            with pytest.raises(ServiceUnavailable) as caught:  # the broker is unreachable
                client.datasets.collect("CartPole-v1", episodes=1)
        assert "broker" in caught.value.detail
        assert sent == ["POST /v1/datasets/collect"]  # a job row was written: never sent twice

    def test_unreachable_server(self):
        client = Client(f"http://127.0.0.1:{_free_port()}", retries=2, backoff=0.01)
        started = time.monotonic()
        with client, pytest.raises(ConnectionFailed) as caught:
            client.policies.list()
        assert "cannot reach" in str(caught.value) and time.monotonic() - started < 10

    def test_timeout_is_explicit(self, server):
        with server.client(timeout=httpx.Timeout(1e-6), retries=0) as client, pytest.raises(ConnectionFailed):
            client.policies.predict("arm", np.zeros((4000, 5)))


def test_retries_until_a_briefly_down_server_is_back(tmp_path, policies):
    """The API is not up yet when the call starts; the client backs off and gets its answer."""
    server = make_server(tmp_path, policies)
    # doubling from 0.5 s, capped at 1 s here (8 s shipped), so the answer follows the start
    # within a second; 300 retries still wait minutes, for an API that starts slowly
    client = Client(server.url, "admin-test-key", retries=300, backoff=0.5)
    client.transport.max_backoff = 1.0
    results: list = []

    def call_it() -> None:
        try:
            results.append(client.policies.predict("single", np.zeros(4)))
        except BcserveError as exc:
            results.append(exc)

    call = threading.Thread(target=call_it)
    try:
        sent = counting(client)
        call.start()
        time.sleep(1.0)
        assert call.is_alive() and len(sent) >= 2  # refused, retried, still waiting
        server.start()
        call.join(300)
        assert not call.is_alive() and results, "the call did not return once the API was up"
        assert isinstance(results[0], Prediction) and results[0].version == 1, results
    finally:
        server.stop()
        client.close()


class Throttling:
    """A tiny real ASGI app behind uvicorn: answers 429 (Retry-After: 0) ``refusals`` times,
    then 200 with an empty policy list, and records every request it received."""

    def __init__(self, refusals: int) -> None:
        self.refusals, self.seen = refusals, []

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            return
        self.seen.append(f"{scope['method']} {scope['path']}")
        refuse = len(self.seen) <= self.refusals
        body = (b'{"type":"about:blank","title":"Too Many Requests","status":429,"detail":"slow down"}'
                if refuse else b"[]")
        headers = [(b"content-type", b"application/problem+json" if refuse else b"application/json")]
        await send({"type": "http.response.start", "status": 429 if refuse else 200,
                    "headers": headers + ([(b"retry-after", b"0")] if refuse else [])})
        await send({"type": "http.response.body", "body": body})


@pytest.fixture
def throttling():
    import uvicorn

    app = Throttling(refusals=2)
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive(), "uvicorn did not start"
        time.sleep(0.02)
    yield app, f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(10)


class TestRateLimited:
    def test_idempotent_call_waits_out_429_as_retry_after_says(self, throttling):
        app, url = throttling
        started = time.monotonic()
        with Client(url, retries=3, backoff=30.0) as client:  # its own backoff would wait >= 15 s
            assert client.policies.list() == []
        assert app.seen == ["GET /v1/policies"] * 3 and time.monotonic() - started < 10

    def test_write_is_not_retried_on_429(self, throttling):
        app, url = throttling
        with Client(url, retries=3, backoff=0.01) as client, pytest.raises(RateLimited) as caught:
            client.datasets.collect("CartPole-v1", episodes=1)
        assert caught.value.status == 429 and caught.value.detail == "slow down"
        assert app.seen == ["POST /v1/datasets/collect"]


class TestRemotePolicy:
    def test_balances_cartpole_in_a_gymnasium_loop(self, server):
        with server.client(READ) as client:
            policy = RemotePolicy(client, "cartpole", version=1)
            env = gym.make("CartPole-v1")
            obs, _ = env.reset(seed=0)
            total, steps, done = 0.0, 0, False
            while not done:
                obs, reward, terminated, truncated, _ = env.step(int(policy(obs)))
                total, steps, done = total + reward, steps + 1, terminated or truncated
            env.close()
        assert total >= 150, total
        assert policy.requests == steps and policy.last.version == 1

    def test_one_request_per_step_for_a_vector_env(self, server):
        envs = gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1") for _ in range(4)])
        with server.client(READ) as client:
            policy = RemotePolicy(client, "cartpole")
            obs, _ = envs.reset(seed=1)
            for _ in range(20):
                actions = policy(obs)
                assert actions.shape == (4,) and actions.dtype == np.int64
                obs, *_ = envs.step(actions)
        envs.close()
        assert policy.requests == 20 and policy.last.version == 2  # no alias: the latest

    def test_executes_the_chunks_of_an_act_policy(self, server, policies):
        """chunky predicts 4 actions per call and executes 2 (its config) before asking again,
        sending the last observation it saw as the history."""
        act = policies["chunky"]
        observations = np.random.default_rng(8).normal(size=(7, 5)).astype(np.float32)
        with server.client(READ) as client:
            policy = RemotePolicy(client, "chunky")
            actions = [policy(obs) for obs in observations]
            assert policy.requests == 4 and policy.history == 1 and policy.execute_steps == 2
            policy.reset()
            again = policy(observations[3])
        for step, action in enumerate(actions):
            asked = step - step % 2  # the step whose observation the chunk was predicted from
            past = observations[max(asked - 1, 0)]
            chunk = act.predict(observations[asked][None], history=past[None, None]).action_chunks[0]
            np.testing.assert_allclose(action, chunk[step % 2], rtol=1e-5, atol=1e-6)
        fresh = act.predict(observations[3][None], history=observations[3][None, None]).action_chunks[0]
        np.testing.assert_allclose(again, fresh[0], rtol=1e-5, atol=1e-6)  # reset: no history, new chunk
