"""Policies, their immutable versions, aliases and artifacts: parse, call ``app.services``, answer."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Path, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from app.auth import key_name
from app.deps import SessionDep, StoreDep
from app.openapi import binary, problems
from app.schemas.policies import (
    ALIAS,
    AliasChangePublic,
    AliasPublic,
    AliasUpdate,
    PolicyPublic,
    PolicyVersionPublic,
    VersionUpdate,
)
from app.services import policies
from app.services.downloads import Download, reward_download, version_artifact
from app.services.policies import alias_history, get_policy, get_version, set_alias, version_public

router = APIRouter(prefix="/policies", tags=["policies"])


def _file(download: Download) -> Response:
    name = download.filename
    headers = {"Content-Disposition": f'attachment; filename="{name}"'} if name else None
    return Response(download.content, media_type=download.media_type, headers=headers)


@router.get("", response_model=list[PolicyPublic])
def list_policies(session: SessionDep) -> list[dict]:
    return policies.list_policies(session)


@router.get("/{name}", response_model=PolicyPublic)
def get_policy_route(name: str, session: SessionDep) -> dict:
    return policies.policy_public(session, get_policy(session, name))


@router.get("/{name}/versions", response_model=list[PolicyVersionPublic])
def list_versions(name: str, session: SessionDep, store: StoreDep) -> list[dict]:
    return policies.list_versions(session, store, name)


@router.get("/{name}/versions/{version}", response_model=PolicyVersionPublic)
def get_version_route(name: str, version: str, session: SessionDep, store: StoreDep) -> dict:
    """``version`` is a number or an alias."""
    return version_public(session, get_version(session, name, version), store)


@router.patch("/{name}/versions/{version}", response_model=PolicyVersionPublic)
def update_version(name: str, version: str, body: VersionUpdate, session: SessionDep,
                   store: StoreDep) -> dict:
    """Set a version's description and/or tags (the weights and config never change)."""
    changes = body.model_dump(include=body.model_fields_set)
    return policies.update_version(session, store, name=name, version=version, changes=changes)


@router.get("/{name}/aliases/history", response_model=list[AliasChangePublic])
def get_alias_history(name: str, session: SessionDep) -> list:
    """Every alias move, oldest first, with the name of the API key that made it."""
    return alias_history(session, name)


@router.put("/{name}/aliases/{alias}", response_model=AliasPublic)
def put_alias(
    name: str, body: AliasUpdate, session: SessionDep, request: Request, alias: str = Path(pattern=ALIAS)
) -> AliasPublic:
    """Point an alias at a version (promotion, rollback); the next predict call sees it."""
    set_alias(session, name=name, alias=alias, version=body.version, key_name=key_name(request))
    return AliasPublic(policy=name, alias=alias, version=body.version)


@router.delete("/{name}/aliases/{alias}", status_code=204)
def delete_alias(name: str, alias: str, session: SessionDep, request: Request) -> Response:
    set_alias(session, name=name, alias=alias, version=None, key_name=key_name(request))
    return Response(status_code=204)


@router.get(
    "/{name}/versions/{version}/artifact",
    response_class=Response,
    responses=binary("application/octet-stream", "application/json", description="Weights, config or ONNX"),
)
async def get_artifact(
    name: str,
    version: str,
    session: SessionDep,
    request: Request,
    format: Literal["safetensors", "onnx", "config"] = "safetensors",
) -> Response:
    """The weights (safetensors), their JSON config, or an ONNX export of the served policy."""
    row = get_version(session, name, version)
    state = request.app.state
    return _file(await run_in_threadpool(
        version_artifact, store=state.store, policies=state.policy_cache, row=row, format=format
    ))


@router.get(
    "/{name}/versions/{version}/reward",
    response_class=Response,
    responses={
        **binary("application/octet-stream", "application/json", description="Reward weights or spec"),
        **problems(404, s404="Unknown policy or version, or a version without a learned reward"),
    },
)
def get_reward(
    name: str, version: str, session: SessionDep, store: StoreDep,
    format: Literal["safetensors", "json"] = "safetensors",
) -> Response:
    """The version's learned reward (airl, gail): safetensors whose metadata carries the JSON
    spec under ``bcserve_reward_config`` (one file: ``LearnedReward.from_files``), or the spec."""
    return _file(reward_download(store=store, row=get_version(session, name, version), format=format))
