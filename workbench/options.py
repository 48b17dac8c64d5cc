"""Typed options from plain data: one validator for every frozen options dataclass.

A design config (TOML) and any other mapping of option values is turned into a stage's
options dataclass by :func:`from_mapping`: unknown keys are refused with a suggestion, each
value is checked against the field's annotated type (one :class:`ParameterError` naming
``table.key``), and the dataclass's own ``__post_init__`` checks ranges.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping

from .errors import ParameterError, WorkbenchError, received
from .model import _unknown


def _describe(tp) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is bool:
        return "true or false"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a number"
    if tp is str:
        return "a string"
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in (tuple, list) and args:
        return f"a list (each {_describe(args[0])})"
    if origin is dict and len(args) == 2:
        return f"a table (each value {_describe(args[1])})"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args if a is not type(None))
    return getattr(tp, "__name__", str(tp))


def _coerce(tp, value):
    """``value`` as type ``tp``, or raise ValueError."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(a, value)
            except ValueError:
                pass
        raise ValueError
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ValueError
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ValueError
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool) \
                and math.isfinite(value):
            return float(value)
        raise ValueError
    if tp is str:
        if isinstance(value, str):
            return value
        raise ValueError
    if origin is typing.Literal:
        if value in args and type(value) is type(next(a for a in args if a == value)):
            return value
        raise ValueError
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            raise ValueError
        inner = args[0] if args else typing.Any
        items = [v if inner is typing.Any else _coerce(inner, v) for v in value]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ValueError
        kt, vt = args if len(args) == 2 else (typing.Any, typing.Any)
        return {(k if kt is typing.Any else _coerce(kt, k)):
                (v if vt is typing.Any else _coerce(vt, v)) for k, v in value.items()}
    return value


def from_mapping(cls, values: Mapping, where: str, base=None):
    """An instance of the options dataclass ``cls`` from ``values`` (keys = field names).

    Parameters
    ----------
    cls : dataclass type
    values : mapping
        Field name -> plain value (TOML types: bool, int, float, str, list).
    where : str
        Prefix of the key in messages (``"gains"`` -> ``gains.grid``).
    base : cls instance, optional
        The options the values replace (default ``cls()``).

    Raises
    ------
    ParameterError
        Unknown key (with a suggestion), a value of the wrong type, or a value the
        dataclass refuses; the message names ``where.key``.
    """
    if not isinstance(values, Mapping):
        raise ParameterError(received(where, values, f"a table [{where}]"))
    hints = typing.get_type_hints(cls)
    fields = [f.name for f in dataclasses.fields(cls) if f.init]
    kw = {}
    for key, value in values.items():
        if key not in fields:
            raise _unknown(key, fields, f"{where}.")
        try:
            kw[key] = _coerce(hints[key], value)
        except ValueError:
            raise ParameterError(received(f"{where}.{key}", value,
                                          _describe(hints[key]))) from None
    try:
        return dataclasses.replace(base if base is not None else cls(), **kw)
    except WorkbenchError as exc:
        text = str(exc)
        field_name = text.split(":", 1)[0]
        if field_name in fields:  # "grid: expected ..." -> "gains.grid: expected ..."
            raise ParameterError(f"{where}.{text}") from None
        raise ParameterError(f"{where}: {text}") from None


def to_mapping(options) -> dict:
    """The fields of an options dataclass as plain data (tuples as lists)."""
    out = {}
    for f in dataclasses.fields(options):
        v = getattr(options, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else v
    return out
