"""The request models generated from the config dataclasses (``app.schemas.configs``): every
field described, and every documented bound, enum and default exactly what the dataclasses'
own checks accept - the schema describes the one set of checks, it cannot drift from it."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import pytest
from pydantic import BaseModel, TypeAdapter

from app.schemas.configs import (
    CONFIG_MODELS,
    TrainConfigSchema,
    dataclass_model,
    training_examples,
    undocumented,
)
from app.schemas.evaluations import EvaluationCreate
from app.schemas.training import OPTIONS, TrainingJobCreate
from learning.algos.registry import ALGORITHMS, options_for
from learning.envs.chunk_execution import Execution
from learning.models.registry import FAMILIES
from learning.train.config import TrainConfig

COMPANIONS: dict[str, dict[str, Any]] = {
    "sampling_steps": {"diffusion_steps": 1000},  # at most diffusion_steps
    "diffusion_steps": {"sampling_steps": 1},
    "num_heads": {"d_model": 64},  # divides d_model
}
"""Options a probe at another option's bound needs (its checks compare the two)."""


def defs() -> dict[str, Any]:
    return TypeAdapter(TrainConfigSchema).json_schema()["$defs"]


def family_schemas() -> list[tuple[str, dict[str, Any]]]:
    every = defs()
    return [(name, every[model.__name__]) for name, model in CONFIG_MODELS.items()]


def probes(prop: dict[str, Any]) -> list[tuple[Any, bool]]:
    """(value, accepted per the schema) at and just past each documented bound and enum."""
    prop = next((p for p in prop.get("anyOf", [prop]) if p.get("type") != "null"), prop)
    kind = prop.get("type")
    out: list[tuple[Any, bool]] = []
    if "enum" in prop or "const" in prop:
        allowed = prop.get("enum", [prop.get("const")])
        out += [(v, True) for v in allowed]
        outside = {"string": "not-a-choice", "boolean": not allowed[0]}.get(kind)
        out.append((outside, False))
    step = 1 if kind == "integer" else 1e-6
    for key, sign, inclusive in (("minimum", -1, True), ("maximum", 1, True),
                                 ("exclusiveMinimum", 1, False), ("exclusiveMaximum", -1, False)):
        if key in prop:
            bound = prop[key]
            if inclusive:
                out += [(bound, True), (bound + sign * step, False)]
            else:
                out += [(bound, False), (bound + sign * step, True)]
    if kind == "array":
        items = prop["items"]
        for value, ok in probes(items):
            out.append(([value], ok))
        if "maxItems" in prop:
            out += [([1] * prop["maxItems"], True), ([1] * (prop["maxItems"] + 1), False)]
        if prop.get("uniqueItems"):
            out.append(([1, 1], False))
    return out


def accepted(build, name: str, value: Any) -> bool:
    """Whether ``build`` accepts ``value`` for ``name``; a refusal must name the field."""
    try:
        build(value)
    except ValueError as exc:
        assert name in str(exc), (name, value, str(exc))
        return False
    return True


class TestDescriptions:
    def test_every_config_and_option_field_is_described(self):
        models: list[type[BaseModel]] = [*CONFIG_MODELS.values(), *OPTIONS.values()]
        assert [m for model in models for m in undocumented(model)] == []
        for name in ("execute_steps", "temporal_ensemble"):
            assert EvaluationCreate.model_fields[name].description

    def test_a_field_without_a_docstring_is_reported(self):
        @dataclass(frozen=True)
        class Half:
            said: int = 1
            """Documented."""
            unsaid: int = 2

        assert undocumented(dataclass_model(Half)) == ["Half.unsaid"]

    def test_each_family_documents_all_of_its_options(self):
        for name, schema in family_schemas():
            props = set(schema["properties"])
            assert set(FAMILIES[name].config.option_names()) <= props
            assert {"hidden_dims", "lr", "epochs", "augmentation", "policy_type"} <= props
            assert schema["additionalProperties"] is False
            assert schema["properties"]["policy_type"]["const"] == name


class TestSchemaIsTheChecks:
    @pytest.mark.parametrize("policy_type", list(FAMILIES))
    def test_bounds_and_enums_are_what_from_dict_accepts(self, policy_type):
        schema = dict(family_schemas())[policy_type]
        probed = 0
        for field, prop in schema["properties"].items():
            if field == "policy_type":
                continue
            for value, ok in probes(prop):
                def build(v, field=field):
                    companions = COMPANIONS.get(field, {})
                    return TrainConfig.from_dict({"policy_type": policy_type, **companions, field: v})
                assert accepted(build, field, value) == ok, (policy_type, field, value, ok)
                probed += 1
        assert probed > 20

    def test_defaults_are_the_standard_preset(self):
        for policy_type, schema in family_schemas():
            config = TrainConfig.from_dict({"policy_type": policy_type}).to_dict()
            for field, prop in schema["properties"].items():
                if "default" in prop:
                    assert prop["default"] == config[field], (policy_type, field)

    def test_augmentation(self):
        schema = defs()["Augmentation"]
        for field, prop in schema["properties"].items():
            for value, ok in probes(prop):
                def build(v, f=field):
                    return TrainConfig.from_dict({"augmentation": {f: v}})
                assert accepted(build, field, value) == ok

    @pytest.mark.parametrize("algorithm", list(ALGORITHMS))
    def test_algorithm_options(self, algorithm):
        schema = OPTIONS[algorithm].model_json_schema()
        assert schema["additionalProperties"] is False
        for field, prop in schema.get("properties", {}).items():
            assert prop["default"] == getattr(ALGORITHMS[algorithm].options(), field)
            for value, ok in probes(prop):
                def build(v, f=field):
                    return options_for(algorithm, {f: v})
                assert accepted(build, field, value) == ok, (field, value)

    def test_evaluation_execution_options(self):
        props = EvaluationCreate.model_json_schema()["properties"]
        for field in ("execute_steps", "temporal_ensemble"):
            for value, ok in probes(props[field]):
                def build(v, f=field):
                    Execution(**{f: v}).check(chunk_size=10**6)
                assert accepted(build, field, value) == ok, (field, value)


def test_probes_can_fail():
    """A bound the checks do not make is caught (the probe of a wrong schema disagrees)."""
    wrong = {"type": "integer", "minimum": 5}
    def build(v):
        return TrainConfig.from_dict({"epochs": v})
    results = [accepted(build, "epochs", v) == ok for v, ok in probes(wrong)]
    assert not all(results)
    assert math.isfinite(defs()["MlpTrainConfig"]["properties"]["lr"]["maximum"])


class TestExamples:
    def test_one_per_family_and_per_algorithm_all_valid(self):
        examples = training_examples(ALGORITHMS)
        families = {e["value"].get("config", {}).get("policy_type") for e in examples.values()}
        assert set(FAMILIES) <= families
        assert {e["value"].get("algorithm", "bc") for e in examples.values()} == set(ALGORITHMS)
        for example in examples.values():
            body = TrainingJobCreate.model_validate(example["value"])
            TrainConfig.from_dict(body.config)
            options_for(body.algorithm, OPTIONS[body.algorithm].model_validate(body.options).model_dump())
