"""Bearer API keys: admin keys may write, read-only keys may read and predict."""

from __future__ import annotations

import hashlib
import hmac
import secrets
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from app.db.models import ApiKeyRow
from app.errors import Forbidden, Unauthorized

BEARER = HTTPBearer(
    auto_error=False,
    scheme_name="bearer",
    description="An API key from BCSERVE_API_KEYS or `bcserve keys add`: "
    "read-only keys may read and predict, admin keys may also write.",
)
"""Declares the bearer scheme in OpenAPI on every route that needs a key (the docs' Authorize)."""
BearerDep = Annotated[HTTPAuthorizationCredentials | None, Depends(BEARER)]


READ_ONLY_WRITES = {
    ("POST", "/v1/predict"),
    ("POST", "/v1/rewards"),
    ("POST", "/v2/models/{name}/infer"),
    ("POST", "/v2/models/{name}/versions/{version}/infer"),
}
"""The writes read keys may make: predict and reward scoring (templates of the paths
``_is_inference`` matches)."""


def _is_inference(method: str, path: str) -> bool:
    """Predict calls, which read keys may make: /v1/predict, /v1/rewards and the OIP's .../infer."""
    oip_infer = path.startswith("/v2/models/") and path.endswith("/infer")
    return method == "POST" and (path in ("/v1/predict", "/v1/rewards") or oip_infer)


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def create_key(session: Session, *, name: str | None, role: str) -> tuple[ApiKeyRow, str]:
    """A new key and its row; only the key's sha256 is stored, so it is shown once."""
    key = "bcs_" + secrets.token_urlsafe(24)
    row = ApiKeyRow(key_sha256=hash_key(key), role=role, name=name)
    session.add(row)
    session.flush()
    return row, key


def _configured(request: Request, key: str) -> tuple[str, str] | None:
    """(role, name) of a key from ``BCSERVE_API_KEYS``: named ``BCSERVE_API_KEYS[i]``."""
    for i, configured in enumerate(request.app.state.settings.parsed_api_keys()):
        if hmac.compare_digest(configured.key.encode(), key.encode()):
            return configured.role, f"BCSERVE_API_KEYS[{i}]"
    return None


def _stored(request: Request, key: str) -> tuple[str, str] | None:
    """(role, name) of a key created through /v1/keys, read on every request (revocable)."""
    with request.app.state.read_sessionmaker() as session:
        row = session.scalar(select(ApiKeyRow).where(ApiKeyRow.key_sha256 == hash_key(key)))
        return (row.role, row.name or f"key {row.id}") if row else None


def key_name(request: Request) -> str | None:
    """The name of the API key this request was authorised with; None without auth."""
    return getattr(request.state, "key_name", None)


def auth_enabled(request: Request) -> bool:
    return request.app.state.auth_enabled


async def require_key(request: Request, _declared: BearerDep = None) -> None:
    """Router dependency for /v1 and /v2: no-op without keys configured.

    Async, so a request with no key to look up in the database (auth off, or a configured
    key) takes no threadpool hop: on the predict path that hop cost more than the forward."""
    if not auth_enabled(request):
        return
    header = request.headers.get("authorization", "")
    scheme, _, key = header.partition(" ")
    if scheme.lower() != "bearer" or not key.strip():
        raise Unauthorized("send 'Authorization: Bearer <key>'")
    identity = _configured(request, key.strip()) or await run_in_threadpool(_stored, request, key.strip())
    if identity is None:
        raise Unauthorized("the API key is not valid")
    role, request.state.key_name = identity
    request.state.role = role
    is_read = request.method in ("GET", "HEAD", "OPTIONS")
    if role != "admin" and not is_read and not _is_inference(request.method, request.url.path):
        raise Forbidden("this API key is read-only; this route needs an admin key")


def require_admin(request: Request) -> None:
    """Route dependency (after ``require_key``) for what only admin keys may even read."""
    if auth_enabled(request) and request.state.role != "admin":
        raise Forbidden("this route needs an admin key")
