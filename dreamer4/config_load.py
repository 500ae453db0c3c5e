"""Resolving a config: dataclass defaults → profile overlay (`dreamer4/profiles/<name>.yaml`) →
YAML files given by the user → `key.sub=value` overrides (later wins), then `config.validate`.

Every step is strict: an unknown key is an error naming the key and its closest valid siblings;
values are checked against the field's type (ints may widen to floats, nothing else is coerced).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import types
import typing
from pathlib import Path
from typing import Any, Literal

import yaml

from dreamer4.config import PROFILE_DIR, PROFILES, Config, validate
from dreamer4.errors import ConfigError


def closest_keys(key: str, valid: typing.Iterable[str]) -> str:
    """The error-message tail for an unknown `key`: its nearest valid names, then all of them."""
    valid = sorted(valid)
    near = difflib.get_close_matches(key, valid, n=3, cutoff=0.5)
    hint = f"did you mean {', '.join(repr(n) for n in near)}? " if near else ""
    return f"{hint}valid keys: {', '.join(valid)}"


def _check_value(value: Any, tp: Any, where: str) -> Any:
    """Return `value` validated against type `tp` (lightly coerced: int→float, list→tuple)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {', '.join(map(repr, args))}")
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _check_value(value, arg, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{where}: {value!r} matches none of {args}")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
            return tuple(_check_value(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        inner = args[0] if args else Any
        items = [_check_value(v, inner, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping for section {tp.__name__}, got {value!r}")
        return merge(tp(), value, where)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported config type {tp!r}")


def merge(cfg: Any, data: dict, where: str = "") -> Any:
    """Return a copy of dataclass `cfg` with the nested mapping `data` applied (strict)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'config'}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(type(cfg))
    names = {f.name for f in dataclasses.fields(cfg)}
    updates = {}
    for key, value in data.items():
        path = f"{where}.{key}" if where else str(key)
        if key not in names:
            raise ConfigError(f"unknown config key {path!r}; {closest_keys(str(key), names)}")
        tp = hints[key]
        current = getattr(cfg, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            updates[key] = merge(current, value, path)
        else:
            updates[key] = _check_value(value, tp, path)
    return dataclasses.replace(cfg, **updates)


def parse_overrides(overrides: typing.Iterable[str]) -> dict:
    """`["a.b=3", "c=[1,2]"]` → nested dict; values are parsed as YAML scalars/lists."""
    out: dict = {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key.sub=value")
        key, raw = item.split("=", 1)
        value = yaml.safe_load(raw) if raw.strip() else ""
        node = out
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r} conflicts with an earlier override of {part!r}")
        node[parts[-1]] = value
    return out


def load_yaml(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {str(path)!r} is not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {str(path)!r}: expected a mapping at the top level")
    return data


def profile_overlay(profile: str) -> dict:
    if profile not in PROFILES:
        raise ConfigError(f"unknown profile {profile!r}; {closest_keys(profile, PROFILES)}")
    return load_yaml(PROFILE_DIR / f"{profile}.yaml")


def load_config(
    profile: str = "small",
    files: typing.Iterable[str | Path] = (),
    overrides: typing.Iterable[str] = (),
) -> Config:
    """Resolve defaults → profile → files → dotted overrides into a validated `Config`."""
    cfg = merge(Config(), profile_overlay(profile), f"profile {profile}")
    cfg = dataclasses.replace(cfg, profile=profile)
    for path in files:
        cfg = merge(cfg, load_yaml(path), str(path))
    cfg = merge(cfg, parse_overrides(overrides), "")
    validate(cfg)
    return cfg


def dump_yaml(cfg: Any) -> str:
    return yaml.safe_dump(json.loads(json.dumps(dataclasses.asdict(cfg), default=list)), sort_keys=False)
