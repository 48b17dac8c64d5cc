"""The ``workbench`` command line: thin argument parsing over the library functions.

Every subcommand registers itself through ``add_<name>(subparsers)`` (in
:data:`COMMANDS`, or ``add_command`` of a module listed in :data:`STAGES`) and sets
``func`` on its parser. Any :class:`WorkbenchError` becomes one line on stderr
and exit code 2; nothing else is caught, so a bug still shows its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

from .errors import ParameterError, SelectionError, WorkbenchError, received
from .model import available_models, load_model, model_json


# --------------------------------------------------------------------------- shared options
def add_model_options(p: argparse.ArgumentParser) -> None:
    """``--model``, ``--params`` and ``--set`` for every command that loads a model."""
    p.add_argument("--model", default="milliroller",
                   help="registered model name or model package directory (default: %(default)s)")
    p.add_argument("--params", type=Path, default=None,
                   help="parameter file (TOML) replacing the model's own")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one parameter, SI units (repeatable), e.g. --set eta=0.9")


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
        try:
            overrides[key.strip()] = float(value)
        except ValueError:
            raise ParameterError(received(f"--set {key.strip()}", value, "a number")) from None
    return overrides


def model_from_args(args) -> object:
    """Load the model named by ``args`` with overrides and output selection applied."""
    model = load_model(args.model, params=args.params, overrides=parse_overrides(args.overrides))
    sensors = parse_int_list(getattr(args, "sensors", None), "--sensors")
    comps = getattr(args, "components", None)
    components = None
    if comps is not None:
        components = [int(c) if c.strip().lstrip("-").isdigit() else c.strip()
                      for c in comps.split(",") if c.strip()]
    if sensors is not None or components is not None:
        model = model.select(sensors=sensors, components=components)
    return model


# --------------------------------------------------------------------------- model show
def _fmt_table(rows, header):
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    line = lambda r: "  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True))  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths]), *map(line, rows)])


def cmd_model_show(args) -> int:
    model = model_from_args(args)
    if args.json:
        print(model_json(model))
        return 0
    d = model.describe()
    out = [f"model {d['model']}: {d['description']}", f"parameters from {model.params_source}", ""]
    sig = lambda ss: [(s["name"], s["unit"], s.get("description", "")) for s in ss]  # noqa: E731
    out += ["states x", _fmt_table(sig(d["states"]), ["name", "unit", "description"]), ""]
    out += ["inputs u", _fmt_table(sig(d["inputs"]), ["name", "unit", "description"]), ""]
    ys = d["outputs"]
    out += [f"outputs y: {len(ys)} ({ys[0]['name']} ... {ys[-1]['name']}, unit {ys[0]['unit']}, "
            f"noise std {d['noise_std']:g})", ""]
    rows = [(p["name"], p["unit"], f"{p['nominal']:.6g}", p["source"]) for p in d["parameters"]]
    out += ["parameters theta", _fmt_table(rows, ["name", "unit", "nominal", "source"]), ""]
    out += ["structure: " + ", ".join(f"{k} = {v}" for k, v in d["structure"].items())]
    units = dict(zip(model.state_names, model.state_units, strict=True))
    out += ["workspace: " + ", ".join(
        f"{k} in [{lo * 1e3:g}, {hi * 1e3:g}] mm" if units[k] == "m" else
        f"{k} in [{lo:g}, {hi:g}] {units[k]}" for k, (lo, hi) in d["workspace"].items()), ""]
    out += ["equations (paper numbers in brackets)"]
    for e in model.equations():
        out += [f"[{e.eq or '-'}] {e.name}: {e.description}"]
        out += [e.latex() if args.latex else e.pretty(), ""]
    print("\n".join(out))
    return 0


def cmd_model_list(args) -> int:
    print("\n".join(available_models()))
    return 0


def add_model(sub) -> None:
    p = sub.add_parser("model", help="inspect a model", description="Inspect a model.")
    msub = p.add_subparsers(dest="model_command", required=True, metavar="{show,list}")
    show = msub.add_parser(
        "show", help="states, inputs, outputs, parameters and equations",
        description="Print the model's states, inputs, outputs and parameters with units and "
                    "nominal values, and its equations with their paper numbers.")
    add_model_options(show)
    add_selection_options(show)
    show.add_argument("--json", action="store_true", help="machine-readable output")
    show.add_argument("--latex", action="store_true", help="equations as LaTeX, not pretty text")
    show.set_defaults(func=cmd_model_show)
    lst = msub.add_parser("list", help="registered model names")
    lst.set_defaults(func=cmd_model_list)


COMMANDS = [add_model]

# Stage modules, each defining ``add_command(subparsers)``; imported when the parser is
# built so that ``workbench --help`` lists every stage.
STAGES: list[str] = ["workbench.cli_observability", "workbench.cli_gains",
                     "workbench.cli_simulate", "workbench.cli_codegen", "workbench.cli_design"]


# --------------------------------------------------------------------------- entry point
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="workbench",
        description="Observer design workbench: from the symbolic model of a magnetically "
                    "actuated micro-robot and its Hall-sensor array to verified embedded C. "
                    "SI units inside; plots and reports in mm.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    for name in STAGES:
        importlib.import_module(name).add_command(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except WorkbenchError as exc:
        print(f"workbench: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("workbench: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into head or less and closed early
        sys.stderr.close()
        return 0


def write_json(path: Path, data: dict) -> None:
    """Write JSON atomically (temporary file, then rename): nothing half-written."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    tmp.replace(path)


if __name__ == "__main__":
    sys.exit(main())
