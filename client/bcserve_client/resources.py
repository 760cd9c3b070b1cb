"""The resource namespaces of ``Client``: datasets, jobs, policies, rewards, evaluations, envs."""

from __future__ import annotations

import base64
import builtins
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any
from urllib.parse import quote

import numpy as np

from bcserve_client.errors import BcserveError
from bcserve_client.frames import encode_frames
from bcserve_client.progress import ProgressBar
from bcserve_client.requests import AlgorithmOptions, TrainConfig
from bcserve_client.types import (
    Alias,
    AliasChange,
    ApiKey,
    Dataset,
    Env,
    Job,
    Page,
    Policy,
    PolicyVersion,
    Prediction,
    RewardScores,
    build,
)

if TYPE_CHECKING:
    from bcserve_client.client import Client

Version = int | str | None
"""A version number, an alias, or None (alias ``production`` if set, else the latest)."""


class JobTimeout(BcserveError):
    """``wait`` gave up before the job ended; ``job`` is its last state."""

    def __init__(self, job: Job, timeout: float) -> None:
        super().__init__(f"job {job.id} is still {job.status} after {timeout:g} s")
        self.job = job


def _seg(value: object) -> str:
    return quote(str(value), safe="")


def _drop_none(**values: Any) -> dict[str, Any]:
    return {k: v for k, v in values.items() if v is not None}


class _Resource:
    def __init__(self, client: Client) -> None:
        self.client = client
        self.http = client.transport

    def _pages(self, path: str, cls: type, limit: int, params: dict[str, Any]) -> Iterator[Any]:
        offset = 0
        while True:
            page = self._page(path, cls, limit, offset, params)
            yield from page.data
            offset += len(page.data)
            if not page.data or offset >= page.count:
                return

    def _page(self, path: str, cls: type, limit: int, offset: int, params: dict[str, Any]) -> Page:
        body = self.http.json("GET", path, params={**params, "limit": limit, "offset": offset})
        items = [self._build(cls, item) for item in body["data"]]
        return Page(data=items, count=body["count"], limit=limit, offset=offset)

    def _build(self, cls: type, item: dict[str, Any]) -> Any:
        return build(cls, item, client=self.client) if cls is Job else build(cls, item)


class _Reader:
    """A file object that advances a progress bar as httpx streams it."""

    def __init__(self, f: IO[bytes], bar: ProgressBar) -> None:
        self.f, self.bar = f, bar

    def read(self, size: int = -1) -> bytes:
        chunk = self.f.read(size)
        self.bar.update(len(chunk))
        return chunk

    def __getattr__(self, name: str) -> Any:
        return getattr(self.f, name)


class Datasets(_Resource):
    def upload(
        self,
        file: str | os.PathLike | bytes,
        name: str,
        *,
        env_id: str | None = None,
        goal_dims: list[int] | str | None = None,
        filename: str | None = None,
        progress: bool = False,
    ) -> Dataset:
        """Upload a demonstrations file (.npz, Minari/robomimic HDF5, JSON Lines) or its bytes."""
        if isinstance(goal_dims, list):
            goal_dims = ",".join(map(str, goal_dims))
        data = _drop_none(name=name, env_id=env_id, goal_dims=goal_dims)
        if isinstance(file, bytes):
            return self._post_file(data, filename or "upload", file)
        path = Path(file)
        if not path.is_file():
            raise FileNotFoundError(f"{path} is not a file")
        with path.open("rb") as f:
            if not progress:
                return self._post_file(data, filename or path.name, f)
            with ProgressBar(path.stat().st_size, desc=f"upload {path.name}", unit="B") as bar:
                return self._post_file(data, filename or path.name, _Reader(f, bar))

    def _post_file(self, data: dict[str, Any], filename: str, body: Any) -> Dataset:
        files = {"file": (filename, body)}
        return build(Dataset, self.http.json("POST", "/v1/datasets", data=data, files=files))

    def create(self, name: str, episodes: list[dict[str, Any]], *, env_id: str | None = None) -> Dataset:
        """A dataset from episodes given as JSON (``observations``, ``actions``?, ``rewards``?)."""
        body = _drop_none(name=name, env_id=env_id, episodes=_jsonable(episodes))
        return build(Dataset, self.http.json("POST", "/v1/datasets", json=body))

    def collect(self, env_id: str, episodes: int = 20, *, name: str | None = None, seed: int = 0,
                max_steps: int | None = None) -> Job:
        """A job recording built-in expert demonstrations; its ``result['dataset_id']`` is the dataset."""
        body = _drop_none(name=name or f"{env_id}-expert", env_id=env_id, episodes=episodes, seed=seed,
                          max_steps=max_steps)
        return build(Job, self.http.json("POST", "/v1/datasets/collect", json=body), client=self.client)

    def get(self, dataset_id: str) -> Dataset:
        return build(Dataset, self.http.json("GET", f"/v1/datasets/{_seg(dataset_id)}"))

    def list(self, *, limit: int = 50, offset: int = 0) -> Page[Dataset]:
        return self._page("/v1/datasets", Dataset, limit, offset, {})

    def iter(self, *, page_size: int = 100) -> Iterator[Dataset]:
        """Every dataset, newest first, fetched a page at a time."""
        return self._pages("/v1/datasets", Dataset, page_size, {})

    def download(self, dataset_id: str) -> bytes:
        """The file exactly as uploaded (JSON bodies come back as JSON Lines)."""
        return self.http.request("GET", f"/v1/datasets/{_seg(dataset_id)}/download").content

    def delete(self, dataset_id: str) -> dict[str, Any]:
        return self.http.json("DELETE", f"/v1/datasets/{_seg(dataset_id)}")


class Jobs(_Resource):
    def get(self, job_id: str) -> Job:
        return build(Job, self.http.json("GET", f"/v1/jobs/{_seg(job_id)}"), client=self.client)

    def list(self, *, status: str | None = None, kind: str | None = None, limit: int = 50,
             offset: int = 0) -> Page[Job]:
        return self._page("/v1/jobs", Job, limit, offset, _drop_none(status=status, kind=kind))

    def iter(self, *, status: str | None = None, kind: str | None = None,
             page_size: int = 100) -> Iterator[Job]:
        """Every matching job, newest first, fetched a page at a time."""
        return self._pages("/v1/jobs", Job, page_size, _drop_none(status=status, kind=kind))

    def train(
        self,
        dataset_id: str | None,
        policy: str,
        *,
        algorithm: str = "bc",
        preset: str | None = None,
        env_id: str | None = None,
        config: TrainConfig | dict[str, Any] | None = None,
        options: AlgorithmOptions | dict[str, Any] | None = None,
        reward: tuple[str, Version] | dict[str, Any] | None = None,
    ) -> Job:
        """Queue a training job (``POST /v1/training-jobs``); its result names the new version.

        ``config`` and ``options`` are typed per policy family and algorithm in
        ``bcserve_client.requests`` (e.g. ``GmmTrainConfig(policy_type="gmm", num_modes=4)``).

        ``algorithm="rl"`` takes no dataset (``dataset_id=None``) but a stored learned reward:
        ``reward=(policy, version)`` (version None: production, else latest) and an ``env_id``."""
        if isinstance(reward, tuple):
            reward = _drop_none(policy=reward[0], version=reward[1])
        body = _drop_none(dataset_id=dataset_id, policy_name=policy, algorithm=algorithm, preset=preset,
                          env_id=env_id, config=config or {}, options=options, reward=reward)
        return build(Job, self.http.json("POST", "/v1/training-jobs", json=body), client=self.client)

    def cancel(self, job_id: str) -> Job:
        return build(Job, self.http.json("POST", f"/v1/jobs/{_seg(job_id)}/cancel"), client=self.client)

    def curves(self, job_id: str) -> bytes:
        """The learning curves as PNG bytes."""
        return self.http.request("GET", f"/v1/jobs/{_seg(job_id)}/curves.png").content

    def wait(self, job_id: str, *, timeout: float | None = None, poll: float = 1.0,
             progress: bool = False) -> Job:
        """Poll until the job ends; ``JobTimeout`` after ``timeout`` seconds (None: no limit)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        bar = ProgressBar(100, desc=job_id[:8]) if progress else None
        try:
            while True:
                job = self.get(job_id)
                if bar is not None:
                    losses = job.metrics.get("val_loss") or []
                    extra = {"val_loss": f"{losses[-1]:.4g}"} if losses else {}
                    bar.set(round(job.progress * 100), status=job.status, **extra)
                if job.done:
                    return job
                if deadline is not None and time.monotonic() >= deadline:
                    raise JobTimeout(job, timeout or 0)
                time.sleep(poll if deadline is None else max(0.0, min(poll, deadline - time.monotonic())))
        finally:
            if bar is not None:
                bar.close()


class Policies(_Resource):
    def list(self) -> list[Policy]:
        return [build(Policy, p) for p in self.http.json("GET", "/v1/policies")]

    def get(self, name: str) -> Policy:
        return build(Policy, self.http.json("GET", f"/v1/policies/{_seg(name)}"))

    def versions(self, name: str) -> builtins.list[PolicyVersion]:
        return [build(PolicyVersion, v) for v in self.http.json("GET", f"/v1/policies/{_seg(name)}/versions")]

    def version(self, name: str, version: int | str) -> PolicyVersion:
        """One version by number or alias."""
        path = f"/v1/policies/{_seg(name)}/versions/{_seg(version)}"
        return build(PolicyVersion, self.http.json("GET", path))

    def set_alias(self, name: str, alias: str, version: int) -> Alias:
        """Point ``alias`` at ``version`` (promotion, rollback); the next predict sees it."""
        path = f"/v1/policies/{_seg(name)}/aliases/{_seg(alias)}"
        return build(Alias, self.http.json("PUT", path, json={"version": version}))

    def delete_alias(self, name: str, alias: str) -> None:
        self.http.request("DELETE", f"/v1/policies/{_seg(name)}/aliases/{_seg(alias)}")

    def alias_history(self, name: str) -> builtins.list[AliasChange]:
        """Every alias move, oldest first, with the name of the key that made it."""
        changes = self.http.json("GET", f"/v1/policies/{_seg(name)}/aliases/history")
        return [build(AliasChange, c) for c in changes]

    def update_version(self, name: str, version: int | str, *, description: Any = ...,
                       tags: Any = ...) -> PolicyVersion:
        """Replace a version's ``description`` and/or ``tags`` ({key: value}); None clears one."""
        body = {k: v for k, v in {"description": description, "tags": tags}.items() if v is not ...}
        path = f"/v1/policies/{_seg(name)}/versions/{_seg(version)}"
        return build(PolicyVersion, self.http.json("PATCH", path, json=body))

    def artifact(self, name: str, version: int | str, format: str = "safetensors") -> bytes:
        """The weights (``safetensors``), their JSON ``config``, or an ``onnx`` export."""
        path = f"/v1/policies/{_seg(name)}/versions/{_seg(version)}/artifact"
        return self.http.request("GET", path, params={"format": format}).content

    def reward(self, name: str, version: Version = None, format: str = "safetensors") -> bytes:
        """A version's learned reward (airl, gail): ``safetensors`` (its JSON spec in the file's
        metadata under ``bcserve_reward_config``) or the ``json`` spec; version None: production,
        else the latest."""
        if version is None:
            policy = self.get(name)
            version = policy.aliases.get("production") or policy.latest_version
            if version is None:
                raise ValueError(f"policy {name!r} has no versions yet")
        path = f"/v1/policies/{_seg(name)}/versions/{_seg(version)}/reward"
        return self.http.request("GET", path, params={"format": format}).content

    def predict(
        self,
        name: str,
        observations: Any = None,
        *,
        version: Version = None,
        goals: Any = None,
        history: Any = None,
        images: dict[str, Any] | None = None,
        image_history: dict[str, Any] | None = None,
        seed: int | None = None,
        return_uncertainty: bool | None = None,
    ) -> Prediction:
        """Actions for a batch (B, obs_dim) of observations, or one (obs_dim,) observation.

        Camera policies take ``images`` ``{camera: (B, H, W, C) uint8}`` ((H, W, C) with one
        observation), sent as PNG, or a list of encoded PNG/JPEG files (``bytes``, one per row),
        sent as they are; ``observations`` may be None when they have no state;
        ``image_history`` ``{camera: (B, T, H, W, C)}`` (oldest first) goes with ``history``.
        ``history`` (B, H, obs_dim) and ``seed`` go to the families that use them. Retried like a
        read: a prediction has no side effect.
        """
        body: dict[str, Any] = {"policy": name}
        single = False
        if observations is not None:
            obs = np.asarray(observations, dtype=np.float32)
            single = obs.ndim == 1
            body["observation" if single else "observations"] = obs.tolist()
        elif images is None:
            raise ValueError("pass observations and/or images")
        if goals is not None:
            body["goal" if single else "goals"] = np.asarray(goals, dtype=np.float32).tolist()
        extra = _drop_none(version=version, seed=seed, return_uncertainty=return_uncertainty)
        if history is not None:
            extra["history"] = np.asarray(history, dtype=np.float32).tolist()
        if images is not None:
            extra["images"] = {c: _frames(f, single, f"images.{c}") for c, f in images.items()}
        if image_history is not None:
            extra["image_history"] = {
                c: encode_frames(_rows(f, single, 5), f"image_history.{c}", history=True)
                for c, f in image_history.items()
            }
        answer = self.http.json("POST", "/v1/predict", json={**body, **extra}, idempotent=True)
        return Prediction.from_json(answer)


class Rewards(_Resource):
    """Stored learned rewards (``POST /v1/rewards``); download one with ``policies.reward``."""

    def score(self, policy: str, observations: Any, actions: Any = None, next_observations: Any = None,
              *, version: Version = None) -> np.ndarray:
        """The learned reward of each row of ``observations`` (N, obs_dim), as (N,) float32."""
        return self.scores(policy, observations, actions, next_observations, version=version).rewards

    def scores(self, policy: str, observations: Any, actions: Any = None, next_observations: Any = None,
               *, version: Version = None) -> RewardScores:
        """The whole answer: ``rewards``, the version that gave them, and (AIRL, with
        ``next_observations``) ``shaped``. Retried like a read: scoring has no side effect."""
        def rows(values: Any) -> Any:
            return None if values is None else np.asarray(values, dtype=np.float32).tolist()

        body = _drop_none(policy=policy, version=version, observations=rows(observations),
                          actions=rows(actions), next_observations=rows(next_observations))
        return RewardScores.from_json(self.http.json("POST", "/v1/rewards", json=body, idempotent=True))


class Evaluations(_Resource):
    def create(self, policy: str, *, version: Version = None, env_id: str | None = None,
               episodes: int = 20, seed: int = 0, max_steps: int | None = None) -> Job:
        """A job rolling the version out; its ``result`` has returns, success rate, normalised score."""
        body = _drop_none(policy=policy, version=version, env_id=env_id, episodes=episodes, seed=seed,
                          max_steps=max_steps)
        return build(Job, self.http.json("POST", "/v1/evaluations", json=body), client=self.client)


class Envs(_Resource):
    def list(self) -> list[Env]:
        return [build(Env, e) for e in self.http.json("GET", "/v1/envs")]


class Keys(_Resource):
    """API keys kept (hashed) in the database; admin keys only."""

    def list(self) -> builtins.list[ApiKey]:
        return [build(ApiKey, k) for k in self.http.json("GET", "/v1/keys")]

    def create(self, name: str | None = None, *, role: str = "read") -> ApiKey:
        """A new key; its ``key`` is in this answer only (the server keeps its sha256)."""
        return build(ApiKey, self.http.json("POST", "/v1/keys", json={"name": name, "role": role}))

    def revoke(self, key_id: int) -> None:
        self.http.request("DELETE", f"/v1/keys/{_seg(key_id)}")


def _frames(frames: Any, single: bool, where: str) -> list[Any]:
    """One base64 frame per row: encoded PNG or JPEG files (a list of bytes) as they are, arrays as PNG."""
    if isinstance(frames, list | tuple) and frames and all(isinstance(f, bytes) for f in frames):
        return [base64.b64encode(f).decode("ascii") for f in frames]
    return encode_frames(_rows(frames, single, 4), where)


def _rows(frames: Any, single: bool, ndim: int) -> np.ndarray:
    """Frames with their row axis (``ndim`` axes in all): one observation's may come without it."""
    array = np.asarray(frames)
    return array[None] if single and array.ndim == ndim - 1 else array


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value
