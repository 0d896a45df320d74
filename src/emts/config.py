"""Typed, frozen configuration.

A config is a tree of frozen dataclasses. Each leaf field carries its help text and, where it
has one, its valid range in ``field(metadata=...)`` (built with :func:`param`), so one
definition gives the YAML schema, the command-line flags and the validation.

* ``load_config(cls, path, overrides)`` reads a YAML file, applies ``key.sub=value`` overrides
  and validates: an unknown key, a wrong type or an out-of-range value raises
  :class:`~emts.errors.UserError` naming the dotted key.
* ``add_config_args(parser, cls)`` adds ``--section.key VALUE`` flags whose ``--help`` is the
  field's help text (CleanRL style: the dataclass *is* the CLI).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, Mapping, Sequence, TypeVar

import yaml

from emts.errors import UserError

T = TypeVar("T")


def param(default: Any, help: str, *, low: float | None = None, high: float | None = None,
          choices: Sequence[Any] | None = None, default_factory: Any = None) -> Any:
    """A config field with help text and an optional inclusive range or set of choices."""
    meta = {"help": help, "low": low, "high": high, "choices": tuple(choices) if choices else None}
    if default_factory is not None:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def section(cls: type, help: str = "") -> Any:
    """A nested config section defaulting to ``cls()``."""
    return dataclasses.field(default_factory=cls, metadata={"help": help, "section": True})


def _type_hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _coerce(key: str, tp: Any, value: Any) -> Any:
    """Check ``value`` against annotation ``tp``; accept ints for floats and lists for tuples."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(key, a, value)
            except UserError as exc:
                errors.append(str(exc))
        raise UserError(errors[0] if errors else f"config key '{key}': invalid value {value!r}")
    if origin is typing.Literal:
        if value not in args:
            raise UserError(f"config key '{key}': {value!r} is not one of {list(args)}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise UserError(f"config key '{key}': expected a list, got {type(value).__name__} {value!r}")
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(f"{key}[{i}]", args[0], v) for i, v in enumerate(value))
        if origin is tuple and args:
            if len(args) != len(value):
                raise UserError(f"config key '{key}': expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(f"{key}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value)))
        return type(value)(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise UserError(f"config key '{key}': expected a number, got {type(value).__name__} {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise UserError(f"config key '{key}': expected an integer, got {type(value).__name__} {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise UserError(f"config key '{key}': expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise UserError(f"config key '{key}': expected a string, got {type(value).__name__} {value!r}")
        return value
    if tp is Any:
        return value
    if isinstance(tp, type) and not isinstance(value, tp):
        raise UserError(f"config key '{key}': expected {tp.__name__}, got {type(value).__name__} {value!r}")
    return value


def _check_range(key: str, f: dataclasses.Field, value: Any) -> None:
    meta = f.metadata
    if value is None:
        return
    if meta.get("choices") and value not in meta["choices"]:
        raise UserError(f"config key '{key}': {value!r} is not one of {list(meta['choices'])}")
    values = value if isinstance(value, tuple) else (value,)
    for v in values:
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            continue
        if meta.get("low") is not None and v < meta["low"]:
            raise UserError(f"config key '{key}': {v} is below the minimum {meta['low']}")
        if meta.get("high") is not None and v > meta["high"]:
            raise UserError(f"config key '{key}': {v} is above the maximum {meta['high']}")


def from_dict(cls: type[T], data: Mapping[str, Any] | None, prefix: str = "") -> T:
    """Build ``cls`` from a (nested) mapping, validating every key; missing keys take defaults."""
    data = dict(data or {})
    if not isinstance(data, dict):
        raise UserError(f"config section '{prefix or 'root'}' must be a mapping")
    hints = _type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        key = prefix + unknown[0]
        raise UserError(f"unknown config key '{key}' (valid keys here: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, f in fields.items():
        key = prefix + name
        tp = hints[name]
        if name not in data:
            if _is_dataclass_type(tp):
                kwargs[name] = from_dict(tp, {}, key + ".")
            continue
        value = data[name]
        if _is_dataclass_type(tp):
            if not isinstance(value, Mapping):
                raise UserError(f"config key '{key}' must be a mapping of its fields")
            kwargs[name] = from_dict(tp, value, key + ".")
            continue
        value = _coerce(key, tp, value)
        _check_range(key, f, value)
        kwargs[name] = value
    obj = cls(**kwargs)
    # Defaults are validated too, so a bad default fails loudly in tests.
    for name, f in fields.items():
        if not _is_dataclass_type(hints[name]):
            _check_range(prefix + name, f, getattr(obj, name))
    post = getattr(obj, "validate", None)
    if callable(post):
        post()
    return obj


def to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def parse_override(text: str) -> tuple[str, Any]:
    """``a.b=value`` with value parsed as YAML (so ``1e-3``, ``true``, ``[1, 2]`` work)."""
    if "=" not in text:
        raise UserError(f"override {text!r} must look like key.sub=value")
    key, raw = text.split("=", 1)
    try:
        value = yaml.safe_load(raw) if raw != "" else ""
    except yaml.YAMLError:
        value = raw
    return key.strip(), value


def _set_nested(data: dict, key: str, value: Any) -> None:
    parts = key.split(".")
    node = data
    for p in parts[:-1]:
        child = node.setdefault(p, {})
        if not isinstance(child, dict):
            raise UserError(f"config key '{key}': '{p}' is not a section")
        node = child
    node[parts[-1]] = value


def read_yaml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise UserError(f"config file not found: {p}")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as exc:
        line = getattr(getattr(exc, "problem_mark", None), "line", None)
        where = f" (line {line + 1})" if line is not None else ""
        raise UserError(f"config file {p} is not valid YAML{where}") from None
    if not isinstance(data, dict):
        raise UserError(f"config file {p} must hold a mapping of sections")
    return data


def load_config(cls: type[T], path: str | Path | None = None,
                overrides: Sequence[str] | Mapping[str, Any] = ()) -> T:
    """YAML file (optional) + overrides (``["env.traffic_density=0.2", ...]`` or a dict)."""
    data = read_yaml(path) if path else {}
    items = overrides.items() if isinstance(overrides, Mapping) else (parse_override(o) for o in overrides)
    for key, value in items:
        _set_nested(data, key, value)
    return from_dict(cls, data)


def replace(cfg: T, **changes: Any) -> T:
    """``dataclasses.replace`` that re-validates the result."""
    return from_dict(type(cfg), {**to_dict(cfg), **{k: (to_dict(v) if dataclasses.is_dataclass(v) else v) for k, v in changes.items()}})


def iter_fields(cls: type, prefix: str = ""):
    """Yield ``(dotted_key, field, type)`` for every leaf field of a config class."""
    hints = _type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if _is_dataclass_type(tp):
            yield from iter_fields(tp, prefix + f.name + ".")
        else:
            yield prefix + f.name, f, tp


def add_config_args(parser, cls: type, prefix: str = "", config_flag: bool = True) -> None:
    """Add ``--prefix.section.key VALUE`` flags for every leaf of ``cls`` (read back by
    :func:`overrides_from_args`)."""
    import argparse

    group = parser.add_argument_group(f"{prefix.rstrip('.') or 'config'} settings (also settable in the YAML file given by --config)")
    if config_flag:
        group.add_argument("--config", dest="config_file", default=None, metavar="YAML",
                           help="YAML config file (see configs/); flags override it")
    for key, f, tp in iter_fields(cls, prefix):
        default = f.default if f.default is not dataclasses.MISSING else (f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        rng = ""
        if f.metadata.get("low") is not None or f.metadata.get("high") is not None:
            rng = f" [{f.metadata.get('low')}, {f.metadata.get('high')}]"
        if f.metadata.get("choices"):
            rng = f" {{{', '.join(map(str, f.metadata['choices']))}}}"
        group.add_argument(f"--{key}", dest=f"cfg::{key}", default=argparse.SUPPRESS, metavar="V",
                           help=f"{f.metadata.get('help', '')}{rng} (default: {default})".replace("%", "%%"))  # argparse formats help


def overrides_from_args(args, prefix: str = "") -> list[str]:
    """Overrides given as flags, with ``prefix`` stripped (``--env.lanes 2`` -> ``lanes=2``)."""
    out = []
    for k, v in vars(args).items():
        if k.startswith("cfg::" + prefix):
            out.append(f"{k[5 + len(prefix):]}={v}")
    return out
