"""The machinery under :mod:`omm_pem.config`: dataclass trees to plain data and back, with types.

:func:`build` turns nested dicts (from YAML) into config dataclasses, converting each leaf to the
type its annotation names and reporting unknown keys with the closest known ones
(``difflib.get_close_matches``); :func:`plain` goes the other way; :func:`parse_value` reads one
``--set`` value in YAML's scalar syntax.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from typing import Any

import yaml

from .model.config import ForecasterConfig

__all__ = ["ConfigError", "Dumper", "plain", "leaf_paths", "unknown_key", "build", "parse_value"]


class ConfigError(ValueError):
    """A configuration key or value that cannot be used; the message names it."""


def _require(ok: bool, key: str, expected: str, got: Any) -> None:
    if not ok:
        raise ConfigError(f"{key}: expected {expected}, got {got!r}")


class Dumper(yaml.SafeDumper):
    """Safe YAML with lists of scalars on one line and mappings as blocks."""


def _represent_list(dumper: yaml.SafeDumper, data: list) -> yaml.Node:
    flow = all(not isinstance(v, (list, dict)) for v in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


Dumper.add_representer(list, _represent_list)


def plain(value: Any) -> Any:
    """Dataclasses (and the ForecasterConfig, via its to_dict) as dicts; tuples as lists."""
    if isinstance(value, ForecasterConfig):
        return plain(value.to_dict())
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value


def leaf_paths(cls: type, prefix: str = "") -> list[str]:
    """Every dotted key of a config class."""
    hints = typing.get_type_hints(cls)
    paths = []
    for f in dataclasses.fields(cls):
        path = f"{prefix}{f.name}"
        kind = hints[f.name]
        paths += leaf_paths(kind, path + ".") if dataclasses.is_dataclass(kind) else [path]
    return paths


def unknown_key(key: str, known: list[str]) -> ConfigError:
    close = difflib.get_close_matches(key, known, n=3, cutoff=0.6)
    hint = f"; did you mean {', '.join(close)}?" if close else f"; known keys: {', '.join(known)}"
    return ConfigError(f"config: unknown key {key!r}{hint}")


def _coerce(value: Any, kind: Any, key: str) -> Any:
    """``value`` as the annotated type ``kind`` (str, int, float, bool, tuples, ``X | None``)."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _coerce(value, inner, key)
    if origin is tuple:
        _require(isinstance(value, (list, tuple)), key, f"a list for {kind}", value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        _require(len(value) == len(args), key, f"{len(args)} entries", value)
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if kind is bool:
        _require(isinstance(value, bool), key, "true or false", value)
    elif kind is int:
        _require(isinstance(value, int) and not isinstance(value, bool), key, "an integer", value)
    elif kind is float:
        if isinstance(value, str):  # YAML reads 1e-3 (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
        _require(isinstance(value, (int, float)) and not isinstance(value, bool), key, "a number", value)
        return float(value)
    elif kind is str:
        _require(isinstance(value, (str, int, float)) and not isinstance(value, bool), key, "a string", value)
        return str(value)
    return value


def build(cls: type, data: Any, prefix: str) -> Any:
    where = prefix.rstrip(".") or "config"
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping of keys, got {data!r}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    for key, value in data.items():
        if key not in known:
            path = f"{prefix}{key}"
            while isinstance(value, dict) and value:  # name the leaf a misspelt section holds
                child, value = next(iter(value.items()))
                path = f"{path}.{child}"
            raise unknown_key(path, leaf_paths(cls, prefix))
    values = {}
    for key, value in data.items():
        kind = hints[key]
        path = f"{prefix}{key}"
        values[key] = (build(kind, value, path + ".") if dataclasses.is_dataclass(kind)
                       else _coerce(value, kind, path))  # fmt: skip
    if cls is ForecasterConfig:
        return _wrap(lambda: ForecasterConfig.from_dict({**ForecasterConfig().to_dict(), **values}), where)
    return _wrap(lambda: cls(**values), where)


def _wrap(make, where: str) -> Any:
    """Re-raise a dataclass's own ``ValueError`` as a ``ConfigError`` naming the section."""
    try:
        return make()
    except ConfigError:
        raise
    except ValueError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def parse_value(text: str) -> Any:
    text = text.strip()
    if text.startswith("(") and text.endswith(")"):  # tuple syntax, read as a YAML list
        text = "[" + text[1:-1] + "]"
    try:
        return yaml.safe_load(text) if text else ""
    except yaml.YAMLError:
        return text
