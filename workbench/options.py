"""Typed options from plain data: one validator for every frozen options dataclass.

A design config (TOML) and any other mapping of option values is turned into a stage's
options dataclass by :func:`from_mapping`: unknown keys are refused with a suggestion, each
value is checked against the field's annotated type (one :class:`ParameterError` naming
``table.key``), and the dataclass's own ``__post_init__`` checks ranges.

The physical range of every numeric option is stated once, as metadata of its dataclass field
(:func:`ranged`: ``field(default=..., metadata={"range": (lo, hi), "unit": ...})``), and
checked by one validator, :func:`check_ranges`, that each options dataclass calls first in its
``__post_init__``; the same metadata can say ``"unique"`` (no value twice in a list),
``"choices"`` (every value one of these) and ``"length"`` (characters of a string).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping

from .errors import ParameterError, WorkbenchError, check_cost, received, unknown


def ranged(default, lo=None, hi=None, unit: str = "", **meta):
    """A dataclass field with ``default`` whose value must lie in [lo, hi] (``unit``).

    Extra keywords go into the metadata too: ``unique=True`` (a list with no value twice),
    ``choices=(...)`` (every value one of these), ``length=(min, max)`` (a string's
    characters), ``why="..."`` (a reason appended to the message).
    """
    metadata = dict(meta, unit=unit)
    if lo is not None or hi is not None:
        metadata["range"] = (lo, hi)
    if isinstance(default, list | dict | set):
        raise TypeError("use a tuple default")
    return dataclasses.field(default=default, metadata=metadata)


def _range_text(lo, hi, unit: str) -> str:
    u = f" {unit}" if unit and unit != "1" else ""
    if lo is not None and hi is not None:
        return f"a number from {lo:g} to {hi:g}{u}"
    if lo is not None:
        return f"a number >= {lo:g}{u}"
    return f"a number <= {hi:g}{u}"


def field_range(cls, name: str) -> str:
    """The stated range of field ``name`` of ``cls`` as text (for --help and messages)."""
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    lo, hi = f.metadata.get("range", (None, None))
    return _range_text(lo, hi, f.metadata.get("unit", ""))


def check_ranges(options, where: str = "") -> None:
    """Refuse a field value outside the range its metadata states (see :func:`ranged`).

    Values that are None, strings where a number is stated, or of another type are left to
    the dataclass's own checks; numbers (and each number of a list) must be finite and in
    range. Called first in every options dataclass's ``__post_init__``.

    Raises
    ------
    ParameterError
        Naming ``where + field``, the value received and the range with its unit.
    """
    for f in dataclasses.fields(options):
        meta = f.metadata
        if not meta:
            continue
        key, value = where + f.name, getattr(options, f.name)
        if value is None:
            continue
        items = list(value) if isinstance(value, tuple | list) else [value]
        why = f" ({meta['why']})" if "why" in meta else ""
        if "range" in meta:
            lo, hi = meta["range"]
            for v in items:
                if isinstance(v, bool) or not isinstance(v, int | float):
                    continue
                if not (math.isfinite(v) and (lo is None or v >= lo)
                        and (hi is None or v <= hi)):
                    raise ParameterError(received(
                        key, v,
                        _range_text(lo, hi, meta.get("unit", "")) + why))
        if "length" in meta and isinstance(value, str):
            lo, hi = meta["length"]
            if not lo <= len(value) <= hi:
                raise ParameterError(received(
                    key, value if len(value) <= 40 else value[:40] + "...",
                    f"{lo} to {hi} characters{why} (this one has {len(value)})"))
        if "choices" in meta and isinstance(value, tuple | list):
            bad = [v for v in items if v not in meta["choices"]]
            if bad:
                raise ParameterError(received(key, bad[0], "one of " + ", ".join(
                    str(c) for c in meta["choices"]) + why))
        if meta.get("unique") and isinstance(value, tuple | list):
            seen = set()
            for v in items:
                if v in seen:
                    raise ParameterError(received(key, v, "each value once (this one is "
                                                  "given twice)"))
                seen.add(v)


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
            raise unknown(key, fields, f"{where}.")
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
