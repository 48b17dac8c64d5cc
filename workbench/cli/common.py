"""Options and parsers shared by the ``workbench`` subcommands.

:func:`options_from_flags` is the one way a subcommand turns its parsed flags into a stage's
options dataclass (flag units converted to SI, flags left out keeping the design.toml
value); :func:`model_from_args` loads the model every subcommand works on.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Callable, Mapping
from pathlib import Path

from ..augment import DEFAULT_SPREAD, augment, check_spread
from ..errors import ParameterError, SelectionError, received
from ..model import check_outputs
from ..registry import load_model


# --------------------------------------------------------------------------- flags -> options
@dataclasses.dataclass(frozen=True)
class Flag:
    """How one command-line flag sets one options field (see :func:`options_from_flags`).

    Attributes
    ----------
    dest : str
        The flag's argparse destination (``args.<dest>``). Its argparse default is None:
        None means "not given", and the field keeps the base options' value.
    scale : float
        Factor from the flag's unit to the field's SI unit (``--gain-bound`` in mm/s:
        1e-3); applied to a number, or to each number of a list.
    parse : callable, optional
        ``parse(value) -> value`` before ``scale`` (e.g. ``"1,2,3"`` -> ``(1, 2, 3)``); its
        errors are the flag's (raise :class:`~workbench.errors.ParameterError` naming it).
    """

    dest: str
    scale: float = 1.0
    parse: Callable | None = None


def options_from_flags(cls, args, flags: Mapping[str, str | Flag], base=None):
    """The options dataclass ``cls`` from parsed flags: the one flag-to-options pattern of
    the CLI.

    Each entry of ``flags`` maps an options field to the flag that sets it (its argparse
    ``dest``, or a :class:`Flag` with a unit factor or a parser). A flag left out (None)
    keeps the value of ``base`` (the model package's design.toml table, typed, as
    :func:`workbench.pipeline.load_config` gives it; default ``cls()``), so that every
    command reads design.toml the same way and a flag given always wins. The options class
    checks the result (:func:`workbench.options.validate`): its one-line error names the
    field, with the SI value.

    Parameters
    ----------
    cls : dataclass type
        The options class (``GainOptions``, ``ObservabilityOptions``, ...).
    args : argparse.Namespace
        The parsed flags.
    flags : mapping of str to str or Flag
        Field name -> flag (``{"grid": "grid", "gain_bound_m_s": Flag("gain_bound", 1e-3)}``).
    base : cls instance, optional
        The options a flag left out keeps.

    Returns
    -------
    cls instance

    Raises
    ------
    ParameterError
        A value the options refuse, or one a :class:`Flag` ``parse`` refuses.
    """
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown_fields = sorted(set(flags) - names)
    if unknown_fields:   # a programming error of the subcommand, not the user's
        raise TypeError(f"{cls.__name__} has no field {', '.join(unknown_fields)}")
    given = {}
    for name, flag in flags.items():
        flag = Flag(flag) if isinstance(flag, str) else flag
        value = getattr(args, flag.dest, None)
        if value is None:
            continue
        if flag.parse is not None:
            value = flag.parse(value)
        if flag.scale != 1.0 and value is not None:
            value = (tuple(v * flag.scale for v in value) if isinstance(value, tuple | list)
                     else value * flag.scale)
        given[name] = value
    return dataclasses.replace(base if base is not None else cls(), **given)


# --------------------------------------------------------------------------- flag parsers
def parse_floats(text: str, key: str, n: int | None = None) -> list[float]:
    """``"a,b,..."`` as finite floats (exactly ``n`` of them if given), one line naming
    ``key`` otherwise."""
    try:
        vals = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ParameterError(received(key, text, "comma-separated numbers")) from None
    if (n is not None and len(vals) != n) or not all(math.isfinite(v) for v in vals):
        raise ParameterError(received(key, text, f"{n or 'some'} comma-separated finite numbers"))
    return vals


def parse_envelope(text):
    """``--envelope NAME=MAX,...`` as a dict ('' for none: every scenario; None when the flag
    is not given); each extra once, each bound finite."""
    if text is None or not text.strip():
        return None
    out = {}
    for item in text.split(","):
        name, _, value = item.partition("=")
        try:
            v = float(value)
        except ValueError:
            v = float("nan")
        if not name.strip() or not math.isfinite(v):
            raise ParameterError(received("--envelope", item, "NAME=MAX with a model extra "
                                          "and a finite upper bound (e.g. k_sync=0.95)"))
        if name.strip() in out:
            raise ParameterError(received("--envelope", item, f"each extra once "
                                          f"({name.strip()} is bounded twice)"))
        out[name.strip()] = v
    return out


# --------------------------------------------------------------------------- shared options
def add_model_options(p: argparse.ArgumentParser) -> None:
    """``--model``, ``--params`` and ``--set`` for every command that loads a model."""
    p.add_argument("--model", default="milliroller",
                   help="registered model name or model package directory (default: %(default)s)")
    p.add_argument("--params", type=Path, default=None,
                   help="parameter file (TOML) replacing the model's own")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one parameter, SI units (repeatable), e.g. --set eta=0.9")
    p.add_argument("--augment", default=None, metavar="NAME[,NAME]",
                   help="estimate these parameters as constant states (theta_dot = 0), e.g. "
                        "--augment m_r; each state's workspace is nominal x [1 - S, 1 + S]")
    p.add_argument("--augment-spread", type=float, default=DEFAULT_SPREAD, metavar="S",
                   help="relative half-width S of an augmented state's workspace [1] "
                        "(default: %(default)s)")


def add_figures_option(p: argparse.ArgumentParser) -> None:
    """``--figures png|svg|pdf`` for every command that draws (PNG always; svg/pdf beside it)."""
    p.add_argument("--figures", choices=("png", "svg", "pdf"), default="png",
                   help="figure files: png (default; the HTML embeds PNG) or svg/pdf vector "
                        "files beside each PNG")


def add_selection_options(p: argparse.ArgumentParser) -> None:
    """``--sensors`` and ``--components`` output selections."""
    p.add_argument("--sensors", default=None, metavar="I,J,...",
                   help="comma-separated sensor indices (row*cols + col); default: all")
    p.add_argument("--components", default=None, metavar="NAME|I,...",
                   help="comma-separated output names (B_s5_z) or indices, after --sensors")


def parse_int_list(text: str | None, key: str) -> list[int] | None:
    if text is None:
        return None
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise SelectionError(received(key, text, "comma-separated integers, e.g. 0,5,10")) from None


def nonnegative_int(text: str) -> int:
    """argparse type for seeds and counts: an integer >= 0 (else a usage error, exit 2)."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0; instead received {text!r}")
    return value


def parse_overrides(items) -> dict[str, float]:
    """``--set KEY=VALUE`` items as a mapping of parameter name to number (SI)."""
    overrides = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ParameterError(received("--set", item, "KEY=VALUE"))
        if key.strip() in overrides:
            raise ParameterError(received("--set", item, f"each parameter once ({key.strip()} "
                                          "is set twice)"))
        try:
            overrides[key.strip()] = float(value)
        except ValueError:
            raise ParameterError(received(f"--set {key.strip()}", value, "a number")) from None
    return overrides


def model_from_args(args) -> object:
    """Load the model named by ``args`` with overrides, output selection and ``--augment``
    (parameters as states, :func:`workbench.augment.augment`) applied."""
    names = getattr(args, "augment", None)
    spread = check_spread(getattr(args, "augment_spread", DEFAULT_SPREAD), "--augment-spread")
    if names is None and spread != DEFAULT_SPREAD:   # checked before the model is built
        raise ParameterError(received("--augment-spread", spread, "to be given only with "
                                      "--augment NAME (it sets an augmented state's workspace)"))
    model = load_model(args.model, params=args.params, overrides=parse_overrides(args.overrides))
    sensors = parse_int_list(getattr(args, "sensors", None), "--sensors")
    comps = getattr(args, "components", None)
    components = None
    if comps is not None:
        components = [int(c) if c.strip().lstrip("-").isdigit() else c.strip()
                      for c in comps.split(",") if c.strip()]
    if sensors is not None or components is not None:
        model = model.select(sensors=sensors, components=components)
    if names is not None:
        model = augment(model, names, spread=spread)
    if names is not None or sensors is not None or components is not None:
        check_outputs(model)  # the selected (or augmented) h: NaN or constant, named here
    return model

__all__ = [
    "Flag", "options_from_flags", "add_model_options", "add_figures_option",
    "add_selection_options", "parse_int_list", "nonnegative_int", "parse_overrides",
    "model_from_args",
]
