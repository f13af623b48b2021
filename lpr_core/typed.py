"""One typed-parameter loader: flat values (from YAML params-files or `-p name:=value`) into frozen dataclasses.

Every configuration dataclass (DetectorConfig, PreprocessConfig, each model's Params, VerificationConfig, ...)
is built by `from_values`, so the rules are the same everywhere: unknown names are refused and named, an int is
accepted for a float (ROS users write `-p exclusion_window_s:=15`), a fractional value for an int is refused
rather than truncated, bools are bools, Literal fields take one of their values, and sequences are lists of
their element type.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from functools import cache
from typing import Any, Literal, TypeVar, get_args, get_origin

from lpr_core.errors import ConfigError

D = TypeVar("D")


@cache
def field_types(cls: type) -> dict[str, Any]:
    """The resolved annotation of every dataclass field of cls."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def from_values(cls: type[D], values: dict[str, Any], what: str, base: D | None = None) -> D:
    """cls with `values` (field name -> raw value) applied over `base` (default: cls()), each coerced to its
    field's type. `what` names the parameter family in messages (e.g. 'preprocessing')."""
    types_ = field_types(cls)
    unknown = sorted(set(values) - set(types_))
    if unknown:
        raise ConfigError(f"unknown {what} parameter(s): {', '.join(unknown)}; known: {', '.join(sorted(types_))}")
    typed = {name: coerce(value, types_[name], f"{what}.{name}" if what else name) for name, value in values.items()}
    return dataclasses.replace(base if base is not None else cls(), **typed)


def coerce(value: Any, annotation: Any, name: str) -> Any:
    """value as `annotation` (bool, int, float, str, Literal[...], tuple/list of those, X | None), or ConfigError."""
    origin = get_origin(annotation)
    if origin is Literal:
        choices = get_args(annotation)
        if value not in choices:
            raise ConfigError(f"parameter {name} must be one of {', '.join(map(repr, choices))}, not {value!r}")
        return value
    if origin in (types.UnionType, typing.Union):
        options = get_args(annotation)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in (o for o in options if o is not type(None)):
            try:
                return coerce(value, option, name)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"parameter {name}: cannot use {value!r}")
    if origin in (tuple, list):
        if isinstance(value, str) or not isinstance(value, (list, tuple)):
            raise ConfigError(f"parameter {name} must be a list, not {value!r}")
        args = get_args(annotation)
        element = args[0] if args else Any
        items = [coerce(v, element, f"{name}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"parameter {name} must be true or false, not {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not float(value).is_integer():
            raise ConfigError(f"parameter {name} must be an integer, not {value!r}")
        return int(value)
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"parameter {name} must be a number, not {value!r}")
        if math.isnan(value):
            raise ConfigError(f"parameter {name} must be a number, not NaN")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"parameter {name} must be a string, not {value!r}")
        return value
    if annotation is Any:
        return value
    raise ConfigError(f"parameter {name}: unsupported type {annotation!r}")
