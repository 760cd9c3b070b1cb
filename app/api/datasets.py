"""Datasets: upload (multipart or JSON), list, get, download, delete."""

from __future__ import annotations

import json
import re
from typing import Any

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import FileResponse, Response
from pydantic import ValidationError
from sqlalchemy import func, select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from app.db.models import Dataset
from app.deps import Limit, Offset, SessionDep, SettingsDep, StoreDep, require_space
from app.docs import body_schema
from app.errors import InvalidInput, Unavailable, UnsupportedMediaType
from app.openapi import binary, problems
from app.schemas.datasets import DatasetCreate, DatasetDeleted, DatasetPublic, DatasetsPublic
from app.services import datasets as service
from app.storage import ArtifactNotFound, ArtifactStore, hash_file
from app.uploads import read_limited_body, stage_multipart
from learning.data.demonstrations import Demonstrations

router = APIRouter(prefix="/datasets", tags=["datasets"])

UPLOAD_DOC = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file", "name"],
                    "properties": {
                        "file": {"type": "string", "format": "binary"},
                        "name": {"type": "string"},
                        "env_id": {"type": "string"},
                        "goal_dims": {"type": "string", "description": "e.g. 4,5"},
                    },
                }
            },
            "application/json": {"schema": body_schema(DatasetCreate)},
        },
    }
}


async def _stage_json(request: Request, store, limit: int) -> service.Upload:  # type: ignore[no-untyped-def]
    body = await read_limited_body(request, limit)
    try:
        payload = DatasetCreate.model_validate_json(body)
    except ValidationError as exc:
        errors = [{"loc": list(e["loc"]), "msg": e["msg"]} for e in exc.errors()[:20]]
        where = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in errors[:3])
        raise InvalidInput(where, errors=errors) from None
    lines = "\n".join(json.dumps(e.model_dump(exclude_none=True)) for e in payload.episodes)
    staged = store.temp_file()
    try:
        staged.write_text(lines + "\n")
    except OSError:  # e.g. no space left: a 507, and nothing half-written stays
        staged.unlink(missing_ok=True)
        raise
    sha = hash_file(staged)
    return service.Upload(staged, sha, staged.stat().st_size, payload.name, payload.env_id, payload.goal_dims)


async def _stage_form(request: Request, store, limit: int) -> service.Upload:  # type: ignore[no-untyped-def]
    staged = await stage_multipart(request, store, limit)
    problems: list[dict[str, Any]] = []
    if staged.path is None or staged.file_field != "file":
        problems.append({"loc": ["body", "file"], "msg": "a file part named 'file' is required"})
    name = staged.fields.get("name", "").strip()
    if not name:
        problems.append({"loc": ["body", "name"], "msg": "a non-empty 'name' field is required"})
    if problems:
        staged.discard()
        raise InvalidInput("; ".join(p["msg"] for p in problems), errors=problems)
    assert staged.path is not None
    return service.Upload(
        staged.path,
        staged.sha256,
        staged.size,
        name[:200],
        staged.fields.get("env_id") or None,
        staged.fields.get("goal_dims"),
    )


def _create(
    request: Request,
    session: Session,
    store: ArtifactStore,
    upload: service.Upload,
    demos: Demonstrations,
    fmt: str,
) -> Dataset:
    """The twin check reads on its own connection, so the write transaction (``session``)
    starts only when the row is inserted, after the artifacts are stored. Committed here, so
    that files a concurrent deletion of the twin removed are stored again before the 201."""
    with request.app.state.read_sessionmaker() as reads:
        twin = service.twin_of(reads, upload.sha256)
    dataset = service.create_dataset(
        session=session, store=store, upload=upload, demos=demos, fmt=fmt, twin=twin
    )
    session.commit()
    service.restore_removed(store, demos, dataset.arrays_sha256, upload)
    return dataset


@router.post(
    "", status_code=201, response_model=DatasetPublic, openapi_extra=UPLOAD_DOC,
    responses=problems(413, 415), dependencies=[Depends(require_space)],
)
async def upload_dataset(
    request: Request, session: SessionDep, store: StoreDep, settings: SettingsDep
) -> Dataset:
    """Upload demonstrations: multipart ``file`` + ``name``, or a JSON body of episodes.

    The file's format is told from its content: .npz, HDF5 (Minari, robomimic), JSON Lines,
    or a LeRobotDataset (v3.0, v2.1) as one .tar, .tar.gz or .zip of its root."""
    content_type = request.headers.get("content-type", "")
    limit = settings.max_upload_bytes
    if content_type.startswith("multipart/form-data"):
        upload = await _stage_form(request, store, limit)
    elif re.match(r"application/(.+\+)?json", content_type):
        upload = await _stage_json(request, store, limit)
    else:
        raise UnsupportedMediaType(
            f"Content-Type {content_type or '(none)'!r} is not accepted: send "
            "multipart/form-data with a 'file' part, or application/json episodes"
        )
    try:
        demos, fmt = await run_in_threadpool(service.parse_upload, upload, limit)
        return await run_in_threadpool(_create, request, session, store, upload, demos, fmt)
    finally:
        upload.path.unlink(missing_ok=True)  # moved into the store on success


@router.get("", response_model=DatasetsPublic)
def list_datasets(
    session: SessionDep,
    limit: Limit = 50,
    offset: Offset = 0,
) -> DatasetsPublic:
    count = session.scalar(select(func.count()).select_from(Dataset)) or 0
    rows = session.scalars(
        select(Dataset).order_by(Dataset.created_at.desc(), Dataset.id).limit(limit).offset(offset)
    )
    return DatasetsPublic(data=[DatasetPublic.model_validate(d) for d in rows], count=count)


@router.get("/{dataset_id}", response_model=DatasetPublic)
def get_dataset(dataset_id: str, session: SessionDep) -> Dataset:
    return service.get_dataset(session, dataset_id)


@router.get(
    "/{dataset_id}/download",
    response_class=FileResponse,
    responses=binary(*service.DOWNLOAD_TYPES, description="Upload"),
)
def download_dataset(dataset_id: str, session: SessionDep, store: StoreDep) -> FileResponse:
    """The file exactly as uploaded (JSON bodies come back as JSON Lines)."""
    dataset = service.get_dataset(session, dataset_id)
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", dataset.name) or dataset.id
    try:
        path = store.local_path(dataset.sha256)
    except ArtifactNotFound:
        raise Unavailable(f"the file of dataset {dataset.id!r} is missing from the artifact store") from None
    media_type, ext = service.download_type(dataset, path)
    return FileResponse(path, media_type=media_type, filename=f"{safe}.{ext}")


@router.get(
    "/{dataset_id}/frames",
    response_class=Response,
    responses={**binary("image/png", description="The frame as PNG"), **problems(404, 422)},
)
def dataset_frame(
    dataset_id: str,
    session: SessionDep,
    store: StoreDep,
    camera: str = Query(description="Camera name (a key of the dataset's images)"),
    index: int = Query(description="Row (transition) index, 0 to num_transitions - 1"),
) -> Response:
    """One camera frame of a stored dataset as PNG."""
    dataset = service.get_dataset(session, dataset_id)
    try:
        png = service.dataset_frame(store, dataset, camera, index)
    except ArtifactNotFound:
        raise Unavailable(f"the arrays of dataset {dataset.id!r} are missing from the store") from None
    return Response(png, media_type="image/png", headers={"Cache-Control": "private, max-age=3600"})


@router.delete("/{dataset_id}", response_model=DatasetDeleted)
def delete_dataset(dataset_id: str, session: SessionDep, store: StoreDep) -> dict:
    return service.delete_dataset(session=session, store=store, dataset_id=dataset_id)
