"""What the registered plugins offer, from the same models that validate recipes: the
``plugins`` listing and the recipes' JSON Schema (``schema``)."""

from __future__ import annotations

import inspect
import textwrap
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Annotated, Any, Literal, get_args, get_origin

from pydantic import BaseModel
from pydantic.json_schema import models_json_schema

from microalign.engine._core.registry import DeviceType, Registry, StepType, device_refs
from microalign.engine._recipe.model import Recipe

if TYPE_CHECKING:
    from microalign.engine._core.manager import DisabledPlugin, HooklessPlugin

__all__ = ["describe_plugins", "format_plugins", "markdown_reference", "recipe_schema"]


def _paragraph(doc: str | None) -> str:
    """The first paragraph of a docstring, on one line."""
    return " ".join((doc or "").strip().split("\n\n")[0].split())


def _description(kind: StepType | DeviceType) -> str:
    """A type's whole description. The registry keeps the first line of the docstring, which
    may stop mid-sentence; this is the first paragraph of that docstring, which ends where its
    author ended it (a description given otherwise is kept as it is)."""
    source = kind.run if isinstance(kind, StepType) else kind.cls
    whole = _paragraph(inspect.getdoc(source))
    first = " ".join(kind.description.split())
    return whole if first and whole.startswith(first) else kind.description


def _models_in(tp: Any, at: str = "") -> list[tuple[type[BaseModel], str]]:
    """The models a parameter's type holds, each with where its fields go below the parameter:
    ``""`` (the value itself), ``".<name>"`` (each value of a map), ``"[]"`` (each item)."""
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return [(tp, at)]
    origin, args = get_origin(tp), get_args(tp)
    if origin is Annotated:
        return _models_in(args[0], at)
    if isinstance(origin, type) and issubclass(origin, Mapping) and len(args) == 2:
        return _models_in(args[1], at + ".<name>")
    if isinstance(origin, type) and issubclass(origin, Sequence | set | frozenset):
        return [m for a in args if a is not Ellipsis for m in _models_in(a, at + "[]")]
    return [m for a in args for m in _models_in(a, at)]


def _fields(
    model: type[BaseModel], path: str = "", within: tuple[type[BaseModel], ...] = ()
) -> list[dict[str, Any]]:
    """A model's fields: name, type, whether required, default, description, the device kind a
    device name must provide, and the fields of a model used as the type (``fields``, with
    ``fields_path``: where they are written, from the top of ``with:``)."""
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
            factory = info.default_factory
            if factory is not None and "default" not in prop:
                entry["default_factory"] = (
                    f"{factory.__name__}()" if isinstance(factory, type) else "computed"
                )
        if name in refs:
            entry["device"] = refs[name].kind.__name__
        nested = {m: at for m, at in _models_in(info.annotation) if m not in within and m is not model}
        if len(nested) == 1:  # a union of several models is named by its type (and in the Markdown)
            ((sub, at),) = nested.items()
            entry["fields_path"] = f"{path}{key}{at}"
            entry["fields"] = _fields(sub, entry["fields_path"] + ".", (*within, model))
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
    if t == "object" and isinstance(prop.get("additionalProperties"), dict):
        return f"map[string, {_type_text(prop['additionalProperties'], defs)}]"
    if t == "array":
        if "prefixItems" in prop:
            return "[" + ", ".join(_type_text(p, defs) for p in prop["prefixItems"]) + "]"
        return f"list[{_type_text(prop.get('items', {}), defs)}]"
    return str(t)


def describe_plugins(
    registry: Registry,
    disabled: Sequence[DisabledPlugin] = (),
    hookless: Sequence[HooklessPlugin] = (),
) -> dict[str, Any]:
    """Every step and device type with its parameters (and a step's outputs); the installed
    plugins left out because they failed, and the plugins that register no hooks."""
    return {
        "steps": [
            {
                "name": s.name,
                "plugin": s.plugin,
                "description": _description(s),
                "params": _fields(s.params),
                "outputs": _fields(s.outputs),
            }
            for s in sorted(registry.steps.values(), key=lambda s: s.name)
        ],
        "devices": [
            {
                "name": d.name,
                "plugin": d.plugin,
                "description": _description(d),
                "simulated": d.simulated,
                "params": _fields(d.params),
            }
            for d in sorted(registry.devices.values(), key=lambda d: d.name)
        ],
        "disabled": [d.as_json() for d in disabled],
        "no_hooks": [h.as_json() for h in hookless],
    }


def _wrapped(text: str, indent: int, width: int | None, hang: int = 4) -> list[str]:
    """``text`` indented; with a width, wrapped at spaces onto continuation lines ``hang``
    further in (never cut); without one (not a terminal), on one line."""
    if width is None:
        return [" " * indent + text]
    return textwrap.wrap(
        text,
        width=max(width, indent + 40),
        initial_indent=" " * indent,
        subsequent_indent=" " * (indent + hang),
        break_long_words=False,
        break_on_hyphens=False,
    ) or [""]


def _field_lines(fields: list[dict[str, Any]], indent: int, width: int | None) -> list[str]:
    lines: list[str] = []
    for f in fields:
        default = "" if f["required"] else f" = {f.get('default')!r}"
        dev = f" (device: {f['device']})" if "device" in f else ""
        about = f"  {f['description']}" if f["description"] else ""
        lines += _wrapped(f"{f['name']}: {f['type']}{default}{dev}{about}", indent, width)
        if f.get("fields"):  # a model as the type: its fields, under it
            lines += _field_lines(f["fields"], indent + 2, width)
    return lines


def format_plugins(info: dict[str, Any], width: int | None = None) -> str:
    """The ``microalign plugins`` listing; ``width`` (a terminal's) wraps long lines."""
    lines: list[str] = []
    for section, title in (("steps", "Step types"), ("devices", "Device types")):
        lines.append(f"{title}:")
        for entry in info[section]:
            sim = " (simulated)" if entry.get("simulated") else ""
            lines.append(f"\n  {entry['name']}{sim}  [{entry['plugin']}]")
            if entry["description"]:
                lines += _wrapped(entry["description"], 4, width, hang=0)
            for group in ("params", "outputs"):
                fields = entry.get(group)
                if not fields:
                    continue
                lines.append(f"    {group}:")
                lines += _field_lines(fields, 6, width)
        lines.append("")
    if info.get("disabled"):
        lines.append("Disabled plugins (they failed to load; their types are missing above):")
        for d in info["disabled"]:
            lines += _wrapped(d["message"], 2, width)
        lines.append("")
    if info.get("no_hooks"):
        lines.append("Plugins that register nothing:")
        for h in info["no_hooks"]:
            lines += _wrapped(h["message"], 2, width)
        lines.append("")
    return "\n".join(lines)


def _cell(text: Any) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _default_text(entry: dict[str, Any]) -> str:
    if entry["required"]:
        return "required"
    factory = entry.get("default_factory")
    if factory == "computed":
        return "computed (see description)"
    return f"`{factory}`" if factory else f"`{entry.get('default')!r}`"


def _table(fields: list[dict[str, Any]], with_default: bool) -> list[str]:
    if not fields:
        return ["(none)", ""]
    head = "| name | type | default | description |" if with_default else "| name | type | description |"
    rule = "|---|---|---|---|" if with_default else "|---|---|---|"
    rows = [head, rule]

    def add(fields: list[dict[str, Any]], path: str) -> None:
        for f in fields:
            kind = _cell(f["type"]) + (f" (device: {f['device']})" if "device" in f else "")
            cells = (
                [f"`{path}{f['name']}`", kind]
                + ([_default_text(f)] if with_default else [])
                + [_cell(f["description"])]
            )
            rows.append("| " + " | ".join(cells) + " |")
            if f.get("fields"):  # a model as the type: its fields, by their path below this one
                add(f["fields"], f["fields_path"] + ".")

    add(fields, "")
    return [*rows, ""]


def _nested(models: list[type[BaseModel]]) -> list[type[BaseModel]]:
    """The models used inside parameter models (a region, a camera's view), depth first."""
    seen: dict[str, type[BaseModel]] = {}

    def visit(tp: Any) -> None:
        if isinstance(tp, type) and issubclass(tp, BaseModel):
            if tp.__name__ not in seen:
                seen[tp.__name__] = tp
                for info in tp.model_fields.values():
                    visit(info.annotation)
            return
        for arg in getattr(tp, "__args__", ()) or ():
            visit(arg)

    for m in models:
        for info in m.model_fields.values():
            visit(info.annotation)
    return [seen[k] for k in sorted(seen)]


def markdown_reference(registry: Registry) -> str:
    """Every step and device type, its parameters (type, default, description) and a step's
    outputs, as Markdown: ``microalign plugins --markdown``, committed as docs/reference.md."""
    lines = [
        "# Reference: step and device types",
        "",
        "Generated by `microalign plugins --markdown` from the models that validate recipes (built-in",
        "plugins only); do not edit by hand: a test fails when this file is stale. Units are in the",
        "names (`_um`, `_deg`, `_px`, `_s`); every parameter may also be a `${...}` reference.",
        "",
        "## Step types",
        "",
    ]
    steps = sorted(registry.steps.values(), key=lambda s: s.name)
    for s in steps:
        lines += [
            f"### `{s.name}`",
            "",
            _description(s) or "(no description)",
            "",
            f"Plugin: `{s.plugin}`.",
            "",
        ]
        lines += [
            "Parameters:",
            "",
            *_table(_fields(s.params), True),
            "Outputs:",
            "",
            *_table(_fields(s.outputs), False),
        ]
    lines += ["## Device types", ""]
    devices = sorted(registry.devices.values(), key=lambda d: d.name)
    for d in devices:
        sim = " Simulated: usable by `--dry-run` as it is." if d.simulated else ""
        lines += [
            f"### `{d.name}`",
            "",
            _description(d) or "(no description)",
            "",
            f"Plugin: `{d.plugin}`.{sim}",
            "",
        ]
        lines += ["Parameters:", "", *_table(_fields(d.params), True)]
    nested = _nested([s.params for s in steps] + [d.params for d in devices])
    if nested:
        lines += ["## Parameter types", "", "Models used inside the parameters above.", ""]
        for m in nested:
            doc = _paragraph(m.__doc__)
            lines += [f"### `{m.__name__}`", "", *([doc, ""] if doc else []), *_table(_fields(m), True)]
    return "\n".join(lines).rstrip() + "\n"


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
