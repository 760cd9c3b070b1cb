"""Numbering policy versions: the one place a PolicyVersion row is created."""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.db.models import Policy, PolicyVersion


def add_policy_version(session: Session, *, policy_name: str, **fields: Any) -> PolicyVersion:
    """Add the next version of ``policy_name`` (creating the policy if it is new)."""
    if session.get(Policy, policy_name) is None:
        try:
            with session.begin_nested():
                session.add(Policy(name=policy_name))
        except IntegrityError:  # created by a concurrent job
            pass
    session.get(Policy, policy_name, with_for_update=True)  # serialise numbering (PostgreSQL)
    latest = session.scalar(
        select(func.max(PolicyVersion.version)).where(PolicyVersion.policy_name == policy_name)
    )
    version = PolicyVersion(policy_name=policy_name, version=(latest or 0) + 1, **fields)
    session.add(version)
    session.flush()
    return version
