"""POST /v1/predict: actions (and ensemble uncertainty) for one or many observations.

The hot path: ``PredictShortcut`` hands ``POST /v1/predict`` to ``predict`` before
FastAPI's routing and dependency resolution (40 % of a single-observation call), the body is
validated by pydantic-core straight from bytes, the version is resolved in one query, and
small batches are answered on the event loop (larger ones in one threadpool hop). Camera
frames (``images``, ``image_history``) are decoded by ``app.services.frames``; a body without
them takes the state-only path unchanged.
"""

from __future__ import annotations

import contextlib
import gc
import re
import time
from collections.abc import Awaitable, Callable, Iterator

import numpy as np
import orjson
from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.routing import Route
from starlette.types import ASGIApp, Receive, Scope, Send

from app.api import oip
from app.auth import require_key
from app.docs import body_schema
from app.errors import InvalidInput
from app.openapi import problems
from app.schemas.policies import PREDICT_EXAMPLES, PredictRequest, PredictResponse
from app.services.frames import decode_images, image_rows
from app.services.serving import check_batch, run_predict, served_policy
from learning.models.base import Prediction
from learning.models.registry import get_family
from learning.serving.policy import Policy

router = APIRouter(tags=["predict"])
DUMPS = orjson.OPT_SERIALIZE_NUMPY
INLINE_ROWS = 64
"""Requests with at most this many observations are answered on the event loop."""
INLINE_FRAMES = 8
"""... and with at most this many camera frames (a PNG decode costs about a thread hop)."""
FRAMES_MARK = b'"image'
"""Bodies holding it may carry frames: parsed by orjson (faster at nested lists than pydantic's
JSON mode) with the garbage collector paused; the others (state only) are validated straight
from bytes, as before."""


def _as_batch(single, batch, field: str) -> tuple[np.ndarray | None, bool]:  # type: ignore[no-untyped-def]
    if single is not None and batch is not None:
        raise InvalidInput(f"send either '{field}' or '{field}s', not both")
    if single is None and batch is None:
        return None, False
    rows = [single] if single is not None else batch
    try:
        array = np.asarray(rows, dtype=np.float32)
    except ValueError:
        raise InvalidInput(f"'{field}s' rows must all have the same length") from None
    return array, single is not None


def _uncertainty(prediction: Prediction, single: bool) -> dict:
    pick = (lambda a: a[0]) if single else (lambda a: a)
    if prediction.probabilities is not None:
        return {
            "probabilities": pick(prediction.probabilities),
            "entropy": pick(prediction.entropy),
            "agreement": pick(prediction.agreement),
        }
    out = {"std": pick(prediction.std)}
    if prediction.mode_weights is not None:
        out["mode_weights"] = pick(prediction.mode_weights)
    return out


def _history(body: PredictRequest, single: bool) -> np.ndarray | None:
    """The request's history as (B, H, obs_dim); a single observation may send (H, obs_dim)."""
    if body.history is None:
        return None
    try:
        history = np.asarray(body.history, dtype=np.float32)
    except ValueError:
        raise InvalidInput("'history' rows must all have the same length") from None
    return history[None] if single and history.ndim == 2 else history


@contextlib.contextmanager
def _collector_paused() -> Iterator[None]:
    """The cyclic garbage collector off while a body with frames is parsed and answered.

    A 64 x 64 RGB frame sent as nested lists is 4,160 lists (acyclic: nothing for the
    collector to find), and the collections their allocation sets off cost several times the
    parse itself (4 ms against 0.35 ms for orjson). Freed by reference counting before the
    collector is back, they leave it nothing to do. Process-wide, so a request that finds it
    already paused leaves it to whoever paused it.
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def _parse(raw: bytes) -> PredictRequest:
    try:
        if FRAMES_MARK in raw:
            return PredictRequest.model_validate(orjson.loads(raw))
        return PredictRequest.model_validate_json(raw)
    except orjson.JSONDecodeError as exc:
        raise InvalidInput(f"the body is not valid JSON: {exc}") from None
    except ValidationError as exc:
        errors = [{"loc": ["body", *e["loc"]], "msg": e["msg"]} for e in exc.errors()[:20]]
        where = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in errors[:3])
        raise InvalidInput(where, errors=errors) from None


def _frames(body: PredictRequest, policy: Policy, observations: np.ndarray | None,
            rows: int) -> tuple[np.ndarray, dict[str, np.ndarray] | None, dict[str, np.ndarray] | None]:
    """(observations, images, image_history) of a request that sends frames, checked against
    the policy's cameras; a policy without state may be sent no observations."""
    expected = policy.spec.images
    images = decode_images(body.images, expected, rows)
    past = decode_images(body.image_history, expected, rows, history=True) if body.image_history else None
    if observations is None:
        if policy.spec.observation_dim:
            raise InvalidInput(f"observations: this policy takes a state of {policy.spec.observation_dim} "
                               "numbers per row besides its cameras")
        observations = np.zeros((rows, 0), dtype=np.float32)
    return observations, images or None, past or None


def _answer(request: Request, body: PredictRequest, start: float) -> bytes:
    state = request.app.state
    observations, single = _as_batch(body.observation, body.observations, "observation")
    goals, _ = _as_batch(body.goal, body.goals, "goal")
    images = past = None
    if body.images is None and body.image_history is None:  # state only
        if observations is None:
            raise InvalidInput("send 'observation' (one) or 'observations' (a batch)")
        check_batch(state, len(observations))
        number, policy = served_policy(state, body.policy, body.version)
        if policy.spec.images:
            decode_images(None, policy.spec.images, len(observations))  # names the missing camera
    else:
        rows = len(observations) if observations is not None else image_rows(body.images)
        if not rows:
            raise InvalidInput("send 'observations' and/or 'images' (one frame per row for each camera)")
        check_batch(state, rows)
        number, policy = served_policy(state, body.policy, body.version)
        observations, images, past = _frames(body, policy, observations, rows)
    prediction = run_predict(policy, observations, goals, history=_history(body, single), seed=body.seed,
                             images=images, image_history=past)
    out: dict = {"policy": body.policy, "version": number}
    out["action" if single else "actions"] = prediction.actions[0] if single else prediction.actions
    if prediction.action_chunks is not None:
        out["action_chunks"] = prediction.action_chunks  # (B, chunk, act_dim), B = 1 for one observation
    wants = body.return_uncertainty
    spread = get_family(policy.spec.policy_type).spread  # a mixture's or samples' spread is the point
    if wants or (wants is None and (policy.spec.ensemble_size > 1 or spread)):
        out["uncertainty"] = _uncertainty(prediction, single)
    answer = orjson.dumps(out, option=DUMPS)
    state.predict_metrics.record(body.policy, number, len(observations), time.perf_counter() - start)
    return answer


def _inline(body: PredictRequest) -> bool:
    """Small enough to answer on the event loop: few observations, few frames to decode."""
    rows = len(body.observations) if body.observations is not None else 1
    if body.images is None and body.image_history is None:
        return rows <= INLINE_ROWS
    frames = sum(map(len, (body.images or {}).values()))
    frames += sum(len(past) for camera in (body.image_history or {}).values() for past in camera)
    return rows <= INLINE_ROWS and frames <= INLINE_FRAMES


PREDICT_RESPONSES: dict = {
    200: {"description": "Actions for the observations", "model": PredictResponse,
          "content": {"application/json": {"example": {
        "policy": "cartpole", "version": 1, "actions": [1, 0],
        "uncertainty": {"probabilities": [[0.1, 0.9], [0.8, 0.2]], "entropy": [0.33, 0.5],
                        "agreement": [1.0, 1.0]},
    }}}},
    **problems(404, 422, s404="Unknown policy, version or alias",
               s422="Bad body: wrong observation length, NaN, batch over the limit"),
}


@router.post("/predict", responses=PREDICT_RESPONSES, openapi_extra={"requestBody": {
    "required": True, "content": {"application/json": {
        "schema": body_schema(PredictRequest), "examples": PREDICT_EXAMPLES,
    }},
}})
async def predict(request: Request) -> Response:
    """Ensembles answer from one batched forward pass over all members."""
    start = time.perf_counter()
    raw = await request.body()
    if FRAMES_MARK not in raw:  # state only
        body = _parse(raw)
        if _inline(body):  # a thread hop costs more than answering a few rows here
            return Response(_answer(request, body, start), media_type="application/json")
        return Response(await run_in_threadpool(_answer, request, body, start), media_type="application/json")
    with _collector_paused():
        body = _parse(raw)
        if _inline(body):
            answer = _answer(request, body, start)
        else:
            answer = await run_in_threadpool(_answer, request, body, start)
        del body  # its frames' lists go while the collector is still off
    return Response(answer, media_type="application/json")


PATH = "/v1/predict"
OIP_INFER = re.compile(r"/v2/models/([^/]+)(?:/versions/([^/]+))?/infer")
"""Open Inference Protocol infer paths: model name and optional version (as FastAPI matches them)."""


class PredictShortcut:
    """ASGI middleware that answers ``POST /v1/predict`` with ``predict`` itself, and the Open
    Inference Protocol's ``POST /v2/models/{name}[/versions/{version}]/infer`` with its infer.

    FastAPI's route matching and dependency resolution cost more than the forward pass of
    a single observation; this does what they do for these routes: ``require_key`` (the
    ``/v1`` and ``/v2`` routers' dependency), the endpoint, and the app's exception handlers
    (problem+json, or ``{"error"}`` under /v2). Other requests go on to the app. The routes stay
    declared for the OpenAPI schema, and ``scope["route"]`` is set to the one matched, so the
    HTTP metrics label it. Added inside ``MetricsMiddleware`` and, like every user middleware,
    inside Starlette's ``ServerErrorMiddleware``, which still turns an unexpected exception into
    the 500.
    """

    ROUTE = Route(PATH, predict, methods=["POST"])
    """What ``scope["route"]`` names (the metrics' route label): the full path, as declared."""
    OIP_ROUTES = (
        Route("/v2/models/{name}/infer", oip.model_infer, methods=["POST"]),
        Route("/v2/models/{name}/versions/{version}/infer", oip.model_version_infer, methods=["POST"]),
    )

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        endpoint = self._endpoint(scope) if scope["type"] == "http" and scope["method"] == "POST" else None
        if endpoint is None:
            await self.app(scope, receive, send)
            return
        app: FastAPI = scope["app"]
        request = Request(scope, receive)
        try:
            await require_key(request)
            response = await endpoint(request)
        except Exception as exc:
            handler = _handler(app, exc)
            if handler is None:
                raise
            response = await handler(request, exc)
        await response(scope, receive, send)

    def _endpoint(self, scope: Scope) -> Callable[[Request], Awaitable[Response]] | None:
        """The endpoint of a path this answers (its route set in ``scope``), else None."""
        path = scope["path"]
        if path == PATH:
            scope["route"] = self.ROUTE
            return predict
        if not path.startswith("/v2/models/") or (match := OIP_INFER.fullmatch(path)) is None:
            return None
        name, version = match.groups()
        scope["route"] = self.OIP_ROUTES[version is not None]
        return lambda request: oip.infer(request, name, version)


def _handler(app: FastAPI, exc: Exception):  # type: ignore[no-untyped-def]
    """The app's handler for ``exc`` (most specific class first), but not the catch-all
    ``Exception`` one: unexpected errors propagate to ``ServerErrorMiddleware`` as elsewhere."""
    for cls in type(exc).__mro__:
        if cls is Exception:
            return None
        if cls in app.exception_handlers:
            return app.exception_handlers[cls]
    return None
