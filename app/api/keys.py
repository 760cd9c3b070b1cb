"""API keys kept (hashed) in the database: create, list, revoke. Admin keys only."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path
from fastapi.responses import Response
from sqlalchemy import select

from app.auth import create_key, require_admin
from app.db.models import ApiKeyRow
from app.deps import SessionDep
from app.errors import NotFound
from app.schemas.keys import ApiKeyCreate, ApiKeyCreated, ApiKeyPublic

router = APIRouter(prefix="/keys", tags=["keys"], dependencies=[Depends(require_admin)])


@router.post("", status_code=201, response_model=ApiKeyCreated)
def create_key_route(body: ApiKeyCreate, session: SessionDep) -> ApiKeyCreated:
    """A new key; the answer is the only place it is ever shown."""
    row, key = create_key(session, name=body.name, role=body.role)
    return ApiKeyCreated(**ApiKeyPublic.model_validate(row).model_dump(), key=key)


@router.get("", response_model=list[ApiKeyPublic])
def list_keys(session: SessionDep) -> list[ApiKeyRow]:
    return list(session.scalars(select(ApiKeyRow).order_by(ApiKeyRow.id)))


@router.delete("/{key_id}", status_code=204)
def revoke_key(key_id: Annotated[int, Path(ge=1, le=2**63 - 1)], session: SessionDep) -> Response:
    row = session.get(ApiKeyRow, key_id)
    if row is None:
        raise NotFound(f"API key {key_id} does not exist")
    session.delete(row)
    return Response(status_code=204)
