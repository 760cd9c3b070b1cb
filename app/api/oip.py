"""Open Inference Protocol (KServe v2 REST): policies served as models at /v2.

A policy is a model; ``{version}`` is a number or an alias, resolved as in /v1/predict (no
version: alias ``production`` if set, else the latest). Inputs ``observations`` [B, obs_dim]
(and ``goals``, ``history`` for policies that take them; camera policies one ``images.<cam>``
UINT8 [B, H, W, C] per camera, ``image_history.<cam>`` [B, history, H, W, C] optionally, and no
``observations`` when they have no state); outputs ``actions`` and the uncertainty of the
policy's kind (``std``, or ``probabilities``/``entropy``/``agreement``).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from sqlalchemy import select, text
from starlette.concurrency import run_in_threadpool

from app.db.models import PolicyVersion
from app.docs import body_schema
from app.oip import HEADER, BadTensor, Decoded, decode, encode
from app.schemas.oip import (
    InferenceRequest,
    InferenceResponse,
    ModelMetadata,
    ModelReady,
    OipError,
    ServerLive,
    ServerMetadata,
    ServerReady,
    TensorMetadata,
)
from app.services.serving import check_batch, run_predict, served_policy
from learning.models.base import Prediction
from learning.serving.policy import Policy

router = APIRouter(prefix="/v2", tags=["open inference protocol"])
health_router = APIRouter(prefix="/v2/health", tags=["open inference protocol"])
INPUTS = ("observations", "goals", "history")
CAMERA_INPUTS = ("images", "image_history")
"""Prefixes of the per-camera inputs: ``images.<cam>``, ``image_history.<cam>``."""
INLINE_ROWS = 64
"""Requests with at most this many observations are answered on the event loop."""
ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"model": OipError, "description": "Bad input"},
    404: {"model": OipError, "description": "Unknown model or version"},
}
INFER_DOC = {"requestBody": {"required": True, "content": {
    "application/json": {"schema": body_schema(InferenceRequest)},
    "application/octet-stream": {"schema": {
        "type": "string", "format": "binary",
        "description": "JSON header of Inference-Header-Content-Length bytes, then the binary tensors",
    }},
}}}


@health_router.get("/live", response_model=ServerLive)
def server_live() -> ServerLive:
    return ServerLive(live=True)


@health_router.get("/ready", response_model=ServerReady, responses={503: {"model": OipError}})
def server_ready(request: Request) -> ServerReady | JSONResponse:
    """Ready to infer: the database and the artifact store answer."""
    try:
        with request.app.state.connect() as conn:
            conn.execute(text("SELECT 1"))
        request.app.state.store.check()
    except Exception as exc:  # readiness reports any failure
        return JSONResponse({"error": f"not ready: {type(exc).__name__}: {exc}"}, status_code=503)
    return ServerReady(ready=True)


@router.get("", response_model=ServerMetadata)
def server_metadata(request: Request) -> ServerMetadata:
    return ServerMetadata(name="bcserve", version=request.app.version, extensions=["binary_tensor_data"])


def _versions(state: Any, name: str) -> list[str]:
    with state.sessionmaker() as session:
        query = select(PolicyVersion.version).where(PolicyVersion.policy_name == name)
        return [str(v) for v in session.scalars(query.order_by(PolicyVersion.version))]


def _metadata(policy: Policy) -> tuple[list[TensorMetadata], list[TensorMetadata]]:
    spec, steps = policy.spec, policy.model.history
    cameras = sorted(spec.images.items())
    described: list[tuple[str, str, list[int]]] = []
    if spec.observation_dim or not spec.images:
        described.append(("observations", "FP32", [-1, spec.observation_dim]))
    if spec.goal_dims:
        described.append(("goals", "FP32", [-1, len(spec.goal_dims)]))
    if steps and spec.observation_dim:
        described.append(("history", "FP32", [-1, steps, spec.observation_dim]))
    described += [(f"images.{camera}", "UINT8", [-1, *shape]) for camera, shape in cameras]
    if steps:
        described += [(f"image_history.{camera}", "UINT8", [-1, steps, *shape]) for camera, shape in cameras]
    inputs = [TensorMetadata(name=n, datatype=d, shape=s) for n, d, s in described]
    if spec.action.type == "discrete":
        n = spec.action.num_actions or 0
        outputs = [("actions", "INT64", [-1]), ("probabilities", "FP32", [-1, n]),
                   ("entropy", "FP32", [-1]), ("agreement", "FP32", [-1])]
    else:
        outputs = [("actions", "FP32", [-1, spec.action.dim]), ("std", "FP32", [-1, spec.action.dim])]
    return inputs, [TensorMetadata(name=n, datatype=d, shape=s) for n, d, s in outputs]


def _model_metadata(request: Request, name: str, version: str | None) -> ModelMetadata:
    state = request.app.state
    number, policy = served_policy(state, name, version)
    inputs, outputs = _metadata(policy)
    versions = _versions(state, name) if version is None else [str(number)]
    return ModelMetadata(name=name, versions=versions, platform="bcserve", inputs=inputs, outputs=outputs)


@router.get("/models/{name}", response_model=ModelMetadata, responses=ERRORS)
def model_metadata(name: str, request: Request) -> ModelMetadata:
    return _model_metadata(request, name, None)


@router.get("/models/{name}/versions/{version}", response_model=ModelMetadata, responses=ERRORS)
def model_version_metadata(name: str, version: str, request: Request) -> ModelMetadata:
    return _model_metadata(request, name, version)


@router.get("/models/{name}/ready", response_model=ModelReady, responses=ERRORS)
def model_ready(name: str, request: Request) -> ModelReady:
    """Ready: the version resolves and its artifact loads (503 when it cannot)."""
    served_policy(request.app.state, name, None)
    return ModelReady(name=name, ready=True)


@router.get("/models/{name}/versions/{version}/ready", response_model=ModelReady, responses=ERRORS)
def model_version_ready(name: str, version: str, request: Request) -> ModelReady:
    served_policy(request.app.state, name, version)
    return ModelReady(name=name, ready=True)


def _outputs(prediction: Prediction) -> dict[str, np.ndarray]:
    """Every array the prediction holds, by field name (actions, std, probabilities, ...)."""
    return {
        f.name: value
        for f in dataclasses.fields(prediction)
        if isinstance(value := getattr(prediction, f.name), np.ndarray)
    }


def _select(decoded: Decoded, available: dict[str, np.ndarray]) -> list[tuple[str, np.ndarray, bool]]:
    request = decoded.request
    all_binary = bool(request.parameters.get("binary_data_output", False))
    if request.outputs is None:
        return [(name, array, all_binary) for name, array in available.items()]
    chosen = []
    for output in request.outputs:
        if output.name not in available:
            raise BadTensor(f"output {output.name!r} does not exist; this model has {sorted(available)}")
        chosen.append((output.name, available[output.name],
                       bool(output.parameters.get("binary_data", all_binary))))
    return chosen


def _answer(
    state: Any, name: str, version: str | None, decoded: Decoded, start: float
) -> tuple[bytes, int | None]:
    tensors = decoded.tensors
    unknown = sorted(k for k in tensors if k not in INPUTS and k.partition(".")[0] not in CAMERA_INPUTS)
    if unknown:
        raise BadTensor(f"unknown input {unknown[0]!r}; inputs are {', '.join(INPUTS)}, images.<camera>")
    for key, array in tensors.items():
        if key in INPUTS and array.dtype.kind != "f":
            raise BadTensor(f"input {key!r} must be FP32, not {array.dtype}")
    observations = tensors.get("observations")
    rows = _rows(tensors)
    check_batch(state, rows)
    seed = decoded.request.parameters.get("seed")
    if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool)):
        raise BadTensor("parameters.seed must be an integer")
    number, policy = served_policy(state, name, version)
    images, past = _cameras(tensors, policy, rows)
    if observations is None:
        if policy.spec.observation_dim or not policy.spec.images:
            raise BadTensor(f"input 'observations' [B, {policy.spec.observation_dim}] FP32 is required")
        observations = np.zeros((rows, 0), dtype=np.float32)
    prediction = run_predict(policy, observations, tensors.get("goals"), history=tensors.get("history"),
                             seed=seed, images=images, image_history=past)
    header: dict[str, Any] = {"model_name": name, "model_version": str(number)}
    if decoded.request.id is not None:
        header["id"] = decoded.request.id
    answer = encode(header, _select(decoded, _outputs(prediction)))
    state.predict_metrics.record(name, number, rows, time.perf_counter() - start)
    return answer


def _rows(tensors: dict[str, np.ndarray]) -> int:
    """The batch size: the observations' rows, else the first camera's."""
    observations = tensors.get("observations")
    if observations is not None:
        return observations.shape[0] if observations.ndim else 1
    for key, array in tensors.items():
        if key.startswith("images."):
            return array.shape[0] if array.ndim else 1
    raise BadTensor("input 'observations' [B, obs_dim] FP32 is required")


def _cameras(tensors: dict[str, np.ndarray], policy: Policy,
             rows: int) -> tuple[dict[str, np.ndarray] | None, dict[str, np.ndarray] | None]:
    """``images.<cam>`` and ``image_history.<cam>`` inputs, checked against the policy's cameras."""
    expected = policy.spec.images
    cameras = ", ".join(sorted(expected)) or "none: this model takes no cameras"
    found: dict[str, dict[str, np.ndarray]] = {"images": {}, "image_history": {}}
    for key, array in tensors.items():
        kind, _, camera = key.partition(".")
        if kind not in found:
            continue
        if camera not in expected:
            raise BadTensor(f"unknown input {key!r}; cameras are {cameras}")
        shape = tuple(expected[camera])
        steps = array.shape[1:2] if kind == "image_history" else ()
        want = [rows, *steps, *shape]
        if array.dtype != np.uint8:
            raise BadTensor(f"input {key!r} must be UINT8, not {array.dtype}")
        if list(array.shape) != want:
            raise BadTensor(f"input {key!r} has shape {list(array.shape)}, expected {want}")
        found[kind][camera] = array if array.flags.writeable else array.copy()
    for camera in sorted(expected):
        if camera not in found["images"]:
            raise BadTensor(f"input 'images.{camera}' UINT8 [B, {', '.join(map(str, expected[camera]))}] "
                            f"is required (cameras: {cameras})")
    return found["images"] or None, found["image_history"] or None


async def infer(request: Request, name: str, version: str | None) -> Response:
    """Infer on a model's version (None: as /v1/predict resolves it); ``PredictShortcut`` calls
    this straight for ``POST .../infer``, past FastAPI's routing."""
    start = time.perf_counter()
    decoded = decode(await request.body(), request.headers.get(HEADER))
    state = request.app.state
    rows = max((a.shape[0] if a.ndim else 1 for a in decoded.tensors.values()), default=1)
    if rows <= INLINE_ROWS:  # a thread hop costs more than answering a few rows here
        body, header_length = _answer(state, name, version, decoded, start)
    else:
        body, header_length = await run_in_threadpool(_answer, state, name, version, decoded, start)
    if header_length is None:
        return Response(body, media_type="application/json")
    return Response(body, media_type="application/octet-stream", headers={HEADER: str(header_length)})


@router.post("/models/{name}/infer", response_model=InferenceResponse, responses=ERRORS,
             openapi_extra=INFER_DOC)
async def model_infer(name: str, request: Request) -> Response:
    """JSON tensors, or the binary tensor data extension (Inference-Header-Content-Length)."""
    return await infer(request, name, None)


@router.post("/models/{name}/versions/{version}/infer", response_model=InferenceResponse,
             responses=ERRORS, openapi_extra=INFER_DOC)
async def model_version_infer(name: str, version: str, request: Request) -> Response:
    return await infer(request, name, version)
