"""Policy versions: lookup by number or alias, and a bounded cache of loaded policies."""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

from sqlalchemy import Connection, Select, bindparam, func, select
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session

from app.db.models import AliasChange, Dataset, Evaluation, Job, Policy, PolicyAlias, PolicyVersion, utcnow
from app.db.registry import add_policy_version
from app.errors import NotFound, ServiceError
from app.schemas.job_params import EvaluateJobParams, TrainJobParams
from app.services.rewards import reward_files, reward_summary
from app.storage import ArtifactNotFound, ArtifactStore
from learning.irl.reward import LearnedReward
from learning.serving.policy import Policy as LoadedPolicy
from learning.spec import DEFAULT_POLICY_TYPE

DEFAULT_ALIAS = "production"
MAX_VERSION = 2**31 - 1
"""Version numbers live in an INTEGER column; larger ones cannot exist."""


class PolicyUnavailable(ServiceError):
    status, title = 503, "Policy unavailable"


def get_policy(session: Session, name: str) -> Policy:
    policy = session.get(Policy, name)
    if policy is None:
        raise NotFound(f"policy {name!r} does not exist")
    return policy


def version_number(version: int | str | None) -> int | str | None:
    """A version given as text: its number when the text is ASCII digits, else an alias name."""
    if isinstance(version, str) and version.isascii() and version.isdigit():
        return int(version)
    return version


def get_version(session: Session, name: str, version: int | str | None) -> PolicyVersion:
    """A version by number, by alias, or (None) the ``production`` alias else the latest."""
    get_policy(session, name)
    version = version_number(version)
    if isinstance(version, int) and not 0 < version <= MAX_VERSION:
        raise NotFound(f"policy {name!r} has no version {version}")
    if isinstance(version, str) or version is None:
        alias = session.get(PolicyAlias, (name, version or DEFAULT_ALIAS))
        if alias is None and version is not None:
            raise NotFound(f"policy {name!r} has no alias {version!r}")
        number = (
            alias.version
            if alias
            else session.scalar(
                select(func.max(PolicyVersion.version)).where(PolicyVersion.policy_name == name)
            )
        )
    else:
        number = version
    row = session.scalar(
        select(PolicyVersion).where(PolicyVersion.policy_name == name, PolicyVersion.version == number)
    )
    if row is None:
        raise NotFound(f"policy {name!r} has no version {number}")
    return row


def version_by_id(session: Session, version_id: int) -> PolicyVersion:
    version = session.get(PolicyVersion, version_id)
    if version is None:
        raise NotFound(f"policy version {version_id} no longer exists")
    return version


def training_dataset(session: Session, version: PolicyVersion) -> Dataset | None:
    """The dataset the version was trained on, if it still exists; for a version trained on a
    stored learned reward (``rl``), the dataset that reward was learnt from (the expert return
    its evaluations are normalised by)."""
    if version.dataset_id:
        return session.get(Dataset, version.dataset_id)
    job = session.get(Job, version.job_id) if version.job_id else None
    source = (job.params or {}).get("reward_version_id") if job else None
    learnt = session.get(PolicyVersion, source) if isinstance(source, int) else None
    return session.get(Dataset, learnt.dataset_id) if learnt is not None and learnt.dataset_id else None


def load_policy(store: ArtifactStore, version: PolicyVersion) -> LoadedPolicy:
    """The version's policy, read from its safetensors weights and JSON config."""
    weights = store.read_bytes(version.weights_sha256)
    config = store.read_bytes(version.config_sha256).decode()
    return LoadedPolicy.from_files(weights, config)


def add_trained_version(
    session: Session,
    *,
    store: ArtifactStore,
    params: TrainJobParams,
    job_id: str,
    dataset: Dataset | None,
    policy: LoadedPolicy,
    metrics: dict[str, Any],
    reward: LearnedReward | None = None,
) -> PolicyVersion:
    """Store a trained policy's files (and its learned reward's) and add it as the next version
    of ``params.policy_name``; without a dataset (``rl``) its shape comes from the policy spec."""
    weights, config_json = policy.to_files()
    return add_policy_version(
        session,
        policy_name=params.policy_name,
        job_id=job_id,
        dataset_id=None if dataset is None else dataset.id,
        dataset_arrays_sha256=None if dataset is None else dataset.arrays_sha256,
        algorithm=params.algorithm,
        config={**params.config.to_dict(), **_stored_execution(policy), "preset": params.preset},
        observation_dim=policy.spec.observation_dim if dataset is None else dataset.observation_dim,
        action=policy.spec.action.to_dict(),
        goal_dims=list(policy.spec.goal_dims if dataset is None else dataset.goal_dims),
        ensemble_size=policy.spec.ensemble_size,
        env_id=params.env_id,
        metrics=metrics,
        weights_sha256=store.put_bytes(weights),
        config_sha256=store.put_bytes(config_json.encode()),
        **reward_files(store, reward),
    )


def _stored_execution(policy: LoadedPolicy) -> dict[str, Any]:
    """The default execution the trained spec stores (``execute_steps``, ``temporal_ensemble``):
    a chunked family chooses it at the end of training where the request left it null, and the
    version's config says what evaluations execute and what ``RemotePolicy`` reads."""
    options = policy.spec.options
    return {k: options[k] for k in ("execute_steps", "temporal_ensemble") if k in options}


def add_evaluation(
    session: Session, *, version: PolicyVersion, job_id: str, params: EvaluateJobParams, result: dict
) -> Evaluation:
    """Record an evaluation job's result on the version it rolled out."""
    evaluation = Evaluation(
        policy_version_id=version.id,
        job_id=job_id,
        env_id=params.env_id,
        episodes=params.episodes,
        seed=params.seed,
        result=result,
    )
    session.add(evaluation)
    return evaluation


def evaluations_of(session: Session, version: PolicyVersion) -> list[dict]:
    rows = session.scalars(
        select(Evaluation).where(Evaluation.policy_version_id == version.id).order_by(Evaluation.created_at)
    )
    return [
        {"job_id": e.job_id, "created_at": e.created_at.isoformat(), "env_id": e.env_id, "seed": e.seed,
         **e.result}
        for e in rows
    ]


_CAMERAS: dict[str, dict[str, list[int]]] = {}
"""Cameras by config sha256: a stored config never changes."""


def policy_cameras(store: ArtifactStore, config_sha256: str) -> dict[str, list[int]]:
    """The cameras a version expects, ``{camera: [H, W, C]}``, from its stored spec JSON's
    ``images`` ({} for state-only specs, those before cameras, and an unreadable config)."""
    cameras = _CAMERAS.get(config_sha256)
    if cameras is not None:
        return cameras
    try:
        spec = json.loads(store.read_bytes(config_sha256))
        images = spec.get("images") or {}
        cameras = {str(cam): [int(v) for v in shape] for cam, shape in images.items()}
    except (ArtifactNotFound, ValueError, TypeError, AttributeError):
        return {}
    if len(_CAMERAS) < 100_000:
        _CAMERAS[config_sha256] = cameras
    return cameras


def version_public(session: Session, version: PolicyVersion, store: ArtifactStore | None = None) -> dict:
    """A version's answer; ``images`` (the cameras it expects) is read from ``store``'s config."""
    return {
        "policy": version.policy_name,
        **{
            c: getattr(version, c)
            for c in (
                "version",
                "created_at",
                "job_id",
                "dataset_id",
                "algorithm",
                "config",
                "observation_dim",
                "action",
                "goal_dims",
                "ensemble_size",
                "env_id",
                "metrics",
                "description",
            )
        },
        # versions stored before families are the default family
        "policy_type": (version.config or {}).get("policy_type", DEFAULT_POLICY_TYPE),
        "tags": version.tags or {},
        "images": {} if store is None else policy_cameras(store, version.config_sha256),
        "reward": reward_summary(store, version),
        "evaluations": evaluations_of(session, version),
    }


def policy_public(session: Session, policy: Policy) -> dict[str, Any]:
    """A policy's answer: its latest version number and its aliases."""
    latest = session.scalar(
        select(func.max(PolicyVersion.version)).where(PolicyVersion.policy_name == policy.name)
    )
    aliases = session.scalars(select(PolicyAlias).where(PolicyAlias.policy_name == policy.name))
    return {"name": policy.name, "latest_version": latest, "aliases": {a.alias: a.version for a in aliases}}


def list_policies(session: Session) -> list[dict[str, Any]]:
    """Every policy's answer, by name."""
    return [policy_public(session, p) for p in session.scalars(select(Policy).order_by(Policy.name))]


def list_versions(session: Session, store: ArtifactStore, name: str) -> list[dict]:
    """Every version's answer of policy ``name``, oldest first (NotFound for an unknown policy)."""
    get_policy(session, name)
    rows = session.scalars(
        select(PolicyVersion).where(PolicyVersion.policy_name == name).order_by(PolicyVersion.version)
    )
    return [version_public(session, v, store) for v in rows]


def update_version(
    session: Session, store: ArtifactStore, *, name: str, version: str, changes: dict[str, Any]
) -> dict:
    """Set the ``description`` and/or ``tags`` in ``changes`` (keys sent; the weights and config
    never change) and answer the version."""
    row = get_version(session, name, version)
    if "description" in changes:
        row.description = changes["description"]
    if "tags" in changes:
        row.tags = changes["tags"] or {}
    session.flush()
    return version_public(session, row, store)


def set_alias(session: Session, *, name: str, alias: str, version: int | None, key_name: str | None) -> None:
    """Point ``alias`` at ``version`` (None deletes it) and append the move to its history;
    NotFound for an unknown policy or version."""
    if version is None:
        get_policy(session, name)
    else:
        get_version(session, name, version)
    row = session.get(PolicyAlias, (name, alias), with_for_update=True)
    previous = row.version if row else None
    if version is None:
        if row is None:
            raise NotFound(f"policy {name!r} has no alias {alias!r}")
        session.delete(row)
    elif row is None:
        session.add(PolicyAlias(policy_name=name, alias=alias, version=version))
    else:
        row.version, row.updated_at = version, utcnow()
    session.add(AliasChange(policy_name=name, alias=alias, version=version, previous_version=previous,
                            key_name=key_name))
    session.flush()


def alias_history(session: Session, name: str) -> list[AliasChange]:
    """Every alias move of a policy, oldest first."""
    get_policy(session, name)
    return list(session.scalars(
        select(AliasChange).where(AliasChange.policy_name == name).order_by(AliasChange.id)
    ))


_ALIAS_VERSION = (
    select(PolicyAlias.version)
    .where(PolicyAlias.policy_name == bindparam("name"), PolicyAlias.alias == bindparam("alias"))
    .scalar_subquery()
)
_LATEST_VERSION = (
    select(func.max(PolicyVersion.version))
    .where(PolicyVersion.policy_name == bindparam("name"))
    .scalar_subquery()
)
_BY_NUMBER = select(PolicyVersion.id, PolicyVersion.version).where(
    PolicyVersion.policy_name == bindparam("name"), PolicyVersion.version == bindparam("number")
)
_BY_ALIAS = select(PolicyVersion.id, PolicyVersion.version).where(
    PolicyVersion.policy_name == bindparam("name"), PolicyVersion.version == _ALIAS_VERSION
)
_BY_DEFAULT = select(PolicyVersion.id, PolicyVersion.version).where(
    PolicyVersion.policy_name == bindparam("name"),
    PolicyVersion.version == func.coalesce(_ALIAS_VERSION, _LATEST_VERSION),
)


_DRIVER_SQL: dict[tuple[str, str], tuple[str, tuple[str, ...] | None]] = {}


def _first_row(conn: Connection, key: str, query: Select, values: dict[str, Any]) -> Any:
    """The first row of ``query`` run on the DBAPI cursor itself: SQLAlchemy's execution
    machinery costs several times the (indexed, single-row) query on the predict path."""
    compiled = _DRIVER_SQL.get((conn.dialect.name, key))
    if compiled is None:
        sql = query.compile(dialect=conn.dialect)
        order = tuple(sql.positiontup or ()) if sql.positional else None
        compiled = _DRIVER_SQL[(conn.dialect.name, key)] = (sql.string, order)
    text, order = compiled
    params = values if order is None else tuple(values[k] for k in order)
    dbapi_error = conn.dialect.loaded_dbapi.Error
    try:
        cursor = conn.connection.cursor()
        try:
            cursor.execute(text, params)
            return cursor.fetchone()
        finally:
            cursor.close()
    except dbapi_error as exc:  # e.g. the server restarted under a kept connection: 503, and a new one
        conn.invalidate(exc)
        raise DBAPIError.instance(text, params, exc, dbapi_error, dialect=conn.dialect) from exc


def resolve_version(conn: Connection, name: str, version: int | str | None) -> tuple[int, int]:
    """(row id, number) of the version predict should use, in one query (the hot path).

    Read on every call, so a moved alias is seen by the very next request in every process.
    """
    version = version_number(version)
    row = None
    if version is None:
        row = _first_row(conn, "default", _BY_DEFAULT, {"name": name, "alias": DEFAULT_ALIAS})
    elif isinstance(version, str):
        row = _first_row(conn, "alias", _BY_ALIAS, {"name": name, "alias": version})
    elif 0 < version <= MAX_VERSION:
        row = _first_row(conn, "number", _BY_NUMBER, {"name": name, "number": version})
    if row is None:
        with Session(bind=conn) as session:
            get_version(session, name, version)  # raises the precise 404
        raise NotFound(f"policy {name!r} has no version {version!r}")
    return row[0], row[1]


class PolicyCache:
    """Loaded policies by version id (versions are immutable), least recently used first out."""

    def __init__(self, store: ArtifactStore, capacity: int) -> None:
        self.store, self.capacity = store, capacity
        self._items: OrderedDict[int, LoadedPolicy] = OrderedDict()
        self._lock = threading.Lock()
        self.observer: Callable[[int], None] = lambda size: None
        """Told the number of loaded policies whenever it changes (the metrics gauge)."""

    def get(self, version: PolicyVersion) -> LoadedPolicy:
        return self.get_by_id(version.id, lambda: version)

    def get_by_id(self, version_id: int, row: Callable[[], PolicyVersion]) -> LoadedPolicy:
        """The loaded policy of a version; ``row`` fetches its database row on a miss."""
        with self._lock:
            if version_id in self._items:
                self._items.move_to_end(version_id)
                return self._items[version_id]
        version = row()
        policy = self._load(version)
        with self._lock:
            self._items[version.id] = policy
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)
            self.observer(len(self._items))
        return policy

    def _load(self, version: PolicyVersion) -> LoadedPolicy:
        where = f"policy {version.policy_name!r} version {version.version}"
        try:
            return load_policy(self.store, version)
        except ArtifactNotFound:
            raise PolicyUnavailable(f"the artifact of {where} is missing from the store") from None
        except (ValueError, UnicodeDecodeError) as exc:
            raise PolicyUnavailable(f"the artifact of {where} is corrupted: {exc}") from None

    def __len__(self) -> int:
        return len(self._items)
