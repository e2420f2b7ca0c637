"""A config dataclass's command-line schema, read from the class itself or from its source.

``--help`` must be instant, but the config classes live beside the code that uses them
(``TrainWMConfig`` in the world-model trainer, ...), whose modules import torch, and importing torch
takes seconds. So :func:`static_fields` reads a config class's fields (name, annotation, default,
help text) and its ``PRESETS`` from the module's *source* with :mod:`ast`, evaluating only literals,
module constants, f-strings and a few pure builtins (``dict``, ``list``, ``tuple``, ...), following
constants imported from other ``tclewm_rl`` modules the same way, and importing nothing.
:func:`live_fields` reads the same from the imported class. Both give :class:`FieldSpec` lists that
one builder (:func:`tclewm_rl.cli.config_parser`) turns into the parser, and a test checks that
every example's help is the same both ways. Anything the reader cannot evaluate raises
:class:`Unresolved`, and the caller imports the class instead (slow but never wrong).

Kept free of torch and every other heavy import.
"""

from __future__ import annotations

import ast
import builtins
import dataclasses
import typing
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

__all__ = ["FieldSpec", "Unresolved", "live_fields", "static_fields"]

PACKAGE_ROOT = Path(__file__).resolve().parent
MISSING = dataclasses.MISSING
_SCALARS = {"int": int, "float": float, "str": str, "bool": bool}
_PURE = {"dict": dict, "list": list, "tuple": tuple, "sorted": sorted, "len": len, "str": str, "int": int,
         "float": float, "min": min, "max": max, "set": set, "frozenset": frozenset}  # fmt: skip
_BINOPS = {ast.Add: lambda a, b: a + b, ast.Sub: lambda a, b: a - b, ast.Mult: lambda a, b: a * b,
           ast.Div: lambda a, b: a / b, ast.FloorDiv: lambda a, b: a // b, ast.Mod: lambda a, b: a % b,
           ast.Pow: lambda a, b: a**b}  # fmt: skip


class Unresolved(Exception):
    """The source holds something this reader does not evaluate (the caller imports the class)."""


@dataclass(frozen=True)
class FieldSpec:
    """One ``--option``: the field's name, its argparse type / nargs / choices, default and help."""

    name: str
    type: Any
    nargs: str | None
    choices: tuple | None
    default: Any
    help: str


# ----------------------------------------------------------------------------------------------
# Annotations -> argparse type, nargs, choices
# ----------------------------------------------------------------------------------------------
def _from_hint(tp) -> tuple[Any, str | None, tuple | None]:
    """A resolved annotation (``typing.get_type_hints``) -> (argparse type, nargs, choices)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Union or (origin is not None and type(None) in args):
        return _from_hint([a for a in args if a is not type(None)][0])
    if origin is typing.Literal:
        return type(args[0]), None, tuple(args)
    if origin in (list, tuple, typing.Sequence) or str(origin) == "<class 'collections.abc.Sequence'>":
        return (args[0] if args else str), "+", None
    return tp, None, None


def _from_source(node: ast.expr) -> tuple[Any, str | None, tuple | None]:
    """The same from an annotation's AST (``from __future__ import annotations`` keeps them text)."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return _from_source(ast.parse(node.value, mode="eval").body)
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.BitOr):  # X | None
        parts = [p for p in (node.left, node.right) if not (isinstance(p, ast.Constant) and p.value is None)]
        if len(parts) != 1:
            raise Unresolved(f"annotation {ast.unparse(node)}")
        return _from_source(parts[0])
    if isinstance(node, ast.Name) and node.id in _SCALARS:
        return _SCALARS[node.id], None, None
    if isinstance(node, ast.Subscript):
        head = node.value.attr if isinstance(node.value, ast.Attribute) else getattr(node.value, "id", "")
        inner = node.slice.elts if isinstance(node.slice, ast.Tuple) else [node.slice]
        if head == "Literal":
            values = tuple(_literal(e) for e in inner)
            return type(values[0]), None, values
        if head == "Optional":
            return _from_source(inner[0])
        if head in ("list", "tuple", "Sequence", "List", "Tuple"):
            tp = _from_source(inner[0])[0]
            return tp, "+", None
    raise Unresolved(f"annotation {ast.unparse(node)}")


def _literal(node: ast.expr):
    try:
        return ast.literal_eval(node)
    except ValueError as e:
        raise Unresolved(f"not a literal: {ast.unparse(node)}") from e


# ----------------------------------------------------------------------------------------------
# Module sources and constants
# ----------------------------------------------------------------------------------------------
def _module_file(module: str) -> Path:
    if module != "tclewm_rl" and not module.startswith("tclewm_rl."):
        raise Unresolved(f"{module} is not a tclewm_rl module")
    rel = Path(*module.split(".")[1:])
    for cand in (PACKAGE_ROOT / rel.with_suffix(".py"), PACKAGE_ROOT / rel / "__init__.py"):
        if cand.is_file():
            return cand
    raise Unresolved(f"no source for {module}")


@lru_cache(maxsize=64)
def _module(module: str) -> _Module:
    return _Module(module, ast.parse(_module_file(module).read_text()))


class _Module:
    """One module's top level: its assignments, imports and classes, evaluated on demand."""

    def __init__(self, name: str, tree: ast.Module):
        self.name, self.assign, self.imports, self.classes = name, {}, {}, {}
        self._values: dict[str, Any] = {}
        for node in tree.body:
            if isinstance(node, ast.Assign):
                for t in node.targets:
                    if isinstance(t, ast.Name):
                        self.assign[t.id] = node.value
            elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.value:
                self.assign[node.target.id] = node.value
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                for a in node.names:  # from M import X: X is M.X, or the module M.X
                    self.imports[a.asname or a.name] = (node.module, a.name)
            elif isinstance(node, ast.Import):
                for a in node.names:
                    self.imports[a.asname or a.name.split(".")[0]] = (a.name if a.asname else a.name, None)
            elif isinstance(node, ast.ClassDef):
                self.classes[node.name] = node

    def value(self, name: str, depth: int = 0):
        if name in self._values:
            return self._values[name]
        if depth > 20:
            raise Unresolved(f"{self.name}.{name}: too deep")
        if name in self.assign:
            v = _eval(self.assign[name], self, depth + 1)
        elif name in self.imports:
            mod, attr = self.imports[name]
            if attr is None:
                v = _ModuleRef(mod)
            elif _is_module(f"{mod}.{attr}"):
                v = _ModuleRef(f"{mod}.{attr}")
            else:
                v = _module(mod).value(attr, depth + 1)
        elif hasattr(builtins, name) and name in _PURE:
            v = _PURE[name]
        else:
            raise Unresolved(f"{self.name}.{name}")
        self._values[name] = v
        return v


@dataclass(frozen=True)
class _ModuleRef:
    name: str


def _is_module(name: str) -> bool:
    try:
        _module_file(name)
        return True
    except Unresolved:
        return False


def _eval(node: ast.expr, mod: _Module, depth: int = 0):
    """The value of a constant expression of ``mod``'s source (raises :class:`Unresolved`)."""
    ev = lambda n: _eval(n, mod, depth)  # noqa: E731
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
        items = [ev(e) for e in node.elts]
        return {ast.Tuple: tuple, ast.List: list, ast.Set: set}[type(node)](items)
    if isinstance(node, ast.Dict):
        out = {}
        for k, v in zip(node.keys, node.values):
            if k is None:
                out.update(ev(v))
            else:
                out[ev(k)] = ev(v)
        return out
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd, ast.Not)):
        v = ev(node.operand)
        return -v if isinstance(node.op, ast.USub) else (+v if isinstance(node.op, ast.UAdd) else not v)
    if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
        return _BINOPS[type(node.op)](ev(node.left), ev(node.right))
    if isinstance(node, ast.JoinedStr):
        return "".join(ev(v) if isinstance(v, ast.Constant) else ev(v) for v in node.values)
    if isinstance(node, ast.FormattedValue):
        v = ev(node.value)
        v = {-1: v, 115: str(v), 114: repr(v), 97: ascii(v)}[node.conversion]
        return format(v, ev(node.format_spec) if node.format_spec else "")
    if isinstance(node, ast.Name):
        return mod.value(node.id, depth)
    if isinstance(node, ast.Attribute):
        base = ev(node.value)
        if isinstance(base, _ModuleRef):
            return _module(base.name).value(node.attr, depth + 1)
        raise Unresolved(ast.unparse(node))
    if isinstance(node, ast.Subscript):
        return ev(node.value)[ev(node.slice)]
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
        fn = mod.value(node.func.id, depth) if node.func.id not in _PURE else _PURE[node.func.id]
        if fn not in _PURE.values():
            raise Unresolved(ast.unparse(node))
        args = [ev(a) for a in node.args if not isinstance(a, ast.Starred)]
        kwargs = {}
        for kw in node.keywords:
            if kw.arg is None:
                kwargs.update(ev(kw.value))
            else:
                kwargs[kw.arg] = ev(kw.value)
        return fn(*args, **kwargs)
    raise Unresolved(ast.unparse(node))


# ----------------------------------------------------------------------------------------------
# Fields
# ----------------------------------------------------------------------------------------------
def _class(mod: _Module, name: str) -> tuple[_Module, ast.ClassDef]:
    if name in mod.classes:
        return mod, mod.classes[name]
    if name in mod.imports and mod.imports[name][1]:
        src, attr = mod.imports[name]
        return _class(_module(src), attr)
    raise Unresolved(f"class {name} of {mod.name}")


def _is_classvar(node: ast.expr) -> bool:
    text = ast.unparse(node)
    return text.startswith(("ClassVar", "typing.ClassVar", "'ClassVar", '"ClassVar'))


def _class_fields(mod: _Module, cls: ast.ClassDef) -> tuple[list[FieldSpec], dict]:
    """(fields in definition order, base classes' first; the class's ``PRESETS``)."""
    fields: dict[str, FieldSpec] = {}
    presets: dict = {}
    for base in cls.bases:
        if not isinstance(base, ast.Name):
            raise Unresolved(f"base {ast.unparse(base)} of {cls.name}")
        bmod, bcls = _class(mod, base.id)
        bf, bp = _class_fields(bmod, bcls)
        fields.update({f.name: f for f in bf})
        presets = bp or presets
    for node in cls.body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        name = node.target.id
        if _is_classvar(node.annotation):
            if name == "PRESETS" and node.value is not None:
                presets = _eval(node.value, mod)
            continue
        default, help_ = MISSING, ""
        v = node.value
        if isinstance(v, ast.Call) and isinstance(v.func, ast.Name) and v.func.id in ("_f", "config_field"):
            kws = {k.arg: k.value for k in v.keywords}
            if "init" in kws and _eval(kws["init"], mod) is False:
                continue
            if "default_factory" in kws or len(v.args) < 2:
                raise Unresolved(f"field {name}: {ast.unparse(v)}")
            default, help_ = _eval(v.args[0], mod), _eval(v.args[1], mod)
        elif isinstance(v, ast.Call):
            raise Unresolved(f"field {name}: {ast.unparse(v)}")
        elif v is not None:
            default = _eval(v, mod)
        tp, nargs, choices = _from_source(node.annotation)
        fields[name] = FieldSpec(name, tp, nargs, choices, default, help_)
    return list(fields.values()), presets


def static_fields(spec: str) -> tuple[list[FieldSpec], dict]:
    """``"package.module:Class"`` -> (its fields, its ``PRESETS`` or ``{}``), from the source alone.

    Examples:
        >>> fields, presets = static_fields("tclewm_rl.trainers.bc:TrainBCConfig")
        >>> next(f.default for f in fields if f.name == "batch_size"), presets["cpu"]["batch_size"]
        (256, 64)
    """
    module, _, name = spec.partition(":")
    mod, cls = _class(_module(module), name)
    return _class_fields(mod, cls)


def live_fields(cls) -> tuple[list[FieldSpec], dict]:
    """The same from the imported dataclass ``cls`` (what :func:`static_fields` must agree with)."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        default = f.default
        if f.default_factory is not MISSING:  # type: ignore[misc]
            default = f.default_factory()  # type: ignore[misc]
        out.append(FieldSpec(f.name, *_from_hint(hints[f.name]), default, f.metadata.get("help", "")))
    return out, dict(getattr(cls, "PRESETS", {}) or {})
