"""``workbench gains``: observer gains satisfying inequality (15), with a certificate.

Thin shim: flags -> :class:`workbench.gains.GainOptions` -> :func:`workbench.gains.run`
(with ``--tradeoff`` :func:`workbench.tradeoff.run`, with ``--certificate``
:func:`workbench.certificate.run`) -> :func:`workbench.report.gains.save` (then
:func:`workbench.report.tradeoff.save`, :func:`workbench.report.certificate.save`) into a
:class:`workbench.io.OutputDir` (``DIR/gain.casadi``, ``DIR/gains.json``,
``DIR/report.html``) -> one summary line.
Exit code 0 for a feasible design, 1 for an infeasible one (the report and the JSON
say where and why; no ``gain.casadi`` is written), 2 for a usage error.

Defaults: a flag left out takes the model package's ``design.toml`` ``[gains]`` value where
it sets one (:func:`workbench.pipeline.load_config`), else the :class:`GainOptions` default
shown in ``--help``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from .. import io
from ..gaincheck import INTEGRATORS
from ..gainlaws import STRUCTURES
from ..gains import GainOptions
from .common import (
    Flag,
    add_figures_option,
    add_model_options,
    add_selection_options,
    model_from_args,
    nonnegative_int,
    options_from_flags,
    parse_envelope,
    parse_int_list,
)

#: The options' defaults, shown in --help (the gain bound in mm/s at this edge).
DEFAULTS = GainOptions()
MM = 1e3  # mm per m


def _finite_float(text: str, zero_ok: bool = False) -> float:
    """argparse type: a finite number > 0 (>= 0 with ``zero_ok``); an ArgumentTypeError
    names the expectation."""
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not (math.isfinite(v) and (v >= 0 if zero_ok else v > 0)):
        raise argparse.ArgumentTypeError(f"expected a finite number {'>=' if zero_ok else '>'}"
                                         f" 0; instead received {text!r}")
    return v


#: Options field -> flag (its unit converted to SI where it has one).
FLAGS = {
    "structure": "structure", "objective": "objective", "grid": "grid",
    "r_points": Flag("r_points", parse=lambda t: tuple(parse_int_list(t, "--r-points"))),
    "delta": "delta",
    "vary": Flag("vary", parse=lambda t: tuple(v.strip() for v in t.split(",") if v.strip())),
    "gain_bound_m_s": Flag("gain_bound", parse=lambda v: v / MM),
    "min_alpha_per_s": "min_alpha",
    "velocity_std_m_s": Flag("velocity_std", parse=lambda v: v / MM),
    "envelope": Flag("envelope", parse=parse_envelope),
    "validation_factor": "validation_factor",
    "validation_samples": Flag("validation_samples", parse=lambda n: n or None),
    "seed": "seed", "integrator": "integrator",
}


def options_from_args(args, base: GainOptions | None = None) -> GainOptions:
    """The :class:`GainOptions` of the parsed flags (``--gain-bound`` mm/s -> m/s).

    ``base``: the options a flag left out keeps (the model package's ``[gains]`` design
    choices); None: the :class:`GainOptions` defaults.
    """
    return options_from_flags(GainOptions, args, FLAGS, base)



def _tradeoff_options(text):
    """``--tradeoff``: None (off), "config" (the flag alone: design.toml's [gains.tradeoff]
    or the defaults) or the options with the rates A1,A2,... given."""
    if text is None:
        return None
    from ..tradeoff import TradeoffOptions
    if text == "config":
        return "config"
    from ..errors import ParameterError, received
    try:
        alphas = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        alphas = ()
    if not alphas:
        raise ParameterError(received("--tradeoff", text, "comma-separated decay rates > 0 "
                                      "in 1/s (e.g. 0.03,0.1,0.3)"))
    try:   # the rates' range, duplicates and the sweep's work, before any design
        return TradeoffOptions(alphas_per_s=alphas)
    except ParameterError as exc:
        raise ParameterError(f"--tradeoff: {exc}") from None


def cmd_gains(args) -> int:
    from ..gains import run
    from ..pipeline import load_config
    from ..report import certificate as rcf
    from ..report import tradeoff as rtd
    from ..report.gains import save

    options_from_args(args)  # the flags alone, checked before the model is built
    trade_options = _tradeoff_options(args.tradeoff)
    model = model_from_args(args)
    config = load_config(None, model)  # the package's design.toml, else defaults
    options = options_from_args(args, config.gains)
    output = io.OutputDir(args.out, "gains")  # checked before the long run
    design = run(model, options, progress=not args.quiet)
    trade = cert = None
    if trade_options is not None and design.feasible:
        from .. import tradeoff as td
        if trade_options == "config":
            trade_options = config.tradeoff
        trade = td.run(model, options, trade_options, chosen=design,
                       simulation=config.simulation, progress=not args.quiet)
    if args.certificate and design.feasible:   # an infeasible design certifies nothing
        from .. import certificate as cf

        cert = cf.run(model, design, config.certificate)
    if design.note:
        print(f"workbench gains: {design.note}", file=sys.stderr)
    figures = not args.no_report
    with output as tmp:
        save(design, tmp, figures=figures, fmt=args.figures, certificate=cert, tradeoff=trade)
        if trade is not None:
            rtd.save(trade, tmp, figures=figures, fmt=args.figures)
        if cert is not None:
            rcf.save(cert, tmp, figures=figures, fmt=args.figures)
    tag = "feasible" if design.feasible else "INFEASIBLE"
    val = design.validation
    print(f"{design.structure}: {tag}, certified alpha = {design.alpha:.4g} 1/s "
          f"(solver {design.alpha_solver:.4g}), {design.solver['final_status']}, "
          f"{design.design.scenarios.n} design + {0 if val is None else val.scenarios.n} "
          f"validation scenarios, noise bound {design.noise_bound_rms * MM:.3g} mm RMS"
          + (f" (sensor noise alone {design.sensor_noise_bound_rms * MM:.3g})"
             if design.velocity_std else "") + ", "
          f"{design.timings['total']:.1f} s -> {output.out}")
    if cert is not None:
        reg = cert.region
        sim = "not simulated" if cert.simulated_s is None else f"simulated {cert.simulated_s:.3g} s"
        print(f"certificate: predicted {cert.predicted_s:.3g} s to "
              f"{cert.options.threshold_m * MM:g} mm from {cert.initial_error_m * MM:.3g} mm "
              f"({sim}); certified region of attraction {reg.radius_min_m * MM:.3g}-"
              f"{reg.radius_max_m * MM:.3g} mm (dV/dt <= -{reg.margin_per_s:.3g} V)")
    if not design.feasible:
        print(f"workbench gains: infeasible: {design.reason}", file=sys.stderr)
        return 1
    if cert is not None and cert.region.level <= 0:
        print(f"workbench gains: FAILED: {cert.region.problem()}", file=sys.stderr)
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
            "coordinates r of the feed-forward law U(x, r, theta) over a full turn (the\n"
            "model's scenario coordinates) x modelling-error vertices theta_i (1 +- delta).\n"
            "The design is re-checked with numpy on all scenarios and on a validation set\n"
            "the solver never saw (a random sample of the grid refined K-fold in every\n"
            "coordinate, design points removed).\n\n"
            "Writes DIR/gain.casadi (casadi.Function L(x, u, theta) -> (n_x, n_y_selected),\n"
            "feasible designs only), DIR/gains.json and DIR/report.html.\n"
            "Exit status: 0 feasible, 1 infeasible (report shows the violating scenarios),\n"
            "2 usage error. The defaults (263 296 design + 400 000 validation scenarios for\n"
            "the milli-roller, 248 752 + 377 571 inside its operating envelope) take about\n"
            "15-45 s on 2 cores; see docs/gains.md.\n"
            "A flag left out takes the model package's design.toml [gains] value where it\n"
            "sets one, else the default shown."))
    add_model_options(p)
    add_selection_options(p)
    p.add_argument("--structure", choices=list(STRUCTURES),
                   default=None,
                   help="diagonal: L = diag(l) on n_x outputs (the paper's; chosen automatically "
                        "when more are selected); diagonal-jt: L = diag(Lambda) J_h^T Sigma^-1, "
                        "state-dependent, local rate proportional to the output information; "
                        "whitened-jt: L = diag(Lambda) R^-T J_h^T Sigma^-1 (R^T R = J_h^T "
                        "Sigma^-1 J_h), local rate proportional to its square root, as a "
                        "Kalman filter's; full: constant n_x x n_y L (default: "
                        f"{DEFAULTS.structure})")
    p.add_argument("--objective", choices=["rate", "noise"], default=None,
                   help="rate: maximise the certified decay rate under --gain-bound; noise: "
                        "minimise the certified steady-state error bound from sensor noise "
                        "(and the unmodelled motion --velocity-std) subject to a certified "
                        "decay rate >= --min-alpha at every scenario (--gain-bound unused) "
                        f"(default: {DEFAULTS.objective})")
    p.add_argument("--grid", type=int, default=None,
                   help="points per state across the workspace bounds, inclusive (default: "
                        "about 121 positions: 11 per axis for 2 states, i.e. 5 mm steps on the "
                        "50 mm milli-roller workspace; 5 per axis for 3 states)")
    p.add_argument("--r-points", default=None, metavar="N,M,...",
                   help="points per coordinate of U's r over a full turn [0, 2pi) "
                        "(in the order of the model's scenario coordinates; default: 8 each)")
    p.add_argument("--delta", type=float, default=None,
                   help="relative modelling error of the parameter vertices, 0 <= delta < 1 "
                        f"[1] (default: {DEFAULTS.delta:g} = 20 %%; 0 for the nominal model "
                        "only)")
    p.add_argument("--vary", default=None, metavar="NAME,...",
                   help="parameters given +-delta, all 2^k corners plus nominal; '' for none "
                        "(default: the model's uncertain parameters, `workbench model show`)")
    p.add_argument("--gain-bound", type=_finite_float,
                   default=None, metavar="MM_PER_S",
                   help="bound on the std of sensor noise the gain injects into each state "
                        "rate, ||row_i(L Sigma^1/2)|| [mm/s] (state unit 1e-3/s) "
                        f"(default: {DEFAULTS.gain_bound_m_s * MM:g})")
    p.add_argument("--min-alpha", type=_finite_float,
                   default=None, metavar="PER_S",
                   help="smallest certified decay rate accepted as feasible [1/s]; with "
                        "--objective noise the rate the design must certify "
                        f"(default: {DEFAULTS.min_alpha_per_s:g})")
    p.add_argument("--velocity-std", type=lambda s: _finite_float(s, zero_ok=True),
                   default=None, metavar="MM_PER_S",
                   help="--objective noise: std of the velocity the model does not predict "
                        "[mm/s], white per sample like the EKF's process noise; with it the "
                        "bound has an optimum bandwidth that falls as the sensor noise rises "
                        "(0: sensor noise only, the slowest certified gain is the best) "
                        f"(default: {DEFAULTS.velocity_std_m_s * MM:g})")
    p.add_argument("--integrator", choices=list(INTEGRATORS),
                   default=None,
                   help="the observer update the sampled certificate holds for, at the "
                        "model's sensing rate: the generated step's --integrator (default: "
                        f"{DEFAULTS.integrator})")
    p.add_argument("--envelope", default=None, metavar="NAME=MAX,...",
                   help="operating envelope: design for and check only the scenarios whose "
                        "plant keeps each named scalar extra of the model at or below MAX "
                        "(milli-roller: k_sync=0.95, every modelling-error vertex rolls "
                        "synchronously with a 5 %% torque margin to step-out); '' for every "
                        "scenario (default: the model's design.toml, else none)")
    p.add_argument("--validation-factor", type=int,
                   default=None, metavar="K",
                   help="validation grid: design grid refined K-fold in every state and r "
                        "coordinate, design (x, r) pairs removed; 1 disables validation "
                        f"(default: {DEFAULTS.validation_factor})")
    p.add_argument("--validation-samples", type=int,
                   default=None, metavar="N",
                   help="check a random subset of N scenarios of the refined grid (seeded by "
                        "--seed); 0 checks all of it (default: "
                        f"{DEFAULTS.validation_samples or 0})")
    p.add_argument("--seed", type=nonnegative_int, default=None,
                   help="seed of the validation sample and of the first cutting-plane subset "
                        f"(default: {DEFAULTS.seed})")
    p.add_argument("--tradeoff", nargs="?", const="config", default=None, metavar="A,...",
                   help="also run the trade-off sweep (slow: one noise design per A plus "
                        "simulations at 10 and 80 uT on the circle and the square): the "
                        "rates A in 1/s, or the flag alone for design.toml's "
                        "[gains.tradeoff] (default rates 0.03,0.05,0.1,0.3,1); writes "
                        "DIR/tradeoff.json and a report section")
    p.add_argument("--certificate", action="store_true",
                   help="also run what the certificate predicts (workbench.certificate, the "
                        "model's design.toml [certificate] options): local-rate map, predicted "
                        "vs simulated time to 0.5 mm from I.C.2, certified region of "
                        "attraction; in gains.json and the report (a few seconds more)")
    p.add_argument("--no-report", action="store_true", help="skip DIR/report.html")
    add_figures_option(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="output directory: a new one, or one an earlier 'workbench gains' "
                        "wrote (replaced whole)")
    p.set_defaults(func=cmd_gains)
