"""Frozen-dataclass configs: conversion to and from JSON-able dicts and command-line overrides.

Every concern (policy, training, task, data) has its own frozen dataclass with named presets; this
module holds the shared mechanics only:

    cfg = apply_overrides(cfg, ["train.lr=1e-4", "policy.alpha=10"])   # dotted paths into nested configs
    d = to_dict(cfg); cfg2 = from_dict(type(cfg), d)                    # round trip through config.json
"""

from __future__ import annotations

import ast
import dataclasses
import json
import typing
from typing import Any, TypeVar

T = TypeVar("T")


def to_dict(cfg: Any) -> dict:
    """Nested dataclass -> plain dict of JSON-able values (tuples become lists)."""
    if not dataclasses.is_dataclass(cfg):
        raise TypeError(f"to_dict expects a dataclass instance, got {type(cfg).__name__}")
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(value: Any, annotation: Any, where: str) -> Any:
    origin = typing.get_origin(annotation)
    if dataclasses.is_dataclass(annotation):
        if isinstance(value, annotation):
            return value
        if not isinstance(value, dict):
            raise ValueError(f"config field {where}: expected a mapping for {annotation.__name__}, got {value!r}")
        return from_dict(annotation, value, _where=where)
    if origin is tuple:
        args = typing.get_args(annotation)
        items = list(value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(items))
        if len(args) != len(items):
            raise ValueError(f"config field {where}: expected {len(args)} values, got {len(items)}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(items, args)))
    if origin is typing.Union or str(origin) == "types.UnionType":
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if value is None:
            return None
        return _coerce(value, args[0], where) if len(args) == 1 else value
    if origin is typing.Literal:
        allowed = typing.get_args(annotation)
        if value not in allowed:
            raise ValueError(f"config field {where}: {value!r} is not one of {allowed}")
        return value
    if annotation is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if annotation is int and isinstance(value, float) and value.is_integer():
        return int(value)
    if annotation in (int, float, str, bool) and not isinstance(value, annotation):
        raise ValueError(f"config field {where}: expected {annotation.__name__}, got {value!r}")
    return value


def from_dict(cls: type[T], data: dict, *, _where: str = "") -> T:
    """Plain dict -> dataclass ``cls``; unknown keys are an error (they usually mean a typo)."""
    types = _field_types(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown config field(s) {unknown} for {cls.__name__}{' at ' + _where if _where else ''}; "
                         f"known: {sorted(names)}")
    kwargs = {k: _coerce(v, types[k], f"{_where}.{k}" if _where else k) for k, v in data.items()}
    return cls(**kwargs)


def _parse_value(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        lowered = text.lower()
        if lowered in ("true", "false"):
            return lowered == "true"
        return text


def apply_overrides(cfg: T, overrides: list[str] | tuple[str, ...]) -> T:
    """Return ``cfg`` with ``"a.b.c=value"`` overrides applied (values parsed as Python literals)."""
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} must look like 'section.field=value'")
        path, text = item.split("=", 1)
        cfg = _replace_path(cfg, path.strip().split("."), _parse_value(text.strip()), path)
    return cfg


def _replace_path(cfg: Any, keys: list[str], value: Any, full: str) -> Any:
    if not dataclasses.is_dataclass(cfg):
        raise ValueError(f"override {full!r}: {type(cfg).__name__} has no fields")
    names = {f.name for f in dataclasses.fields(cfg)}
    head = keys[0]
    if head not in names:
        raise ValueError(f"override {full!r}: {type(cfg).__name__} has no field {head!r}; known: {sorted(names)}")
    if len(keys) == 1:
        new = _coerce(value, _field_types(type(cfg))[head], full)
    else:
        new = _replace_path(getattr(cfg, head), keys[1:], value, full)
    return dataclasses.replace(cfg, **{head: new})


def lookup_preset(presets: dict[str, Any], name: str, what: str) -> Any:
    """``presets[name]()`` with an error that lists the known names."""
    if name not in presets:
        raise ValueError(f"unknown {what} preset {name!r}; known: {sorted(presets)}")
    return presets[name]()
