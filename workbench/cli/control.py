"""``workbench control``: closed-loop position control on the estimate (docs/control.md).

    workbench control --gain DIR [--scenario circle|square|sine|PATH.csv | --waypoints
        X,Y;X,Y;...] [--estimators observer,ekf,lm] [--delta 0.2] --out DIR

The plant, sensors and estimators are those of ``workbench simulate`` (the model's own
noise, quantum, range and rates unless given); the controller is a line-of-sight guidance
on each estimator's estimate that commands the model's scenario coordinates by role (the
heading; the rate where the model has one, inside the operating envelope the gain was
certified in). Writes metrics.json, paths.png and report.html. Exit 0 ok; 1 a FAILED line
(a waypoint not reached, a command outside the range or the envelope, the plant left the
workspace; the results are written either way); 2 bad input (nothing written).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

from .. import control as ctl
from .. import io
from .. import plant as pl
from .. import simulation as sim
from ..errors import ParameterError, received
from ..gainlaws import load_gain
from ..report import control as report
from .common import (
    Flag,
    add_figures_option,
    add_model_options,
    model_from_args,
    nonnegative_int,
    options_from_flags,
    parse_envelope,
    parse_floats,
)
from .simulate import FLAGS as SIMULATE_FLAGS
from .simulate import check_nyquist

C = ctl.ControlOptions()
D = C.simulation


def _waypoints(text: str | None):
    if text is None:
        return None
    pts = [p for p in text.split(";") if p.strip()]
    if not pts:
        raise ParameterError(received("--waypoints", text, "X,Y;X,Y;... in mm"))
    return tuple(tuple(v * 1e-3 for v in parse_floats(p, "--waypoints", 2)) for p in pts)


def _envelope(text: str):
    """``--envelope NAME=MAX,...`` (``workbench gains``' parser); an empty one is refused:
    leaving the flag out is what takes the gain's certified envelope."""
    if not text.strip():
        raise ParameterError(received("--envelope", text, "NAME=MAX[,...]"))
    return parse_envelope(text)


#: The plant, sensor and estimator flags this command shares with ``workbench simulate``
#: (its field -> flag table, units converted there).
SIMULATION_FIELDS = ("scenario", "duration_s", "frequency_hz", "delta", "delta_on", "seeds",
                     "seed0", "noise_std_T", "estimators", "gain_rate_per_s", "ic_m",
                     "xhat0_m", "size_m", "quantum_T", "saturation_T", "delta_params")
#: The controller's own flags: ControlOptions field -> flag (mm -> m).
CONTROL_FLAGS = {"lookahead_m": Flag("lookahead", 1e-3), "acceptance_m": Flag("acceptance", 1e-3),
                 "reach_tolerance_m": Flag("reach_tolerance", 1e-3),
                 "slow_radius_m": Flag("slow_radius", 1e-3), "latency_samples": "latency",
                 "envelope": Flag("envelope", parse=_envelope)}


def options_from_args(args) -> ctl.ControlOptions:
    """:class:`~workbench.control.ControlOptions` from the flags (mm and µT -> SI here)."""
    simulation = options_from_flags(sim.SimulationOptions, args,
                                    {k: SIMULATE_FLAGS[k] for k in SIMULATION_FIELDS}, base=D)
    base = ctl.ControlOptions(simulation=simulation, waypoints_m=_waypoints(args.waypoints),
                              open_loop=not args.no_open_loop)
    return options_from_flags(ctl.ControlOptions, args, CONTROL_FLAGS, base=base)


def cmd(args) -> int:
    options = options_from_args(args)
    out = io.OutputDir(args.out, "control")        # refuses a bad --out before the run
    model = model_from_args(args)
    check_nyquist(options.simulation, model)       # --frequency: as workbench simulate
    gain = None if args.gain is None else load_gain(model, args.gain)[1]
    result = ctl.run(model, gain, options, progress=not args.quiet)
    with out as tmp:
        report.save(result, tmp, figures=not args.no_plots, fmt=args.figures)
    if not args.quiet:
        header, rows = report.table_rows(result)
        for row in rows:
            print("  ".join(f"{h.split(' [')[0]} {v}" for h, v in zip(header, row, strict=True)))
        print(f"-> {args.out} ({result.timing_s:.0f} s)")
    for p in result.problems:
        print(f"FAILED: {p}", file=sys.stderr)
    return 1 if result.problems else 0


def add_command(sub) -> None:
    p = sub.add_parser(
        "control", help="closed-loop position control on the estimate (line-of-sight "
        "guidance), against the open loop",
        description="Drive the plant with a line-of-sight guidance law on each estimator's "
        "estimate toward a target path or waypoints: the heading of the model's feed-forward "
        "law always, its rate (where it has one) inside the rate's range and the operating "
        "envelope the gain was certified in; U is evaluated at the estimate; one sensing "
        "period of latency. Lengths in mm on the command line, SI inside. See "
        "docs/control.md.")
    p._negative_number_matcher = re.compile(
        r"^-(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?([,;][-+]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?)*$")
    add_model_options(p)
    g = p.add_argument_group("target")
    g.add_argument("--scenario", default=D.scenario, metavar="circle|square|sine|PATH.csv",
                   help="target path: a built-in shape through the start, or a CSV with a "
                        "header t,x,y (s, mm) (default: %(default)s)")
    g.add_argument("--waypoints", default=None, metavar="X,Y;X,Y;...",
                   help="waypoints in mm, visited in order from the start (instead of a "
                        "path), e.g. '15,5;15,-15;-5,-15;-5,5'")
    g.add_argument("--ic", default=None, metavar="X,Y",
                   help="true start, mm (default: "
                        f"{','.join(f'{v * 1e3:g}' for v in sim.DEFAULT_IC_M)})")
    g.add_argument("--xhat0", default=None, metavar="X,Y",
                   help="initial estimate, mm (default: as workbench simulate: the workspace "
                        "centre, or the gain's certified region boundary toward it)")
    g.add_argument("--size", type=float, default=None,
                   help="circle diameter / square side / sine span [mm] (default 20 / 28 / 20)")
    g.add_argument("--duration", type=float, default=D.duration_s,
                   help="run length [s] (default: %(default)g)")
    g.add_argument("--frequency", type=float, default=D.frequency_hz,
                   help="nominal actuator rotation |Omega|/2pi [Hz]: the rate commanded away "
                        "from the final target (default: %(default)g)")
    g.add_argument("--delta", type=float, default=D.delta,
                   help="modelling error: the plant's --delta-params are (1 + delta) times the "
                        "model's [1] (0.2 = 20 %%; default %(default)g)")
    g.add_argument("--delta-params", default=None, metavar="NAME,...",
                   help="parameters carrying the modelling error (default: the model's "
                        "uncertain ones)")
    g.add_argument("--delta-on", choices=pl.DELTA_SIDES, default=D.delta_on,
                   help="which of those carry it: all, only those h depends on (h) or only "
                        "the others (f) (default %(default)s)")
    g.add_argument("--seeds", type=int, default=D.seeds,
                   help="noise realisations (default: %(default)s)")
    g.add_argument("--seed0", type=nonnegative_int, default=D.seed0,
                   help="first seed (default: %(default)s)")
    s = p.add_argument_group("sensors (defaults: the model's)")
    s.add_argument("--noise", type=float, default=D.noise_std_T,
                   help="Gaussian noise std per output [T] (default: the parameter file's)")
    s.add_argument("--quantum", type=float, default=None, help="quantisation step [uT]")
    s.add_argument("--saturation", type=float, default=None,
                   help="sensor range +- [mT] (0: none)")
    e = p.add_argument_group("estimators and gain")
    e.add_argument("--estimators", default=",".join(D.estimators), metavar="NAME,...",
                   help="each in the loop in turn: any of observer, ekf, lm "
                        "(default: %(default)s)")
    e.add_argument("--gain", type=Path, default=None, metavar="DIR",
                   help="gain directory from `workbench gains` (its certified envelope "
                        "bounds the commanded rate)")
    e.add_argument("--gain-rate", type=float, default=D.gain_rate_per_s,
                   help="without --gain: L = rate * pinv(dh/dx) [1/s] (default: %(default)g)")
    c = p.add_argument_group("controller")
    c.add_argument("--lookahead", type=float, default=None,
                   help=f"look-ahead distance of the guidance [mm] (default "
                        f"{C.lookahead_m * 1e3:g})")
    c.add_argument("--acceptance", type=float, default=None,
                   help="a waypoint is passed when the estimate is this close [mm] (default "
                        f"{C.acceptance_m * 1e3:g})")
    c.add_argument("--reach-tolerance", type=float, default=None,
                   help="metric: a waypoint is reached when the true roller is this close, "
                        f"[mm] (default {C.reach_tolerance_m * 1e3:g})")
    c.add_argument("--slow-radius", type=float, default=None,
                   help="the rate falls to its range's low end within this distance of the "
                        f"final target [mm] (default {C.slow_radius_m * 1e3:g})")
    c.add_argument("--envelope", default=None, metavar="NAME=MAX[,...]",
                   help="operating envelope the commanded rate keeps at the estimate "
                        "(default: the gain's certified one, e.g. k_sync=0.95)")
    c.add_argument("--latency", type=int, default=C.latency_samples,
                   help="sensing periods from a measurement to its command (default: "
                        "%(default)s)")
    c.add_argument("--no-open-loop", action="store_true",
                   help="skip the open-loop comparison run")
    o = p.add_argument_group("output")
    o.add_argument("--no-plots", action="store_true", help="metrics.json and report only")
    add_figures_option(o)
    o.add_argument("--quiet", action="store_true", help="no progress, no summary")
    o.add_argument("--out", type=Path, required=True, help="output directory")
    p.set_defaults(func=cmd)
