"""Frozen configuration dataclasses loaded from TOML.

Unknown keys, wrong types and out-of-range values raise `ConfigError` naming the full key
(e.g. ``noise.along_line.length_scale``) and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from simbench.errors import ConfigError, InputFileError

C = TypeVar("C")


def check_range(
    key: str,
    value: float,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> None:
    """Raise `ConfigError` unless lo <= value <= hi (strict where the bound is open)."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{key} must be finite, got {value}")
    bad_lo = lo is not None and (value <= lo if lo_open else value < lo)
    bad_hi = hi is not None and (value >= hi if hi_open else value > hi)
    if bad_lo or bad_hi:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        lo_s = "-inf" if lo is None else f"{lo:g}"
        hi_s = "inf" if hi is None else f"{hi:g}"
        raise ConfigError(f"{key} = {value!r} is out of range; allowed {left}{lo_s}, {hi_s}{right}")


def check_choice(key: str, value: str, choices: typing.Iterable[str]) -> None:
    choices = tuple(choices)
    if value not in choices:
        raise ConfigError(f"{key} = {value!r} is not one of {', '.join(map(repr, choices))}")


def _convert(value: Any, annotation: Any, key: str) -> Any:
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if annotation is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{key}: invalid value {value!r}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{key} = {value!r} is not one of {', '.join(map(repr, args))}")
        return value
    if dataclasses.is_dataclass(annotation):
        if isinstance(value, annotation):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{key} must be a table, got {type(value).__name__}")
        return from_dict(annotation, value, key)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} must be an array, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{key} must have {len(args)} entries, got {len(value)}")
        return tuple(_convert(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key} must be a table, got {type(value).__name__}")
        return dict(value)
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} must be an integer, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} must be a number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, got {value!r}")
        return value
    return value


def from_dict(cls: type[C], data: dict[str, Any], prefix: str = "") -> C:
    """Build the frozen dataclass `cls` from a (TOML) table, rejecting unknown keys.

    Nested dataclass fields take nested tables; missing keys take the field defaults.
    The dataclass's own `__post_init__` validates ranges.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or cls.__name__} must be a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f" in [{prefix}]" if prefix else ""
        raise ConfigError(
            f"unknown key {unknown[0]!r}{where}; allowed keys: {', '.join(sorted(fields))}"
        )
    kwargs = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        kwargs[name] = _convert(value, hints[name], key)
    try:
        return cls(**kwargs)
    except TypeError as exc:  # a required field is missing
        raise ConfigError(f"{prefix or cls.__name__}: {exc}") from None


OMIT_DEFAULT = "omit_default"
ADDED_FIELD = types.MappingProxyType({OMIT_DEFAULT: True})
"""Metadata of a dataclass field added after configs were recorded, as in
``field(default_factory=X, metadata=ADDED_FIELD)``: `to_dict` leaves it out while it holds its
default, so the fingerprints of datasets and the recipes of trained models made before it
existed stay the same."""


def _is_omitted_default(config: Any, f: dataclasses.Field) -> bool:
    if not f.metadata.get(OMIT_DEFAULT):
        return False
    if f.default is not dataclasses.MISSING:
        default = f.default
    else:
        default = f.default_factory()  # type: ignore[misc]
    return getattr(config, f.name) == default


def to_dict(config: Any) -> dict[str, Any]:
    """The fully resolved config as plain TOML/JSON-compatible values (tuples -> lists).
    Fields with `ADDED_FIELD` metadata are left out while they hold their default."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {
                f.name: plain(getattr(v, f.name))
                for f in dataclasses.fields(v)
                if not _is_omitted_default(v, f)
            }
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, Path):
            return str(v)
        return v

    return plain(config)


def load_toml(path: str | Path, allow_empty: bool = True) -> dict[str, Any]:
    """Read a TOML file, turning missing files and syntax errors into one-line errors.

    allow_empty: False makes a file without a single key (empty, or only comments) an error:
    for a config that would otherwise silently mean "every default" (a full default training
    from an empty file is more often a mistake than a wish).
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"config file not found: {path}")
    try:
        with path.open("rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise InputFileError(f"malformed TOML in {path}: {exc}") from None
    except UnicodeDecodeError as exc:  # TOML is UTF-8 by definition
        raise InputFileError(
            f"{path} is not UTF-8 text (byte {exc.start}); save it as UTF-8"
        ) from None
    except RecursionError:
        raise InputFileError(f"malformed TOML in {path}: nested too deeply") from None
    except OSError as exc:
        raise InputFileError(f"cannot read {path}: {exc.strerror or exc}") from None
    if not data and not allow_empty:
        raise ConfigError(
            f"{path} is empty (no table, no key); write the settings into it, or pass "
            "--defaults to use every default"
        )
    return data


def replace(config: C, **changes: Any) -> C:
    """`dataclasses.replace` that re-validates."""
    return dataclasses.replace(config, **changes)  # type: ignore[type-var]


def first_difference(old: Any, new: Any, prefix: str = "") -> str | None:
    """The dotted key of the first difference between two JSON values (configs, dataset
    fingerprints, model recipes), e.g. ``config.noise.white.sigma`` or ``variants[1]``;
    None if they are equal. Keys are visited in sorted order; lists of unequal length differ
    as a whole."""
    if isinstance(old, dict) and isinstance(new, dict):
        for key in sorted(set(old) | set(new)):
            where = f"{prefix}.{key}" if prefix else str(key)
            if key not in old or key not in new:
                return where
            diff = first_difference(old[key], new[key], where)
            if diff is not None:
                return diff
        return None
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        for i, (a, b) in enumerate(zip(old, new)):
            diff = first_difference(a, b, f"{prefix}[{i}]")
            if diff is not None:
                return diff
        return None
    return None if old == new else (prefix or "<root>")
