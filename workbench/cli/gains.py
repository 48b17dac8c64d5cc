"""``workbench gains``: observer gains satisfying inequality (15), with a certificate.

Thin shim over :mod:`workbench.gains`: build the design and validation scenario sets,
synthesise, write ``DIR/gain.casadi``, ``DIR/gains.json`` and ``DIR/report.html``.
Exit code 0 for a feasible design, 1 for an infeasible one (the report and the JSON
say where and why; no ``gain.casadi`` is written), 2 for a usage error.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import ParameterError, received
from .common import (
    add_model_options,
    add_selection_options,
    model_from_args,
    nonnegative_int,
    parse_int_list,
)


def _floats_positive(text: str, key: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ParameterError(received(key, text, "a number")) from None
    if not v > 0:
        raise ParameterError(received(key, text, "a positive number"))
    return v


def cmd_gains(args) -> int:
    from .. import gains as g

    model = model_from_args(args)
    # default: 11 points per axis for a planar state (121 positions); a 3D state keeps
    # about as many positions (5 per axis) instead of 11^3
    grid = args.grid if args.grid is not None else max(3, int(round(121 ** (1 / model.n_x))))
    r_points = parse_int_list(args.r_points, "--r-points")
    if args.vary is None:  # the model's own uncertain parameters
        vary = list(model.definition.uncertain)
    else:
        vary = [v.strip() for v in args.vary.split(",") if v.strip()]
    for key, v, lo in (("--grid", grid, 2), ("--validation-factor", args.validation_factor, 1)):
        if v < lo:
            raise ParameterError(received(key, v, f"an integer >= {lo}"))
    design_set = g.scenario_grid(model, grid, r_points, args.delta, vary)
    validation = None
    if args.validation_factor > 1:
        samples = args.validation_samples or None
        validation = g.refined_scenarios(design_set, args.validation_factor, samples, args.seed)
    note = None
    if args.structure == "diagonal" and model.n_y != model.n_x:
        outputs = g.default_diagonal_outputs(model, design_set)
        note = (f"diagonal structure: outputs {', '.join(outputs)} chosen from "
                f"{model.n_y} candidates (largest 10th-percentile |det| of the noise-scaled "
                "output Jacobian over the nominal scenarios)")
        print(f"workbench gains: {note}", file=sys.stderr)
        model = model.select(components=outputs)
    design = g.synthesize_gains(
        model, design_set, args.structure, gain_bound=args.gain_bound * 1e-3,
        min_alpha=args.min_alpha, validation=validation, seed=args.seed,
        progress=not args.quiet)
    html = None
    if not args.no_report:
        from ..report.gains import gain_report
        html = gain_report(model, design, note=note)
    out = g.save_design(design, args.out, html)
    tag = "feasible" if design.feasible else "INFEASIBLE"
    print(f"{args.structure}: {tag}, certified alpha = {design.alpha:.4g} 1/s "
          f"(solver {design.alpha_solver:.4g}), {design.solver['final_status']}, "
          f"{design.design.scenarios.n} design + "
          f"{0 if validation is None else validation.n} validation scenarios, "
          f"{design.timings['total']:.1f} s -> {out}")
    if not design.feasible:
        print(f"workbench gains: infeasible: {design.reason}", file=sys.stderr)
        return 1
    return 0


def add_command(sub) -> None:
    p = sub.add_parser(
        "gains", help="observer gains satisfying eq. (15) with a Lyapunov certificate",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Design the gain L of the observer (13) so that the linearised error dynamics\n"
            "A - L C (A = df/dx, C = dh/dx) satisfy eq. (15) at every scenario, and certify it\n"
            "with a common quadratic Lyapunov function: A_cl^T P + P A_cl + 2 alpha P < 0 for\n"
            "all scenarios (cvxpy LMIs, Clarabel with SCS as fallback, alpha maximised by\n"
            "bisection, cutting plane over the scenarios). Scenarios: workspace grid x the\n"
            "coordinates r of the feed-forward law U(x, r, theta) over a full turn (milli-\n"
            "roller: heading, actuator phase) x modelling-error vertices theta_i (1 +- delta).\n"
            "The design is re-checked with numpy on all scenarios and on a validation set\n"
            "the solver never saw (a random sample of the grid refined K-fold in every\n"
            "coordinate, design points removed).\n\n"
            "Writes DIR/gain.casadi (casadi.Function L(x, u, theta) -> (n_x, n_y_selected),\n"
            "feasible designs only), DIR/gains.json and DIR/report.html.\n"
            "Exit status: 0 feasible, 1 infeasible (report shows the violating scenarios),\n"
            "2 usage error. The defaults (131 648 design + 400 000 validation scenarios for\n"
            "the milli-roller) take about 15-45 s on 2 cores; see docs/gains.md."))
    add_model_options(p)
    add_selection_options(p)
    p.add_argument("--structure", choices=["diagonal", "diagonal-jt", "full"],
                   default="diagonal-jt",
                   help="diagonal: L = diag(l) on n_x outputs (the paper's; chosen automatically "
                        "when more are selected); diagonal-jt: L = diag(Lambda) J_h^T Sigma^-1, "
                        "state-dependent; full: constant n_x x n_y L (default: %(default)s)")
    p.add_argument("--grid", type=int, default=None,
                   help="points per state across the workspace bounds, inclusive (default: "
                        "about 121 positions: 11 per axis for 2 states, i.e. 5 mm steps on the "
                        "50 mm milli-roller workspace; 5 per axis for 3 states)")
    p.add_argument("--r-points", default=None, metavar="N,M,...",
                   help="points per coordinate of U's r over a full turn [0, 2pi) "
                        "(milli-roller: heading,phase; default: 8 each)")
    p.add_argument("--delta", type=float, default=0.2,
                   help="relative modelling error of the parameter vertices, 0 <= delta < 1 "
                        "(default: %(default)s = 20 %%; 0 for the nominal model only)")
    p.add_argument("--vary", default=None, metavar="NAME,...",
                   help="parameters given +-delta, all 2^k corners plus nominal; '' for none "
                        "(default: the model's uncertain parameters; milli-roller: the paper's "
                        "eta, R, m_r, m_a)")
    p.add_argument("--gain-bound", type=lambda s: _floats_positive(s, "--gain-bound"),
                   default=20.0, metavar="MM_PER_S",
                   help="bound on the std of sensor noise the gain injects into each state "
                        "rate, ||row_i(L Sigma^1/2)||, in mm/s (state unit 1e-3/s) "
                        "(default: %(default)s)")
    p.add_argument("--min-alpha", type=lambda s: _floats_positive(s, "--min-alpha"),
                   default=0.01, metavar="PER_S",
                   help="smallest certified decay rate accepted as feasible, 1/s "
                        "(default: %(default)s)")
    p.add_argument("--validation-factor", type=int, default=2, metavar="K",
                   help="validation grid: design grid refined K-fold in every state and r "
                        "coordinate, design (x, r) pairs removed; 1 disables validation "
                        "(default: %(default)s)")
    p.add_argument("--validation-samples", type=int, default=400000, metavar="N",
                   help="check a random subset of N scenarios of the refined grid (seeded by "
                        "--seed); 0 checks all of it (default: %(default)s)")
    p.add_argument("--seed", type=nonnegative_int, default=0,
                   help="seed of the first cutting-plane subset")
    p.add_argument("--no-report", action="store_true", help="skip DIR/report.html")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="output directory (created; gain files in it are replaced)")
    p.set_defaults(func=cmd_gains)
