"""Sweeping what a killed process left behind: staged temp files and unreferenced artifacts.

An upload stages its bytes, stores its artifacts, then commits its row; a process killed in
between leaves a temp file or an artifact no row names, and one killed while removing an
artifact leaves it set aside (``ArtifactStore.remove_unless``). The API sweeps all three at
start. Only what was last written more than ``older_than_s`` ago is a candidate, so the files
of uploads and jobs still in progress in other processes (written moments ago) are never
touched; a local artifact that an upload deduplicates onto is touched, so it counts as new
again, and removal itself asks the database again after setting the artifact aside.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass
from itertools import islice
from typing import Any

from sqlalchemy import Column, Table, select
from sqlalchemy.orm import Session

from app.db.models import Base
from app.storage import ArtifactStore

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Swept:
    temp_files: int
    artifacts: int
    set_aside: int = 0


def referenced_artifacts(session: Session) -> set[str]:
    """Every sha256 a row names: rows reference artifacts through columns named ``*sha256``."""
    refs: set[str] = set()
    for table in Base.metadata.sorted_tables:
        for column in table.columns:
            if column.name.endswith("sha256"):
                refs.update(session.scalars(select(column).where(column.is_not(None)).distinct()))
    return refs


def is_referenced(session: Session, sha256: str) -> bool:
    """Whether any row names the artifact (a fresh query: what is committed now)."""
    for table in Base.metadata.sorted_tables:
        for column in table.columns:
            if column.name.endswith("sha256") and session.scalar(
                select(column).where(column == sha256).limit(1)
            ):
                return True
    return False


def artifact_columns() -> Iterator[tuple[Table, Column, str]]:
    """(table, column, role) of every column naming an artifact by its sha256 (``api_keys``'
    hash column names a key, not an artifact); the role is the column's name less ``sha256``
    (``weights``, ``config``), ``file`` for a bare ``sha256``."""
    for table in Base.metadata.sorted_tables:
        if table.name == "api_keys":
            continue
        for column in table.columns:
            if column.name.endswith("sha256"):
                yield table, column, column.name.removesuffix("_sha256").removesuffix("sha256") or "file"


def users_of(session: Session, sha256: str) -> list[str]:
    """What uses an artifact, e.g. ``policy p v3 (weights)``, ``dataset 1f2e… (arrays)``."""
    users = []
    for table, column, role in artifact_columns():
        for row in session.execute(select(table).where(column == sha256).limit(20)).mappings():
            users.append(f"{row_name(table.name, row)} ({role})")
    return users


def row_name(table: str, row: Any) -> str:
    if table == "policy_versions":
        return f"policy {row['policy_name']} v{row['version']}"
    if table == "datasets":
        return f"dataset {row['id']} {row['name']!r}"
    if table == "jobs":
        return f"job {row['id']}"
    return f"{table} {row.get('id', '')}".strip()


def remove_unreferenced(session: Session, store: ArtifactStore, sha256: str) -> bool:
    """Remove an artifact that no row names, safe against a row committed meanwhile."""
    return store.remove_unless(sha256, lambda: is_referenced(session, sha256))


def sweep_orphans(
    *, session: Session, store: ArtifactStore, older_than_s: float, limit: int = 100_000
) -> Swept:
    """Remove temp files and unreferenced artifacts older than ``older_than_s`` (at most
    ``limit`` artifacts are looked at per sweep, so a start never waits on a huge store)."""
    before = time.time() - older_than_s
    temp_files = store.remove_temp_files_older_than(before)
    candidates = list(islice(store.artifacts_older_than(before), limit))
    orphans = set(candidates) - referenced_artifacts(session) if candidates else set()
    removed = sum(remove_unreferenced(session, store, sha256) for sha256 in orphans)
    settled = store.settle_set_aside(lambda sha256: is_referenced(session, sha256), before)
    if temp_files or removed or settled:
        log.info(
            "swept %d temp file(s) and %d unreferenced artifact(s); settled %d set-aside artifact(s)",
            temp_files, removed, settled,
        )
    return Swept(temp_files=temp_files, artifacts=removed, set_aside=settled)
