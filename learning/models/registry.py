"""``policy_type`` -> its family: the config class and the model class.

Adding a family is one module (``learning/models/<name>.py`` with a ``FamilyConfig``
subclass and a ``PolicyModel`` subclass; see :mod:`learning.models.base`) and one line in
``FAMILIES``.
"""

from __future__ import annotations

from dataclasses import dataclass

from learning.models.base import FamilyConfig, PolicyModel
from learning.models.mlp import MLPConfig, MLPPolicy


@dataclass(frozen=True)
class Family:
    config: type[FamilyConfig]
    """Validated options of the family (defaults: ``config()``)."""
    model: type[PolicyModel]
    """Built as ``model(spec, train=..., generator=...)``."""


FAMILIES: dict[str, Family] = {
    "mlp": Family(MLPConfig, MLPPolicy),
}
POLICY_TYPES: tuple[str, ...] = tuple(FAMILIES)
DEFAULT_POLICY_TYPE = "mlp"


def get_family(policy_type: object) -> Family:
    """The family registered as ``policy_type``; ValueError naming the allowed ones."""
    if not isinstance(policy_type, str) or policy_type not in FAMILIES:
        raise ValueError(f"policy_type: must be {' | '.join(FAMILIES)}, got {policy_type!r}")
    return FAMILIES[policy_type]
