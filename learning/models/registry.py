"""``policy_type`` -> its family: the config class and the model class.

Adding a family is one module (``learning/models/<name>.py`` with a ``FamilyConfig``
subclass and a ``PolicyModel`` subclass; see :mod:`learning.models.base`) and one line in
``FAMILIES``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import torch

from learning.models.act import ACTConfig, ACTModel
from learning.models.base import FamilyConfig, PolicyModel
from learning.models.diffusion import DiffusionConfig, DiffusionModel
from learning.models.gmm import GMMConfig, GMMModel
from learning.models.mlp import MLPConfig, MLPPolicy
from learning.spec import PolicySpec, TrainingTerms


@dataclass(frozen=True)
class Family:
    config: type[FamilyConfig]
    """Validated options of the family (defaults: ``config()``)."""
    model: type[PolicyModel]
    """Built as ``model(spec, train=..., generator=...)``."""
    discrete: bool = False
    """Whether it learns discrete actions too (else continuous only)."""
    ensembles: bool = False
    """Whether ``ensemble_size`` > 1 is supported."""
    mlp_head: bool = False
    """Whether the MLP head's options apply: ``bound_actions`` (tanh into the box) and
    ``action_reg_coef``."""
    spread: bool = False
    """Whether one member's prediction has a spread of its own (mixture components, samples):
    predict answers it as uncertainty by default, as it does for ensembles."""

    def check_common(
        self, name: str, *, ensemble_size: int, bound_actions: bool, action_reg_coef: float
    ) -> None:
        """ValueError naming the first common option this family does not support."""
        if ensemble_size != 1 and not self.ensembles:
            raise ValueError(f"ensemble_size: policy_type {name} trains one member (ensembles: mlp, gmm)")
        if bound_actions and not self.mlp_head:
            raise ValueError(
                f"bound_actions: applies to policy_type mlp only ({name} actions are clipped to the box)"
            )
        if action_reg_coef and not self.mlp_head:
            raise ValueError(f"action_reg_coef: applies to policy_type mlp only, not {name}")

    def check_actions(self, name: str, action_type: str) -> None:
        """ValueError when the demonstrations' action type is one this family cannot learn."""
        if action_type == "discrete" and not self.discrete:
            raise ValueError(f"policy_type: {name} learns continuous actions; the dataset's are discrete")


FAMILIES: dict[str, Family] = {
    "mlp": Family(MLPConfig, MLPPolicy, discrete=True, ensembles=True, mlp_head=True),
    "gmm": Family(GMMConfig, GMMModel, ensembles=True, spread=True),
    "act": Family(ACTConfig, ACTModel),
    "diffusion": Family(DiffusionConfig, DiffusionModel, spread=True),
}
POLICY_TYPES: tuple[str, ...] = tuple(FAMILIES)


def get_family(policy_type: object) -> Family:
    """The family registered as ``policy_type``; ValueError naming the allowed ones."""
    if not isinstance(policy_type, str) or policy_type not in FAMILIES:
        raise ValueError(f"policy_type: must be {' | '.join(FAMILIES)}, got {policy_type!r}")
    return FAMILIES[policy_type]


def spec_from_dict(d: Any) -> PolicySpec:
    """A stored config dict -> its ``PolicySpec``, the family's options checked and completed
    (an option stored before it existed takes its ``STORED_DEFAULTS`` value)."""
    spec = PolicySpec.from_dict(d)
    options = get_family(spec.policy_type).config.from_stored(spec.options).to_dict()
    return replace(spec, options=options)


def build_model(
    spec: PolicySpec, *, train: TrainingTerms | None = None, generator: torch.Generator | None = None
) -> PolicyModel:
    """A fresh model of ``spec``'s family (``generator`` draws the initial weights)."""
    return get_family(spec.policy_type).model(spec, train=train, generator=generator)
