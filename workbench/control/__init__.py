"""Closed-loop position control on the estimate -> :class:`ControlResult` (issue 27, part 1).

The law (docs/control.md states it with its equations): a look-ahead (line-of-sight)
guidance on the estimate x̂ toward a target path (a built-in shape or a CSV, as
:mod:`workbench.references` makes them) or a list of waypoints. At every sensing instant
the estimator's latest estimate is projected onto the path (arc length σ, searched in a
window around the previous σ so that the projection never jumps across the path), the
aim point is the path point ``lookahead_m`` further on (never past the next waypoint not
yet reached), and the scenario coordinates of the model's feed-forward law are filled by
*role*:

* ``"heading"``: the direction from x̂ to the aim point, rad;
* ``"rate"`` (where the model has one): the nominal rotation rate 2π·frequency, slowed
  linearly within ``slow_radius_m`` of the final target, clipped to the coordinate's
  declared ``range`` and lowered until every bound of the operating envelope the gain was
  certified in (``gains.json`` → ``scenarios.envelope``, e.g. the milli-roller's
  ``k_sync <= 0.95``) holds at x̂ for every actuator phase sampled: the controller never
  commands a step-out;
* ``"phase"``: advances by itself at the rate in force (2π·frequency without a rate);
* further ``"direction"`` angles: 0 (the references' rule, :func:`~workbench.references.
  check_scenario`).

The input is U at the estimate, u = U(x̂, r, θ) (the plant receives U(x̂, r, θ_plant), the
estimators U(x̂, r, θ_obs), as in the open-loop simulation). A command computed from the
measurement at t_k takes effect at t_{k+1}: the one-sample latency of the hardware loop,
which also makes every actuation segment of the next sensing period known when the
estimator predicts over it.

Plant and sensors are those of :mod:`workbench.simulation` (modelling error Δ, noise,
quantisation, saturation masking, Earth field and its calibration error, the actuator map
and its error), stepped one actuation tick at a time with the same midpoint step and the
same noise draws per seed (:func:`closed_loop` in replay mode reproduces
``workbench.plant.simulate_plant`` + ``workbench.plant.measure``; tests/test_control.py checks it).
The estimators are the step functions of :mod:`workbench.estimators`, one per run.

Layout: this module (options, result, :func:`run`, the metrics);
:mod:`workbench.control.guidance` (the law); :mod:`workbench.control.loop` (the closed loop).

Names imported from other modules (for the lead's re-pointing after the split):
``workbench.simulation``: SimulationOptions, SensorModel, DEFAULT_IC_M, PLANT_MARGIN,
SCENARIOS, build_reference, default_xhat0, error_metrics, perturbed_theta,
saturation_mask, simulate, and the options' ``for_model``, ``sensors``,
``estimator_options``, ``metric_options``, ``seed_list``, ``delta_params_for``;
``workbench.estimators``: EstimatorSet, build_estimators; ``workbench.references``:
Reference, check_scenario, follow_path, path_distance, planar_state, rate_index;
``workbench.gainlaws``: Gain, check_gain, pinv_gain; ``workbench.model``: Model;
``workbench.sampling``: check_envelope; ``workbench.augment``: is_augmented;
``workbench.compiled``: batch; ``workbench.options``: ranged, validate.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from .. import metrics as mt
from .. import plant as pl
from .. import references as refs
from .. import simulation as sim
from ..augment import is_augmented
from ..errors import ParameterError, received
from ..estimators import build_estimators
from ..gainlaws import Gain, check_gain, pinv_gain
from ..io import jsonable
from ..model import Model
from ..options import ranged, validate
from ..references import Reference, check_scenario, follow_path, path_distance, planar_state
from ..sampling import check_envelope
from .guidance import Guidance, GuidanceLaw
from .loop import ClosedLoopRun, closed_loop

__all__ = ["ControlOptions", "ControlResult", "run"]


# =========================================================================== options
@dataclass(frozen=True)
class ControlOptions:
    """One closed-loop study (``workbench control``); its defaults are the CLI's.

    Attributes
    ----------
    simulation : SimulationOptions
        Plant, sensors, estimators and target shape, as ``workbench simulate`` takes them:
        ``scenario`` / ``ic_m`` / ``size_m`` give the target path and the start,
        ``frequency_hz`` the nominal actuator rotation (the speed knob), ``delta`` the
        modelling error, ``noise_std_T`` ... ``saturation_T`` the sensors, ``estimators``
        one closed loop each, ``seeds``/``seed0`` the noise realisations, ``xhat0_m`` the
        initial estimate (None: ``simulation.default_xhat0``). Default: one seed, 60 s.
    waypoints_m : tuple of (x, y) or None
        Waypoints, m, visited in order from the start ``simulation.ic_m``; None: follow
        the path of ``simulation.scenario``.
    lookahead_m : float
        Look-ahead distance Δ of the guidance along the path, m.
    acceptance_m : float
        A waypoint counts as passed (the aim moves on to the next) when the *estimate* is
        this close to it, m.
    reach_tolerance_m : float
        Metric: a waypoint is *reached* when the *true* roller comes this close, m.
    slow_radius_m : float
        Within this distance of the final target the commanded rate falls linearly from
        the nominal to the low end of the rate's range, m (models with a rate).
    envelope : dict or None
        Operating envelope ``{state extra: upper bound}`` the commanded rate must keep
        at x̂; None: the one the gain was certified in (``gains.json`` ``scenarios``
        ``envelope``; none when it carries none).
    envelope_phases : int
        Actuator phases over one turn at which the envelope is checked.
    rate_steps : int
        Candidate rates, from the wanted one down to the low end of the range, tried
        against the envelope (the largest that satisfies it is commanded).
    latency_samples : int
        Sensing periods between a measurement and the command computed from it taking
        effect (1: the hardware loop's).
    open_loop : bool
        Also run the open-loop feed-forward along the nominal reference on the same
        seed (``simulation.simulate``) for comparison.
    """

    simulation: sim.SimulationOptions = sim.SimulationOptions(seeds=1)
    waypoints_m: tuple[tuple[float, float], ...] | None = None
    lookahead_m: float = ranged(0.3e-3, 1e-6, 0.1, "m")
    acceptance_m: float = ranged(0.2e-3, 1e-6, 0.1, "m")
    reach_tolerance_m: float = ranged(0.5e-3, 1e-6, 0.1, "m")
    slow_radius_m: float = ranged(2e-3, 0, 0.1, "m")
    envelope: dict | None = None
    envelope_phases: int = ranged(8, 1, 360)
    rate_steps: int = ranged(12, 1, 1000)
    latency_samples: int = ranged(1, 1, 1000)
    open_loop: bool = True

    def __post_init__(self):
        validate(self)          # types, ranges (options.ranged metadata)
        if not isinstance(self.simulation, sim.SimulationOptions):
            raise ParameterError(received("simulation", type(self.simulation).__name__,
                                          "a SimulationOptions"))
        if self.envelope is not None and not isinstance(self.envelope, Mapping):
            raise ParameterError(received("envelope", self.envelope,
                                          "a table {state extra = upper bound}"))
        if self.waypoints_m is not None:
            try:
                w = np.asarray(self.waypoints_m, float)
            except (TypeError, ValueError):
                w = np.zeros((0, 0))
            if w.ndim != 2 or w.shape[0] < 1 or w.shape[1] != 2 or not np.isfinite(w).all():
                raise ParameterError(received("waypoints_m", self.waypoints_m,
                                              "one or more finite (x, y) pairs in m"))
            if self.simulation.scenario not in refs.SCENARIOS:
                raise ParameterError(received("waypoints_m", "with a CSV scenario",
                                              "waypoints or a scenario CSV, not both"))
            object.__setattr__(self, "waypoints_m", tuple(tuple(map(float, p)) for p in w))


@dataclass(frozen=True)
class ControlResult:
    """A closed-loop study: every estimator in the loop, the open loop beside it.

    Attributes
    ----------
    runs : dict str -> list of ClosedLoopRun
        Per estimator, one per seed.
    metrics : dict
        JSON-ready metrics (lengths in mm): per estimator and seed, and ``open_loop``.
    guidance : Guidance
    waypoints : ndarray, shape (W, 2) or None
        m.
    open_loop : SimulationResult or None
    envelope : dict
        The bounds the commanded rate kept.
    rate_range : (float, float) or None
        The rate coordinate's range, rad/s.
    config : dict
        Everything needed to repeat the run (JSON-ready).
    timing_s : float
    """

    runs: dict
    metrics: dict
    guidance: Guidance
    waypoints: np.ndarray | None
    open_loop: object | None
    envelope: dict
    rate_range: tuple[float, float] | None
    config: dict
    timing_s: float = math.nan

    @property
    def problems(self) -> list[str]:
        """One sentence per failure: the plant left the workspace, a commanded rate
        outside its range or the envelope, a waypoint not reached. Empty when none."""
        out = []
        for name, per in self.metrics["closed_loop"].items():
            for m in per:
                s = m["seed"]
                if m["left_workspace_s"] is not None:
                    out.append(f"{name} in the loop (seed {s}): the plant left the workspace "
                               f"at t = {m['left_workspace_s']:.3g} s")
                if not m["command"]["rate_in_range"]:
                    out.append(f"{name} in the loop (seed {s}): a commanded rate outside "
                               "the rate's range")
                if not m["command"]["envelope_kept_at_estimate"]:
                    out.append(f"{name} in the loop (seed {s}): a command outside the "
                               f"envelope {self.envelope} at the estimate")
                for i, w in enumerate(m.get("waypoints") or []):
                    if w["reached_s"] is None:
                        out.append(f"{name} in the loop (seed {s}): waypoint {i + 1} "
                                   f"({w['at_mm'][0]:.3g}, {w['at_mm'][1]:.3g}) mm not "
                                   f"reached within {self.config['reach_tolerance_mm']:g} mm "
                                   f"(closest {w['closest_mm']:.3g} mm)")
        return out

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_json(self) -> dict:
        return jsonable({"config": self.config, "problems": self.problems, **self.metrics})


# =========================================================================== the study
def _target(model: Model, options: ControlOptions, sopt: sim.SimulationOptions
            ) -> tuple[Guidance, np.ndarray | None, Reference]:
    """(guidance, waypoints (W, 2) m or None, the open-loop reference along the target)."""
    o = options
    if o.waypoints_m is None:
        ref = sim.build_reference(model, sopt)
        closed = sopt.scenario in refs.SCENARIOS
        path = np.asarray(ref.path, float)
        gates = [] if closed else [len(path) - 1]
        return Guidance.along(path, closed, gates, o.lookahead_m, o.acceptance_m,
                              o.slow_radius_m), None, ref
    start = np.asarray(sopt.ic_m if sopt.ic_m is not None else sim.DEFAULT_IC_M, float)
    wp = np.asarray(o.waypoints_m, float)
    ws = np.asarray(model.workspace, float)[:2]
    for i, p in enumerate(np.vstack([start, wp])):
        if ((p < ws[:, 0]) | (p > ws[:, 1])).any():
            raise ParameterError(received(
                "waypoint" if i else "start", f"({p[0] * 1e3:.3g}, {p[1] * 1e3:.3g}) mm",
                f"inside the workspace x in [{ws[0, 0] * 1e3:g}, {ws[0, 1] * 1e3:g}] mm, "
                f"y in [{ws[1, 0] * 1e3:g}, {ws[1, 1] * 1e3:g}] mm"))
    path = np.vstack([start, wp])
    t = np.arange(max(int(round(sopt.duration_s * sopt.actuation_rate_hz)), 2)) \
        / sopt.actuation_rate_hz
    ref = follow_path(model, "waypoints", path, t, closed=False, frequency=sopt.frequency_hz,
                      lookahead=sopt.lookahead_m)
    return Guidance.along(path, False, list(range(1, len(path))), o.lookahead_m,
                          o.acceptance_m, o.slow_radius_m), wp, ref


def _distances(x: np.ndarray, guidance: Guidance, waypoints: np.ndarray | None,
               t: np.ndarray, tol: float) -> dict:
    """Distance of the true path from the target (mm), the waypoints' reach times."""
    d = path_distance(x[:, :2], guidance.path)
    out = {"path_distance_mm": {"mean": float(d.mean() * 1e3),
                                "p95": float(np.percentile(d, 95) * 1e3),
                                "max": float(d.max() * 1e3)},
           "final_path_distance_mm": float(path_distance(x[-1:, :2], guidance.path)[0] * 1e3)}
    if waypoints is not None:
        rows, k0 = [], 0
        for w in waypoints:
            dw = np.hypot(*(x[:, :2] - w[None, :]).T)
            hit = np.flatnonzero(dw[k0:] <= tol)
            reached = None if hit.size == 0 else float(t[k0 + hit[0]])
            rows.append({"at_mm": (w * 1e3).tolist(), "reached_s": reached,
                         "closest_mm": float(dw[k0:].min() * 1e3) if k0 < len(dw) else None})
            k0 = k0 + int(hit[0]) if hit.size else len(dw)
        out["waypoints"] = rows
        out["final_error_mm"] = float(np.hypot(*(x[-1, :2] - waypoints[-1])) * 1e3)
    return out


def _run_metrics(r: ClosedLoopRun, guidance: Guidance, waypoints, options: ControlOptions,
                 sopt: sim.SimulationOptions, model: Model, law: GuidanceLaw) -> dict:
    est = mt.error_metrics(r.x, r.xhat, sopt.sensing_rate_hz, sopt.metric_options,
                            model.workspace)
    m = {"seed": r.seed, "left_workspace_s": r.left_workspace_s,
         **_distances(r.x, guidance, waypoints, r.t, options.reach_tolerance_m),
         "estimation": est.to_json()}
    cmd = {"heading_rad": {"min": float(np.nanmin(r.heading)),
                           "max": float(np.nanmax(r.heading))}}
    rr = law.rate_range
    if r.rate is not None:
        cmd["rate_rad_s"] = {"min": float(np.nanmin(r.rate)), "max": float(np.nanmax(r.rate)),
                             "mean": float(np.nanmean(r.rate))}
        cmd["rate_in_range"] = bool(rr is None or (
            (r.rate >= rr[0] - 1e-9).all() and (r.rate <= rr[1] + 1e-9).all()))
    else:
        cmd["rate_in_range"] = True
    env = law.envelope
    cmd["envelope_at_estimate_max"] = {k: float(np.nanmax(r.envelope_at_estimate[:, i]))
                                       for i, k in enumerate(env)}
    cmd["envelope_at_truth_max"] = {k: float(np.nanmax(r.envelope_at_truth[:, i]))
                                    for i, k in enumerate(env)}
    cmd["envelope_kept_at_estimate"] = bool(all(
        (r.envelope_at_estimate[:, i] <= b + 1e-12).all() for i, b in enumerate(env.values())))
    m["command"] = cmd
    return m


def run(model: Model, gain: Gain | None = None, options: ControlOptions = ControlOptions(),
        *, progress: bool = False) -> ControlResult:
    """One closed-loop study as ``workbench control`` runs it (without writing).

    Every estimator of ``options.simulation.estimators`` is put in the loop in turn, on
    every seed; with ``options.open_loop`` the open-loop feed-forward along the nominal
    reference of the same target runs on the same seeds (``simulation.simulate``).

    Parameters
    ----------
    model : Model
        The observer's (and controller's) model; restricted to the gain's outputs.
    gain : Gain, optional
        The observer gain; default the least-squares gain at
        ``options.simulation.gain_rate_per_s``.
    options : ControlOptions
    progress : bool
        A progress line on stderr.

    Returns
    -------
    ControlResult
    """
    t0 = time.perf_counter()
    if is_augmented(model):
        raise ParameterError(received("model", model.name, "a model without augmented "
                                      "parameter states (closed-loop control of an augmented "
                                      "model is not implemented)"))
    sopt = options.simulation.for_model(model)
    if gain is None:
        gain = pinv_gain(model, sopt.gain_rate_per_s)
    model = check_gain(model, gain)
    check_scenario(model)
    guidance, waypoints, ref = _target(model, options, sopt)
    x0 = ref.xbar[0]
    if sopt.xhat0_m is None:
        xhat0, rule = sim.default_xhat0(model, gain, x0)
    else:
        xhat0, rule = planar_state(model, sopt.xhat0_m)[0], "given (xhat0_m)"
    if options.envelope is not None:
        env_src, env = "options", options.envelope
    else:
        scen = gain.info.get("scenarios") if isinstance(gain.info, Mapping) else None
        env = (scen or {}).get("envelope") or {}
        env_src = "the gain's certified envelope" if env else "none"
    env = check_envelope(model, env)
    fs, fa = sopt.sensing_rate_hz, sopt.actuation_rate_hz
    S = int(math.ceil(fa / fs)) + 1
    est = build_estimators(model, gain, 1.0 / fs, S, sopt.estimator_options)
    thp = pl.perturbed_theta(model, sopt.delta, sopt.delta_params_for(model))
    runs: dict[str, list[ClosedLoopRun]] = {}
    metrics: dict[str, list[dict]] = {}
    law = None
    for name in sopt.estimators:
        runs[name], metrics[name] = [], []
        for seed in sopt.seed_list:
            law = GuidanceLaw(model, guidance, sopt.frequency_hz, env,
                              options.envelope_phases, options.rate_steps)
            bar = None
            if progress:
                def bar(f, name=name, seed=seed):
                    print(f"\rcontrol: {name} seed {seed} {f * 100:3.0f} %", end="",
                          file=sys.stderr, flush=True)
            r = closed_loop(model, est, name, x0=x0, xhat0=xhat0,
                            duration_s=len(ref.t) / fa, sensing_rate_hz=fs,
                            actuation_rate_hz=fa, sensors=sopt.sensors, seed=seed,
                            theta_plant=thp, law=law, latency=options.latency_samples,
                            progress=bar)
            runs[name].append(r)
            metrics[name].append(_run_metrics(r, guidance, waypoints, options, sopt, model, law))
    if progress:
        print("\r", end="", file=sys.stderr)
    open_loop, open_metrics = None, None
    if options.open_loop:
        open_loop = sim.simulate(
            model, ref, gain, x0=x0, xhat0=xhat0, estimators=sopt.estimators,
            seeds=sopt.seed_list, delta=sopt.delta, delta_params=sopt.delta_params_for(model),
            sensors=sopt.sensors, sensing_rate=fs, options=sopt.estimator_options,
            metric_options=sopt.metric_options)
        p = open_loop.plant
        open_metrics = {
            "left_workspace": p.left_workspace,
            "mean_deviation_from_reference_mm": float(np.linalg.norm(
                p.x[:, :2] - p.xbar[:, :2], axis=1).mean() * 1e3),
            **_distances(p.x, guidance, waypoints, p.t, options.reach_tolerance_m),
            "estimation_mae_mm": {n: [m.mae * 1e3 for m in ms]
                                  for n, ms in open_loop.metrics.items()}}
    rr = None if law is None or law.rate_range is None else tuple(map(float, law.rate_range))
    config = {
        "model": model.identity, "target": "waypoints" if waypoints is not None
        else sopt.scenario, "closed_path": guidance.closed,
        "waypoints_mm": None if waypoints is None else (waypoints * 1e3).tolist(),
        "x0_mm": (np.asarray(x0) * 1e3).tolist(), "xhat0_mm": (xhat0 * 1e3).tolist(),
        "xhat0_rule": rule, "duration_s": len(ref.t) / fa, "sensing_rate_hz": fs,
        "actuation_rate_hz": fa, "frequency_hz": sopt.frequency_hz,
        "delta": sopt.delta, "delta_params": sopt.delta_params_for(model),
        "seeds": list(sopt.seed_list), "estimators": list(sopt.estimators),
        "noise_std_T": sopt.noise_std_T, "quantum_T": sopt.quantum_T,
        "saturation_T": sopt.saturation_T,
        "gain": {"kind": gain.kind, "alpha": gain.alpha, "source": gain.source},
        "lookahead_mm": options.lookahead_m * 1e3,
        "acceptance_mm": options.acceptance_m * 1e3,
        "reach_tolerance_mm": options.reach_tolerance_m * 1e3,
        "slow_radius_mm": options.slow_radius_m * 1e3,
        "latency_samples": options.latency_samples,
        "envelope": env, "envelope_source": env_src,
        "envelope_phases": options.envelope_phases, "rate_steps": options.rate_steps,
        "rate_range_rad_s": rr,
        "roles": {s.name: s.role for s in model.scenario},
    }
    result_metrics = {"closed_loop": metrics, "open_loop": open_metrics}
    return ControlResult(runs, result_metrics, guidance, waypoints, open_loop, env, rr,
                         config, timing_s=time.perf_counter() - t0)

