"""Operations routes, problem+json errors, settings and API keys."""

import pytest

from app.config import Settings
from tests.helpers import assert_problem


class TestOperations:
    def test_healthz(self, client):
        assert client.get("/healthz").json() == {"status": "ok"}

    def test_readyz_checks_database_broker_and_store(self, client):
        body = client.get("/readyz").json()
        assert body["checks"] == {"database": "ok", "broker": "ok", "artifact_store": "ok"}

    def test_readyz_names_the_unreachable_broker(self, app_factory):
        from fastapi.testclient import TestClient

        app = app_factory(broker_url="redis://127.0.0.1:1/0")
        with TestClient(app) as client:
            body = assert_problem(client.get("/readyz"), 503, "broker")
        assert "database" not in body["detail"]

    def test_metrics_count_requests_by_route(self, client):
        client.get("/healthz")
        client.get("/v1/jobs/abc")
        text = client.get("/metrics").text
        assert 'bcserve_http_requests_total{method="GET",route="/healthz",status="200"}' in text
        assert 'route="/v1/jobs/{job_id}",status="404"' in text
        assert "bcserve_http_request_duration_seconds_bucket" in text

    def test_docs_and_openapi(self, client):
        assert client.get("/docs").status_code == 200
        assert "/v1/jobs" in client.get("/openapi.json").json()["paths"]


class TestProblems:
    def test_unknown_route(self, client):
        assert_problem(client.get("/v1/nope"), 404)

    def test_wrong_method(self, client):
        assert_problem(client.delete("/healthz"), 405)

    def test_unknown_job(self, client):
        assert_problem(client.get("/v1/jobs/doesnotexist"), 404, "doesnotexist")

    def test_bad_query_parameter(self, client):
        body = assert_problem(client.get("/v1/jobs?limit=0"), 422, "limit")
        assert body["errors"][0]["loc"] == ["query", "limit"]


class TestSettings:
    def test_refuses_public_bind_without_keys(self):
        with pytest.raises(ValueError, match="without API keys"):
            Settings(host="0.0.0.0", api_keys="")

    def test_public_bind_with_keys(self):
        assert Settings(host="0.0.0.0", api_keys="k1").parsed_api_keys()[0].role == "admin"

    def test_bad_role(self):
        with pytest.raises(ValueError, match="role"):
            Settings(api_keys="k1:root").parsed_api_keys()

    def test_embedded_defaults_live_under_data_dir(self, tmp_path):
        s = Settings(data_dir=tmp_path)
        assert s.database_url.startswith("sqlite:///") and str(tmp_path) in s.database_url
        assert s.broker_url.startswith("sqla+sqlite:///")
        assert s.artifact_url == f"file://{tmp_path / 'artifacts'}"


class TestApiKeys:
    @pytest.fixture
    def keyed(self, app_factory):
        from fastapi.testclient import TestClient

        with TestClient(app_factory(api_keys="adminkey:admin,readkey:read")) as c:
            yield c

    def test_missing_key(self, keyed):
        r = keyed.get("/v1/jobs")
        assert_problem(r, 401, "Bearer")
        assert r.headers["www-authenticate"] == "Bearer"

    def test_wrong_key(self, keyed):
        assert_problem(keyed.get("/v1/jobs", headers={"Authorization": "Bearer nope"}), 401)

    def test_read_key_reads(self, keyed):
        r = keyed.get("/v1/jobs", headers={"Authorization": "Bearer readkey"})
        assert r.status_code == 200

    def test_read_key_cannot_write(self, keyed):
        r = keyed.post("/v1/jobs/x/cancel", headers={"Authorization": "Bearer readkey"})
        assert_problem(r, 403, "read-only")

    def test_admin_key_writes(self, keyed):
        r = keyed.post("/v1/jobs/x/cancel", headers={"Authorization": "Bearer adminkey"})
        assert_problem(r, 404)  # past auth: the job does not exist

    def test_predict_needs_a_key_and_read_keys_may_predict(self, keyed):
        """POST /v1/predict skips FastAPI's routing (PredictShortcut): the same auth applies."""
        from app.auth import hash_key
        from app.db.models import ApiKeyRow

        ask = {"policy": "nope", "observation": [0.0]}
        missing = keyed.post("/v1/predict", json=ask)
        assert_problem(missing, 401, "Bearer")
        assert missing.headers["www-authenticate"] == "Bearer"
        assert_problem(keyed.post("/v1/predict", json=ask, headers={"Authorization": "Bearer nope"}), 401)
        with keyed.app.state.sessionmaker.begin() as session:
            session.add(ApiKeyRow(key_sha256=hash_key("dbread"), role="read", name="ci"))
        for key in ("readkey", "adminkey", "dbread"):  # past auth: the policy does not exist
            answer = keyed.post("/v1/predict", json=ask, headers={"Authorization": f"Bearer {key}"})
            assert_problem(answer, 404)
        bad = keyed.post("/v1/predict", content=b"{", headers={"Authorization": "Bearer readkey",
                                                               "Content-Type": "application/json"})
        assert_problem(bad, 422)
        scraped = keyed.get("/metrics").text
        assert 'bcserve_http_requests_total{method="POST",route="/v1/predict",status="401"} 2.0' in scraped
        assert 'bcserve_http_requests_total{method="POST",route="/v1/predict",status="404"} 3.0' in scraped

    def test_health_needs_no_key(self, keyed):
        assert keyed.get("/healthz").status_code == 200

    def test_hashed_database_key(self, keyed):
        from app.auth import hash_key
        from app.db.models import ApiKeyRow

        with keyed.app.state.sessionmaker.begin() as session:
            session.add(ApiKeyRow(key_sha256=hash_key("dbkey"), role="read", name="ci"))
        assert keyed.get("/v1/jobs", headers={"Authorization": "Bearer dbkey"}).status_code == 200


class TestKeysCommand:
    def test_added_key_authenticates_and_is_stored_hashed(self, app_factory, database_url, tmp_path):
        import subprocess
        import sys

        from fastapi.testclient import TestClient

        env = {"BCSERVE_DATABASE_URL": database_url, "BCSERVE_DATA_DIR": str(tmp_path / "var"),
               "PATH": "/usr/bin:/bin"}
        out = subprocess.run([sys.executable, "-m", "app.cli", "keys", "add", "ci", "--role", "read"],
                             env=env, capture_output=True, text=True, check=True)
        key = out.stdout.strip()
        from sqlalchemy import create_engine, text

        engine = create_engine(database_url)
        try:
            with engine.connect() as conn:
                stored = [r[0] for r in conn.execute(text("SELECT key_sha256 FROM api_keys"))]
                assert key not in stored
                from app.auth import hash_key

                assert hash_key(key) in stored
            app = app_factory(api_keys="adminkey:admin")
            with TestClient(app) as client:
                ok = client.get("/v1/jobs", headers={"Authorization": f"Bearer {key}"})
                assert ok.status_code == 200
                denied = client.post("/v1/jobs/x/cancel", headers={"Authorization": f"Bearer {key}"})
                assert denied.status_code == 403
        finally:
            with engine.begin() as conn:
                conn.execute(text("DELETE FROM api_keys"))
            engine.dispose()


class TestSchemaCheck:
    def test_api_refuses_to_start_on_an_unmigrated_database(self, tmp_path):
        from fastapi.testclient import TestClient

        from app.main import create_app

        app = create_app(Settings(data_dir=tmp_path, database_url=f"sqlite:///{tmp_path / 'empty.db'}"))
        with pytest.raises(RuntimeError, match="bcserve migrate"), TestClient(app):
            pass
        app.state.engine.dispose()

    def test_readyz_reports_a_schema_behind_the_code(self, client):
        from sqlalchemy import text

        with client.app.state.sessionmaker.begin() as session:
            session.execute(text("UPDATE alembic_version SET version_num = 'old'"))
        assert_problem(client.get("/readyz"), 503, "database", "bcserve migrate")
