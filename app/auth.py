"""Bearer API keys: admin keys may write, read-only keys may read and predict."""

from __future__ import annotations

import hashlib
import hmac

from fastapi import Request
from sqlalchemy import select

from app.db.models import ApiKeyRow
from app.errors import Forbidden, Unauthorized

READ_ONLY_WRITES = {("POST", "/v1/predict")}


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def _role_of(request: Request, key: str) -> str | None:
    for configured in request.app.state.settings.parsed_api_keys():
        if hmac.compare_digest(configured.key.encode(), key.encode()):
            return configured.role
    with request.app.state.sessionmaker() as session:
        row = session.scalar(select(ApiKeyRow).where(ApiKeyRow.key_sha256 == hash_key(key)))
        return row.role if row else None


def auth_enabled(request: Request) -> bool:
    return request.app.state.auth_enabled


def require_key(request: Request) -> None:
    """Router dependency for /v1: no-op without keys configured."""
    if not auth_enabled(request):
        return
    header = request.headers.get("authorization", "")
    scheme, _, key = header.partition(" ")
    if scheme.lower() != "bearer" or not key.strip():
        raise Unauthorized("send 'Authorization: Bearer <key>'")
    role = _role_of(request, key.strip())
    if role is None:
        raise Unauthorized("the API key is not valid")
    is_read = request.method in ("GET", "HEAD", "OPTIONS")
    if role != "admin" and not is_read and (request.method, request.url.path) not in READ_ONLY_WRITES:
        raise Forbidden("this API key is read-only; this route needs an admin key")
