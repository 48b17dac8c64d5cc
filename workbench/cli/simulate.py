"""``workbench simulate``: the observer in closed simulation, Section III, region of attraction.

Three modes share the options::

    workbench simulate [run]    --scenario circle|square|sine|PATH.csv ... --out DIR
    workbench simulate section3 --out DIR      # the paper's Figs. 3-4 grid, table
    workbench simulate roa      --scenario ... --out DIR   # region of attraction map

The defaults are the milli-roller's hardware (MLX90393: 0.16 uT steps, +-5 mT range;
2 kHz actuation, 0.94 kHz sensing; modelling error on eta, R, m_r, m_a); the library
(:mod:`workbench.simulate`) takes every one of them as an argument.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from .. import simulate as sim
from ..errors import ParameterError, received
from ..io import write_json
from .common import (
    add_model_options,
    add_selection_options,
    model_from_args,
    nonnegative_int,
)

MODES = ("run", "section3", "roa")


# --------------------------------------------------------------------------- parsing helpers
def _floats(text: str, key: str, n: int | None = None) -> list[float]:
    try:
        vals = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ParameterError(received(key, text, "comma-separated numbers")) from None
    if (n is not None and len(vals) != n) or not all(math.isfinite(v) for v in vals):
        raise ParameterError(received(key, text, f"{n or 'some'} comma-separated finite numbers"))
    return vals


def _sensors(args) -> sim.SensorModel:
    return sim.SensorModel(
        noise_std=args.noise, quantum=args.quantum * 1e-6,
        saturation=args.saturation * 1e-3 if args.saturation > 0 else math.inf,
        earth_field=tuple(v * 1e-6 for v in _floats(args.earth, "--earth", 3)),
        earth_calibration_error=tuple(v * 1e-6 for v in _floats(args.earth_cal_error,
                                                                "--earth-cal-error", 3)),
        map_error=args.map_error)


def _options(args) -> sim.EstimatorOptions:
    return sim.EstimatorOptions(integrator=args.integrator,
                                ekf_velocity_std=args.ekf_velocity_std * 1e-3,
                                ekf_p0_std=args.ekf_p0_std * 1e-3,
                                lm_iterations=args.lm_iterations, schedule=args.schedule)


def _gain(args, model):
    """(model restricted to the gain's outputs, Gain) from --gain / --diag-gain / --gain-rate."""
    if args.gain is not None and args.diag_gain is not None:
        raise ParameterError(received("--diag-gain", args.diag_gain,
                                      "either --gain DIR or --diag-gain, not both"))
    if args.gain is not None:
        return sim.load_gain(model, args.gain)
    if args.diag_gain is not None:
        return model, sim.diagonal_gain(model, _floats(args.diag_gain, "--diag-gain"))
    return model, sim.pinv_gain(model, args.gain_rate)


def _reference(args, model, ic_mm):
    if args.scenario in sim.SCENARIOS:
        return sim.make_reference(
            model, args.scenario, np.array(ic_mm) * 1e-3, duration=args.duration,
            size=None if args.size is None else args.size * 1e-3,
            speed=None if args.speed is None else args.speed * 1e-3,
            frequency=args.frequency, rate=args.actuation_rate)
    if not args.scenario.lower().endswith(".csv") and not Path(args.scenario).is_file():
        raise ParameterError(received("--scenario", args.scenario,
                                      f"one of {', '.join(sim.SCENARIOS)} or a CSV file"))
    return sim.reference_from_csv(model, args.scenario, duration=args.duration,
                                  frequency=args.frequency, rate=args.actuation_rate)


class _Progress:
    """A tqdm bar on stderr (silent with --quiet)."""

    def __init__(self, total: int, desc: str, quiet: bool):
        self.bar = None
        if not quiet:
            from tqdm import tqdm
            self.bar = tqdm(total=total, desc=desc, file=sys.stderr, leave=False,
                            dynamic_ncols=True)

    def __call__(self, label: str = "") -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(label)
            self.bar.update(1)

    def close(self):
        if self.bar is not None:
            self.bar.close()


class _Output:
    """Write into a temporary sibling directory, move into DIR only on success."""

    def __init__(self, out: Path):
        self.out = Path(out)
        self.tmp = self.out.parent / f".{self.out.name}.tmp{os.getpid()}"

    def __enter__(self) -> Path:
        self.out.parent.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(self.tmp, ignore_errors=True)
        self.tmp.mkdir()
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return False
        if not self.out.exists():
            self.tmp.replace(self.out)
            return False
        for f in self.tmp.iterdir():
            f.replace(self.out / f.name)
        self.tmp.rmdir()
        return False


# --------------------------------------------------------------------------- plots
# --------------------------------------------------------------------------- commands
def _title(args, model, gain, ic_mm) -> str:
    return (f"{model.name}, {args.scenario}, IC ({ic_mm[0]:g}, {ic_mm[1]:g}) mm, "
            f"noise {args.noise * 1e6:g} uT, delta {args.delta * 100:g} %, gain {gain.kind}")


def _delta_params(args, model) -> list[str]:
    """--delta-params, or the model's uncertain parameters (milli-roller: eta, R, m_r, m_a)."""
    if args.delta_params is None:
        return list(model.definition.uncertain)
    return [s for s in args.delta_params.split(",") if s]


def _ic(args):
    if args.ic is None:
        return [-5.0, 5.0]
    return _floats(args.ic, "--ic", 2)


def cmd_run(args) -> int:
    model = model_from_args(args)
    model, gain = _gain(args, model)
    names = sim.check_estimators(args.estimators.split(","))
    if args.scenario not in sim.SCENARIOS and args.ic is not None:
        raise ParameterError(received("--ic", args.ic, "no --ic with a CSV reference (the "
                                      "roller starts at its first point)"))
    ic_mm = _ic(args)
    ref = _reference(args, model, ic_mm)
    x0 = ref.xbar[0]  # every reference starts at its first point (the IC for built-in shapes)
    ic_mm = list(np.asarray(x0) * 1e3)
    seeds = range(args.seed0, args.seed0 + args.seeds)
    bar = _Progress(args.seeds * len(names), "simulate", args.quiet)
    t0 = time.perf_counter()
    try:
        xhat0 = sim.planar_state(model, np.array(_floats(args.xhat0, "--xhat0", 2)) * 1e-3)[0]
        res = sim.simulate(model, ref, gain, x0=x0, xhat0=xhat0,
                           estimators=names, seeds=seeds, delta=args.delta,
                           delta_params=_delta_params(args, model),
                           sensors=_sensors(args), sensing_rate=args.sensing_rate,
                           options=_options(args),
                           metric_options=sim.MetricOptions(args.threshold * 1e-3, args.window),
                           progress=bar)
    finally:
        bar.close()
    data = res.to_json()
    data["config"]["scenario_arg"] = args.scenario
    data["config"]["frequency_hz"] = args.frequency
    data["timing_s"] = time.perf_counter() - t0
    data["units"] = "lengths in mm, times in s; metrics per estimator, per seed and aggregated"
    with _Output(args.out) as tmp:
        write_json(tmp / "metrics.json", data)
        if not args.no_plots:
            title = _title(args, model, gain, ic_mm)
            for fig, name in ((sim.plot_paths(res, title), "paths.png"),
                              (sim.plot_errors(res, title), "errors.png")):
                fig.savefig(tmp / name, dpi=120)
    if not args.quiet:
        for n in names:
            a = data["estimators"][n]["aggregate"]
            print(f"{n:8s} MAE {a['mae_mm']['mean']:.3f} +- {a['mae_mm']['std']:.3f} mm, "
                  f"per axis {np.round(a['mae_xy_mm']['mean'], 3).tolist()} mm, "
                  f"converged {a['converged_fraction'] * 100:.0f} % of {len(seeds)} seeds")
        print(f"-> {args.out}")
    return 0


def cmd_roa(args) -> int:
    model = model_from_args(args)
    model, gain = _gain(args, model)
    names = sim.check_estimators(args.estimators.split(","))
    ic_mm = _ic(args)
    args.duration = args.roa_duration
    ref = _reference(args, model, ic_mm)
    x0 = ref.xbar[0]
    bar = _Progress(len(names), "region of attraction", args.quiet)
    t0 = time.perf_counter()
    try:
        roa = sim.region_of_attraction(
            model, ref, gain, x0=x0, extent=args.roa_extent * 1e-3, n=args.roa_grid,
            estimators=names, seed=args.seed0, sensors=_sensors(args),
            sensing_rate=args.sensing_rate, options=_options(args),
            threshold=args.threshold * 1e-3, delta=args.delta,
            delta_params=_delta_params(args, model), progress=bar)
    finally:
        bar.close()
    data = roa.to_json()
    data["timing_s"] = time.perf_counter() - t0
    with _Output(args.out) as tmp:
        write_json(tmp / "roa.json", data)
        if not args.no_plots:
            title = (f"region of attraction, {args.scenario} from ({ic_mm[0]:g}, {ic_mm[1]:g}) "
                     f"mm, {args.roa_duration:g} s, noise {args.noise * 1e6:g} uT, delta "
                     f"{args.delta * 100:g} %, gain {gain.kind}, {model.n_y} outputs")
            sim.plot_roa(roa, title).savefig(tmp / "roa.png", dpi=120)
    if not args.quiet:
        print("converged fraction: " + ", ".join(f"{k} {v * 100:.0f} %"
                                                 for k, v in roa.fraction.items()))
        print(f"-> {args.out}")
    return 0


def _fmt_pair(v, s=None, nd=2):
    if v is None:
        return "-"
    txt = ", ".join(f"{a:.{nd}f}" + (f" ± {b:.{nd}f}" if s is not None else "")
                    for a, b in zip(v, s if s is not None else v, strict=True))
    return f"({txt})"


def section3_table(rows: list[dict], estimators: list[str]) -> str:
    """Markdown table of the Section III grid: the paper's numbers beside ours."""
    head = ["case", "fig.", "traj.", "IC (mm)", "σ (µT)", "Δ", "paper MAE (x, y) mm",
            "observer MAE (x, y) ± std mm", "observer ‖e‖ MAE mm", "SS-MAE mm", "conv. s",
            "final ‖e‖ mm", "seeds"]
    extra = [e for e in estimators if e != "observer"]
    head += [f"{e} ‖e‖ MAE mm" for e in extra]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        p = r["paper"]
        paper = _fmt_pair(p.get("mae_xy_mm"), p.get("std_xy_mm")) if p else "-"
        o = r["ours"].get("observer")
        if o is None:
            continue
        agg = o["aggregate"]
        ss = agg["ss_mae_mm"]["mean"]
        cv = agg["convergence_s"]["mean"]
        cells = [r["id"], r["figure"], r["scenario"],
                 f"{r['ic_name']} ({r['ic_mm'][0]:g}, {r['ic_mm'][1]:g})",
                 f"{r['noise_T'] * 1e6:g}", f"{r['delta'] * 100:g} %", paper,
                 _fmt_pair(agg["mae_xy_mm"]["mean"], agg["std_xy_mm"]["mean"]),
                 f"{agg['mae_mm']['mean']:.3f}",
                 "never < thr." if ss is None else f"{ss:.3f}",
                 "-" if cv is None else f"{cv:.2f}",
                 f"{agg['final_error_mm']['mean']:.3g}", f"{agg['n_seeds']}"]
        for e in extra:
            a = r["ours"].get(e)
            cells.append("-" if a is None else f"{a['aggregate']['mae_mm']['mean']:.3f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def cmd_section3(args) -> int:
    model = model_from_args(args)
    model, gain = _gain(args, model)
    names = sim.check_estimators(args.estimators.split(","))
    cases = sim.section3_cases()
    if args.quick:
        cases = [c for c in cases if c["figure"] != "3(e)"]
    seeds = list(range(args.seed0, args.seed0 + args.seeds))
    sensors0 = _sensors(args)
    opts = _options(args)
    dparams = _delta_params(args, model)
    mopts = sim.MetricOptions(args.threshold * 1e-3, args.window)
    plants: dict = {}
    done: dict = {}
    est = None
    n_runs = sum((1 if c["figure"] == "3(e)" else len(seeds))
                 * (len(names) if c["figure"] in ("3(a)", "3(b)", "3(c)", "3(d)") else 1)
                 for c in cases)
    bar = _Progress(n_runs, "section III", args.quiet)
    rows = []
    t0 = time.perf_counter()
    try:
        for c in cases:
            key = (c["scenario"], c["ic"], c["noise"], c["delta"])
            ests = names if c["figure"] in ("3(a)", "3(b)", "3(c)", "3(d)") else ["observer"]
            pkey = (c["scenario"], c["ic"], c["delta"])
            if pkey not in plants:
                ref = sim.make_reference(model, c["scenario"], c["ic"], duration=args.duration,
                                         frequency=args.frequency, rate=args.actuation_rate)
                thp = sim.perturbed_theta(model, c["delta"], dparams)
                plants[pkey] = sim.simulate_plant(model, ref, c["ic"], theta_plant=thp,
                                                  sensors=sensors0,
                                                  sensing_rate=args.sensing_rate)
            plant = plants[pkey]
            if est is None:
                est = sim.build_estimators(model, gain, plant.Ts, plant.seg_dt.shape[1], opts)
            sensors = dataclasses.replace(sensors0, noise_std=c["noise"])
            todo = [e for e in ests if (key, e) not in done]
            if todo:
                # the Fig. 3(e) sweep runs the first seed only (run time)
                res = sim.simulate(model, plant.reference, gain, x0=c["ic"], estimators=todo,
                                   seeds=seeds[:1] if c["figure"] == "3(e)" else seeds,
                                   delta=c["delta"], delta_params=dparams,
                                   sensors=sensors, sensing_rate=args.sensing_rate,
                                   options=opts, metric_options=mopts, progress=bar,
                                   estimator_set=est, plant=plant)
                js = res.to_json()["estimators"]
                for e in todo:
                    done[(key, e)] = js[e]
            rows.append({"id": c["id"], "figure": c["figure"], "scenario": c["scenario"],
                         "ic_name": c["ic_name"], "ic_mm": [v * 1e3 for v in c["ic"]],
                         "noise_T": c["noise"], "delta": c["delta"], "paper": c["paper"],
                         "ours": {e: done[(key, e)] for e in ests}})
    finally:
        bar.close()
    elapsed = time.perf_counter() - t0
    table = section3_table(rows, names)
    data = {"model": model.identity, "gain": {"kind": gain.kind, "alpha": gain.alpha,
                                              "source": gain.source},
            "seeds": seeds, "duration_s": args.duration, "frequency_hz": args.frequency,
            "sensors": {"quantum_T": sensors0.quantum, "saturation_T": sensors0.saturation
                        if math.isfinite(sensors0.saturation) else None,
                        "earth_field_T": list(sensors0.earth_field),
                        "map_error": sensors0.map_error},
            "delta_params": dparams, "estimator_options": opts.__dict__,
            "timing_s": elapsed, "cases": rows}
    md = ["# Section III reproduced", "",
          f"Model `{model.name}` ({model.n_y} outputs), gain {gain.kind} ({gain.source}), "
          f"{len(seeds)} seeds, {args.duration:g} s per run, rotation {args.frequency:g} Hz, "
          f"sensing {args.sensing_rate:g} Hz, actuation {args.actuation_rate:g} Hz. "
          "Paper numbers are per-axis MAE (x, y) in mm (± the std of the error, Fig. 4); ours "
          "are means over seeds. `never < thr.`: the error never settled below the convergence "
          f"threshold ({args.threshold:g} mm, {args.window:g} s window). Run time "
          f"{elapsed:.0f} s.", "", table, ""]
    with _Output(args.out) as tmp:
        write_json(tmp / "section3.json", data)
        (tmp / "section3.md").write_text("\n".join(md))
        if not args.no_plots:
            _plot_noise(rows, tmp / "section3_noise.png")
    if not args.quiet:
        print(table)
        print(f"-> {args.out} ({elapsed:.0f} s)")
    return 0


def _plot_noise(rows, png):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts: dict = {}
    for r in rows:
        if r["scenario"] == "circle" and r["delta"] == 0 and "observer" in r["ours"]:
            a = r["ours"]["observer"]["aggregate"]["mae_mm"]
            pts.setdefault(r["ic_name"], {})[r["noise_T"] * 1e6] = (a["mean"], a["std"])
    if not pts:
        return
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for ic, d in sorted(pts.items()):
        s = sorted(d)
        ax.errorbar(s, [d[k][0] for k in s], yerr=[d[k][1] for k in s], marker="o", capsize=3,
                    label=ic)
    ax.set_xlabel("noise std σ (µT)")
    ax.set_ylabel("observer MAE |e| (mm)")
    ax.set_title("circular trajectory, MAE vs noise (cf. Fig. 3(e))", fontsize=9)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)


def cmd(args) -> int:
    if args.seeds is None:
        args.seeds = 2 if args.mode == "section3" else 5
    if not (isinstance(args.seeds, int) and args.seeds >= 1):
        raise ParameterError(received("--seeds", args.seeds, "an integer >= 1"))
    return {"run": cmd_run, "section3": cmd_section3, "roa": cmd_roa}[args.mode](args)


def add_command(sub) -> None:
    p = sub.add_parser(
        "simulate", help="simulate plant, sensors and estimators (observer, EKF, LM)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=__doc__.split("\n\n", 1)[1] + "\nThe roller is driven open loop by the "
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
    g = p.add_argument_group("scenario")
    g.add_argument("--scenario", default="circle", metavar="circle|square|sine|PATH.csv",
                   help="built-in reference through the initial position, or a CSV with a "
                        "header t,x,y (s, mm) (default: %(default)s)")
    g.add_argument("--ic", default=None, metavar="X,Y",
                   help="true initial position, mm (default: -5,5 = the paper's I.C.2; a CSV "
                        "reference starts at its first point)")
    g.add_argument("--xhat0", default="0,0", metavar="X,Y",
                   help="initial estimate of every estimator, mm (default: %(default)s)")
    g.add_argument("--duration", type=float, default=60.0, help="run length, s (default: 60)")
    g.add_argument("--frequency", type=float, default=1.0,
                   help="actuator rotation frequency |Omega|/2pi, Hz (paper: 0-5; default 1)")
    g.add_argument("--speed", type=float, default=None,
                   help="reference speed, mm/s (default: the nominal model's phase-averaged "
                        "speed at the start)")
    g.add_argument("--size", type=float, default=None,
                   help="circle diameter / square side / sine span, mm (default 20 / 28 / 20)")
    g.add_argument("--delta", type=float, default=0.0,
                   help="modelling error: the plant's --delta-params are (1 + delta) times the "
                        "observer's (0.1 = 10 %%; default 0)")
    g.add_argument("--delta-params", default=None, metavar="NAME,...",
                   help="parameters carrying the modelling error (default: the model's "
                        "uncertain parameters; milli-roller: eta, R, m_r, m_a)")
    g.add_argument("--seeds", type=int, default=None, help="Monte Carlo seeds (default: 5; "
                   "section3: 2, its Fig. 3(e) sweep 1)")
    g.add_argument("--seed0", type=nonnegative_int, default=0, help="first seed (default: 0)")
    s = p.add_argument_group("sensors (defaults: MLX90393)")
    s.add_argument("--noise", type=float, default=10e-6,
                   help="Gaussian noise std per field component, T (default: 10e-6)")
    s.add_argument("--quantum", type=float, default=0.16, help="quantisation step, uT "
                   "(default: 0.16; 0: none)")
    s.add_argument("--saturation", type=float, default=5.0,
                   help="sensor range +-, mT (default: 5; 0: none)")
    s.add_argument("--earth", default="0,20,-44", metavar="BX,BY,BZ",
                   help="Earth field at the sensors, uT (default: %(default)s)")
    s.add_argument("--earth-cal-error", default="0,0,0", metavar="BX,BY,BZ",
                   help="error of the Earth-field calibration the estimator subtracts, uT")
    s.add_argument("--map-error", type=float, default=0.0,
                   help="relative error of the pre-calculated actuator map (0.125 = 0.25 mT at "
                        "2 mT; default 0)")
    s.add_argument("--sensing-rate", type=float, default=940.0,
                   help="sensing/estimation rate, Hz (default: 940)")
    s.add_argument("--actuation-rate", type=float, default=2000.0,
                   help="actuation/plant rate, Hz (default: 2000)")
    e = p.add_argument_group("estimators")
    e.add_argument("--estimators", default="observer,ekf,lm", metavar="NAME,...",
                   help="any of observer, ekf, lm (default: %(default)s)")
    e.add_argument("--gain", type=Path, default=None, metavar="DIR",
                   help="gain directory from `workbench gains` (gain.casadi + gains.json)")
    e.add_argument("--diag-gain", default=None, metavar="L1,L2",
                   help="constant diagonal gain diag(l1, l2) on the first n_x selected outputs, "
                        "m/(T s) (the paper's form; select outputs with --components)")
    e.add_argument("--gain-rate", type=float, default=5.0,
                   help="without --gain/--diag-gain: L = rate * pinv(dh/dx) at the reference, "
                        "1/s (default: 5)")
    e.add_argument("--integrator", choices=("zoh", "euler"), default="zoh",
                   help="prediction over a sensing period: zoh = follow the actuation "
                        "segments (Euler per segment), euler = one forward-Euler step "
                        "(default: zoh)")
    e.add_argument("--schedule", choices=("reference", "estimate"), default="reference",
                   help="evaluate the observer gain L at the reference x̄ (eq. (13), the "
                        "paper's) or at the estimate x̂ (default: reference)")
    e.add_argument("--ekf-velocity-std", type=float, default=1.0,
                   help="EKF process noise, std of unmodelled velocity, mm/s (default: 1)")
    e.add_argument("--ekf-p0-std", type=float, default=10.0,
                   help="EKF initial std, mm (default: 10)")
    e.add_argument("--lm-iterations", type=int, default=4,
                   help="Levenberg-Marquardt iterations per sample (default: 4)")
    m = p.add_argument_group("metrics and output")
    m.add_argument("--threshold", type=float, default=1.0,
                   help="convergence: trailing-window mean |e| below this, mm (default: 1)")
    m.add_argument("--window", type=float, default=0.5,
                   help="convergence window, s (default: 0.5)")
    m.add_argument("--roa-extent", type=float, default=25.0,
                   help="roa: initial errors up to +- this, mm (default: 25)")
    m.add_argument("--roa-grid", type=int, default=9, help="roa: points per axis (default: 9)")
    m.add_argument("--roa-duration", type=float, default=15.0,
                   help="roa: run length, s (default: 15)")
    m.add_argument("--quick", action="store_true",
                   help="section3: skip the Fig. 3(e) noise sweep")
    m.add_argument("--no-plots", action="store_true", help="write JSON (and Markdown) only")
    m.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    m.add_argument("--out", type=Path, required=True, help="output directory")
    p.set_defaults(func=cmd)
