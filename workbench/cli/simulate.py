"""``workbench simulate``: the observer in closed simulation, Section III, region of attraction.

Three modes share the options::

    workbench simulate [run]    --scenario circle|square|sine|PATH.csv ... --out DIR
    workbench simulate section3 --out DIR      # the paper's Figs. 3-4 grid, table
    workbench simulate roa      --scenario ... --out DIR   # region of attraction map

The defaults are those of workbench.simulation.SimulationOptions: the model's own sensor
noise ([noise] std of its parameter file), sensor quantum, range and loop rates (its
SensorFacts, `workbench model show`), modelling error on the model's uncertain parameters.
The section3 cases come from the model package (section3.toml beside its params.toml).

Exit status of a run: 0 every requested estimator converged and stayed converged; 1 a
FAILED line on stderr (the plant left the workspace, or an estimator diverged, ended far
from the truth or did not converge; metrics.json lists them under "problems"; the results
are written either way); 2 bad input (nothing is written).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np

from .. import io
from .. import metrics as mt
from .. import plant as pl
from .. import references as refs
from .. import roa as ro
from .. import section3 as s3
from .. import simulation as sim
from ..errors import ParameterError, check_cost, received
from ..gainlaws import diagonal_gain, load_gain
from ..report import simulation as report
from ..traces import DEFAULT_MAX_ROWS
from .common import (
    Flag,
    add_figures_option,
    add_model_options,
    add_selection_options,
    model_from_args,
    nonnegative_int,
    options_from_flags,
    parse_floats,
)

MODES = ("run", "section3", "roa")
D = sim.SimulationOptions()
R = ro.RoaOptions()
S3 = s3.Section3Options()


# --------------------------------------------------------------------------- parsing helpers
def _csv(values, scale: float = 1.0) -> str:
    """A default tuple in the flag's unit, for --help."""
    return ",".join(f"{v * scale:g}" for v in values)


def _saturation(mT: float):
    """``--saturation`` mT -> T, 0: none (None)."""
    return mT * 1e-3 if mT != 0 else None


#: Options field -> flag: mm, uT and mT converted to SI (``Flag.scale``), lists parsed.
FLAGS = {
    "scenario": "scenario", "duration_s": "duration", "frequency_hz": "frequency",
    "delta": "delta", "delta_on": "delta_on", "seed0": "seed0", "noise_std_T": "noise",
    "map_error": "map_error", "plant_output": "plant_output",
    "sensing_rate_hz": "sensing_rate", "actuation_rate_hz": "actuation_rate",
    "estimators": Flag("estimators", parse=lambda t: tuple(t.split(","))),
    "gain_rate_per_s": "gain_rate", "integrator": "integrator", "schedule": "schedule",
    "lm_iterations": "lm_iterations", "window_s": "window",
    "ic_m": Flag("ic", 1e-3, lambda t: tuple(parse_floats(t, "--ic", 2))),
    "xhat0_m": Flag("xhat0", 1e-3, lambda t: tuple(parse_floats(t, "--xhat0", 2))),
    "earth_field_T": Flag("earth", 1e-6, lambda t: tuple(parse_floats(t, "--earth", 3))),
    "earth_calibration_error_T": Flag("earth_cal_error", 1e-6,
                                      lambda t: tuple(parse_floats(t, "--earth-cal-error", 3))),
    "lookahead_m": Flag("lookahead", 1e-3), "size_m": Flag("size", 1e-3),
    "quantum_T": Flag("quantum", 1e-6),
    "ekf_velocity_std_m_s": Flag("ekf_velocity_std", 1e-3),
    "ekf_p0_std_m": Flag("ekf_p0_std", 1e-3), "threshold_m": Flag("threshold", 1e-3),
    "saturation_T": Flag("saturation", parse=_saturation),
    "delta_params": Flag("delta_params", parse=lambda t: tuple(n for n in t.split(",") if n)),
    "seeds": "seeds",
}
#: The flags of ``workbench simulate roa`` only.
ROA_FLAGS = {"duration_s": "roa_duration", "grid": "roa_grid",
             "extent_m": Flag("roa_extent", 1e-3)}


def options_from_args(args, cls):
    """The options dataclass ``cls`` (:class:`~workbench.simulation.SimulationOptions`,
    :class:`~workbench.roa.RoaOptions` or :class:`~workbench.section3.Section3Options`) from
    the parsed flags ``args`` (mm, µT and mT converted to SI here); a flag left out keeps
    the default of ``cls``."""
    # a flag of another mode is never silently ignored
    own = {ro.RoaOptions: ("roa_extent", "roa_grid", "roa_duration"),
           s3.Section3Options: ("quick",)}
    defaults = {"roa_extent": None, "roa_grid": ro.RoaOptions.grid,
                "roa_duration": ro.RoaOptions.duration_s, "quick": False}
    for mode_cls, flags in own.items():
        for flag in flags:
            if cls is not mode_cls and getattr(args, flag) != defaults[flag]:
                mode = "roa" if mode_cls is ro.RoaOptions else "section3"
                raise ParameterError(received(
                    "--" + flag.replace("_", "-"), getattr(args, flag),
                    f"to be given only with 'workbench simulate {mode}'"))
    flags = dict(FLAGS)
    if cls is ro.RoaOptions:
        flags.update(ROA_FLAGS)
    elif cls is s3.Section3Options:
        flags["quick"] = "quick"
    return options_from_flags(cls, args, flags)


#: Most rows (path points) of a scenario CSV: the reference's pursuit step evaluates every
#: segment of the path at every actuation tick (``workbench simulate --scenario P.csv
#: --duration 1 --seeds 1 --estimators observer``: 3.9 s with 1 000 rows, 6.3 s with 10 000;
#: 100 000 rows did not finish in minutes).
MAX_CSV_ROWS = 10_000


def _check_csv_rows(scenario: str) -> None:
    """Refuse a scenario CSV of more than :data:`MAX_CSV_ROWS` rows before reading it."""
    path = Path(scenario)
    if scenario in refs.SCENARIOS or not path.is_file():
        return
    with path.open("rb") as fh:
        rows = sum(chunk.count(b"\n") for chunk in iter(lambda: fh.read(1 << 20), b""))
    check_cost("--scenario", str(path), rows - 1, MAX_CSV_ROWS, "path points (CSV rows)",
               "resample the path more coarsely; the run follows it by pursuit anyway")


def check_nyquist(options, model) -> None:
    """``--frequency`` below half the actuation rate: the actuation samples the rotating
    field once per period of that rate, and a faster rotation aliases onto a slower one."""
    act = options.actuation_rate_hz or model.sensor.actuation_rate_hz
    if options.frequency_hz >= act / 2:
        raise ParameterError(received(
            "--frequency", options.frequency_hz,
            f"a rotation frequency below the actuation's Nyquist frequency {act / 2:g} Hz "
            f"(half the actuation rate {act:g} Hz; faster rotations alias)"))


def _gain(args, model):
    """The Gain from --gain / --diag-gain, or None (the least-squares gain at --gain-rate)."""
    if args.gain is not None and args.diag_gain is not None:
        raise ParameterError(received("--diag-gain", args.diag_gain,
                                      "either --gain DIR or --diag-gain, not both"))
    if args.gain is not None:
        return load_gain(model, args.gain)[1]
    if args.diag_gain is not None:
        return diagonal_gain(model, parse_floats(args.diag_gain, "--diag-gain"))
    return None


# --------------------------------------------------------------------------- commands
def cmd(args) -> int:
    cls = {"run": sim.SimulationOptions, "section3": s3.Section3Options,
           "roa": ro.RoaOptions}[args.mode]
    options = options_from_args(args, cls)
    if args.mode != "run" and args.trace_rows != DEFAULT_MAX_ROWS:
        raise ParameterError(received("--trace-rows", args.trace_rows,
                                      "to be given only with 'workbench simulate run'"))
    _check_csv_rows(options.scenario)
    out = io.OutputDir(args.out, "simulate")    # refuses a bad --out before the run
    model = model_from_args(args)
    check_nyquist(options, model)
    gain = _gain(args, model)
    if args.mode == "run":
        result = sim.run(model, gain, options, progress=not args.quiet)
    elif args.mode == "roa":
        result = ro.run(model, gain, options, progress=not args.quiet)
    else:
        result = s3.run(model, gain, s3.section3_cases(model), options,
                                  progress=not args.quiet)
    with out as tmp:
        report.save(result, tmp, figures=not args.no_plots, fmt=args.figures,
                    trace_rows=args.trace_rows or None)
    if not args.quiet:
        _summary(result)
        print(f"-> {args.out}" + (f" ({result.timing_s:.0f} s)" if args.mode == "section3"
                                  else ""))
    for n in getattr(result, "notes", []):
        print(f"note: {n}", file=sys.stderr)
    # the verdict (results written either way): every problem is one FAILED line, and any
    # FAILED line means exit 1 (the plant left the workspace, an estimator diverged, ended
    # far from the truth or did not converge; docs/simulation.md)
    problems = getattr(result, "problems", [])
    for p in problems:
        print(f"FAILED: {p}", file=sys.stderr)
    return 1 if problems else 0


def _summary(result) -> None:
    if isinstance(result, sim.SimulationResult):
        for n, ms in result.metrics.items():
            a = mt.aggregate(ms)
            print(f"{n:8s} MAE {a['mae_mm']['mean']:.3f} +- {a['mae_mm']['std']:.3f} mm, "
                  f"per axis {np.round(a['mae_xy_mm']['mean'], 3).tolist()} mm, "
                  f"converged {a['converged_fraction'] * 100:.0f} % of {len(result.seeds)} "
                  "seeds")
    elif isinstance(result, ro.RegionOfAttraction):
        print("converged fraction: " + ", ".join(f"{k} {v * 100:.0f} %"
                                                 for k, v in result.fraction.items()))
    else:
        print(report.section3_table(list(result.rows), list(result.estimators)))


def add_command(sub) -> None:
    p = sub.add_parser(
        "simulate", help="simulate plant, sensors and estimators (observer, EKF, LM)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=__doc__.split("\n\n", 1)[1] + "\nThe plant is driven open loop by the "
        "feed-forward law U(x̄, r) along the reference; the estimators (observer (13), EKF, "
        "Levenberg-Marquardt inversion of h) all see the same noisy, quantised readings minus "
        "the actuator map and the Earth calibration. See docs/simulation.md.")
    # let values such as "--ic -5,5" and "--noise -1e-6" through as values (argparse only
    # recognises plain negative numbers like "-5" by itself)
    p._negative_number_matcher = re.compile(
        r"^-(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?(,[-+]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?)*$")
    p.add_argument("mode", nargs="?", default="run", choices=MODES,
                   help="run (default): one Monte Carlo study; section3: the paper's Section "
                        "III grid and comparison table; roa: region-of-attraction map")
    add_model_options(p)
    add_selection_options(p)
    ic = _csv(sim.DEFAULT_IC_M, 1e3)
    g = p.add_argument_group("scenario")
    g.add_argument("--scenario", default=None, metavar="circle|square|sine|PATH.csv",
                   help="built-in reference through the initial position, or a CSV with a "
                        f"header t,x,y (s, mm) (default: {D.scenario})")
    g.add_argument("--ic", default=None, metavar="X,Y",
                   help=f"true initial position [mm] (default: {ic} = the paper's I.C.2; a "
                        "CSV reference starts at its first point)")
    g.add_argument("--xhat0", default=None, metavar="X,Y",
                   help="initial estimate of every estimator [mm] (default: the workspace "
                        "centre; with a gain whose gains.json carries a certified region of "
                        "attraction, the point of its boundary toward the centre when the "
                        "centre lies outside it; section3: the workspace centre)")
    g.add_argument("--duration", type=float, default=None,
                   help=f"run length [s] (default: {D.duration_s:g})")
    g.add_argument("--frequency", type=float, default=None,
                   help="actuator rotation frequency |Omega|/2pi [Hz]: the rate of the scenario "
                        "coordinate with role 'phase' and the value of one with role 'rate' "
                        "(milli-roller: the speed knob, paper: 0-5 Hz; unused by a model "
                        f"with neither; default {D.frequency_hz:g})")
    g.add_argument("--lookahead", type=float, default=None,
                   help="look-ahead of the reference's steering along the named path [mm] "
                        f"(default {D.lookahead_m * 1e3:g}; the reference is the nominal "
                        "model's own path)")
    g.add_argument("--size", type=float, default=None,
                   help="circle diameter / square side / sine span [mm] (default 20 / 28 / 20)")
    g.add_argument("--delta", type=float, default=None,
                   help="modelling error: the plant's --delta-params are (1 + delta) times the "
                        f"observer's [1] (0.1 = 10 %%; default {D.delta:g})")
    g.add_argument("--delta-params", default=None, metavar="NAME,...",
                   help="parameters carrying the modelling error (default: the model's "
                        "uncertain parameters, `workbench model show`)")
    g.add_argument("--delta-on", choices=pl.DELTA_SIDES, default=None,
                   help="which of those carry it: all, only those the measurement h depends "
                        f"on (h; milli-roller: m_r) or only the others (f) (default {D.delta_on})")
    g.add_argument("--seeds", type=int, default=None, help=f"Monte Carlo seeds (default: "
                   f"{D.seeds}; section3: {S3.seeds}, its Fig. 3(e) sweep 1)")
    g.add_argument("--seed0", type=nonnegative_int, default=None,
                   help=f"first seed (default: {D.seed0})")
    s = p.add_argument_group("sensors (defaults: the model's, `workbench model show`)")
    s.add_argument("--noise", type=float, default=None,
                   help="Gaussian noise std per output [T] (default: the parameter file's "
                        "[noise] std)")
    s.add_argument("--quantum", type=float, default=None, help="quantisation step [uT] "
                   "(default: the model's sensor quantum_T; 0: none)")
    s.add_argument("--saturation", type=float, default=None,
                   help="sensor range +- [mT] (default: the model's sensor range_T; 0: none)")
    s.add_argument("--earth", default=None, metavar="BX,BY,BZ",
                   help=f"Earth field at the sensors [uT] (default: "
                        f"{_csv(D.earth_field_T, 1e6)})")
    s.add_argument("--earth-cal-error", default=None, metavar="BX,BY,BZ",
                   help="error of the Earth-field calibration the estimator subtracts [uT] "
                        f"(default: {_csv(D.earth_calibration_error_T, 1e6)})")
    s.add_argument("--map-error", type=float, default=None,
                   help="relative error of the pre-calculated actuator map [1] (0.125 = 0.25 mT "
                        f"at 2 mT; default {D.map_error:g})")
    s.add_argument("--plant-output", default=None, metavar="EXTRA",
                   help="the plant measures this model extra instead of h, a modelling error "
                        "the estimators do not know (milli-roller: y_lag, the roller's dipole "
                        "lagging B by the angle its torque implies; default: h)")
    s.add_argument("--sensing-rate", type=float, default=None,
                   help="sensing/estimation rate [Hz] (default: the model's sensing_rate_hz)")
    s.add_argument("--actuation-rate", type=float, default=None,
                   help="actuation/plant rate [Hz] (default: the model's actuation_rate_hz)")
    e = p.add_argument_group("estimators")
    e.add_argument("--estimators", default=None, metavar="NAME,...",
                   help=f"any of observer, ekf, lm (default: {','.join(D.estimators)})")
    e.add_argument("--gain", type=Path, default=None, metavar="DIR",
                   help="gain directory from `workbench gains` (gain.casadi + gains.json)")
    e.add_argument("--diag-gain", default=None, metavar="L1,L2",
                   help="constant diagonal gain diag(l1, l2) on the first n_x selected outputs, "
                        "[m/(T*s)] (the paper's form; select outputs with --components)")
    e.add_argument("--gain-rate", type=float, default=None,
                   help="without --gain/--diag-gain: L = rate * pinv(dh/dx) at the reference "
                        f"[1/s] (default: {D.gain_rate_per_s:g})")
    e.add_argument("--integrator", choices=("zoh", "euler"), default=None,
                   help="prediction over a sensing period: zoh = follow the actuation "
                        "segments (Euler per segment), euler = one forward-Euler step "
                        f"(default: {D.integrator})")
    e.add_argument("--schedule", choices=("reference", "estimate"), default=None,
                   help="evaluate the observer gain L at the reference x̄ (eq. (13), the "
                        f"paper's) or at the estimate x̂ (default: {D.schedule})")
    e.add_argument("--ekf-velocity-std", type=float, default=None,
                   help="EKF process noise, std of unmodelled velocity [mm/s] (default: "
                        f"{D.ekf_velocity_std_m_s * 1e3:g})")
    e.add_argument("--ekf-p0-std", type=float, default=None,
                   help=f"EKF initial std [mm] (default: {D.ekf_p0_std_m * 1e3:g})")
    e.add_argument("--lm-iterations", type=int, default=None,
                   help=f"Levenberg-Marquardt iterations per sample (default: {D.lm_iterations})")
    m = p.add_argument_group("metrics and output")
    m.add_argument("--threshold", type=float, default=None,
                   help="convergence: trailing-window mean |e| below this [mm] (default: "
                        f"{D.threshold_m * 1e3:g})")
    m.add_argument("--window", type=float, default=None,
                   help=f"convergence window [s] (default: {D.window_s:g})")
    m.add_argument("--roa-extent", type=float, default=None,
                   help=f"roa: initial errors up to +- this [mm] (default: {R.extent_m * 1e3:g})")
    m.add_argument("--roa-grid", type=int, default=R.grid,
                   help="roa: points per axis (default: %(default)s)")
    m.add_argument("--roa-duration", type=float, default=R.duration_s,
                   help="roa: run length [s] (default: %(default)g)")
    m.add_argument("--quick", action="store_true",
                   help="section3: skip the optional cases (the Fig. 3(e) noise sweep)")
    m.add_argument("--no-plots", action="store_true", help="write JSON (and Markdown) only")
    add_figures_option(m)
    m.add_argument("--trace-rows", type=nonnegative_int, default=DEFAULT_MAX_ROWS, metavar="N",
                   help="run: traces.parquet holds at most N rows over all seeds, every k-th "
                        "sample beyond (0: every sample; default: %(default)s)")
    m.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    m.add_argument("--out", type=Path, required=True, help="output directory")
    p.set_defaults(func=cmd)
