"""The dashboard's pages and assets as HTTP resources (the browser tests drive them)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import app.dashboard

HERE = Path(app.dashboard.__file__).parent
PAGES = ["/ui/datasets", "/ui/datasets/abc", "/ui/jobs", "/ui/jobs/abc", "/ui/policies", "/ui/policies/p",
         "/ui/envs"]


class TestPages:
    def test_root_leads_to_the_dashboard(self, client):
        r = client.get("/", follow_redirects=False)
        assert r.status_code == 307 and r.headers["location"] == "/ui/jobs"

    @pytest.mark.parametrize("path", PAGES)
    def test_pages_are_html_that_may_load_only_this_server(self, client, path):
        r = client.get(path)
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        csp = r.headers["content-security-policy"]
        assert "default-src 'self'" in csp and "connect-src 'self'" in csp
        assert '<script type="module" src="/ui/static/app.js">' in r.text

    def test_pages_hold_no_data_so_they_open_without_a_key(self, app_factory):
        from fastapi.testclient import TestClient

        with TestClient(app_factory(api_keys="k:admin")) as c:
            page = c.get("/ui/jobs")
            assert page.status_code == 200 and 'data-auth="on"' in page.text
            assert c.get("/v1/jobs").status_code == 401  # the data still needs the key

    def test_page_escapes_what_it_echoes(self, client):
        r = client.get("/ui/policies/%3Cscript%3Ealert(1)")
        assert "<script>alert(1)" not in r.text and "&lt;script&gt;" in r.text


class TestAssets:
    @pytest.mark.parametrize(("name", "kind"), [("app.js", "javascript"), ("style.css", "text/css"),
                                                ("favicon.svg", "image/svg+xml")])
    def test_served_from_the_package(self, client, name, kind):
        r = client.get(f"/ui/static/{name}")
        assert r.status_code == 200 and kind in r.headers["content-type"]

    def test_missing_asset_is_a_404(self, client):
        assert client.get("/ui/static/nope.js").status_code == 404

    def test_nothing_refers_to_another_origin(self):
        """Every asset is shipped: no URL in the templates or scripts points off this server."""
        for path in [*HERE.glob("templates/*.html"), *HERE.glob("static/*")]:
            urls = re.findall(r"(?:https?:)?//[\w.-]+\.[a-z]{2,}[^\s\"')]*", path.read_text())
            assert [u for u in urls if u != "http://www.w3.org/2000/svg"] == [], path.name

    def test_module_imports_resolve(self):
        """Each ``import ... from "./x.js"`` names a shipped file (no build step to catch it)."""
        for script in HERE.glob("static/*.js"):
            for name in re.findall(r"""from "\./([\w.]+)"|import\("\./([\w.]+)"\)""", script.read_text()):
                assert (HERE / "static" / (name[0] or name[1])).exists(), (script.name, name)
