"""Typed dataclass configs: to and from plain dicts (JSON, YAML), dotted overrides, YAML presets.

A config is a frozen dataclass whose fields are numbers, strings, booleans, tuples or nested configs. Unknown keys
are rejected by name; a dotted override such as `net.d_model=128` is parsed by the field's type and applied with
`dataclasses.replace`, so `__post_init__` validates the result.
"""

from __future__ import annotations

import contextlib
import dataclasses
import types
import typing
from importlib import resources
from typing import Any, TypeVar

import yaml

from mpdiff.errors import InputError

C = TypeVar("C")


def to_dict(cfg: Any) -> dict[str, Any]:
    """A nested dict of plain values (tuples become lists), ready for JSON."""
    out = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            value = to_dict(value)
        elif isinstance(value, tuple):
            value = list(value)
        out[f.name] = value
    return out


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """Check and convert a plain value to the type `hint` of the field at `where`."""
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise InputError(f"{where}: expected a mapping of {hint.__name__} fields, got {value!r}")
        return from_dict(hint, value, prefix=f"{where}.")
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except InputError as e:
                errors.append(str(e))
        raise InputError(errors[0] if errors else f"{where}: bad value {value!r}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise InputError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], where) for v in value)
        if len(args) != len(value):
            raise InputError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, where) for v, a in zip(value, args, strict=True))
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise InputError(f"{where}: expected true or false, got {value!r}")
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise InputError(f"{where}: expected an integer, got {value!r}")
    if hint is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        raise InputError(f"{where}: expected a number, got {value!r}")
    if hint is str:
        if isinstance(value, str):
            return value
        raise InputError(f"{where}: expected a string, got {value!r}")
    return value


def _default(f: dataclasses.Field) -> Any:
    """The default value of field `f` (a fresh one from its default_factory), or None when it has none."""
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def from_dict(cls: type[C], data: dict[str, Any], prefix: str = "") -> C:
    """Build config `cls` from a nested dict; missing keys keep their defaults, unknown keys raise InputError."""
    hints = _field_types(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise InputError(f"{prefix}{unknown[0]}: unknown option; known: {', '.join(sorted(names))}")
    defaults = {f.name: _default(f) for f in dataclasses.fields(cls)}
    kwargs = {}
    for k, v in data.items():
        if isinstance(v, dict) and dataclasses.is_dataclass(defaults[k]):
            # A partial mapping refines the default this class gives the field (its default_factory), not the
            # nested class's own defaults: `optim: {batch_size: 64}` keeps BESO's betas and warm-up.
            v = merge(to_dict(defaults[k]), v)
        kwargs[k] = _coerce(v, hints[k], f"{prefix}{k}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        if isinstance(e, InputError):
            raise
        raise InputError(f"{prefix.rstrip('.') or cls.__name__}: {e}") from e


def merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    """Recursive dict update (update wins); neither input is modified."""
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def dotted_to_nested(overrides: dict[str, Any]) -> dict[str, Any]:
    """{"net.d_model": 128} -> {"net": {"d_model": 128}}."""
    nested: dict[str, Any] = {}
    for key, value in overrides.items():
        node = nested
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return nested


def parse_override(text: str) -> tuple[str, Any]:
    """"--net.d_model=128" or "net.d_model=128" -> ("net.d_model", 128); the value is parsed as YAML."""
    body = text[2:] if text.startswith("--") else text
    if "=" not in body:
        raise InputError(f"{text}: an override must look like --section.key=value")
    key, raw = body.split("=", 1)
    value = yaml.safe_load(raw) if raw else ""
    if isinstance(value, str):  # YAML 1.1 reads 3e-4 (no dot) as a string
        with contextlib.suppress(ValueError):
            value = float(value)
    return key, value


def apply_overrides(cfg: C, overrides: dict[str, Any]) -> C:
    """A copy of `cfg` with dotted overrides applied and validated."""
    return from_dict(type(cfg), merge(to_dict(cfg), dotted_to_nested(overrides)))


def load_preset(filename: str) -> dict[str, Any]:
    """A YAML file shipped in `mpdiff/presets/`, as a dict (values only: no tags, no code)."""
    text = resources.files("mpdiff.presets").joinpath(filename).read_text()
    return yaml.safe_load(text) or {}
