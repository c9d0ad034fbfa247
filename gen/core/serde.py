"""Exact JSON/TOML round trips for frozen dataclasses (numpy-free, bpy-free).

Tuples are written as lists and read back as tuples, nested dataclasses by their type
hints. Floats survive JSON exactly (Python writes the shortest repr that reads back).
Unknown keys and wrong types raise :class:`ProcamError` naming the dotted field.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import json
import math
import textwrap
import types
import typing
from typing import Any

from gen.core.errors import ProcamError


def to_dict(obj) -> Any:
    """Dataclass (or nested tuples of them) -> plain JSON-able dict/list."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def to_json(obj, indent: int | None = 1) -> str:
    return json.dumps(to_dict(obj), indent=indent, sort_keys=False)


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _convert(tp, value, path: str):
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ProcamError(path or tp.__name__, "expected a table", value)
        return from_dict(tp, value, path)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, value, path)
            except ProcamError as e:
                errors.append(e)
        raise errors[0]
    if origin is typing.Literal:
        if value not in args:
            raise ProcamError(path, f"must be one of {', '.join(map(repr, args))}", value)
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ProcamError(path, "expected a list", value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ProcamError(path, f"expected {len(args)} values", value)
        return tuple(_convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ProcamError(path, "expected a number", value)
        if not math.isfinite(value):
            raise ProcamError(path, "must be a finite number", value)
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ProcamError(path, "expected an integer", value)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ProcamError(path, "expected true or false", value)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ProcamError(path, "expected a string", value)
        return value
    if tp is typing.Any:
        return value
    raise TypeError(f"serde: unsupported type {_type_name(tp)} at {path}")


def from_dict(cls, data: dict, path: str = ""):
    """Build dataclass ``cls`` from ``data``; missing keys take the field defaults."""
    hints = typing.get_type_hints(cls)
    names = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in names:
            full = f"{path}.{key}" if path else key
            raise ProcamError(full, "unknown key", hint=f"known keys: {', '.join(names)}")
    kwargs = {}
    for name, f in names.items():
        full = f"{path}.{name}" if path else name
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], full)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ProcamError(full, "missing required key")
    obj = cls(**kwargs)
    raise_on_check(obj, path)
    return obj


def raise_on_check(obj, path: str = "") -> None:
    """Raise ProcamError for the first problem ``obj.check()`` reports (if it has one)."""
    check = getattr(obj, "check", None)
    if check is not None:
        for name, message, value in check():
            full = f"{path}.{name}" if path else name
            raise ProcamError(full, message, value)


def from_json(cls, text: str):
    return from_dict(cls, json.loads(text))


@functools.cache
def field_docs(cls) -> dict[str, str]:
    """The attribute docstrings of dataclass ``cls`` and its dataclass bases, by field name,
    read from the source (the string literal right under each field), whitespace folded.
    The one source of a field's documentation: the CLI's help text is built from it."""
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body
        except (OSError, TypeError):  # no source (frozen app): help falls back to the bare flag
            continue
        for a, b in zip(body, body[1:]):
            if (isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr)
                    and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str)):
                out[a.target.id] = " ".join(b.value.value.split())
    return out


def field_help(cls, name: str, default: bool = True) -> str:
    """argparse help for field ``name`` of ``cls``: its docstring, plus its default."""
    doc = field_docs(cls).get(name, "")
    if default:
        f = {f.name: f for f in dataclasses.fields(cls)}[name]
        if f.default is not dataclasses.MISSING and f.default not in ("", None):
            d = f.default
            d = " ".join(map(str, d)) if isinstance(d, tuple) else d
            doc += f" (default: {d})"
    return doc.replace("%", "%%")


def add_field_flag(parser, cls, name: str, *flags: str, default_from: str | None = None, **kw):
    """Add ``--name`` (or ``flags``) for field ``name`` of dataclass ``cls`` to an argparse
    parser: help from the field's docstring, type and choices from its hint (Literal ->
    choices, tuple[X, ...] -> nargs="+", bool -> ``--name``/``--no-name``), default None (the dataclass keeps the default),
    dest the field's name. ``default_from`` names where the value comes from when the flag
    is absent (e.g. "the config's render.device"), instead of the dataclass default.
    ``kw`` overrides any of these."""
    hint = typing.get_type_hints(cls)[name]
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):  # X | None
        hint = next(a for a in args if a is not type(None))
        origin, args = typing.get_origin(hint), typing.get_args(hint)
    doc = field_help(cls, name, default=default_from is None)
    if default_from:
        doc += f" (default: {default_from})"
    opts: dict = {"dest": name, "default": None, "help": doc}
    if origin is typing.Literal:
        opts.update(choices=list(args), type=type(args[0]))
    elif origin is tuple:
        opts.update(nargs="+", type=args[0])
    elif hint is bool:  # --name / --no-name
        opts["action"] = argparse.BooleanOptionalAction
    elif hint in (int, float, str):
        opts["type"] = hint
    opts.update(kw)
    parser.add_argument(*(flags or ("--" + name.replace("_", "-"),)), **opts)


def flag_values(args, names) -> dict:
    """The fields ``names`` that were given on the command line (not None in the argparse
    namespace ``args``; a field without a flag counts as not given), by name."""
    return {n: getattr(args, n) for n in names if getattr(args, n, None) is not None}
