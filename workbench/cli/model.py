"""``workbench model show|list``: inspect a model."""

from __future__ import annotations

from ..model import available_models, model_json
from .common import add_model_options, add_selection_options, model_from_args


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


def add_command(sub) -> None:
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
