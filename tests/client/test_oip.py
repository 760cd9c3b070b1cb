"""The Open Inference Protocol (/v2) driven by Triton's own HTTP client, and bad tensors -> 400."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
import tritonclient.http as triton
from tritonclient.utils import InferenceServerException

from tests.client.conftest import ADMIN, READ, seen

AUTH = {"Authorization": f"Bearer {READ}"}  # read keys may infer


@pytest.fixture(scope="module")
def triton_client(server):
    client = triton.InferenceServerClient(url=server.url.removeprefix("http://"))
    yield client
    client.close()


def infer(client, model: str, obs: np.ndarray, *, binary: bool, version: str = "", outputs=None):
    tensor = triton.InferInput("observations", list(obs.shape), "FP32")
    tensor.set_data_from_numpy(obs, binary_data=binary)
    requested = [triton.InferRequestedOutput(name, binary_data=binary) for name in outputs or []]
    return client.infer(model, [tensor], model_version=version, outputs=requested or None,
                        request_id="req-7", headers=dict(AUTH))  # tritonclient writes into it


class TestHealthAndMetadata:
    def test_server(self, triton_client):
        assert triton_client.is_server_live() and triton_client.is_server_ready()
        meta = triton_client.get_server_metadata(headers=AUTH)
        assert meta["name"] == "bcserve" and "binary_tensor_data" in meta["extensions"]

    def test_models(self, triton_client):
        assert triton_client.is_model_ready("cartpole", headers=AUTH)
        assert triton_client.is_model_ready("cartpole", "2", headers=AUTH)
        assert not triton_client.is_model_ready("cartpole", "9", headers=AUTH)
        assert not triton_client.is_model_ready("nosuch", headers=AUTH)
        meta = triton_client.get_model_metadata("cartpole", headers=AUTH)
        assert meta["versions"] == ["1", "2"]
        assert meta["inputs"] == [{"name": "observations", "datatype": "FP32", "shape": [-1, 4]}]
        assert {o["name"]: o["datatype"] for o in meta["outputs"]} == {
            "actions": "INT64", "probabilities": "FP32", "entropy": "FP32", "agreement": "FP32"}
        arm = triton_client.get_model_metadata("arm", "1", headers=AUTH)
        assert arm["versions"] == ["1"] and {o["name"] for o in arm["outputs"]} == {"actions", "std"}

    def test_unknown_model_is_404(self, triton_client):
        with pytest.raises(InferenceServerException) as caught:
            triton_client.get_model_metadata("nosuch", headers=AUTH)
        assert caught.value.status() == "404" and "nosuch" in caught.value.message()


def test_openapi_documents_every_v2_route(server):
    paths = httpx.get(f"{server.url}/openapi.json").json()["paths"]
    v2 = {path: ops for path, ops in paths.items() if path.startswith("/v2")}
    assert len(v2) == 9, sorted(v2)
    for path, ops in v2.items():
        for op in ops.values():
            assert "$ref" in str(op["responses"]["200"]["content"]["application/json"]["schema"]), path
    infer = paths["/v2/models/{name}/infer"]["post"]
    assert set(infer["requestBody"]["content"]) == {"application/json", "application/octet-stream"}
    assert "400" in infer["responses"] and "404" in infer["responses"]


class TestInfer:
    @pytest.mark.parametrize("binary", [False, True], ids=["json", "binary"])
    def test_same_numbers_as_v1_predict(self, server, triton_client, binary):
        obs = np.random.default_rng(5).normal(size=(7, 5)).astype(np.float32)
        result = infer(triton_client, "arm", obs, binary=binary, outputs=["actions", "std"])
        with server.client(READ) as client:
            expected = client.policies.predict("arm", obs)
        response = result.get_response()
        assert response["id"] == "req-7" and response["model_version"] == "1"
        np.testing.assert_array_equal(result.as_numpy("actions"), expected.actions)
        np.testing.assert_array_equal(result.as_numpy("std"), expected.std)
        assert result.as_numpy("actions").dtype == np.float32

    @pytest.mark.parametrize("binary", [False, True], ids=["json", "binary"])
    def test_discrete_outputs_and_alias(self, server, triton_client, binary):
        obs = np.random.default_rng(6).normal(size=(9, 4)).astype(np.float32) * 0.1
        with server.client() as client:
            client.policies.set_alias("cartpole", "production", 1)
            seen(lambda: client.policies.get("cartpole").aliases.get("production") == 1)
            try:
                default = infer(triton_client, "cartpole", obs, binary=binary)  # all outputs
                staged = infer(triton_client, "cartpole", obs, binary=binary, version="production")
                expected = client.policies.predict("cartpole", obs, return_uncertainty=True)
            finally:
                client.policies.delete_alias("cartpole", "production")
        for result in (default, staged):
            assert result.get_response()["model_version"] == "1" == str(expected.version)
            np.testing.assert_array_equal(result.as_numpy("actions"), expected.actions)
            np.testing.assert_array_equal(result.as_numpy("probabilities"), expected.probabilities)
            np.testing.assert_array_equal(result.as_numpy("agreement"), expected.agreement)
        assert default.as_numpy("actions").dtype == np.int64

    def test_large_binary_batch(self, triton_client, policies):
        obs = np.random.default_rng(7).normal(size=(1024, 5)).astype(np.float32)
        result = infer(triton_client, "arm", obs, binary=True, version="1")
        np.testing.assert_allclose(result.as_numpy("actions"), policies["arm"].predict(obs).actions,
                                   rtol=1e-5, atol=1e-6)

    def test_unknown_version_is_404(self, triton_client):
        with pytest.raises(InferenceServerException) as caught:
            infer(triton_client, "arm", np.zeros((1, 5), np.float32), binary=True, version="7")
        assert caught.value.status() == "404"

    def test_auth(self, server):
        body = {"inputs": [{"name": "observations", "shape": [1, 5], "datatype": "FP32", "data": [0] * 5}]}
        anonymous = httpx.post(f"{server.url}/v2/models/arm/infer", json=body)
        assert anonymous.status_code == 401 and "Bearer" in anonymous.json()["error"]
        assert httpx.get(f"{server.url}/v2/health/ready").status_code == 200  # probes need no key


def post(server, body: bytes, header_length: int | str | None = None, model: str = "arm") -> httpx.Response:
    headers = {"Authorization": f"Bearer {ADMIN}"}
    if header_length is not None:
        headers["Inference-Header-Content-Length"] = str(header_length)
    return httpx.post(f"{server.url}/v2/models/{model}/infer", content=body, headers=headers)


def tensor(**overrides) -> dict:
    return {"name": "observations", "shape": [2, 5], "datatype": "FP32", "data": [0.5] * 10, **overrides}


def request(*inputs, **extra) -> bytes:
    return json.dumps({"inputs": list(inputs), **extra}).encode()


BINARY_HEADER = request(tensor(data=None, parameters={"binary_data_size": 40}))
BAD = {
    "malformed JSON": (b'{"inputs": [', None, "not valid JSON"),
    "no inputs": (request(), None, "inputs"),
    "wrong datatype": (request(tensor(datatype="INT32", data=[1] * 10)), None, "FP32"),
    "unknown datatype": (request(tensor(datatype="STRING")), None, "STRING"),
    "wrong shape": (request(tensor(shape=[2, 4], data=[0.5] * 8)), None, "(batch, 5)"),
    "data shorter than shape": (request(tensor(data=[0.5] * 9)), None, "9 values"),
    "ragged data": (request(tensor(data=[[0.5] * 5, [0.5] * 4])), None, "regular list"),
    "strings as numbers": (request(tensor(data=["a"] * 10)), None, "numbers"),
    "negative dimension": (request(tensor(shape=[-2, 5])), None, "negative"),
    "no data": (request(tensor(data=None)), None, "neither"),
    "unknown input": (request(tensor(), tensor(name="extra")), None, "unknown input"),
    "unknown output": (request(tensor(), outputs=[{"name": "value"}]), None, "'value'"),
    "goals to a policy without goals": (request(tensor(), tensor(name="goals")), None, "goal"),
    "header length not a number": (BINARY_HEADER + bytes(40), "ten", "integer"),
    "header length past the body": (BINARY_HEADER + bytes(40), 10_000, "outside"),
    "header length inside the JSON": (BINARY_HEADER + bytes(40), 12, "not valid JSON"),
    "binary data too short": (BINARY_HEADER + bytes(20), len(BINARY_HEADER), "ends after"),
    "binary data too long": (BINARY_HEADER + bytes(48), len(BINARY_HEADER), "follow"),
    "binary size not the shape's": (request(tensor(data=None, parameters={"binary_data_size": 12}))
                                    + bytes(12), len(request(tensor(data=None, parameters={
                                        "binary_data_size": 12}))), "not 10 x 4"),
    "NaN in binary data": (BINARY_HEADER + np.full(10, np.nan, np.float32).tobytes(), len(BINARY_HEADER),
                           "NaN"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_tensors_are_400_with_the_reason(server, case):
    body, header_length, fragment = BAD[case]
    r = post(server, body, header_length)
    assert r.status_code == 400, (r.status_code, r.text)
    assert fragment.lower() in r.json()["error"].lower(), r.json()


def test_infer_is_counted_like_v1_predict(server, triton_client):
    """OIP calls show in the same prediction metrics as /v1/predict: by policy and version."""
    from prometheus_client.parser import text_string_to_metric_families

    def scrape() -> dict:
        text = httpx.get(f"{server.url}/metrics").text
        return {(s.name, tuple(sorted(s.labels.items()))): s.value
                for family in text_string_to_metric_families(text) for s in family.samples}

    labels = (("policy", "single"), ("version", "1"))
    counted = [("bcserve_predictions_total", labels), ("bcserve_predicted_observations_total", labels),
               ("bcserve_predict_duration_seconds_count", (("policy", "single"),))]
    before = scrape()
    obs = np.zeros((3, 4), np.float32)
    infer(triton_client, "single", obs, binary=False)
    infer(triton_client, "single", obs, binary=True, version="1")
    after = scrape()
    assert [after[k] - before.get(k, 0.0) for k in counted] == [2, 6, 2]
    assert after[("bcserve_policy_cache_policies", ())] >= 1
