"""Checking a recipe against the registered plugins, and compiling it for the runner.

Everything that can be known before a device opens is checked here, and every problem is
collected with its location: the recipe's shape, device and step types, their parameters,
device capabilities, the ``${...}`` references (the step exists earlier, declares the output,
the types fit) and conditions. A part whose shape is wrong is reported once and then treated
as unknown, so that the rest of the recipe is still checked without a cascade of follow-on
errors. The result, a :class:`Compiled` recipe, is what the runner runs.
"""

from __future__ import annotations

import difflib
import errno
import functools
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, TypeVar

from pydantic import BaseModel, ValidationError

from microalign.engine._core.errors import Diagnostics
from microalign.engine._core.kinds import moving_kind_of_type
from microalign.engine._core.registry import DeviceType, Registry, device_refs
from microalign.engine._recipe import expr, shipped, standin
from microalign.engine._recipe.compiled import (
    Compiled,
    CompiledDevice,
    CompiledRepeat,
    CompiledStep,
    CompiledWatch,
    Mode,
)
from microalign.engine._recipe.located import (
    data_path,
    model_keys,
    report_errors,
    report_validation,
    validate_strict,
)
from microalign.engine._recipe.model import DeviceSpec, Recipe, RepeatItem, Step, Watch
from microalign.engine._recipe.salvage import Item, Placeholder, fields_of, model_at, salvage
from microalign.engine._recipe.source import Located, Path_
from microalign.engine._recipe.types import SchemaNode, fits, type_of_value
from microalign.engine.protocols import Camera, Warnings

__all__ = ["Compiled", "check"]

M = TypeVar("M", bound=BaseModel)
REPEAT_OUTPUTS = SchemaNode(
    {"type": "object", "properties": {"iterations": {"type": "integer"}, "converged": {"type": "boolean"}}}
)
UNKNOWN = SchemaNode({})
_UNKNOWN: Any = object()
"""A template's value that is not known before the run."""


def _top_level_fields(model: type[BaseModel]) -> Callable[[Path_], list[str] | None]:
    """The keys allowed at the top of a ``with:`` block (for "did you mean")."""
    return lambda path: None if path else model_keys(model)


def _suggest(name: str, known: list[str]) -> str:
    close = difflib.get_close_matches(name, known, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _kind_name(kind: type) -> str:
    dtype = getattr(kind, "device_type", None)
    return dtype.name if isinstance(dtype, DeviceType) else kind.__name__


class _Checker:
    def __init__(self, src: Located, registry: Registry, recipe_dir: Path) -> None:
        self.src = src
        self.reg = registry
        self.dir = recipe_dir
        self.diag = Diagnostics()
        self.vars: dict[str, Any] = {}
        self.all_ids: dict[str, Path_] = {}
        self.ids: dict[str, str] = {}
        self.broken: set[Path_] = set()
        """Paths of strings whose ``${...}`` did not parse (reported once, then left alone)."""
        self.loops: list[str] = []
        """Ids of the repeat blocks enclosing the step being checked."""
        self.broken_devices: set[str] = set()
        self.skippable: dict[str, Path_] = {}
        """Steps with ``on_error: skip``: nothing after them may use their outputs."""

    # ---------------------------------------------------------------- helpers
    def err(self, path: Path_, message: str, *, key: bool = False, offset: int = 0) -> None:
        self.diag.extend(self.src.error(path, message, key=key, offset=offset))

    def validate(
        self,
        model: type[M],
        data: Any,
        base: Path_,
        *,
        what: str = "",
        fields_at: Callable[[Path_], list[str] | None] | None = None,
        skip: Callable[[Path_], bool] = lambda _p: False,
    ) -> M | None:
        try:
            return validate_strict(model, data)
        except ValidationError as exc:
            report_validation(
                exc,
                data,
                base,
                self.src,
                self.diag,
                what=what,
                skip=skip,
                fields_at=fields_at or _top_level_fields(model),
            )
            return None

    def compile_tree(self, value: Any, path: Path_, templates: list[tuple[Path_, expr.Template]]) -> Any:
        if isinstance(value, str):
            try:
                t = expr.parse_template(value)
            except expr.ExprError as exc:
                shown = value if len(value) <= 80 else f"{value[:60]}... ({len(value)} characters)"
                self.err(path, f"in {shown!r}: {exc.message}", offset=exc.offset)
                self.broken.add(path)
                return value
            if t is None:
                return value.replace("$${", "${")
            templates.append((path, t))
            return t
        if isinstance(value, dict):
            return {k: self.compile_tree(v, (*path, k), templates) for k, v in value.items()}
        if isinstance(value, list):
            return [self.compile_tree(v, (*path, i), templates) for i, v in enumerate(value)]
        return value

    # ---------------------------------------------------------------- references
    def ref_type(self, ref: expr.Ref, scope: dict[str, SchemaNode] | None, here: str | None) -> expr.Type:
        """The type ``ref`` gives; ``scope`` None means device parameters (vars only)."""
        head, name = ref.path[0], ref.path[1]
        if head == "vars":
            if name not in self.vars:
                known = sorted(self.vars)
                raise expr.ExprError(
                    f"no variable {name!r} in vars{_suggest(str(name), known)}"
                    f" (vars: {', '.join(known) or 'none'})",
                    ref.offset,
                )
            value = self.vars[name]
            for part in ref.path[2:]:
                try:
                    value = value[part]
                except (KeyError, IndexError, TypeError):
                    raise expr.ExprError(
                        f"${{{ref.text}}}: vars.{name} has no element {part!r}", ref.offset
                    ) from None
            return type_of_value(value)
        if scope is None:
            raise expr.ExprError(
                "device parameters can use ${vars.*} only, not step outputs (devices open before any step runs)",
                ref.offset,
            )
        if not isinstance(head, str) or head not in scope:
            if head == here:
                msg = f"step {head!r} cannot use its own outputs"
            elif head in self.loops:
                msg = f"repeat {head!r} cannot use its own outputs inside its body: they exist after the loop"
            elif head in self.all_ids:
                msg = f"step {head!r} runs later: a step can only use outputs of steps before it"
            else:
                msg = f"no step {head!r}{_suggest(str(head), sorted(self.all_ids))}"
            raise expr.ExprError(msg, ref.offset)
        if head in self.skippable:
            line = self.src.where((*self.skippable[head], "on_error")).line
            raise expr.ExprError(
                f"step {head!r} has on_error: skip (line {line}): it may end without outputs, "
                "so nothing after it can use them",
                ref.offset,
            )
        node = scope[head]
        walked = str(head)
        for part in ref.path[1:]:
            nxt = node.child(part)
            if nxt is None:
                if walked == head:
                    props = sorted(node.schema.get("properties", {}))
                    raise expr.ExprError(
                        f"step {head!r} ({self.ids.get(head)}) has no output {part!r}"
                        f"{_suggest(str(part), props)}; its outputs: {', '.join(props) or 'none'}",
                        ref.offset,
                    )
                raise expr.ExprError(f"{walked} has no element {part!r}", ref.offset)
            node = nxt
            walked += f"[{part}]" if isinstance(part, int) else f".{part}"
        return node.type()

    def check_templates(
        self,
        templates: list[tuple[Path_, expr.Template]],
        scope: dict[str, SchemaNode] | None,
        here: str | None,
        expected_at: Callable[[Path_], SchemaNode | None] | None = None,
    ) -> dict[Path_, expr.Type]:
        """Report every template's problems; return the type each one without a problem gives."""
        kinds: dict[Path_, expr.Type] = {}
        for path, t in templates:
            offset = 0
            try:
                kind: expr.Type = "string"
                for node, offset in t.nodes():
                    kind = expr.infer(node, lambda r: self.ref_type(r, scope, here))
                    expected = expected_at(path) if expected_at is not None else None
                    if expected is None:
                        continue
                    if t.whole is not None and not expected.admits(kind):
                        raise expr.ExprError(
                            f"gives {kind}, but {path[-1]!r} expects {expected.describe()}", 0
                        )
                    if t.whole is None and not fits("string", expected.kinds()):
                        offset = 0
                        raise expr.ExprError(
                            f"text around ${{...}} gives a string, but {path[-1]!r} expects "
                            f"{expected.describe()}; write the value as one ${{...}}",
                            0,
                        )
                kinds[path] = kind if t.whole is not None else "string"
            except expr.ExprError as exc:
                self.err(path, exc.message, offset=offset + exc.offset)
        return kinds

    def condition(
        self, value: Any, path: Path_, scope: dict[str, SchemaNode], here: str | None
    ) -> expr.Template | bool | None:
        if value is None or isinstance(value, bool):
            return value
        name = path[-1]
        example = "such as ${verify.within_tolerance}"
        if not isinstance(value, str):
            self.err(path, f"{name!r} must be a ${{...}} condition {example}, or true/false; not {value!r}")
            return None
        templates: list[tuple[Path_, expr.Template]] = []
        compiled = self.compile_tree(value, path, templates)
        if path in self.broken:
            return None
        if not isinstance(compiled, expr.Template):
            self.err(path, f"{name!r} must be a ${{...}} condition {example}, not {value!r}")
            return None
        if compiled.whole is None:
            self.err(path, f"{name!r} must be one ${{...}} condition, not text around it")
            return None
        try:
            kind = expr.infer(compiled.whole, lambda r: self.ref_type(r, scope, here))
            if kind not in ("boolean", "any"):
                self.err(path, f"{name!r} must give true or false, but {value!r} gives {kind}", offset=2)
        except expr.ExprError as exc:
            self.err(path, exc.message, offset=2 + exc.offset)
        return compiled

    # ---------------------------------------------------------------- vars and devices
    def check_vars(self, raw: Any) -> None:
        def walk(v: Any, p: Path_) -> None:
            if isinstance(v, str) and "${" in v.replace("$${", ""):
                name = "vars" + "".join(f"[{k}]" if isinstance(k, int) else f".{k}" for k in p[1:])
                self.err(
                    p,
                    f"{name}: a variable is a plain value and cannot hold ${{...}} (write $${{ for a literal '${{')",
                )
            elif isinstance(v, dict):
                for k, x in v.items():
                    walk(x, (*p, k))
            elif isinstance(v, list):
                for i, x in enumerate(v):
                    walk(x, (*p, i))

        walk(raw, ("vars",))

    def device(self, name: str, spec: DeviceSpec, specs: dict[str, DeviceSpec]) -> dict[Mode, CompiledDevice]:
        out: dict[Mode, CompiledDevice] = {}
        base: Path_ = ("devices", name)
        if spec.use is None and spec.fake is None:
            self.err(
                base, f"device {name!r} needs 'use' (its type), or 'fake' for a dry-run-only device", key=True
            )
            return out
        variants: list[tuple[Mode, str, dict[str, Any], Path_]] = []
        if spec.use is not None:
            variants.append(("real", spec.use, spec.with_, base))
        if spec.fake is not None:
            variants.append(("fake", spec.fake.use, spec.fake.with_, (*base, "fake")))
        for mode, use, params, path in variants:
            kind = self.reg.devices.get(use)
            if kind is None:
                known = sorted(self.reg.devices)
                self.err(
                    (*path, "use"),
                    f"unknown device type {use!r}{_suggest(use, known)}; known: {', '.join(known)}",
                )
                continue
            wpath = (*path, "with")
            resolved, bad = self.resolve_vars(params, wpath)
            for fname, ref in device_refs(kind.params):
                target = resolved.get(fname, kind.params.model_fields[fname].default)
                if isinstance(target, str) and (*wpath, fname) not in bad:
                    self.check_device_ref(target, ref.kind, (*wpath, fname), specs, mode, f"device {name!r}")
            model = self.validate(
                kind.params,
                resolved,
                wpath,
                what=f"device {name!r} ({use})",
                skip=_skip_within(wpath, bad),
            )
            if model is None:
                continue
            compiled = CompiledDevice(name, kind, model)
            out[mode] = compiled
            if mode == "real" and kind.simulated and spec.fake is None:
                out["fake"] = compiled
        return out

    def resolve_vars(self, value: Any, path: Path_) -> tuple[Any, set[Path_]]:
        """Device params with their ``${vars.*}`` filled in, and the paths that could not be."""
        templates: list[tuple[Path_, expr.Template]] = []
        tree = self.compile_tree(value, path, templates)
        before = len(self.diag.problems)
        bad = {p for p in self.broken if p[: len(path)] == path}
        for tp, t in templates:
            self.check_templates([(tp, t)], None, None)
            if len(self.diag.problems) > before:
                bad.add(tp)
                before = len(self.diag.problems)

        def fill(t: expr.Template, p: Path_) -> Any:
            if p in bad:
                return None
            try:
                return expr.render(t, lambda r: _walk(self.vars[str(r.path[1])], r.path[2:]))
            except (expr.ExprError, KeyError, IndexError, TypeError) as exc:
                self.err(p, f"cannot evaluate this: {getattr(exc, 'message', exc)}")
                bad.add(p)
                return None

        resolved = expr.substitute(tree, path, fill)
        return (resolved if isinstance(resolved, dict) else {}), bad

    def vars_only(self, value: Any) -> Any:
        """The value of a template that uses ``${vars.*}`` only (None for any other, or for one
        that cannot be evaluated: its own error is reported where it is checked)."""
        known = self.known_value(value)
        return None if known is _UNKNOWN else known

    def known_value(self, value: Any) -> Any:
        """The value of a template that uses ``${vars.*}`` only, known before anything runs
        (``--set`` is applied before the check); ``_UNKNOWN`` for any other, or for one that
        cannot be evaluated."""
        if not isinstance(value, expr.Template):
            return _UNKNOWN
        if any(r.path[0] != "vars" for node, _ in value.nodes() for r in expr.refs(node)):
            return _UNKNOWN
        try:
            return expr.render(value, lambda r: _walk(self.vars[str(r.path[1])], r.path[2:]))
        except (expr.ExprError, KeyError, IndexError, TypeError, ValueError, OverflowError):
            return _UNKNOWN

    def check_device_ref(
        self, target: str, kind: type, path: Path_, specs: dict[str, DeviceSpec], mode: Mode, who: str
    ) -> None:
        if target in self.broken_devices:
            return
        spec = specs.get(target)
        if spec is None:
            self.err(path, f"{who}: no device named {target!r}{_suggest(target, sorted(specs))}")
            return
        if mode == "real" and spec.use is None:
            self.err(path, f"{who}: device {target!r} exists only in dry runs (it has no 'use')")
            return
        use = spec.use if mode == "real" or spec.fake is None else spec.fake.use
        dtype = self.reg.devices.get(use or "")
        if dtype is not None and not dtype.provides(kind):
            self.err(path, f"{who}: device {target!r} ({use}) is not a {_kind_name(kind)}")

    # ---------------------------------------------------------------- steps
    def steps(
        self,
        items: list[Item],
        path: Path_,
        scope: dict[str, SchemaNode],
        specs: dict[str, DeviceSpec],
    ) -> tuple[CompiledStep | CompiledRepeat, ...]:
        out: list[CompiledStep | CompiledRepeat] = []
        for i, item in enumerate(items):
            p = (*path, i)
            if isinstance(item, Placeholder):
                if item.id is not None:
                    scope[item.id] = UNKNOWN
                continue
            if isinstance(item, RepeatItem):
                when = self.condition(item.when, (*p, "when"), scope, None)
                inner = dict(scope)
                self.loops.append(item.id or "")
                body = self.steps(list(item.repeat.steps), (*p, "repeat", "steps"), inner, specs)
                until = self.condition(item.repeat.until, (*p, "repeat", "until"), inner, None)
                self.loops.pop()
                scope.update(inner)
                if item.id is not None:
                    scope[item.id] = REPEAT_OUTPUTS
                out.append(
                    CompiledRepeat(
                        item.id,
                        item.repeat.max,
                        until or False,
                        body,
                        when,
                        item.repeat.fail_if_not_converged,
                        p,
                    )
                )
                continue
            compiled = self.step(item, p, scope, specs)
            if compiled is not None:
                out.append(compiled)
            if item.on_error == "skip":
                self.skippable[item.id] = p
            kind = self.reg.steps.get(item.use)
            scope[item.id] = SchemaNode(_json_schema(kind.outputs, "serialization")) if kind else UNKNOWN
        return tuple(out)

    def step(
        self, item: Step, p: Path_, scope: dict[str, SchemaNode], specs: dict[str, DeviceSpec]
    ) -> CompiledStep | None:
        when = self.condition(item.when, (*p, "when"), scope, item.id)
        kind = self.reg.steps.get(item.use)
        templates: list[tuple[Path_, expr.Template]] = []
        base = (*p, "with")
        tree = self.compile_tree(item.with_, base, templates)
        if kind is None:
            known = sorted(self.reg.steps)
            self.err(
                (*p, "use"),
                f"unknown step type {item.use!r}{_suggest(item.use, known)}; known: {', '.join(known)}",
            )
            self.check_templates(templates, scope, item.id)
            return None
        params_schema = SchemaNode(_json_schema(kind.params, "validation"))

        def expected_at(path: Path_) -> SchemaNode | None:
            node: SchemaNode | None = params_schema
            for part in path[len(base) :]:
                node = node.child(part) if node is not None else None
            return node

        kinds = self.check_templates(templates, scope, item.id, expected_at)
        dynamic = {tp for tp, _ in templates} | {b for b in self.broken if b[: len(base)] == base}
        values = {tp: v for tp, t in templates if tp in kinds and (v := self.known_value(t)) is not _UNKNOWN}
        later = {tp: (expected_at(tp), kinds[tp]) for tp, _ in templates if tp in kinds and tp not in values}

        def value_at(_t: expr.Template, tp: Path_) -> Any:
            # a ${vars.*} template has its value now; another is validated as written (its
            # field's errors are skipped: the reference checks said what is wrong with it)
            return values[tp] if tp in values else _walk(item.with_, tp[len(base) :])

        data = expr.substitute(tree, base, value_at)
        what = f"step {item.id!r} ({item.use})"
        before = len(self.diag.problems)
        model = self.validate(
            kind.params, data, base, what=what, skip=_skip_within(base, dynamic - set(values))
        )
        # the params' own rules (one of to, by or along) cannot run on ${...} strings: run them with
        # stand-ins for the step outputs, unless something here is already reported
        if model is None and later and len(self.diag.problems) == before and dynamic <= {*values, *later}:
            self.combinations(kind.params, tree, data, base, values, later, what)
        for fname, ref in device_refs(kind.params):
            target = item.with_.get(fname, kind.params.model_fields[fname].default)
            if (*base, fname) in dynamic:  # "${vars.cam}" is known now; a step's output only at run time
                target = self.vars_only(tree.get(fname) if isinstance(tree, dict) else None)
            if not isinstance(target, str):
                continue
            spec = specs.get(target)
            modes = ["real"] if spec is not None and spec.use is not None else []
            if spec is not None and (spec.fake is not None or spec.use is None):
                modes.append("fake")
            for mode in modes or ["real"]:
                self.check_device_ref(target, ref.kind, (*base, fname), specs, mode, f"step {item.id!r}")
        static = model if model is not None and not dynamic else None
        return CompiledStep(item.id, kind, tree, static, when, item.timeout_s, p, item.retry, item.on_error)

    def combinations(
        self,
        model: type[BaseModel],
        tree: Any,
        data: Any,
        base: Path_,
        known: dict[Path_, Any],
        unknown: dict[Path_, tuple[SchemaNode | None, expr.Type]],
        what: str,
    ) -> None:
        """Report what the params model's validators refuse with every reference to a step output
        standing in for a value of its type (see :mod:`standin`), shown as the recipe writes it."""
        errors = standin.combination_errors(model, tree, base, lambda _t, tp: known[tp], unknown)
        for err in errors:
            path, _ = data_path(data, tuple(err["loc"]))
            err["input"] = _walk(data, path)
        report_errors(errors, data, base, self.src, self.diag, what=what, fields_at=_top_level_fields(model))

    # ---------------------------------------------------------------- watch
    def watch(self, entries: list[Watch], specs: dict[str, DeviceSpec]) -> tuple[CompiledWatch, ...]:
        out: list[CompiledWatch] = []
        names: dict[str, int] = {}
        for i, w in enumerate(entries):
            path: Path_ = ("watch", i)
            kind = "flags" if w.flags is not None else "frames" if w.frames else "inside"
            name = w.id or f"{w.device}.{kind}"
            if name in names:
                self.err(
                    path,
                    f"watch {name!r} is given twice (first as watch entry {names[name] + 1}); give it an id",
                )
                continue
            names[name] = i
            spec = specs.get(w.device)
            if spec is None:
                self.err(
                    (*path, "device"),
                    f"watch {name!r}: no device named {w.device!r}{_suggest(w.device, sorted(specs))}",
                )
                continue
            uses = [u for u in (spec.use, spec.fake.use if spec.fake else None) if u]
            for use in uses:
                dtype = self.reg.devices.get(use)
                if dtype is not None:
                    self.check_watched(name, w, kind, use, dtype, path)
            out.append(CompiledWatch(name, w, path))
        return tuple(out)

    def check_watched(self, name: str, w: Watch, kind: str, use: str, dtype: DeviceType, path: Path_) -> None:
        who = f"watch {name!r}: device {w.device!r} ({use})"
        if kind == "flags" and not dtype.provides(Warnings):
            self.err((*path, "flags"), f"{who} reports no warning flags (it has no warning_flags())")
        elif kind == "frames" and not dtype.provides(Camera):
            self.err((*path, "frames"), f"{who} is not a camera")
        elif kind == "inside":
            moving = moving_kind_of_type(dtype)
            given = len(w.inside or ())
            if moving is None:
                self.err((*path, "inside"), f"{who} has no position to watch")
            elif given != len(moving.axes):
                n = len(moving.axes)
                what = (
                    "1 axis: give 1 [low, high] range"
                    if n == 1
                    else f"{n} axes: give {n} [low, high] ranges ({', '.join(moving.axes)})"
                )
                self.err((*path, "inside"), f"{who} has {what}, not {given}")

    def collect_ids(self, items: list[Item], path: Path_) -> None:
        for i, item in enumerate(items):
            p = (*path, i)
            ident = item.id
            if ident is not None:
                if ident in self.all_ids or ident == "vars":
                    first = self.src.where((*self.all_ids.get(ident, ()), "id"))
                    why = "is reserved" if ident == "vars" else f"is used twice (first at line {first.line})"
                    self.err((*p, "id"), f"step id {ident!r} {why}")
                else:
                    self.all_ids[ident] = p
                    self.ids[ident] = (
                        "repeat"
                        if isinstance(item, RepeatItem)
                        else item.use
                        if isinstance(item, Step)
                        else "?"
                    )
            if isinstance(item, RepeatItem):
                self.collect_ids(list(item.repeat.steps), (*p, "repeat", "steps"))


@functools.lru_cache(maxsize=512)
def _json_schema(model: type[BaseModel], mode: Literal["validation", "serialization"]) -> dict[str, Any]:
    """A model's JSON Schema, built once per model: a recipe uses each step type many times, and
    building a schema costs milliseconds. Callers must not modify it."""
    return model.model_json_schema(mode=mode)


def _skip_within(base: Path_, dynamic: set[Path_]) -> Callable[[Path_], bool]:
    """Skip validation errors at (or around) values that are references or broken ones: their
    problems are reported by the reference checks, once."""
    return lambda q: bool(q) and any(_overlap((*base, *q), d) for d in dynamic)


def _overlap(a: Path_, b: Path_) -> bool:
    """Whether one path lies inside the other (an error at a list holding a reference, say)."""
    n = min(len(a), len(b))
    return a[:n] == b[:n]


def _walk(value: Any, rest: tuple[str | int, ...]) -> Any:
    for part in rest:
        value = value[part]
    return value


_TYPE_WORDS = {str: "string", int: "number", float: "number", bool: "boolean", list: "list"}


def check(src: Located, registry: Registry, recipe_dir: Path) -> Compiled:
    """Check a loaded recipe; raise :class:`RecipeError` listing every problem found."""
    c = _Checker(src, registry, recipe_dir)
    c.diag.problems.extend(src.problems)
    data = src.data
    if data is None:
        c.err((), "the recipe is empty: it needs at least 'name' and 'steps'")
        c.diag.raise_if_any()
    if not isinstance(data, dict):
        word = _TYPE_WORDS.get(type(data), type(data).__name__)
        c.err((), f"a recipe is a mapping of keys (name, steps, ...), not a {word}")
        c.diag.raise_if_any()
    recipe = c.validate(Recipe, data, (), fields_at=lambda p: fields_of(model_at(data, p)))
    if recipe is None:
        recipe, c.broken_devices = salvage(data)
    c.vars = dict(recipe.vars)
    c.check_vars(data.get("vars"))
    items: list[Item] = list(recipe.steps)
    c.collect_ids(items, ("steps",))
    devices: dict[Mode, dict[str, CompiledDevice]] = {"real": {}, "fake": {}}
    for name, spec in recipe.devices.items():
        for mode, compiled in c.device(name, spec, recipe.devices).items():
            devices[mode][name] = compiled
    scope: dict[str, SchemaNode] = {}
    steps = c.steps(items, ("steps",), scope, recipe.devices)
    out_templates: list[tuple[Path_, expr.Template]] = []
    outputs = {k: c.compile_tree(v, ("outputs", k), out_templates) for k, v in recipe.outputs.items()}
    c.check_templates(out_templates, scope, None)
    watch = c.watch(list(recipe.watch), recipe.devices)
    calibration = None
    if recipe.calibration is not None and shipped.is_name(recipe.calibration):
        try:
            calibration = shipped.shipped_calibration(recipe.calibration)
        except shipped.NotShipped as exc:
            c.err(("calibration",), str(exc))
    elif recipe.calibration is not None:
        try:
            calibration = (recipe_dir / recipe.calibration).resolve()
            found, special = calibration.is_file(), calibration.exists() and not calibration.is_file()
        except (OSError, ValueError, RuntimeError) as exc:  # a NUL, a name too long, a symlink loop
            why = f"{os.strerror(errno.ELOOP)} ({exc})" if isinstance(exc, RuntimeError) else str(exc)
            c.err(("calibration",), f"calibration file {recipe.calibration!r} cannot be looked for: {why}")
            calibration, found, special = None, True, False
        if special:
            c.err(
                ("calibration",),
                f"calibration file {recipe.calibration!r} ({calibration}) is not a regular file "
                "(a directory, a FIFO or a device)",
            )
        elif not found:
            c.err(
                ("calibration",),
                f"calibration file {recipe.calibration!r} not found (looked at {calibration})",
            )
    c.diag.raise_if_any()
    return Compiled(recipe, src, steps, devices, outputs, calibration, c.ids, watch)
