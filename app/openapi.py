"""The error answers /openapi.json documents: problem+json (RFC 9457) on every route, and
file bodies, so that clients and the fuzzing test see what the API really answers.
(``app.docs`` serves the document and hoists the bodies that routes parse themselves.)"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from pydantic import BaseModel

from app.errors import PROBLEM


class ProblemItem(BaseModel):
    loc: list[str | int]
    msg: str
    type: str | None = None


class Problem(BaseModel):
    """An error as RFC 9457 problem details; validation errors list each field."""

    type: str
    title: str
    status: int
    detail: str
    errors: list[ProblemItem] | None = None


WHY = {
    401: "No API key, or one that is not valid",
    403: "The API key may not do this (a read-only key on a write)",
    404: "Something named in the request does not exist",
    409: "The resource is in a state that does not allow this",
    413: "The upload is over BCSERVE_MAX_UPLOAD_MB",
    415: "The Content-Type is not accepted",
    422: "The request is invalid; `errors` names each field",
    500: "An unexpected error; nothing was stored",
    503: "The database, broker or artifact store is unavailable; nothing was stored, retry shortly",
    507: "A volume is full or below BCSERVE_MIN_FREE_MB (the detail names it, with its free space)",
}
V1_PROBLEMS = (401, 403, 404, 422, 500, 503, 507)
"""What every /v1 route may answer besides its success."""


def problems(*statuses: int, **why: str) -> dict[int | str, dict[str, Any]]:
    """``responses=`` entries for problem+json answers; ``why={"404": "..."}`` words one."""
    schema = {"$ref": f"#/components/schemas/{Problem.__name__}"}
    return {
        s: {"description": why.get(f"s{s}", WHY[s]), "content": {PROBLEM: {"schema": schema}}}
        for s in statuses
    }


def binary(*media_types: str, description: str = "The file") -> dict[int | str, dict[str, Any]]:
    """``responses=`` entry for a 200 whose body is a file of one of ``media_types``."""
    schema = {"type": "string", "format": "binary"}
    return {200: {"description": description, "content": {m: {"schema": schema} for m in media_types}}}


def install_problem_schema(app: FastAPI) -> None:
    """Put the Problem schema (which ``problems`` points to) into the document's components."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        schema = build()
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        if Problem.__name__ not in components:
            defs = Problem.model_json_schema(ref_template="#/components/schemas/{model}")
            components.update(defs.pop("$defs", {}))
            components[Problem.__name__] = defs
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
