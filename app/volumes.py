"""Free space on the volumes bcserve writes to, and telling a full one from other errors.

The volumes are the data directory (upload staging, the S3 read cache), the local artifact
store and a SQLite database's directory; two on one filesystem count once. ENOSPC, EDQUOT
and SQLite's "database or disk is full" become :class:`app.errors.InsufficientStorage`
(507), naming the volume and what is free on it; ``BCSERVE_MIN_FREE_MB`` is the floor below
which uploads and new jobs are refused before they start writing.
"""

from __future__ import annotations

import errno
import os
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

from app.errors import InsufficientStorage

NO_SPACE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
SQLITE_FULL = "database or disk is full"


@dataclass(frozen=True)
class Volume:
    name: str
    """What bcserve keeps there: data, artifacts, database."""
    path: Path

    @property
    def mount(self) -> Path:
        return mount_point(self.path)

    def free_bytes(self) -> int:
        return free_bytes(self.path)


def _existing(path: Path) -> Path:
    path = Path(path).absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def mount_point(path: Path) -> Path:
    """The mount point of the filesystem ``path`` (or its nearest existing parent) is on."""
    path = _existing(path).resolve()
    while not os.path.ismount(path) and path != path.parent:
        path = path.parent
    return path


def free_bytes(path: Path) -> int:
    """Bytes an unprivileged writer may still use on ``path``'s filesystem."""
    st = os.statvfs(_existing(path))
    return st.f_bavail * st.f_frsize


def human(n: int) -> str:
    for unit, size in (("GB", 1 << 30), ("MB", 1 << 20), ("KB", 1 << 10)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n} bytes"


def volumes(settings) -> list[Volume]:  # type: ignore[no-untyped-def]
    """The volumes ``settings`` write to, one per filesystem (the first name wins)."""
    found = [Volume("data", Path(settings.data_dir))]
    store = urlparse(settings.artifact_url)
    if store.scheme in ("", "file"):
        root = store.netloc + store.path if store.scheme else settings.artifact_url
        found.append(Volume("artifacts", Path(root)))
    database = urlparse(settings.database_url)
    if database.scheme.startswith("sqlite") and database.path not in ("", "/", "/:memory:"):
        found.append(Volume("database", Path(database.path[1:]).parent))
    unique, devices = [], set()
    for volume in found:
        device = os.stat(_existing(volume.path)).st_dev
        if device not in devices:
            devices.add(device)
            unique.append(volume)
    return unique


def is_no_space(exc: BaseException | None) -> bool:
    """ENOSPC/EDQUOT or SQLite's SQLITE_FULL anywhere in ``exc``'s chain."""
    seen = 0
    while exc is not None and seen < 10:
        if isinstance(exc, OSError) and exc.errno in NO_SPACE_ERRNOS:
            return True
        if SQLITE_FULL in str(exc) and type(exc).__name__ in ("OperationalError", "DatabaseError"):
            return True
        exc = getattr(exc, "orig", None) or exc.__cause__ or exc.__context__
        seen += 1
    return False


def full_volume(exc: BaseException, candidates: list[Volume]) -> Volume:
    """The volume ``exc`` ran out of: the one its file name is on, else the database's for
    SQLite, else the one with the least free space."""
    filename = getattr(exc, "filename", None)
    if filename:
        device = os.stat(_existing(Path(filename))).st_dev
        for volume in candidates:
            if os.stat(_existing(volume.path)).st_dev == device:
                return volume
        return Volume("data", _existing(Path(filename)))
    if SQLITE_FULL in str(exc):
        for volume in candidates:
            if volume.name == "database":
                return volume
    return min(candidates, key=Volume.free_bytes)


def no_space_message(volume: Volume) -> str:
    """``no space left on <mount> (<what>): <n> free``: a job's error and a 507's detail."""
    return f"no space left on {volume.mount} ({volume.name}): {human(volume.free_bytes())} free"


def insufficient_storage(exc: BaseException, candidates: list[Volume]) -> InsufficientStorage:
    volume = full_volume(exc, candidates)
    return InsufficientStorage(
        f"{no_space_message(volume)}; nothing was stored, retry once space is freed",
        errors=[_where(volume)],
    )


def _where(volume: Volume) -> dict:
    return {"loc": ["volume", volume.name], "msg": str(volume.mount), "free_bytes": volume.free_bytes()}


def below_floor(candidates: list[Volume], min_free: int, need: int = 0) -> Volume | None:
    """The first volume below ``min_free``, or that ``need`` more bytes of files would take
    below it (files go to the data and artifacts volumes, not the database's)."""
    for volume in candidates:
        if volume.free_bytes() - (0 if volume.name == "database" else need) < min_free:
            return volume
    return None


def require_free(candidates: list[Volume], min_free_mb: float, what: str, need: int = 0) -> None:
    """InsufficientStorage (507) if ``what`` (with ``need`` bytes) would go below the floor."""
    volume = below_floor(candidates, int(min_free_mb * 2**20), need)
    if volume is None:
        return
    free = volume.free_bytes()
    size = f" of {human(need)}" if need else ""
    raise InsufficientStorage(
        f"{what}{size} refused: {human(free)} free on {volume.mount} ({volume.name}), and "
        f"BCSERVE_MIN_FREE_MB={min_free_mb:g} must stay free; retry once space is freed",
        errors=[_where(volume)],
    )
