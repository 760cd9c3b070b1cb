"""``bcserve fsck``: every stored artifact against its sha256, every row's references against the store.

Finds: referenced artifacts that are missing, corrupted (hashed now, and quarantined by the
store), or quarantined earlier; stored artifacts that no row names (orphans, counted only when
older than ``min_age_s``: an upload in progress stores before it commits). ``repair`` removes
the orphans (as the start-up sweep does, safe against a row committed meanwhile) and marks the
versions whose weights or config are gone with the tag ``bcserve.broken``.
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass, field

from sqlalchemy import RowMapping, select
from sqlalchemy.orm import Session

from app.db.models import FINISHED_STATUSES, PolicyVersion, utcnow
from app.services.artifacts import artifact_columns, remove_unreferenced, row_name
from app.storage import ArtifactCorrupted, ArtifactNotFound, ArtifactStore

BROKEN_TAG = "bcserve.broken"


@dataclass
class Report:
    checked: int = 0
    missing: list[str] = field(default_factory=list)
    corrupted: list[str] = field(default_factory=list)
    orphans: list[str] = field(default_factory=list)
    recent_unreferenced: int = 0
    quarantined: list[str] = field(default_factory=list)
    removed: int = 0
    marked: list[str] = field(default_factory=list)

    @property
    def clean(self) -> bool:
        return not (self.missing or self.corrupted or self.orphans)

    def lines(self) -> list[str]:
        out = [f"checked {self.checked} referenced artifact(s)"]
        out += [f"missing    {m}" for m in self.missing]
        out += [f"corrupted  {c}" for c in self.corrupted]
        out += [f"orphan     {o}" for o in self.orphans]
        out += [f"quarantined {q}" for q in self.quarantined]
        if self.recent_unreferenced:
            out.append(f"{self.recent_unreferenced} unreferenced artifact(s) too recent to call orphans")
        out += [f"removed {self.removed} orphan(s)"] if self.removed else []
        out += [f"marked     {m} ({BROKEN_TAG})" for m in self.marked]
        out.append("clean" if self.clean else (
            f"{len(self.missing)} missing, {len(self.corrupted)} corrupted, {len(self.orphans)} orphaned"
        ))
        return out


def references(session: Session) -> dict[str, list[tuple[str, str, RowMapping]]]:
    """sha256 -> [(table, role, row)] for every row naming an artifact; a finished job's
    checkpoint is not a reference (the store drops it when the job ends)."""
    refs: dict[str, list[tuple[str, str, RowMapping]]] = defaultdict(list)
    for table, column, role in artifact_columns():
        for row in session.execute(select(table).where(column.is_not(None))).mappings():
            if table.name == "jobs" and row["status"] in FINISHED_STATUSES:
                continue
            refs[row[column.name]].append((table.name, role, row))
    return refs


def fsck(session: Session, store: ArtifactStore, *, repair: bool = False, min_age_s: float = 600) -> Report:
    report = Report()
    refs = references(session)
    broken_versions: dict[int, list[str]] = defaultdict(list)
    for sha256, users in sorted(refs.items()):
        report.checked += 1
        try:
            store.verify(sha256)
            continue
        except ArtifactCorrupted:
            bucket, what = report.corrupted, "corrupted"
        except ArtifactNotFound:
            bucket, what = report.missing, "missing"
        for table, role, row in users:
            bucket.append(f"{sha256}  {row_name(table, row)} ({role})")
            if table == "policy_versions" and role in ("weights", "config"):
                broken_versions[row["id"]].append(f"{role} {what} ({sha256})")
    before = time.time() - min_age_s
    stored_old = set(store.artifacts_older_than(before))
    stored_all = set(store.artifacts_older_than(time.time() + 1))
    unreferenced = stored_all - refs.keys()
    report.orphans = sorted(unreferenced & stored_old)
    report.recent_unreferenced = len(unreferenced - stored_old)
    report.quarantined = store.quarantined()
    if repair:
        report.removed = sum(remove_unreferenced(session, store, sha256) for sha256 in report.orphans)
        for version_id, problems in broken_versions.items():
            version = session.get_one(PolicyVersion, version_id)
            mark = f"{'; '.join(problems)} (fsck {utcnow():%Y-%m-%d})"
            version.tags = {**(version.tags or {}), BROKEN_TAG: mark}
            report.marked.append(f"policy {version.policy_name} v{version.version}")
    return report
