"""Policies, their immutable versions, aliases and artifacts."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Path, Request
from fastapi.responses import Response
from sqlalchemy import func, select
from starlette.concurrency import run_in_threadpool

from app.auth import key_name
from app.db.models import Policy, PolicyAlias, PolicyVersion
from app.deps import SessionDep, StoreDep
from app.errors import InvalidInput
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
from app.services.policies import alias_history, get_policy, get_version, set_alias, version_public
from app.services.rewards import require_reward, with_config
from learning.serving.export import to_onnx

router = APIRouter(prefix="/policies", tags=["policies"])


def _public(session, policy: Policy) -> PolicyPublic:  # type: ignore[no-untyped-def]
    latest = session.scalar(
        select(func.max(PolicyVersion.version)).where(PolicyVersion.policy_name == policy.name)
    )
    aliases = session.scalars(select(PolicyAlias).where(PolicyAlias.policy_name == policy.name))
    return PolicyPublic(
        name=policy.name, latest_version=latest, aliases={a.alias: a.version for a in aliases}
    )


@router.get("", response_model=list[PolicyPublic])
def list_policies(session: SessionDep) -> list[PolicyPublic]:
    return [_public(session, p) for p in session.scalars(select(Policy).order_by(Policy.name))]


@router.get("/{name}", response_model=PolicyPublic)
def get_policy_route(name: str, session: SessionDep) -> PolicyPublic:
    return _public(session, get_policy(session, name))


@router.get("/{name}/versions", response_model=list[PolicyVersionPublic])
def list_versions(name: str, session: SessionDep, store: StoreDep) -> list[dict]:
    get_policy(session, name)
    rows = session.scalars(
        select(PolicyVersion).where(PolicyVersion.policy_name == name).order_by(PolicyVersion.version)
    )
    return [version_public(session, v, store) for v in rows]


@router.get("/{name}/versions/{version}", response_model=PolicyVersionPublic)
def get_version_route(name: str, version: str, session: SessionDep, store: StoreDep) -> dict:
    """``version`` is a number or an alias."""
    return version_public(session, get_version(session, name, version), store)


@router.patch("/{name}/versions/{version}", response_model=PolicyVersionPublic)
def update_version(name: str, version: str, body: VersionUpdate, session: SessionDep,
                   store: StoreDep) -> dict:
    """Set a version's description and/or tags (the weights and config never change)."""
    row = get_version(session, name, version)
    if "description" in body.model_fields_set:
        row.description = body.description
    if "tags" in body.model_fields_set:
        row.tags = body.tags or {}
    session.flush()
    return version_public(session, row, store)


@router.get("/{name}/aliases/history", response_model=list[AliasChangePublic])
def get_alias_history(name: str, session: SessionDep) -> list:
    """Every alias move, oldest first, with the name of the API key that made it."""
    return alias_history(session, name)


@router.put("/{name}/aliases/{alias}", response_model=AliasPublic)
def put_alias(
    name: str, body: AliasUpdate, session: SessionDep, request: Request, alias: str = Path(pattern=ALIAS)
) -> AliasPublic:
    """Point an alias at a version (promotion, rollback); the next predict call sees it."""
    get_version(session, name, body.version)
    set_alias(session, name=name, alias=alias, version=body.version, key_name=key_name(request))
    return AliasPublic(policy=name, alias=alias, version=body.version)


@router.delete("/{name}/aliases/{alias}", status_code=204)
def delete_alias(name: str, alias: str, session: SessionDep, request: Request) -> Response:
    get_policy(session, name)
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
    store = request.app.state.store
    filename = f"{name}-v{row.version}"
    if format == "config":
        return Response(store.read_bytes(row.config_sha256), media_type="application/json")
    if format == "safetensors":
        return Response(
            store.read_bytes(row.weights_sha256),
            media_type="application/octet-stream",
            headers={"Content-Disposition": f'attachment; filename="{filename}.safetensors"'},
        )
    policy = request.app.state.policy_cache.get(row)
    if not policy.model.exports_onnx:
        problem = f"policy_type {policy.spec.policy_type} is offered as safetensors only (no ONNX export)"
        raise InvalidInput(problem, errors=[{"loc": ["query", "format"], "msg": problem}])
    onnx_bytes = await run_in_threadpool(to_onnx, policy)
    return Response(
        onnx_bytes,
        media_type="application/octet-stream",
        headers={"Content-Disposition": f'attachment; filename="{filename}.onnx"'},
    )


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
    row = get_version(session, name, version)
    require_reward(row)
    assert row.reward_weights_sha256 and row.reward_config_sha256
    config = store.read_bytes(row.reward_config_sha256)
    if format == "json":
        return Response(config, media_type="application/json")
    return Response(
        with_config(store.read_bytes(row.reward_weights_sha256), config.decode()),
        media_type="application/octet-stream",
        headers={"Content-Disposition": f'attachment; filename="{name}-v{row.version}-reward.safetensors"'},
    )
