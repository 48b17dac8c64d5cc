"""Typed options from plain data: one validator for every frozen options dataclass.

The physical range of every numeric option is stated once, as metadata of its dataclass field
(:func:`ranged`: ``field(default=..., metadata={"range": (lo, hi), "unit": ...})``; also
``gt``/``lt``, ``choices``, ``unique``, ``length``, ``why``), and its type once, as the field's
annotation (``int``, ``float``, ``Literal[...]`` for a choice, ``X | None``). One check reads
both, :func:`check_field`:

* :func:`validate` is what an options dataclass calls first in its ``__post_init__``;
* :func:`from_mapping` turns a design config (TOML) table into the dataclass: unknown keys
  refused with a suggestion, each value coerced to its annotation and checked against its
  metadata (one :class:`ParameterError` naming ``table.key``), then the dataclass built.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import types
import typing
from collections.abc import Mapping

import numpy as np

from .errors import ParameterError, WorkbenchError, check_cost, received, unknown


def ranged(default, lo=None, hi=None, unit: str = "", **meta):
    """A dataclass field with ``default`` whose value must lie in [lo, hi] (``unit``).

    Extra keywords go into the metadata too: ``gt=`` / ``lt=`` (strict bounds, JSON-schema
    naming as :class:`~workbench.definition.ParameterSpec`), ``finite=False`` (±inf allowed
    within the bounds; ``finite=True`` with no bounds: any finite number), ``unique=True``
    (a list with no value twice), ``choices=(...)`` (the
    value, or every value of a list, one of these; a ``Literal`` annotation states them
    too), ``length=(min, max)`` (a string's characters), ``why="..."`` (a reason appended to
    the message). :func:`validate` and :func:`from_mapping` read them.
    """
    metadata = dict(meta, unit=unit)
    if lo is not None or hi is not None:
        metadata["range"] = (lo, hi)
    if isinstance(default, list | dict | set):
        raise TypeError("use a tuple default")
    return dataclasses.field(default=default, metadata=metadata)


def _range_text(lo, hi, unit: str, gt=None, lt=None) -> str:
    u = f" {unit}" if unit and unit != "1" else ""
    low = f">= {lo:g}" if lo is not None else (f"> {gt:g}" if gt is not None else None)
    high = f"<= {hi:g}" if hi is not None else (f"< {lt:g}" if lt is not None else None)
    if lo is not None and hi is not None:
        return f"a number from {lo:g} to {hi:g}{u}"
    u = f" in {unit}" if u else ""
    if low and high:
        return f"a number {low} and {high}{u}"
    if low or high:
        return f"a number {low or high}{u}"
    return f"a number{u}"


def _meta_range_text(meta) -> str:
    lo, hi = meta.get("range", (None, None))
    return _range_text(lo, hi, meta.get("unit", ""), meta.get("gt"), meta.get("lt"))


def field_range(cls, name: str) -> str:
    """The stated range of field ``name`` of ``cls`` as text (for --help and messages)."""
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    return _meta_range_text(f.metadata)


def choices_text(choices) -> str:
    """``'a' or 'b'`` for two choices, ``one of 'a', 'b', 'c'`` for more (the expectation
    every choice message states)."""
    quoted = [repr(c) for c in choices]
    return " or ".join(quoted) if len(quoted) == 2 else "one of " + ", ".join(quoted)


@functools.cache
def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def _literal(tp) -> tuple | None:
    """The values of a ``Literal`` annotation (also inside ``X | None``), else None."""
    if typing.get_origin(tp) is typing.Literal:
        return typing.get_args(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        found = [_literal(a) for a in typing.get_args(tp)]
        found = [f for f in found if f is not None]
        return found[0] if len(found) == 1 else None
    return None


def _optional(tp) -> bool:
    return tp is typing.Any or (typing.get_origin(tp) in (typing.Union, types.UnionType)
                                and type(None) in typing.get_args(tp))


def _is_number(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and not (
        isinstance(v, float) and math.isnan(v))


def _conforms(tp, value) -> bool:
    """``value`` is of annotation ``tp`` (numbers: int for int, any real for float; a
    type this does not know is taken as it is)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is typing.Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_conforms(a, value) for a in args)
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, bool | np.bool_)
    if tp is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool | np.bool_)
    if tp is float:
        return _is_number(value)
    if tp is str:
        return isinstance(value, str)
    if origin is typing.Literal:   # a str subclass is a str; True is not the choice 1
        return any(value == a and isinstance(value, type(a))
                   and isinstance(value, bool) == isinstance(a, bool) for a in args)
    if origin in (tuple, list):
        if not isinstance(value, tuple | list):
            return False
        inner = [a for a in args if a is not Ellipsis]
        if len(inner) > 1 and Ellipsis not in args:   # tuple[float, float]: fixed length
            return len(value) == len(inner) and all(
                _conforms(a, v) for a, v in zip(inner, value, strict=True))
        return not inner or all(_conforms(inner[0], v) for v in value)
    if origin is dict:
        if not isinstance(value, Mapping):
            return False
        kt, vt = args if len(args) == 2 else (typing.Any, typing.Any)
        return all(_conforms(kt, k) and _conforms(vt, v) for k, v in value.items())
    return True


def _expected(tp, meta) -> str:
    """What a value of annotation ``tp`` with field metadata ``meta`` must be (message text)."""
    choices = meta.get("choices", _literal(tp))
    ranges = "range" in meta or "gt" in meta or "lt" in meta
    if ranges:
        numbers_text = _meta_range_text(meta)
        if _integral(tp):
            numbers_text = numbers_text.replace("a number", "an integer", 1)
    if typing.get_origin(tp) in (tuple, list) and ranges:
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        count = f" of {len(args)}" if Ellipsis not in typing.get_args(tp) and len(args) > 1 \
            else ""
        text = f"a list{count} (each {numbers_text})"
    elif choices is not None and typing.get_origin(tp) not in (tuple, list):
        text = choices_text(choices)
        if ranges and "choices" not in meta:      # float | Literal["model"]: both
            text = f"{numbers_text} or {choices_text(choices)}"
    elif ranges:
        text = numbers_text
    else:
        text = _describe(tp)
    if _optional(tp) and "or None" not in text and tp is not typing.Any:
        text += ", or None"
    return text + (f" ({meta['why']})" if "why" in meta else "")


def check_field(cls, name: str, value, where: str = "") -> None:
    """Check one field's ``value`` against its annotation and metadata (see :func:`ranged`).

    The one check behind :func:`validate` and :func:`from_mapping`: the type of the
    annotation (``int``, ``float``, ``bool``, ``str``, ``Literal``, ``X | None``, tuples,
    tables), the choices (metadata ``choices`` or the ``Literal``), the range (``range``,
    ``gt``, ``lt``; finite unless ``finite=False``), ``length`` and ``unique``.

    Raises
    ------
    ParameterError
        Naming ``where + name``, the value received and what was expected (with the unit).
    """
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    tp, meta, key = _hints(cls).get(name, typing.Any), f.metadata, where + name
    if value is None:
        if not _optional(tp):
            raise ParameterError(received(key, value, _expected(tp, meta)))
        return
    if not _conforms(tp, value):
        shown = value if not isinstance(value, str) or len(value) <= 40 else value[:40] + "..."
        raise ParameterError(received(key, shown, _expected(tp, meta)))
    _check_meta(key, value, meta, _integral(tp))


def _integral(tp) -> bool:
    """Whether annotation ``tp`` speaks of integers (``int``, ``int | None``, tuples of int)."""
    if tp is int:
        return True
    return typing.get_origin(tp) in (typing.Union, types.UnionType, tuple, list) and any(
        _integral(a) for a in typing.get_args(tp) if a is not Ellipsis)


def _check_meta(key: str, value, meta, integer: bool = False) -> None:
    """The metadata checks of one value (numbers in range, length, choices, unique);
    ``integer``: the range message says "an integer" (the annotation's)."""
    if not meta:
        return
    items = list(value) if isinstance(value, tuple | list) else [value]
    why = f" ({meta['why']})" if "why" in meta else ""
    if "range" in meta or "gt" in meta or "lt" in meta or meta.get("finite") is True:
        lo, hi = meta.get("range", (None, None))
        gt, lt = meta.get("gt"), meta.get("lt")
        finite = meta.get("finite", True)
        for v in items:
            if isinstance(v, bool) or not isinstance(v, numbers.Real):
                continue
            ok = (math.isfinite(v) if finite else not math.isnan(v)) \
                and (lo is None or v >= lo) and (hi is None or v <= hi) \
                and (gt is None or v > gt) and (lt is None or v < lt)
            if not ok:
                text = _meta_range_text(meta)
                if integer:
                    text = text.replace("a number", "an integer", 1)
                raise ParameterError(received(key, v, text + why))
    if "length" in meta and isinstance(value, str):
        lo, hi = meta["length"]
        if not lo <= len(value) <= hi:
            raise ParameterError(received(
                key, value if len(value) <= 40 else value[:40] + "...",
                f"{lo} to {hi} characters{why} (this one has {len(value)})"))
    if "choices" in meta:
        if isinstance(value, tuple | list):
            bad = [v for v in items if v not in meta["choices"]]
            if bad:
                raise ParameterError(received(key, bad[0], "one of " + ", ".join(
                    str(c) for c in meta["choices"]) + why))
        elif value not in meta["choices"]:
            raise ParameterError(received(key, value, choices_text(meta["choices"]) + why))
    if meta.get("unique") and isinstance(value, tuple | list):
        seen = set()
        for v in items:
            if v in seen:
                raise ParameterError(received(key, v, "each value once (this one is "
                                              "given twice)"))
            seen.add(v)


def validate(options, where: str = "") -> None:
    """The one ``__post_init__`` check of an options dataclass: every field against its
    annotation and metadata (:func:`check_field`), in field order.

    Call it first in ``__post_init__``; what stays hand-written there is what no annotation
    states (a check across fields, a model-dependent one). ``Literal`` fields need no
    choice check of their own, ``ranged`` fields no type or range check.

    Raises
    ------
    ParameterError
        Naming ``where + field``, the value received and what was expected.
    """
    for f in dataclasses.fields(options):
        check_field(type(options), f.name, getattr(options, f.name), where)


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
    if origin in (tuple, list) and len(args) > 1 and Ellipsis not in args:
        return f"a list of {len(args)} (each {_describe(args[0])})"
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
        Unknown key (with a suggestion), a value of the wrong type or outside its field's
        metadata (range, choices, length, unique: what :func:`validate` reads), or a value
        the dataclass refuses; the message names ``where.key``.
    """
    if not isinstance(values, Mapping):
        raise ParameterError(received(where, values, f"a table [{where}]"))
    hints = _hints(cls)
    meta = {f.name: f.metadata for f in dataclasses.fields(cls) if f.init}
    fields = list(meta)
    kw = {}
    for key, value in values.items():
        if key not in fields:
            raise unknown(key, fields, f"{where}.")
        try:
            kw[key] = _coerce(hints[key], value)
        except ValueError:
            raise ParameterError(received(f"{where}.{key}", value,
                                          _expected(hints[key], meta[key]))) from None
        if kw[key] is not None:   # the field's metadata, as validate reads it
            _check_meta(f"{where}.{key}", kw[key], meta[key], _integral(hints[key]))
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


# --------------------------------------------------------------------------- work estimates
#: Longest request a command starts: its estimated work on the shared 2 cores, s.
MAX_WORK_S = 3600.0
#: One actuation step of a simulation seed with the three estimators, s
#: (``workbench simulate --duration 200 --seeds 1``: about 35 s for 400 000 steps).
STEP_S = 9e-5
#: Set-up and metrics of one simulation seed, s (``workbench simulate --duration 0.001
#: --seeds 2001 --no-plots``: 19.4 s, against 4.5 s for one seed: 7.5 ms per seed).
SEED_S = 7.5e-3
#: One gain design, s: the milli-roller's design.toml noise design (whitened-jt, 248 752
#: design + 379 443 validation scenarios) took 68.5 s on the shared cores (``workbench gains
#: --objective noise --min-alpha 0.1 --no-report``); the trade-off sweep runs such designs.
DESIGN_S = 60.0


def simulation_work_s(duration_s: float, rate_hz: float, seeds: int, runs: int = 1) -> float:
    """Estimated work of ``runs`` simulations of ``seeds`` seeds each, s: per seed its set-up
    (:data:`SEED_S`) and ``duration_s x rate_hz`` steps (:data:`STEP_S`)."""
    return runs * seeds * (SEED_S + duration_s * rate_hz * STEP_S)


def check_work(key, value, estimate_s: float, what: str, hint: str = "") -> None:
    """Refuse a request whose estimated work exceeds :data:`MAX_WORK_S`, before any work.

    Raises
    ------
    ParameterError
        Naming ``key``, the value, the limit and the estimate (``what`` says what it counts).
    """
    check_cost(key, value, estimate_s, MAX_WORK_S, f"s of work ({what})", hint)

__all__ = [
    "ranged", "validate", "check_field", "choices_text", "field_range",
    "from_mapping", "to_mapping", "MAX_WORK_S", "STEP_S", "SEED_S", "DESIGN_S",
    "simulation_work_s", "check_work",
]
