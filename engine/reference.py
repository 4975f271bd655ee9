"""What the registered plugins offer, from the same models that validate recipes: the
``plugins`` listing and the recipes' JSON Schema (``schema``)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel
from pydantic.json_schema import models_json_schema

from microalign.engine.recipe import Recipe
from microalign.engine.registry import Registry, device_refs

__all__ = ["describe_plugins", "format_plugins", "recipe_schema"]


def _fields(model: type[BaseModel]) -> list[dict[str, Any]]:
    schema = model.model_json_schema()
    props = schema.get("properties", {})
    required = set(schema.get("required", []))
    refs = dict(device_refs(model))
    out = []
    for name, info in model.model_fields.items():
        key = info.alias or name
        prop = props.get(key, {})
        entry: dict[str, Any] = {
            "name": key,
            "type": _type_text(prop, schema.get("$defs", {})),
            "required": key in required,
            "description": info.description or "",
        }
        if key not in required:
            entry["default"] = prop.get("default")
        if name in refs:
            entry["device"] = refs[name].kind.__name__
        out.append(entry)
    return out


def _type_text(prop: dict[str, Any], defs: dict[str, Any]) -> str:
    if "$ref" in prop:
        return str(prop["$ref"]).rsplit("/", 1)[-1]
    if "anyOf" in prop:
        return " | ".join(_type_text(p, defs) for p in prop["anyOf"])
    if "enum" in prop:
        return " | ".join(repr(v) for v in prop["enum"])
    if "const" in prop:
        return repr(prop["const"])
    t = prop.get("type", "any")
    if t == "array":
        if "prefixItems" in prop:
            return "[" + ", ".join(_type_text(p, defs) for p in prop["prefixItems"]) + "]"
        return f"list[{_type_text(prop.get('items', {}), defs)}]"
    return str(t)


def describe_plugins(registry: Registry) -> dict[str, Any]:
    """Every step and device type with its parameters (and a step's outputs)."""
    return {
        "steps": [
            {
                "name": s.name,
                "plugin": s.plugin,
                "description": s.description,
                "params": _fields(s.params),
                "outputs": _fields(s.outputs),
            }
            for s in sorted(registry.steps.values(), key=lambda s: s.name)
        ],
        "devices": [
            {
                "name": d.name,
                "plugin": d.plugin,
                "description": d.description,
                "simulated": d.simulated,
                "params": _fields(d.params),
            }
            for d in sorted(registry.devices.values(), key=lambda d: d.name)
        ],
    }


def format_plugins(info: dict[str, Any]) -> str:
    lines: list[str] = []
    for section, title in (("steps", "Step types"), ("devices", "Device types")):
        lines.append(f"{title}:")
        for entry in info[section]:
            sim = " (simulated)" if entry.get("simulated") else ""
            lines.append(f"\n  {entry['name']}{sim}  [{entry['plugin']}]")
            if entry["description"]:
                lines.append(f"    {entry['description']}")
            for group in ("params", "outputs"):
                fields = entry.get(group)
                if not fields:
                    continue
                lines.append(f"    {group}:")
                for f in fields:
                    default = "" if f["required"] else f" = {f.get('default')!r}"
                    dev = f" (device: {f['device']})" if "device" in f else ""
                    lines.append(f"      {f['name']}: {f['type']}{default}{dev}  {f['description']}")
        lines.append("")
    return "\n".join(lines)


_RECIPE_MODELS = {"Recipe", "Step", "RepeatItem", "Repeat", "DeviceSpec", "DeviceFake"}
_REFERENCE = {"type": "string", "pattern": r"\$\{", "description": "A ${...} reference or expression."}


def _allow_references(schema: dict[str, Any]) -> None:
    """Let every property (and list element) of a parameter model be a ``${...}`` string too, as
    the checker allows; its type is checked when the recipe is validated, not by the editor."""
    props = schema.get("properties", {})
    for name, prop in props.items():
        props[name] = _or_reference(prop)


def _or_reference(prop: dict[str, Any]) -> dict[str, Any]:
    inner = dict(prop)
    if isinstance(inner.get("items"), dict):
        inner["items"] = _or_reference(inner["items"])
    if isinstance(inner.get("prefixItems"), list):
        inner["prefixItems"] = [_or_reference(p) for p in inner["prefixItems"]]
    outer: dict[str, Any] = {k: inner.pop(k) for k in ("description", "default", "title") if k in inner}
    return {**outer, "anyOf": [inner, _REFERENCE]}


def recipe_schema(registry: Registry) -> dict[str, Any]:
    """The JSON Schema of a recipe, with each step's and device's ``with:`` checked against its
    type's Params by ``if use == T then with: Params(T)``."""
    steps = sorted(registry.steps.values(), key=lambda s: s.name)
    devices = sorted(registry.devices.values(), key=lambda d: d.name)
    models: list[tuple[type[BaseModel], Literal["validation"]]] = [(Recipe, "validation")]
    models += [(s.params, "validation") for s in steps] + [(d.params, "validation") for d in devices]
    refs, schema = models_json_schema(models, title="microalign recipe")
    defs = schema["$defs"]
    for name, definition in defs.items():
        if name not in _RECIPE_MODELS:  # a parameter model: any value may be a ${...} instead
            _allow_references(definition)

    def rules(kinds: list[Any]) -> list[dict[str, Any]]:
        return [
            {
                "if": {"properties": {"use": {"const": k.name}}, "required": ["use"]},
                "then": {"properties": {"with": refs[(k.params, "validation")]}},
            }
            for k in kinds
        ]

    defs["Step"]["allOf"] = rules(steps)
    defs["Step"]["properties"]["use"]["enum"] = [s.name for s in steps]
    for name in ("DeviceSpec", "DeviceFake"):
        defs[name]["allOf"] = rules(devices)
    root = dict(refs[(Recipe, "validation")])
    out = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "microalign recipe",
        **defs[root["$ref"].rsplit("/", 1)[-1]],
        "$defs": defs,
    }
    return out
