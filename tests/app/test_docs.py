"""/docs, /redoc and the OpenAPI document: local assets only, bearer auth, predict examples."""

from __future__ import annotations

import re

import pytest
from fastapi.testclient import TestClient

from app.schemas.policies import PredictRequest
from learning.algos.registry import ALGORITHMS
from learning.models.registry import FAMILIES

ASSET = re.compile(r"""(?:src|href)=["']([^"']+)["']""")


@pytest.fixture
def keyed(app_factory):
    with TestClient(app_factory(api_keys="adminkey:admin,readkey:read")) as c:
        yield c


class TestDocsPages:
    @pytest.mark.parametrize("page", ["/docs", "/redoc"])
    def test_every_asset_is_served_by_bcserve(self, client, page):
        html = client.get(page).text
        assets = ASSET.findall(html)
        assert assets and all(a.startswith("/") and not a.startswith("//") for a in assets), assets
        assert "cdn." not in html and "fonts.googleapis" not in html and "tiangolo" not in html
        for asset in assets:
            response = client.get(asset)
            assert response.status_code == 200, asset
            assert len(response.content) > 100, asset

    def test_vendored_assets_carry_their_licences(self, client):
        licences = ("swagger-ui-dist-5.36.0/LICENSE", "swagger-ui-dist-5.36.0/NOTICE", "redoc-2.5.4/LICENSE")
        for path in licences:
            assert client.get(f"/static/vendor/{path}").status_code == 200

    def test_favicon(self, client):
        response = client.get("/favicon.ico")
        assert response.status_code == 200 and b"<svg" in response.content


class TestOpenAPI:
    def test_no_security_scheme_without_keys(self, client):
        schema = client.get("/openapi.json").json()
        assert "securitySchemes" not in schema.get("components", {})
        assert "security" not in schema["paths"]["/v1/predict"]["post"]

    def test_bearer_scheme_on_keyed_routes_only(self, keyed):
        schema = keyed.get("/openapi.json").json()
        bearer = schema["components"]["securitySchemes"]["bearer"]
        assert (bearer["type"], bearer["scheme"]) == ("http", "bearer")
        assert schema["paths"]["/v1/predict"]["post"]["security"] == [{"bearer": []}]
        assert schema["paths"]["/v1/datasets"]["get"]["security"] == [{"bearer": []}]
        assert "security" not in schema["paths"]["/healthz"]["get"]

    def test_predict_examples_are_valid_requests(self, client):
        body = client.get("/openapi.json").json()["paths"]["/v1/predict"]["post"]["requestBody"]
        examples = body["content"]["application/json"]["examples"]
        assert len(examples) >= 2
        for example in examples.values():
            PredictRequest.model_validate(example["value"])
        # What "Try it out" sends: the first example, answered by the real route.
        first = next(iter(examples.values()))["value"]
        response = client.post("/v1/predict", json=first)
        assert response.status_code == 404 and first["policy"] in response.json()["detail"]

    def test_training_config_is_typed_per_family_with_examples(self, client):
        schema = client.get("/openapi.json").json()
        config = schema["components"]["schemas"]["TrainingJobCreate"]["properties"]["config"]
        variants = [schema["components"]["schemas"][v["$ref"].rsplit("/", 1)[1]] for v in config["oneOf"]]
        assert [v["properties"]["policy_type"]["const"] for v in variants] == list(FAMILIES)
        gmm = schema["components"]["schemas"]["GmmTrainConfig"]["properties"]["num_modes"]
        assert gmm["minimum"] == 1 and gmm["default"] == 3 and "Mixture components" in gmm["description"]
        body = schema["paths"]["/v1/training-jobs"]["post"]["requestBody"]["content"]["application/json"]
        examples = list(body["examples"].values())
        assert {e["value"].get("config", {}).get("policy_type") for e in examples} >= set(FAMILIES)
        assert {e["value"].get("algorithm", "bc") for e in examples} == set(ALGORITHMS)
        # What "Try it out" sends: each example passes validation and stops at the unknown dataset or reward.
        for example in examples:
            response = client.post("/v1/training-jobs", json=example["value"])
            assert response.status_code == 404, (example, response.text)

    def test_document_has_no_inline_defs(self, client):
        """ReDoc cannot resolve an inline ``$defs`` (it showed "Something went wrong")."""
        text = client.get("/openapi.json").text
        assert "$defs" not in text
        schema = client.get("/openapi.json").json()
        assert "EpisodeIn" in schema["components"]["schemas"]
