"""Turning plain TOML data into frozen dataclasses, with errors that name the offending entry.

:func:`build` walks a dataclass's type hints and converts a ``dict`` parsed by :mod:`tomllib` into an
instance, checking every value's type on the way. Supported field types: ``float`` (ints accepted; NaN
always rejected, ±inf only where the field's metadata says ``allow_inf``), ``int``, ``bool``, ``str``,
``Literal[...]``, ``Vec3`` (three numbers), ``X | None``, nested dataclasses and ``tuple[X, ...]`` of any of
these. A class may take over its own parsing with a ``from_toml(value, path)`` classmethod.

Errors are :class:`~fcswarm.errors.ScenarioError` with the dotted path of the entry, e.g.
``controller.T: expected a number, got 'abc'``. Every number is bounded: finite floats by
:data:`MAX_MAGNITUDE`, integers by :data:`MAX_INT`; fields that size work or set a timer have tighter,
per-field ranges (:func:`fcswarm.config.scenario.validate`, :func:`fcswarm.runtime.faults.load_faults`).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import types
import typing
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

from fcswarm.errors import ScenarioError

Vec3 = tuple[float, float, float]
"""A 3-vector in the world frame (ENU, z up), SI units."""

T = TypeVar("T")

MAX_MAGNITUDE = 1e9
"""The largest magnitude of any finite number in a scenario or fault file. Scenarios are in SI units
(metres, seconds, gains in 1/s and 1/s²), where nothing real comes near it (a billion metres); beyond it,
products such as gain × error, a square or position / map cell overflow to inf and then NaN in the
middle of a run instead of failing at load."""

MAX_INT = 2**63 - 1
"""Integers are TOML's signed 64-bit range (``tomllib`` reads longer ones; numpy seeds and MAVLink ids
would not take them)."""


def build(cls: type[T], data: object, path: str = "") -> T:
    """Convert ``data`` (a table parsed from TOML) into the dataclass ``cls``.

    Unknown keys, missing required keys and values of the wrong type raise ``ScenarioError`` naming
    the dotted ``path`` of the entry.
    """
    if not isinstance(data, dict):
        raise ScenarioError(f"{path or 'scenario'}: expected a table, got {_show(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for key in data:
        if key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ScenarioError(f"{_join(path, key)}: unknown key{hint}")
    values: dict[str, Any] = {}
    for name, field in fields.items():
        sub = _join(path, name)
        if name in data:
            values[name] = convert(hints[name], data[name], sub, dict(field.metadata))
        elif field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
            raise ScenarioError(f"{sub}: missing required key")
    try:
        return cls(**values)
    except ScenarioError:
        raise
    except (TypeError, ValueError) as exc:  # a __post_init__ check that forgot to name its path
        raise ScenarioError(f"{path or 'scenario'}: {exc}") from None


def convert(tp: Any, value: object, path: str, meta: dict[str, Any] | None = None) -> Any:
    """Convert one TOML value to the annotated type ``tp`` (see the module docstring)."""
    meta = meta or {}
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        options = [a for a in get_args(tp) if a is not type(None)]
        if value is None:
            return None
        if len(options) == 1:
            return convert(options[0], value, path, meta)
        raise TypeError(f"unsupported union {tp}")  # pragma: no cover - schema bug, not user input
    if origin is Literal:
        allowed = get_args(tp)
        if value not in allowed:
            choices = ", ".join(repr(a) for a in allowed)
            raise ScenarioError(f"{path}: expected one of {choices}, got {_show(value)}")
        return value
    if tp == Vec3:
        if not isinstance(value, list) or len(value) != 3:
            raise ScenarioError(f"{path}: expected a list of three numbers, got {_show(value)}")
        return tuple(_number(v, f"{path}[{k}]", meta) for k, v in enumerate(value))
    if origin is tuple:
        args = get_args(tp)
        if len(args) != 2 or args[1] is not Ellipsis:  # pragma: no cover - schema bug
            raise TypeError(f"unsupported tuple type {tp}")
        if not isinstance(value, list):
            raise ScenarioError(f"{path}: expected a list, got {_show(value)}")
        return tuple(convert(args[0], v, f"{path}[{k}]", meta) for k, v in enumerate(value))
    if isinstance(tp, type) and hasattr(tp, "from_toml"):
        return tp.from_toml(value, path)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return build(tp, value, path)
    if tp is float:
        return _number(value, path, meta)
    if tp is bool:
        if not isinstance(value, bool):
            raise ScenarioError(f"{path}: expected true or false, got {_show(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{path}: expected a whole number, got {_show(value)}")
        if not -MAX_INT - 1 <= value <= MAX_INT:
            raise ScenarioError(
                f"{path}: must be a 64-bit whole number, got one of {len(str(abs(value)))} digits"
            )
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{path}: expected a string, got {_show(value)}")
        return value
    raise TypeError(f"unsupported field type {tp}")  # pragma: no cover - schema bug


def _number(value: object, path: str, meta: dict[str, Any]) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(f"{path}: expected a number, got {_show(value)}")
    bounds = f"must be between -{show_number(MAX_MAGNITUDE)} and {show_number(MAX_MAGNITUDE)}"
    try:
        number = float(value)
    except OverflowError:  # an integer beyond the range of a float
        raise ScenarioError(f"{path}: {bounds}, got an integer of {len(str(abs(value)))} digits") from None
    if math.isnan(number):
        raise ScenarioError(f"{path}: must be a finite number, got nan")
    if math.isinf(number):
        if not meta.get("allow_inf", False):
            raise ScenarioError(f"{path}: must be a finite number, got {number}")
    elif abs(number) > MAX_MAGNITUDE:
        raise ScenarioError(f"{path}: {bounds}, got {_show(value)}")
    return number


def to_plain(obj: object) -> Any:
    """The inverse of :func:`build`: a dataclass tree as plain dicts, lists and scalars."""
    if hasattr(obj, "to_toml"):
        return obj.to_toml()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out = {}
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if v is not None:
                out[f.name] = to_plain(v)
        return out
    if isinstance(obj, tuple | list):
        return [to_plain(v) for v in obj]
    return obj


def show_number(x: float) -> str:
    """A number for a message, short: ``1e9``, ``0.0001``, ``3600``."""
    return f"{x:g}".replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")


def _join(path: str, key: object) -> str:
    text = str(key)
    if not text or not text.replace("_", "").replace("-", "").isalnum() or not text.isascii():
        text = json.dumps(text)  # a quoted key, written so that the message stays on one line
    return f"{path}.{text}" if path else text


def _show(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."
