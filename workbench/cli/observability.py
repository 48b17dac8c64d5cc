"""``workbench observability``: maps of the observability matrix (17), Fig. 2, sensor selection.

    workbench observability [map]  --out DIR   N_c / sigma_min maps of the selected outputs
    workbench observability fig2   --out DIR   Fig. 2 panels (m = 3, 6, 9, 12) and N_c(m)
    workbench observability select --out DIR   greedy sensor selection (worst-case sigma_min)

Thin shim over :mod:`workbench.observability`. Outputs are written into a temporary
directory next to DIR and moved in only when complete.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
from pathlib import Path

from .. import observability as ob
from ..errors import ParameterError, received
from .common import add_model_options, add_selection_options, model_from_args, parse_int_list

ACTIONS = ("map", "fig2", "select")


def _samples(args, model) -> ob.InputSet:
    if args.inputs == "nominal":
        return ob.nominal_inputs(model)
    if model.U is None:
        raise ParameterError(received("--inputs", "scenario",
                                      "a model with an input law U (or --inputs nominal)"))
    base = ob.default_inputs(model)
    if not args.samples:
        return base
    counts = ob.default_sample_counts(model)
    for item in args.samples:
        key, sep, value = item.partition("=")
        if not sep or not value.strip().isdigit():
            raise ParameterError(received("--samples", item, "NAME=COUNT, e.g. phase=8"))
        counts[key.strip()] = int(value)
    return ob.scenario_inputs(model, counts)


def _panel_sets(text: str | None, model):
    """``'5;5,10'`` -> {number of outputs: sensors}, one panel per set."""
    if text is None:
        return None
    sets = [parse_int_list(part, "--panel-sensors") for part in text.split(";") if part.strip()]
    if not sets or any(not s for s in sets):
        raise ParameterError(received("--panel-sensors", text, "sets like '5;5,10;5,10,6'"))
    panels = {len(ob.sensor_outputs(model, s)): s for s in sets}
    if len(panels) != len(sets):
        raise ParameterError(received("--panel-sensors", text,
                                      "sets of distinct sizes (one panel per m)"))
    return panels


class _Staging:
    """Write into a temporary sibling of ``out``; move files in on success, else remove."""

    def __init__(self, out: Path):
        self.out = Path(out)

    def __enter__(self) -> Path:
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.", dir=self.out.parent))
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.out.mkdir(parents=True, exist_ok=True)
            for f in sorted(self.tmp.iterdir()):
                os.replace(f, self.out / f.name)
        shutil.rmtree(self.tmp, ignore_errors=True)
        return False


def _write_json(path: Path, data: dict) -> None:
    # allow_nan=False: a stray inf/NaN is a bug, never silently written.
    path.write_text(json.dumps(data, indent=1, allow_nan=False))


def _common(args, model):
    return dict(order=args.order, scaling=args.scaling, inputs=_samples(args, model),
                rtol=args.rtol, backend=args.backend, progress=not args.quiet)


def cmd_observability(args) -> int:
    import matplotlib

    matplotlib.use("Agg")
    model = model_from_args(args)
    if args.grid is not None and args.grid < 2:
        raise ParameterError(received("--grid", args.grid, "an integer >= 2 points per axis"))
    if args.action == "fig2":
        return _fig2(args, model)
    if args.action == "select":
        return _select(args, model)
    omap = ob.observability_map(model, grid=args.grid or 101, **_common(args, model))
    with _Staging(args.out) as tmp:
        _write_json(tmp / "observability.json", omap.to_json())
        ob.save_map_figure(omap, tmp / "observability.png")
        for q in ("condition_mean", "condition_worst", "sigma_min_mean", "sigma_min_worst"):
            ob.save_map_figure(omap, tmp / f"map_{q}.png", quantities=(q,))
    s = omap.summary()
    print(f"m = {s['m']} outputs, order {omap.order}, {omap.scaling} scaling, "
          f"{omap.inputs.n_samples} input samples, {s['n_points']} points")
    print(f"N_c mean over workspace {_f(s['condition_mean_over_workspace'])}, "
          f"worst {_f(s['condition_worst'])}; sigma_min worst {s['sigma_min_worst']:.4g} "
          f"[{omap.sigma_unit}]; rank-deficient points: {s['n_unobservable_any_input']}")
    print(f"wrote {args.out}/observability.json and PNG maps")
    return 0


def _f(v):
    return "n/a (rank deficient everywhere)" if v is None else f"{v:.4g}"


def _fig2(args, model) -> int:
    import matplotlib.pyplot as plt
    import numpy as np

    res = ob.fig2(model, panel_sensors=_panel_sets(args.panel_sensors, model),
                  curve_order=parse_int_list(args.curve_order, "--curve-order"),
                  grid=args.grid or 101, **_common(args, model))
    with _Staging(args.out) as tmp:
        _write_json(tmp / "fig2.json", res.to_json())
        fig = ob.plot_fig2(res, args.scaling)
        fig.savefig(tmp / "fig2.png", dpi=130)
        plt.close(fig)
        fig, ax = plt.subplots(figsize=(5, 4))
        ob.plot_condition_curve(res.curve, ax, "(e)")
        fig.tight_layout()
        fig.savefig(tmp / "fig2_curve.png", dpi=130)
        plt.close(fig)
        for pm in res.panels.values():
            ob.save_map_figure(pm, tmp / f"fig2_m{pm.m}.png")
    fit = res.curve.fit
    for pm in res.panels.values():
        s = pm.summary()
        print(f"m = {pm.m:2d} sensors {list(pm.sensors)}: N_c mean "
              f"{_f(s['condition_mean_over_workspace'])}, worst {_f(s['condition_worst'])}, "
              f"rank-deficient points {s['n_unobservable_any_input']}")
    print("curve m: " + " ".join(str(int(m)) for m in res.curve.m))
    print("mean N_c: " + " ".join(f"{v:.3g}" for v in np.asarray(res.curve.condition_mean)))
    if fit["a"] is not None:
        print(f"trend N_c = {fit['a']:.4g} * m^{fit['b']:.4g} (R^2 = {fit['r2']:.3f})")
    print(f"wrote {args.out}/fig2.json, fig2.png, fig2_curve.png")
    return 0


def _select(args, model) -> int:
    import matplotlib.pyplot as plt
    import numpy as np

    compare = {f"fig2 m={m}": v for m, v in ob.default_panel_sensors(model).items()}
    relax = parse_int_list(args.relax, "--relax") or ()
    kw = _common(args, model)
    kw["scaling"] = args.scaling if args.scaling_given else "noise"
    kw.pop("rtol")  # selection ranks by sigma_min, no rank test
    sel = ob.select_sensors(model, grid=args.grid or 21, compare=compare, relaxation_k=relax,
                            **kw)
    with _Staging(args.out) as tmp:
        _write_json(tmp / "selection.json", {"model": model.identity, **sel.to_json(),
                                             "inputs": kw["inputs"].to_json()})
        fig, ax = plt.subplots(figsize=(5.5, 4))
        k = np.arange(1, len(sel.order) + 1)
        ax.plot(k, sel.sigma_min_worst, "o-", ms=4, label="greedy")
        ax.plot(k, sel.best_sigma_min_worst, "x--", ms=5,
                label="best found (swaps; exhaustive where C(n, k) <= 2000)")
        ax.axhline(sel.full, color="k", lw=0.8, label="full array")
        ax.axhline(0.95 * sel.full, color="k", ls="--", lw=0.8, label="95 % of full")
        for label, c in sel.compare.items():
            ax.plot(len(c["sensors"]), c["sigma_min_worst"], "s", label=label)
        ax.set_xlabel("number of sensors k")
        unit = ob.scale_factors(model, sel.order_k, sel.scaling)[2].split(" (")[0]
        ax.set_ylabel(f"worst-case sigma_min [{unit}]\n({sel.scaling} scaling)", fontsize=8)
        ax.set_title(f"sensor selection over {sel.grid_points} points x {sel.n_input_samples} "
                     f"inputs; k95 = {sel.k95}", fontsize=9)
        ax.legend(fontsize=6)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(tmp / "selection.png", dpi=130)
        plt.close(fig)
    print(f"greedy order: {list(sel.order)}")
    print("worst-case sigma_min: " + " ".join(f"{v:.4g}" for v in sel.sigma_min_worst))
    print("after swaps:          " + " ".join(f"{v:.4g}" for v in sel.best_sigma_min_worst))
    for kk in (1, 2, 3, 4):
        if kk <= len(sel.best_sets):
            print(f"best {kk}: {list(sel.best_sets[kk - 1])}")
    print(f"exhaustive (optimal on the grid) for k in {list(sel.exact_k)}")
    print(f"full array {sel.full:.4g}; {sel.k95} sensors reach 95 % "
          f"({list(sel.best_sets[sel.k95 - 1])})")
    for label, c in sel.compare.items():
        print(f"{label} {c['sensors']}: {c['sigma_min_worst']:.4g} vs greedy "
              f"{c['greedy_sensors']}: {c['greedy_same_k']:.4g}, best "
              f"{c['best_sensors']}: {c['best_same_k']:.4g}")
    for kk, r in (sel.relaxation or {}).items():
        print(f"relaxation k={kk}: {r}")
    print(f"wrote {args.out}/selection.json, selection.png")
    return 0


class _ScalingAction(argparse.Action):
    def __call__(self, parser, ns, values, option_string=None):
        setattr(ns, self.dest, values)
        ns.scaling_given = True


def add_command(sub) -> None:
    p = sub.add_parser(
        "observability", help="observability maps (17), Fig. 2, sensor selection",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Condition number N_c = sigma_max/sigma_min and sigma_min of the "
                    "Lie-derivative observability matrix O = d/dx [h; L_f h; ...] of eq. (17) "
                    "over the workspace, with the input held constant during "
                    "differentiation and taken from the input law U(x, r) of eq. (13).\n\n"
                    "actions:\n"
                    "  map     (default) maps of the selected outputs -> observability.json, PNGs\n"
                    "  fig2    Fig. 2 panels m = 3, 6, 9, 12 and mean N_c against m -> fig2.*\n"
                    "  select  greedy sensor selection on worst-case sigma_min -> selection.*")
    p.add_argument("action", nargs="?", choices=ACTIONS, default="map",
                   help="what to compute (default: %(default)s)")
    add_model_options(p)
    add_selection_options(p)
    p.add_argument("--out", type=Path, required=True, help="output directory (created)")
    p.add_argument("--grid", type=int, default=None, metavar="N",
                   help="grid points per axis over the model workspace (>= 2; default 101, "
                        "21 for select)")
    p.add_argument("--order", type=int, default=None, metavar="K",
                   help="highest Lie derivative order k (>= 0; default n_x - 1 as in (17))")
    p.add_argument("--scaling", choices=ob.SCALINGS, default="raw", action=_ScalingAction,
                   help="raw: SI (m, T) as in the paper; noise: outputs / noise std, states "
                        "in mm (default raw; noise for select)")
    p.set_defaults(scaling_given=False)
    p.add_argument("--inputs", choices=("scenario", "nominal"), default="scenario",
                   help="scenario: input law U(x, r) swept over its coordinates (mean and "
                        "worst); nominal: the parameter file's u everywhere")
    p.add_argument("--samples", action="append", default=[], metavar="NAME=COUNT",
                   help="samples of a scenario coordinate over [0, 2 pi) rad (repeatable; "
                        "default 8 for the last coordinate, 4 for the others; milliroller: "
                        "heading=4 phase=8)")
    p.add_argument("--rtol", type=float, default=None,
                   help="relative rank tolerance: rank = #{sigma > rtol sigma_max} "
                        "(default max(rows, n_x) * machine eps)")
    p.add_argument("--backend", choices=ob.BACKENDS, default="numpy",
                   help="bulk evaluator: numpy (vectorised SX instructions) or casadi "
                        "Function.map (default %(default)s)")
    p.add_argument("--panel-sensors", default=None, metavar="I,J;I,J,K;...",
                   help="fig2: sensor sets of the panels, ';'-separated "
                        "(default: the 4 sensors nearest the workspace centre, farthest-point "
                        "first; milliroller 5;5,10;5,10,6;5,10,6,9)")
    p.add_argument("--curve-order", default=None, metavar="I,J,...",
                   help="fig2: order in which the N_c(m) curve adds sensors "
                        "(default: by distance to the workspace centre)")
    p.add_argument("--relax", default=None, metavar="K,...",
                   help="select: also solve the cvxpy convex relaxation for these k")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_observability)
