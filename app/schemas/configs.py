"""Request models generated from the learning core's config dataclasses, for /openapi.json.

``TrainConfig`` (common options), each family's ``FamilyConfig`` (``learning.models.registry``)
and each algorithm's options (``learning.algos.registry``) become pydantic models: a field's
docstring is its description, its default the default, its bounds (``learning.checks.bounded``
metadata, or ``max_items``/``item_ge``/``item_le``/``unique`` on sequences) ``minimum``/
``maximum``, a ``Literal`` an ``enum``. They document; the dataclasses validate (a route
parses ``config`` with ``TrainConfig.from_dict``), so there is one set of checks.
A field without a docstring gets no description; ``undocumented`` lists those (a test fails on
any), so an undocumented option cannot ship.
"""

from __future__ import annotations

import ast
import inspect
import itertools
import textwrap
from dataclasses import MISSING, fields, is_dataclass
from dataclasses import Field as DataclassField
from functools import cache
from typing import Annotated, Any, Literal, Union, get_args, get_origin, get_type_hints

from pydantic import BaseModel, ConfigDict, Field, PlainValidator, create_model
from pydantic_core import PydanticCustomError

from learning.models.registry import FAMILIES, Family
from learning.spec import DEFAULT_POLICY_TYPE
from learning.train.config import PRESETS, TrainConfig

PRESET_NAMES = tuple(PRESETS)
DEFAULT_PRESET = "standard"


@cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of ``cls`` and its dataclass bases (cleanrl-style)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if klass is object or not is_dataclass(klass):
            continue
        tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        body = tree.body[0].body  # type: ignore[attr-defined]
        for node, after in itertools.pairwise(body):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)
            ):
                docs[node.target.id] = " ".join(inspect.cleandoc(after.value.value).split())
    return docs


def _default(f: DataclassField) -> Any:
    if f.default is not MISSING:
        value = f.default
    elif f.default_factory is not MISSING:
        value = f.default_factory()
    else:
        return ...
    return _json(value)


def _json(value: Any) -> Any:
    if isinstance(value, tuple):
        return list(value)
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: _json(getattr(value, f.name)) for f in fields(value)}
    return value


def _annotation(hint: Any, meta: Any) -> Any:
    """The JSON-facing type of a dataclass field's type hint (tuples are lists)."""
    if get_origin(hint) is tuple:
        item = get_args(hint)[0]
        bounds = {k: meta[f"item_{k}"] for k in ("ge", "le") if f"item_{k}" in meta}
        return list[Annotated[item, Field(**bounds)]] if bounds else list[item]  # type: ignore[valid-type]
    if isinstance(hint, type) and is_dataclass(hint):
        return dataclass_model(hint)
    return hint


def _field_info(f: DataclassField, doc: str | None, **changes: Any) -> Any:
    meta = dict(f.metadata)
    kwargs: dict[str, Any] = {k: meta[k] for k in ("ge", "le", "gt", "lt") if k in meta}
    if "max_items" in meta:
        kwargs["max_length"] = meta["max_items"]
    extra = {"uniqueItems": True} if meta.get("unique") else None
    kwargs.update(changes)
    default = kwargs.pop("default", _default(f))
    doc = kwargs.pop("description", doc)
    return Field(default, description=doc, json_schema_extra=extra, **kwargs)  # type: ignore[arg-type]


def model_fields(cls: type, *, skip: tuple[str, ...] = (), changes: dict[str, dict[str, Any]] | None = None,
                 described: dict[str, str] | None = None) -> dict[str, Any]:
    """``create_model`` field definitions of dataclass ``cls``, each described by its docstring
    (None without one). ``changes[name]`` overrides Field arguments (a default, a bound);
    ``described`` appends to a description."""
    hints = get_type_hints(cls)
    docs = field_docs(cls)
    out: dict[str, Any] = {}
    for f in fields(cls):
        if f.name in skip:
            continue
        doc = docs.get(f.name)
        if doc:
            doc = f"{doc} {(described or {}).get(f.name, '')}".strip()
        change = dict((changes or {}).get(f.name, {}))
        annotation = change.pop("annotation", _annotation(hints[f.name], f.metadata))
        out[f.name] = (annotation, _field_info(f, doc, **change))
    return out


@cache
def dataclass_model(cls: type, name: str | None = None) -> type[BaseModel]:
    """A pydantic model of dataclass ``cls``: its fields documented, unknown keys refused."""
    return create_model(  # type: ignore[call-overload, no-any-return]
        name or cls.__name__,
        __config__=ConfigDict(extra="forbid"),
        __doc__=inspect.cleandoc(cls.__doc__ or ""),
        **model_fields(cls),
    )


def _preset_notes(values: dict[str, dict[str, Any]]) -> dict[str, str]:
    """"Presets: conservative X, aggressive Y." for each option a preset changes."""
    notes: dict[str, list[str]] = {}
    for preset, changed in values.items():
        if preset != DEFAULT_PRESET:
            for key, value in changed.items():
                notes.setdefault(key, []).append(f"{preset} {_json(value)}")
    return {key: f"Presets: {', '.join(parts)}." for key, parts in notes.items()}


def _common_presets() -> dict[str, dict[str, Any]]:
    standard = PRESETS[DEFAULT_PRESET]
    return {
        name: {f.name: getattr(config, f.name) for f in fields(TrainConfig)
               if f.name != "options" and getattr(config, f.name) != getattr(standard, f.name)}
        for name, config in PRESETS.items()
    }


def _family_common(name: str, family: Family) -> tuple[dict[str, dict[str, Any]], dict[str, str]]:
    """How the family narrows the common options (``Family.check_common``, its ``TRAINING``)."""
    others = ", ".join(n for n in FAMILIES if n != name)
    changes: dict[str, dict[str, Any]] = {"policy_type": {
        "annotation": Literal[name],
        "default": name if name == DEFAULT_POLICY_TYPE else ...,
        "description": f"The policy family: {name} for these options (others: {others})."
        + (" The default." if name == DEFAULT_POLICY_TYPE else ""),
    }}
    notes: dict[str, str] = {}
    if not family.ensembles:
        changes["ensemble_size"] = {"le": 1}
        notes["ensemble_size"] = f"{name} trains one member."
    if not family.mlp_head:
        changes["bound_actions"] = {"annotation": Literal[False]}
        changes["action_reg_coef"] = {"le": 0.0}
        notes["bound_actions"] = notes["action_reg_coef"] = "mlp only."
    for key, value in getattr(family.config, "TRAINING", {}).items():
        changes.setdefault(key, {})["default"] = value
        notes[key] = f"{name} default {value} (unless the request sets epochs or max_steps)."
    return changes, notes


def model_name(policy_type: str) -> str:
    return f"{policy_type.capitalize()}TrainConfig"


def family_model(name: str, family: Family) -> type[BaseModel]:
    """The ``config`` of a training job with ``policy_type`` ``name``: the common options (as the
    family takes them), then the family's own."""
    changes, notes = _family_common(name, family)
    common_notes = _preset_notes(_common_presets())
    described = {k: f"{common_notes.get(k, '')} {notes.get(k, '')}".strip() for k in {*common_notes, *notes}}
    family_fields = model_fields(family.config, described=_preset_notes(family.config.PRESETS))
    doc = inspect.cleandoc(family.config.__doc__ or "")
    return create_model(  # type: ignore[call-overload, no-any-return]
        model_name(name),
        __config__=ConfigDict(extra="forbid", title=f"policy_type {name}"),
        __doc__=f"policy_type {name}. {doc} Defaults: the standard preset"
        + (f", with the family's own {_json(family.config.TRAINING)}." if family.config.TRAINING else "."),
        **model_fields(TrainConfig, skip=("options",), changes=changes, described=described),
        **family_fields,
    )


CONFIG_MODELS: dict[str, type[BaseModel]] = {name: family_model(name, f) for name, f in FAMILIES.items()}
"""The documented ``config`` of each ``policy_type``."""

TrainConfigSchema = Annotated[  # type: ignore[valid-type]
    Union[tuple(CONFIG_MODELS.values())], Field(discriminator="policy_type")  # noqa: UP007
]
"""``config`` of POST /v1/training-jobs: one of ``CONFIG_MODELS``, chosen by ``policy_type``."""


def options_models(algorithms: dict[str, Any]) -> dict[str, type[BaseModel]]:
    """The documented (and validating) ``options`` model of each algorithm in ``algorithms``."""
    return {name: dataclass_model(a.options) for name, a in algorithms.items()}


OPTIONS_MAP = "x-algorithm-options"
"""The OpenAPI extension on ``options`` naming each algorithm's options model."""


def options_schema(models: dict[str, type[BaseModel]]) -> Any:
    """The documented type of ``options``: any one algorithm's options model."""
    return Union[tuple(models.values())]  # noqa: UP007


def options_field(models: dict[str, type[BaseModel]]) -> Any:
    """The ``options`` field: {} by default, described with each algorithm's options model."""
    each = [f"{name}: {m.__name__}" if m.model_fields else f"{name}: none" for name, m in models.items()]
    return Field(
        default_factory=dict,
        description=f"The algorithm's options, every one optional ({'; '.join(each)}); "
        "one the algorithm does not take is a 422 naming it.",
        json_schema_extra={OPTIONS_MAP: {name: m.__name__ for name, m in models.items()}},
    )


def _object(value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise PydanticCustomError("dict_type", "Input should be a valid dictionary")
    return value


def documented_object(schema: Any) -> Any:
    """A JSON object field parsed as a plain dict (the learning core validates it: one set of
    checks) and documented as ``schema`` in /openapi.json."""
    return Annotated[dict[str, Any], PlainValidator(_object, json_schema_input_type=schema)]


def _without_discriminator(schema: dict[str, Any]) -> None:
    # ReDoc 2.5 shows a property's oneOf as "any" when it has a discriminator (checked in
    # Chromium); each variant's const policy_type tells them apart all the same.
    schema.pop("discriminator", None)


def config_field() -> Any:
    """The ``config`` field: {} by default, documented as one model per ``policy_type``."""
    return Field(
        default_factory=dict, description=CONFIG_DESCRIPTION, json_schema_extra=_without_discriminator
    )


CONFIG_DESCRIPTION = (
    "Training options, every one optional (defaults: the preset's, `standard` without one). "
    "`policy_type` picks the policy family (" + ", ".join(FAMILIES) + ", default mlp); its own options sit "
    "next to the common ones. An option the family does not take is a 422 naming it."
)


def example_config(policy_type: str) -> dict[str, Any]:
    """A small valid ``config`` for ``policy_type``: the family's own options at their defaults,
    a short training run."""
    options = {f.name: _json(_default(f)) for f in fields(FAMILIES[policy_type].config)}
    kept = dict(list(options.items())[:3])
    own_length = "max_steps" in getattr(FAMILIES[policy_type].config, "TRAINING", {})
    length = {"max_steps": 200} if own_length else {"epochs": 20}
    return {"policy_type": policy_type, "hidden_dims": [64, 64], **length, **kept}


def undocumented(model: type[BaseModel]) -> list[str]:
    """``Model.field`` for every field of ``model`` and the models it nests that has no description."""
    items = model.model_fields.items()
    missing = [f"{model.__name__}.{name}" for name, info in items if not info.description]
    for info in model.model_fields.values():
        for nested in _models_in(info.annotation):
            missing += undocumented(nested)
    return missing


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    return [m for arg in get_args(annotation) for m in _models_in(arg)]


EXAMPLE_DATASET = "<id from POST /v1/datasets>"
EXAMPLE_ENV = "Pendulum-v1"
EXAMPLE_REWARD = {"policy": "pendulum-airl"}


def training_examples(algorithms: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """OpenAPI ``examples`` of POST /v1/training-jobs ("Try it out" starts from the first):
    one bc job per policy family, then one per other algorithm with its options' defaults."""
    examples = {
        f"bc, policy_type {name}": {
            "summary": f"Behavioural cloning, policy_type {name} (a short run)",
            "value": {"dataset_id": EXAMPLE_DATASET, "policy_name": f"pendulum-{name}",
                      "config": example_config(name)},
        }
        for name in FAMILIES
    }
    for name, algorithm in algorithms.items():
        if name == "bc":
            continue
        needs = algorithm.requires
        options = {f.name: _json(_default(f)) for f in fields(algorithm.options)}
        value: dict[str, Any] = {"policy_name": f"pendulum-{name}", "algorithm": name, "env_id": EXAMPLE_ENV}
        if needs.dataset:
            value["dataset_id"] = EXAMPLE_DATASET
        if needs.reward:
            value["reward"] = EXAMPLE_REWARD
        value |= {"config": {"hidden_dims": [64, 64]}, "options": dict(list(options.items())[:3])}
        examples[name] = {"summary": algorithm.summary.split(":")[0], "value": value}
    return examples


def execution_field(name: str) -> Any:
    """The Field of evaluation option ``name`` (``learning.envs.chunk_execution.Execution``):
    its docstring and bounds, default None (the policy's own, from its spec)."""
    from learning.envs.chunk_execution import Execution

    f = next(f for f in fields(Execution) if f.name == name)
    doc = f"Chunked policies. {field_docs(Execution)[name]} Default: the policy's own (its config's {name})."
    return _field_info(f, doc, default=None)
