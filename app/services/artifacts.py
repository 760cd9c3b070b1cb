"""Sweeping what a killed process left behind: staged temp files and unreferenced artifacts.

An upload stages its bytes, stores its artifacts, then commits its row; a process killed in
between leaves a temp file or an artifact no row names. The API sweeps both at start. Only
what was last written more than ``older_than_s`` ago is a candidate, so the files of uploads
and jobs still in progress in other processes (written moments ago) are never touched; a
local artifact that an upload deduplicates onto is touched, so it counts as new again.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from itertools import islice

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.models import Base
from app.storage import ArtifactStore

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Swept:
    temp_files: int
    artifacts: int


def referenced_artifacts(session: Session) -> set[str]:
    """Every sha256 a row names: rows reference artifacts through columns named ``*sha256``."""
    refs: set[str] = set()
    for table in Base.metadata.sorted_tables:
        for column in table.columns:
            if column.name.endswith("sha256"):
                refs.update(session.scalars(select(column).where(column.is_not(None)).distinct()))
    return refs


def sweep_orphans(
    *, session: Session, store: ArtifactStore, older_than_s: float, limit: int = 100_000
) -> Swept:
    """Remove temp files and unreferenced artifacts older than ``older_than_s`` (at most
    ``limit`` artifacts are looked at per sweep, so a start never waits on a huge store)."""
    before = time.time() - older_than_s
    temp_files = store.remove_temp_files_older_than(before)
    candidates = list(islice(store.artifacts_older_than(before), limit))
    orphans = set(candidates) - referenced_artifacts(session) if candidates else set()
    for sha256 in orphans:
        store.delete(sha256)
    if temp_files or orphans:
        log.info("swept %d temp file(s) and %d unreferenced artifact(s)", temp_files, len(orphans))
    return Swept(temp_files=temp_files, artifacts=len(orphans))
