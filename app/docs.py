"""/docs (Swagger UI) and /redoc, served entirely by bcserve: no CDN, no request off the machine.

The assets are vendored, at pinned versions with their licences, under
``app/static/vendor/`` (see its README). Every route that needs a key declares the bearer
scheme (``app.auth.BEARER``), so with API keys on Swagger UI shows "Authorize"; without keys
the scheme is left out of the document.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel

STATIC_DIR = Path(__file__).parent / "static"
SWAGGER_UI = "/static/vendor/swagger-ui-dist-5.36.0"
REDOC = "/static/vendor/redoc-2.5.4"
FAVICON = "/static/favicon.svg"


def body_schema(model: type[BaseModel]) -> dict[str, Any]:
    """JSON schema of a body a route parses itself, for ``openapi_extra``.

    Nested models point into ``components/schemas``, where ``install_docs`` moves them:
    an inline ``$defs`` breaks ReDoc ("Invalid reference token: $defs").
    """
    return model.model_json_schema(ref_template="#/components/schemas/{model}")


def install_docs(app: FastAPI) -> None:
    """Mount ``/static`` and add ``/docs``, ``/redoc`` and ``/favicon.ico``.

    Create the app with ``docs_url=None, redoc_url=None`` (FastAPI's own pages load from a CDN).
    """
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/docs", include_in_schema=False)
    def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} - API docs",
            swagger_js_url=f"{SWAGGER_UI}/swagger-ui-bundle.js",
            swagger_css_url=f"{SWAGGER_UI}/swagger-ui.css",
            swagger_favicon_url=FAVICON,
            # validatorUrl: no badge fetched from the public validator service.
            swagger_ui_parameters={"persistAuthorization": True, "validatorUrl": None,
                                   "tryItOutEnabled": True},
        )

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return get_redoc_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} - API reference",
            redoc_js_url=f"{REDOC}/redoc.standalone.js",
            redoc_favicon_url=FAVICON,
            with_google_fonts=False,
        )

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon() -> FileResponse:
        return FileResponse(STATIC_DIR / "favicon.svg", media_type="image/svg+xml")

    build = app.openapi

    def openapi() -> dict[str, Any]:
        """FastAPI's document, nested body models hoisted; without API keys, no bearer scheme."""
        if app.openapi_schema is None:
            schema = build()  # the cached document itself, changed in place once
            _hoist_defs(schema)
            if not app.state.auth_enabled:
                _drop_security(schema)
        return build()

    app.openapi = openapi  # type: ignore[method-assign]


def _hoist_defs(schema: dict[str, Any]) -> None:
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    for operations in schema["paths"].values():
        for operation in operations.values():
            for media in operation.get("requestBody", {}).get("content", {}).values():
                for name, definition in media.get("schema", {}).pop("$defs", {}).items():
                    components.setdefault(name, definition)


def _drop_security(schema: dict[str, Any]) -> None:
    schema.get("components", {}).pop("securitySchemes", None)
    for operations in schema["paths"].values():
        for operation in operations.values():
            operation.pop("security", None)
