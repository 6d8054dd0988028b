"""Typed presets: frozen dataclasses filled from TOML files shipped as package data.

Every parameter set in the project is a frozen dataclass whose field names follow the paper's
symbols (``d_sensed``, ``p_distance``, ``P_thr``) with the unit in the name or the docstring.
``load_dataclass`` builds one from a mapping and names the offending key on any mismatch, so a
malformed user file fails with ``ConfigError("tunnel.toml: [profile] unknown key 'widht'")``.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

from tunnelreport.errors import ConfigError

T = TypeVar("T")

PRESET_PACKAGE = "tunnelreport.presets"


def preset_names(kind: str) -> list[str]:
    """Names of the shipped presets of one kind (files ``presets/<kind>/<name>.toml``)."""
    root = resources.files(PRESET_PACKAGE).joinpath(kind)
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def read_toml(name_or_path: str | Path, kind: str) -> tuple[dict[str, Any], str]:
    """Read a shipped preset by name, or a user TOML file by path. Returns (data, source label)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ConfigError(f"{kind} file not found: {p}")
        try:
            return tomllib.loads(p.read_text(encoding="utf-8")), str(p)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{p}: malformed TOML: {e}") from None
        except UnicodeDecodeError:
            raise ConfigError(f"{p}: not a UTF-8 text file") from None
    names = preset_names(kind)
    if str(name_or_path) not in names:
        raise ConfigError(f"unknown {kind} preset '{name_or_path}'; valid presets: {', '.join(names)}")
    text = resources.files(PRESET_PACKAGE).joinpath(kind, f"{name_or_path}.toml").read_text("utf-8")
    return tomllib.loads(text), f"{kind} preset '{name_or_path}'"


def _coerce(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        return load_dataclass(tp, value, where)
    if origin in (types.UnionType, typing.Union):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(a, value, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {value!r}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {', '.join(map(repr, args))}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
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
    if isinstance(tp, type) and issubclass(tp, str) and hasattr(tp, "__members__"):  # StrEnum
        try:
            return tp(value)
        except ValueError:
            valid = ", ".join(m.value for m in tp)  # type: ignore[attr-defined]
            raise ConfigError(f"{where}: {value!r} is not one of {valid}") from None
    return value


def load_dataclass(cls: type[T], data: dict[str, Any], where: str = "") -> T:
    """Build the frozen dataclass ``cls`` from ``data``; unknown or ill-typed keys raise ConfigError."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for key in data:
        if key not in fields:
            raise ConfigError(f"{where}: unknown key '{key}'; valid keys: {', '.join(fields)}")
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = _coerce(hints[name], data[name], f"{where}.{name}" if where else name)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{where}: missing required key '{name}'")
    return cls(**kwargs)


def to_dict(obj: Any) -> Any:
    """A dataclass tree as plain JSON/TOML-ready data (tuples become lists, enums their values)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    if hasattr(obj, "value") and hasattr(type(obj), "__members__"):
        return obj.value
    return obj
