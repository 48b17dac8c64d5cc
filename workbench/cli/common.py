"""Options and parsers shared by the ``workbench`` subcommands."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..augment import DEFAULT_SPREAD, augment, check_spread
from ..errors import ParameterError, SelectionError, received
from ..model import check_outputs
from ..registry import load_model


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
                   help="relative half-width S of an augmented state's workspace "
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
