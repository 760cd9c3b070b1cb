"""Datasets: validate staged demonstrations, store them, describe them."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.db.models import Dataset, Job, PolicyVersion
from app.errors import InvalidInput, NotFound, PayloadTooLarge
from app.schemas.jobs import TRAINING_KINDS
from app.services.artifacts import remove_unreferenced
from app.storage import ArtifactStore
from learning.data import loading, quality
from learning.data.archive import ArchiveLimits
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.data.errors import DataTooLarge
from learning.data.formats import DataError
from learning.data.npz import read_frame
from learning.envs.compatibility import fit_demonstrations

FORMAT_FILES = {
    "npz": ("application/octet-stream", "npz"),
    "minari": ("application/x-hdf5", "hdf5"),
    "robomimic": ("application/x-hdf5", "hdf5"),
    "jsonl": ("application/x-ndjson", "jsonl"),
    "lerobot": ("application/x-tar", "tar"),
}
"""Media type and file extension of each format's download (a LeRobot zip or tar.gz: ``download_type``)."""
DOWNLOAD_TYPES = sorted(
    {media for media, _ in FORMAT_FILES.values()} | {"application/zip", "application/gzip"}
)
"""Every media type a download may have."""
ARCHIVE_EXPANSION = 4
"""A LeRobotDataset archive may unpack to this many times the upload limit (BCSERVE_MAX_UPLOAD_MB)."""


@dataclass(frozen=True)
class Upload:
    """Bytes received and staged in the store's temp area, with the form's fields."""

    path: Path
    sha256: str
    size: int
    name: str
    env_id: str | None
    goal_dims: str | list[int] | None


def _invalid(exc: DataError) -> InvalidInput | PayloadTooLarge:
    kind = PayloadTooLarge if isinstance(exc, DataTooLarge) else InvalidInput
    return kind(str(exc), errors=[{"loc": [exc.field], "msg": exc.detail}])


def parse_upload(upload: Upload, max_upload_bytes: int | None = None) -> tuple[Demonstrations, str]:
    """Read a staged upload of any format; camera frames come back mapped from unlinked
    staging files, so nothing is left in the temp area whatever happens."""
    limits = ArchiveLimits(ARCHIVE_EXPANSION * max_upload_bytes) if max_upload_bytes else ArchiveLimits()
    try:
        return loading.load_demonstrations(upload.path, archive_limits=limits)
    except DataError as exc:
        raise _invalid(exc) from None


def twin_of(session: Session, sha256: str) -> str | None:
    """The id of a dataset with the same content, if any (a read: no write lock)."""
    return session.scalar(select(Dataset.id).where(Dataset.sha256 == sha256).limit(1))


def create_dataset(
    *,
    session: Session,
    store: ArtifactStore,
    upload: Upload,
    demos: Demonstrations,
    fmt: str,
    twin: str | None,
) -> Dataset:
    """Validate against env and goal dims, store upload + canonical arrays, add the row.

    Everything that can reject runs before anything is stored, so a rejected upload
    leaves neither a row nor an artifact. The artifacts are stored before ``session`` runs
    its first statement: on SQLite a write transaction holds the one write lock from its
    first statement to its commit, and storing takes far longer than inserting the row.
    ``twin`` (``twin_of`` on a read session) names a dataset with the same content. A
    process killed between storing and committing leaves artifacts no row names: the API
    sweeps them at start (``app.services.artifacts``).
    """
    try:
        goal_dims = loading.validate_goal_dims(upload.goal_dims, demos.observation_dim)
        if upload.env_id:
            env_spec = fit_demonstrations(demos, upload.env_id)
            if demos.actions is not None:  # observation-only data stays action type "none"
                demos = replace(demos, action_spec=env_spec)
    except DataError as exc:
        raise _invalid(exc) from None
    arrays_sha, _ = store_arrays(store, demos)
    store.put_file(upload.path, upload.sha256, keep=True)  # kept for restore_removed
    return add_dataset(
        session=session,
        demos=demos,
        name=upload.name,
        env_id=upload.env_id,
        fmt=fmt,
        goal_dims=goal_dims,
        sha256=upload.sha256,
        size_bytes=upload.size,
        arrays_sha256=arrays_sha,
        twin=twin,
    )


def store_arrays(store: ArtifactStore, demos: Demonstrations) -> tuple[str, int]:
    """Store the canonical arrays (npz) of ``demos``; returns their sha256 and size in bytes."""
    staged = store.temp_file()
    try:
        loading.save_canonical(demos, staged)
        size = staged.stat().st_size
        return store.put_file(staged), size
    finally:
        staged.unlink(missing_ok=True)


def add_dataset(
    *,
    session: Session,
    demos: Demonstrations,
    name: str,
    env_id: str | None,
    fmt: str,
    goal_dims: list[int],
    sha256: str,
    size_bytes: int,
    arrays_sha256: str,
    twin: str | None,
) -> Dataset:
    """The row of stored demonstrations (an upload or a collection), with their statistics
    and quality warnings; ``twin`` (``twin_of``) names a dataset with the same content."""
    warnings = quality.warnings(demos, env_id)
    if twin:
        warnings.append(f"identical content to dataset {twin}: the stored file is shared")
    dataset = Dataset.from_description(
        quality.describe(demos),
        name=name,
        env_id=env_id,
        format=fmt,
        goal_dims=goal_dims,
        warnings=warnings,
        sha256=sha256,
        size_bytes=size_bytes,
        arrays_sha256=arrays_sha256,
    )
    session.add(dataset)
    session.flush()
    return dataset


def restore_removed(
    store: ArtifactStore, demos: Demonstrations, arrays_sha256: str, upload: Upload | None = None
) -> None:
    """After the row's commit: store again what a removal running meanwhile took.

    An upload or collection with the same content as another dataset shares its files; a
    deletion of that dataset between our storing and our commit removes them
    (``ArtifactStore.remove_unless`` explains why checking after the commit is enough)."""
    if not store.exists(arrays_sha256):
        stored, _ = store_arrays(store, demos)
        assert stored == arrays_sha256, "canonical arrays are written deterministically"
    if upload is not None and not store.exists(upload.sha256):
        store.put_file(upload.path, upload.sha256, keep=True)


def load_demonstrations(store: ArtifactStore, dataset: Dataset) -> Demonstrations:
    """The canonical arrays of a dataset, with the action spec stored at upload."""
    demos, _ = loading.load_demonstrations(store.local_path(dataset.arrays_sha256))
    return replace(demos, action_spec=ActionSpec.from_dict(dataset.action))


def download_type(dataset: Dataset, path: Path) -> tuple[str, str]:
    """(media type, extension) of a dataset's download; a LeRobot archive is told by its bytes."""
    if dataset.format != "lerobot":
        return FORMAT_FILES[dataset.format]
    with path.open("rb") as f:
        head = f.read(4)
    if head.startswith(b"PK"):
        return "application/zip", "zip"
    if head.startswith(b"\x1f\x8b"):
        return "application/gzip", "tar.gz"
    return FORMAT_FILES["lerobot"]


def dataset_frame(store: ArtifactStore, dataset: Dataset, camera: str, index: int) -> bytes:
    """One stored frame as PNG bytes; 404 for an unknown camera, 422 for a row out of range."""
    from learning.data.frames import encode_png

    if camera not in (dataset.images or {}):
        cameras = ", ".join(sorted(dataset.images or {})) or "none: it has no cameras"
        raise NotFound(f"dataset {dataset.id!r} has no camera {camera!r} (cameras: {cameras})")
    if not 0 <= index < dataset.num_transitions:
        last = dataset.num_transitions - 1
        raise InvalidInput(
            f"index {index} is out of range: dataset {dataset.id!r} has rows 0 to {last}",
            errors=[{"loc": ["query", "index"], "msg": f"must be 0 to {last}"}],
        )
    return encode_png(read_frame(store.local_path(dataset.arrays_sha256), camera, index))


def get_dataset(session: Session, dataset_id: str) -> Dataset:
    dataset = session.get(Dataset, dataset_id)
    if dataset is None:
        raise NotFound(f"dataset {dataset_id!r} does not exist")
    return dataset


def delete_dataset(*, session: Session, store: ArtifactStore, dataset_id: str) -> dict:
    """Delete the row; keep the files while a policy version or another dataset needs them.

    The deletion is committed before any file goes: a failed commit leaves row and files.
    An upload of the same content committing meanwhile keeps them too (``restore_removed``)."""
    dataset = get_dataset(session, dataset_id)
    trained_on = session.scalar(select(func.count()).where(PolicyVersion.dataset_id == dataset_id))
    active = session.scalars(
        select(Job.params).where(Job.kind.in_(TRAINING_KINDS), Job.status.in_(("queued", "running")))
    )
    training_now = sum(1 for params in active if params.get("dataset_id") == dataset_id)
    session.delete(dataset)
    session.flush()
    shared = session.scalar(
        select(func.count()).where(
            (Dataset.sha256 == dataset.sha256) | (Dataset.arrays_sha256 == dataset.arrays_sha256)
        )
    )
    session.commit()
    if trained_on or training_now:
        kept, detail = True, (
            f"dataset deleted; its files are kept because {trained_on} policy "
            f"version(s) were trained on it and {training_now} training job(s) are using it, "
            "and versions must stay reproducible"
        )
    else:
        # Each file is set aside, then asked for again: a twin may commit meanwhile.
        # A collected dataset's file is its canonical arrays: one sha for both.
        # Every file is tried (a list, not a short-circuiting generator).
        kept = bool(shared) or not all(
            [remove_unreferenced(session, store, sha) for sha in {dataset.sha256, dataset.arrays_sha256}]
        )
        detail = (
            "dataset deleted; its files are kept because another dataset has the same content"
            if kept else "dataset and its files deleted"
        )
    return {"id": dataset_id, "deleted": True, "artifact_kept": kept, "detail": detail}
