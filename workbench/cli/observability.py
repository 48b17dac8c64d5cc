"""``workbench observability``: maps of the observability matrix (17), Fig. 2, sensor selection.

    workbench observability [map]  --out DIR   N_c / sigma_min maps of the selected outputs
    workbench observability fig2   --out DIR   Fig. 2 panels (m = 3, 6, 9, 12) and N_c(m)
    workbench observability select --out DIR   greedy sensor selection (worst-case sigma_min)

Thin shim: flags -> :class:`~workbench.observability.ObservabilityOptions` (or
``Fig2Options``, :class:`~workbench.sensors.SelectionOptions`) -> ``run`` ->
:func:`workbench.report.observability.save` into a :class:`workbench.io.OutputDir` -> a
short summary. Each action owns its output directory (marker ``observability``,
``observability fig2``, ``observability select``).
"""

from __future__ import annotations

import argparse
from dataclasses import fields
from pathlib import Path

from .. import io
from ..bulk import BACKENDS
from ..errors import ParameterError, received
from ..fig2 import Fig2Options
from ..observability import (
    INPUT_KINDS,
    SCALINGS,
    ObservabilityOptions,
    SweepOptions,
)
from ..sensors import SelectionOptions
from .common import (
    Flag,
    add_figures_option,
    add_model_options,
    add_selection_options,
    model_from_args,
    options_from_flags,
    parse_int_list,
)

ACTIONS = ("map", "fig2", "select")
#: The options' defaults, shown in --help.
MAP, SELECT = ObservabilityOptions(), SelectionOptions()


def _samples(items) -> dict[str, int] | None:
    """``--samples NAME=COUNT`` items as a mapping (None when not given)."""
    counts = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not value.strip().isdigit():
            raise ParameterError(received("--samples", item, "NAME=COUNT, e.g. phase=8"))
        counts[key.strip()] = int(value)
    return counts or None


def _panel_sets(text: str | None) -> tuple[tuple[int, ...], ...] | None:
    """``'5;5,10'`` -> ((5,), (5, 10)), one panel per set."""
    if text is None:
        return None
    sets = [parse_int_list(part, "--panel-sensors") for part in text.split(";") if part.strip()]
    if not sets or any(not s for s in sets):
        raise ParameterError(received("--panel-sensors", text, "sets like '5;5,10;5,10,6'"))
    return tuple(tuple(s) for s in sets)


def options_from_args(args, cls: type[SweepOptions] = ObservabilityOptions,
                      base: SweepOptions | None = None) -> SweepOptions:
    """The options of class ``cls`` from the parsed flags; flags not given keep the values of
    ``base`` (the map: the model package's design.toml ``[observability]``), else the
    defaults of ``cls``."""
    given = {name: getattr(args, (flag if isinstance(flag, str) else flag.dest)) not in
             (None, []) for name, flag in FLAGS.items()}
    names = {f.name for f in fields(cls)}
    action = {ObservabilityOptions: "map", Fig2Options: "fig2",
              SelectionOptions: "select"}.get(cls, cls.__name__)
    for key, flag in _ACTION_FLAGS.items():   # a flag of another action is never ignored
        if given[key] and key not in names:
            users = [a for a, c in (("map", ObservabilityOptions), ("fig2", Fig2Options),
                                    ("select", SelectionOptions))
                     if key in {f.name for f in fields(c)}]
            raise ParameterError(received(flag, getattr(args, flag[2:].replace("-", "_")),
                                          f"to be given only with 'workbench observability "
                                          f"{' or '.join(users)}' (not {action})"))
    return options_from_flags(cls, args, {k: f for k, f in FLAGS.items() if k in names},
                              base)


#: Options field -> flag (lists parsed).
FLAGS = {
    "grid": "grid", "order": "order", "scaling": "scaling", "inputs": "inputs",
    "samples": Flag("samples", parse=lambda items: _samples(items)), "rtol": "rtol",
    "backend": "backend", "panel_sensors": Flag("panel_sensors", parse=lambda t: _panel_sets(t)),
    "curve_order": Flag("curve_order",
                        parse=lambda t: tuple(parse_int_list(t, "--curve-order"))),
    "relaxation_k": Flag("relax", parse=lambda t: tuple(parse_int_list(t, "--relax"))),
}


#: Option field -> the flag that sets it, for the flags whose default is None (not given).
_ACTION_FLAGS = {"grid": "--grid", "scaling": "--scaling", "samples": "--samples",
                 "panel_sensors": "--panel-sensors", "curve_order": "--curve-order",
                 "relaxation_k": "--relax", "rtol": "--rtol"}


def cmd_observability(args) -> int:
    cls = {"map": ObservabilityOptions, "fig2": Fig2Options, "select": SelectionOptions}
    options = options_from_args(args, cls[args.action])   # bad flags before the model
    model = model_from_args(args)
    if args.action == "map":   # the package's design.toml [observability], else defaults
        from ..pipeline import load_config

        options = options_from_args(args, ObservabilityOptions,
                                    load_config(None, model).observability)
    command = "observability" if args.action == "map" else f"observability {args.action}"
    output = io.OutputDir(args.out, command)  # checked before the long run
    if args.action == "fig2":
        return _fig2(args, model, options, output)
    if args.action == "select":
        return _select(args, model, options, output)
    from ..observability import run
    from ..report.observability import save

    omap = run(model, options, progress=not args.quiet)
    with output as tmp:
        save(omap, tmp, fmt=args.figures)
    s = omap.summary()
    print(f"m = {s['m']} outputs, order {omap.order}, {omap.scaling} scaling, "
          f"{omap.inputs.n_samples} input samples, {s['n_points']} points")
    print(f"N_c mean over workspace {_f(s['condition_mean_over_workspace'])}, "
          f"worst {_f(s['condition_worst'])}; sigma_min worst {s['sigma_min_worst']:.4g} "
          f"[{omap.sigma_unit}]; rank-deficient points: {s['n_unobservable_any_input']}")
    rc = s.get("sensor_range") or {}
    sat = omap.saturation_text()
    print(f"sensor range: {sat}" if sat else
          f"sensor range: no reading reaches it (peak {rc.get('max_reading_T', 0) * 1e3:.3g} "
          f"mT of ±{(rc.get('range_T') or float('inf')) * 1e3:g} mT)")
    print(f"wrote {args.out}/observability.json and PNG maps")
    return 0


def _f(v):
    return "n/a (rank deficient everywhere)" if v is None else f"{v:.4g}"


def _fig2(args, model, options, output) -> int:
    import numpy as np

    from ..fig2 import run
    from ..report.observability import save

    res = run(model, options, progress=not args.quiet)
    with output as tmp:
        save(res, tmp, fmt=args.figures)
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


def _select(args, model, options, output) -> int:
    from ..report.observability import save
    from ..sensors import run

    sel = run(model, options, progress=not args.quiet)
    with output as tmp:
        save(sel, tmp, fmt=args.figures)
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
    p.add_argument("--out", type=Path, required=True,
                   help="output directory: new, empty, or an earlier output of the same action "
                        "(replaced whole)")
    # Defaults that differ per action are None here and filled from the action's options.
    p.add_argument("--grid", type=int, default=None, metavar="N",
                   help=f"grid points per axis over the model workspace (>= 2 points; default: the "
                        f"model's design.toml [observability] grid, else {MAP.grid}; "
                        f"{SELECT.grid} for select)")
    p.add_argument("--order", type=int, default=None, metavar="K",
                   help="highest Lie derivative order k (>= 0; default n_x - 1 as in (17))")
    p.add_argument("--scaling", choices=SCALINGS, default=None,
                   help=f"raw: SI (m, T) as in the paper; noise: outputs / noise std, states "
                        f"in mm (default: the model's design.toml [observability] "
                        f"scaling, else {MAP.scaling}; {SELECT.scaling} for select)")
    p.add_argument("--inputs", choices=INPUT_KINDS, default=None,
                   help="scenario: input law U(x, r) swept over its coordinates (mean and "
                        "worst); nominal: the parameter file's u everywhere "
                        f"(default {MAP.inputs})")
    p.add_argument("--samples", action="append", default=None, metavar="NAME=COUNT",
                   help="samples of a scenario coordinate over [0, 2 pi) rad (repeatable; "
                        "default 8 for the last coordinate, 4 for the others; milliroller: "
                        "heading=4 phase=8)")
    p.add_argument("--rtol", type=float, default=None,
                   help="relative rank tolerance [1]: rank = #{sigma > rtol sigma_max} "
                        "(default max(rows, n_x) * machine eps)")
    p.add_argument("--backend", choices=BACKENDS, default=None,
                   help="bulk evaluator: numpy (vectorised SX instructions) or casadi "
                        f"Function.map (default {MAP.backend})")
    p.add_argument("--panel-sensors", default=None, metavar="I,J;I,J,K;...",
                   help="fig2: sensor sets of the panels, ';'-separated "
                        "(default: the 4 sensors nearest the workspace centre, farthest-point "
                        "first; milliroller 5;5,10;5,10,6;5,10,6,9)")
    p.add_argument("--curve-order", default=None, metavar="I,J,...",
                   help="fig2: order in which the N_c(m) curve adds sensors "
                        "(default: by distance to the workspace centre)")
    p.add_argument("--relax", default=None, metavar="K,...",
                   help="select: also solve the cvxpy convex relaxation for these k")
    add_figures_option(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_observability)
