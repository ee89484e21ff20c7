"""Typed, validated configs: frozen dataclasses, overrides checked against their fields."""

from __future__ import annotations

import dataclasses
import json
import typing
from typing import Any, TypeVar

T = TypeVar("T")


def field_names(cls_or_obj: Any) -> list[str]:
    """Names of a dataclass's fields, in declaration order."""
    return [f.name for f in dataclasses.fields(cls_or_obj)]


def _int(value: Any, name: str) -> int:
    """An int field's value: integers and integral strings like ``1e6`` only (``7.9`` is an error)."""
    try:
        number = float(value) if isinstance(value, str) else value
        if isinstance(number, bool) or not float(number).is_integer():
            raise ValueError
        return int(number)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"bad value {value!r} for {name}: expected an integer") from None


def _coerce(value: Any, annotation: Any, name: str) -> Any:
    """Coerce a (possibly string) value to a field's annotated type."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is typing.Literal:
        if value not in args:
            raise ValueError(f"bad value {value!r} for {name}; valid: {', '.join(map(repr, args))}")
        return value
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        if value is None or value == "None":
            if type(None) in args:
                return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, name)
            except (ValueError, TypeError):
                continue
        raise ValueError(f"bad value {value!r} for {name}: expected {annotation}")
    if origin in (tuple, list):
        if isinstance(value, str):
            try:
                value = json.loads(value if value.startswith("[") else f"[{value}]")
            except json.JSONDecodeError:
                if not (args and args[0] is str and not value.startswith("[")):
                    raise ValueError(f"bad value {value!r} for {name}: "
                                     "expected a list like 64,64 or [64, 64]") from None
                value = [v.strip() for v in value.split(",") if v.strip()]  # names: state,object
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"bad value {value!r} for {name}: expected a list like 64,64 or [64, 64]")
        inner = args[0] if args else Any
        seq = [_coerce(v, inner, name) for v in value]
        return tuple(seq) if origin is tuple else seq
    if annotation is bool:
        if isinstance(value, str):
            low = value.lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError(f"bad value {value!r} for {name}: expected a bool (true/false)")
        return bool(value)
    if annotation is int:
        return _int(value, name)
    if annotation is float:
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ValueError(f"bad value {value!r} for {name}: expected a number") from None
    if annotation is str:
        return str(value)
    return value


def replace(config: T, overrides: dict[str, Any] | None = None, *, what: str = "config") -> T:
    """``dataclasses.replace`` that rejects unknown keys (listing valid ones) and coerces types.

    Nested config fields take a dict (``{"agent": {"learning_rate": 3e-4}}``) or dotted
    keys (``"agent.learning_rate"``).

    Raises:
      ValueError: for an unknown key or a value that does not fit the field's type.
    """
    if not overrides:
        return config
    hints = typing.get_type_hints(type(config))
    valid = field_names(config)
    flat: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for key, value in overrides.items():
        head, dot, rest = key.partition(".")
        if dot:
            nested.setdefault(head, {})[rest] = value
        elif isinstance(value, dict) and dataclasses.is_dataclass(getattr(config, key, None)):
            nested.setdefault(key, {}).update(value)
        else:
            flat[key] = value
    unknown = sorted((set(flat) | set(nested)) - set(valid))
    if unknown:
        raise ValueError(f"unknown {what} key(s) {', '.join(unknown)}; valid: {', '.join(valid)}")
    coerced = {k: _coerce(v, hints[k], f"{what}.{k}") for k, v in flat.items()}
    for head, sub in nested.items():
        inner = getattr(config, head)
        if not dataclasses.is_dataclass(inner):
            raise ValueError(f"{what}.{head} is not a nested config; set it as {what}.{head}=VALUE")
        coerced[head] = replace(inner, sub, what=f"{what}.{head}")
    new = dataclasses.replace(config, **coerced)
    validate = getattr(new, "validate", None)
    if validate is not None:
        validate()
    return new


def to_dict(config: Any) -> dict[str, Any]:
    """A JSON-friendly dict of a (nested) dataclass."""
    return dataclasses.asdict(config)
