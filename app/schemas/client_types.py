"""Renders the Python client's request types (``client/bcserve_client/requests.py``) from
/openapi.json: a ``TypedDict`` per request model (each training ``config`` family, each
algorithm's ``options``, the training and evaluation bodies), field docstrings from the
descriptions, bounds and defaults; and the names the CLI's help lists. The client stays
httpx + numpy: it gets a file, not an import of the server.

``python -m app.schemas.client_types`` rewrites the file; ``tests/client/test_request_types.py``
fails when it differs from what the server's document gives.
"""

from __future__ import annotations

import json
import sys
import textwrap
from pathlib import Path
from typing import Any

from app.schemas.configs import OPTIONS_MAP

ROOTS = ("TrainingJobCreate", "EvaluationCreate")
"""The request bodies whose models the client gets (and every model they reference)."""
ALIASES = {
    ("TrainingJobCreate", "config"): "TrainConfig",
    ("TrainingJobCreate", "options"): "AlgorithmOptions",
}
"""Names for the unions of these properties."""
TARGET = Path(__file__).resolve().parents[2] / "client" / "bcserve_client" / "requests.py"
WIDTH = 100
HEADER = '''"""Request types of the bcserve API: ``config`` of a training job per policy family, ``options``
per algorithm, the training and evaluation bodies (``TypedDict``s: plain dicts, checked by type
checkers), and the names they use.

Generated from the server's /openapi.json by ``python -m app.schemas.client_types``; do not edit
(``tests/client/test_request_types.py`` fails when this file and the server's document differ).
"""

from __future__ import annotations

from typing import Literal, Required, TypedDict
'''


def _ref(schema: dict[str, Any]) -> str | None:
    ref = schema.get("$ref")
    return ref.rsplit("/", 1)[1] if ref else None


def _python_type(schema: dict[str, Any]) -> str:
    if name := _ref(schema):
        return name
    if "const" in schema:
        return f"Literal[{_literal(schema['const'])}]"
    if "enum" in schema:
        return f"Literal[{', '.join(_literal(v) for v in schema['enum'])}]"
    for key in ("oneOf", "anyOf"):
        if key in schema:
            return " | ".join(dict.fromkeys(_python_type(s) for s in schema[key]))
    kind = schema.get("type")
    if kind == "array":
        return f"list[{_python_type(schema.get('items', {}))}]"
    simple = {"integer": "int", "number": "float", "boolean": "bool", "string": "str", "null": "None"}
    if kind in simple:
        return simple[kind]
    return "dict[str, object]" if kind == "object" else "object"


def _literal(value: Any) -> str:
    """Python source of a JSON value, double-quoted as ruff wants."""
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, tuple | list):
        inner = ", ".join(_literal(v) for v in value)
        return f"({inner},)" if isinstance(value, tuple) and len(value) == 1 else (
            f"({inner})" if isinstance(value, tuple) else f"[{inner}]")
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_literal(k)}: {_literal(v)}" for k, v in value.items()) + "}"
    return repr(value)


def _number(value: Any, kind: str | None) -> Any:
    """An integer bound as an int (the document may carry it as a float)."""
    return int(value) if kind == "integer" and isinstance(value, float) and value.is_integer() else value


def _constraints(schema: dict[str, Any]) -> str:
    """'range [1, 32]', '<= 16 items'... of a property (the non-null branch of an optional one)."""
    schema = next((s for s in schema.get("anyOf", [schema]) if s.get("type") != "null"), schema)
    kind = schema.get("type")
    schema = {k: _number(v, kind) for k, v in schema.items()}
    parts = []
    if {"minimum", "exclusiveMinimum", "maximum", "exclusiveMaximum"} & set(schema):
        low = f"[{schema['minimum']}" if "minimum" in schema else f"({schema.get('exclusiveMinimum', '-inf')}"
        high = f"{schema['maximum']}]" if "maximum" in schema else f"{schema.get('exclusiveMaximum', 'inf')})"
        parts.append(f"range {low}, {high}")
    if "maxItems" in schema:
        parts.append(f"at most {schema['maxItems']} items")
    items = schema.get("items", {})
    if "minimum" in items or "maximum" in items:
        kind = items.get("type")
        low, high = _number(items.get("minimum", "-inf"), kind), _number(items.get("maximum", "inf"), kind)
        parts.append(f"items in [{low}, {high}]")
    if schema.get("uniqueItems"):
        parts.append("distinct")
    return "; ".join(parts)


def _docstring(text: str, indent: str) -> list[str]:
    text = text.replace("\\", "\\\\").replace('"""', '\\"\\"\\"')
    lines = textwrap.wrap(text, WIDTH - len(indent) - 3) or [""]
    if len(lines) == 1:
        return [f'{indent}"""{lines[0]}"""']
    return [f'{indent}"""{lines[0]}', *(f"{indent}{line}" for line in lines[1:-1]), f'{indent}{lines[-1]}"""']


def _property_doc(schema: dict[str, Any]) -> str:
    words = [schema.get("description", "").strip()]
    if extra := _constraints(schema):
        words.append(f"{extra.capitalize()}.")
    if "default" in schema:
        words.append(f"Default {json.dumps(schema['default'])}.")
    return " ".join(w for w in words if w)


def _reachable(components: dict[str, Any]) -> list[str]:
    """The models ``ROOTS`` reference, each after the ones it references."""
    order: list[str] = []

    def visit(name: str) -> None:
        if name in order:
            return
        for child in _refs_in(components[name]):
            if child != name:
                visit(child)
        order.append(name)

    for root in ROOTS:
        visit(root)
    return order


def _refs_in(schema: Any) -> list[str]:
    if isinstance(schema, dict):
        ref = _ref(schema)
        found = [ref] if ref else []
        return found + [r for value in schema.values() for r in _refs_in(value)]
    if isinstance(schema, list):
        return [r for value in schema for r in _refs_in(value)]
    return []


def _typed_dict(name: str, schema: dict[str, Any]) -> list[str]:
    lines = [f"class {name}(TypedDict, total=False):"]
    lines += _docstring(schema.get("description", name), "    ")
    required = set(schema.get("required", []))
    for prop, sub in schema.get("properties", {}).items():
        annotation = ALIASES.get((name, prop)) or _python_type(sub)
        lines.append(f"    {prop}: {f'Required[{annotation}]' if prop in required else annotation}")
        if doc := _property_doc(sub):
            lines += _docstring(doc, "    ")
    if not schema.get("properties"):
        lines.append("    pass" if len(lines) == 1 else "")
    return [line for line in lines if line != ""]


def render(document: dict[str, Any]) -> str:
    """The client's ``requests.py`` for the OpenAPI ``document``."""
    components = document["components"]["schemas"]
    out = [HEADER]
    for name in _reachable(components):
        out.append("\n" + "\n".join(_typed_dict(name, components[name])) + "\n")
    body = components["TrainingJobCreate"]["properties"]
    for (model, prop), alias in ALIASES.items():
        union = components[model]["properties"][prop]
        members = [_ref(s) for s in union.get("oneOf", union.get("anyOf", []))]
        out.append(f"{alias} = {' | '.join(m for m in members if m)}")
    families = [components[_ref(s)] for s in body["config"]["oneOf"]]  # type: ignore[index]
    family_names = [f["properties"]["policy_type"]["const"] for f in families]
    common = [p for p in families[0]["properties"] if all(p in f["properties"] for f in families)]
    algorithms = body["algorithm"]["enum"]
    models = body["options"][OPTIONS_MAP]
    by_algorithm = {a: tuple(components[models[a]].get("properties", {})) for a in algorithms}
    presets = next(s["enum"] for s in body["preset"]["anyOf"] if "enum" in s)
    out.append("")
    out.append(f"POLICY_TYPES: tuple[str, ...] = {_literal(tuple(family_names))}")
    out.append(f"ALGORITHMS: tuple[str, ...] = {_literal(tuple(algorithms))}")
    out.append(f"PRESETS: tuple[str, ...] = {_literal(tuple(presets))}")
    out.append(_names("COMMON_OPTIONS", tuple(p for p in common if p != "policy_type")))
    out.append('"""``config`` keys every policy family takes."""')
    family_options = {n: tuple(p for p in f["properties"] if p not in common)
                      for n, f in zip(family_names, families, strict=True)}
    out.append(_mapping("FAMILY_OPTIONS", family_options, "Each policy family's own ``config`` keys."))
    out.append(_mapping("ALGORITHM_OPTIONS", by_algorithm, "Each algorithm's ``options`` keys."))
    return "\n".join(out) + "\n"


def _names(name: str, names: tuple[str, ...]) -> str:
    return f"{name}: tuple[str, ...] = {_wrapped(names, '')}"


def _wrapped(names: tuple[str, ...], indent: str) -> str:
    """A tuple of strings as source, one line if it fits, else wrapped at ``WIDTH``."""
    one = _literal(names)
    if len(indent) + len(one) + 40 <= WIDTH:
        return one
    lines, line = ["("], indent + "   "
    for item in names:
        if len(line) + len(item) + 4 > WIDTH:
            lines.append(line.rstrip())
            line = indent + "   "
        line += f" {_literal(item)},"
    return "\n".join([*lines, line.rstrip(), indent + ")"])


def _mapping(name: str, values: dict[str, tuple], doc: str) -> str:
    lines = [f"{name}: dict[str, tuple[str, ...]] = {{"]
    for key, names in values.items():
        lines.append(f"    {_literal(key)}: {_wrapped(names, '    ')},")
    return "\n".join([*lines, "}", f'"""{doc}"""'])


def main() -> None:
    from app.main import create_app

    text = render(create_app().openapi())
    if sys.argv[1:] == ["--check"]:
        sys.exit(0 if TARGET.read_text() == text else 1)
    TARGET.write_text(text)
    print(f"wrote {TARGET}")


if __name__ == "__main__":
    main()
