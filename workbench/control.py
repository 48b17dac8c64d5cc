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
``simulation.simulate_plant`` + ``simulation.measure``; tests/test_control.py checks it).
The estimators are the step functions of :mod:`workbench.estimators`, one per run.

Names imported from other modules (for the lead's re-pointing after the split):
``workbench.simulation``: SimulationOptions, SensorModel, DEFAULT_IC_M, PLANT_MARGIN,
SCENARIOS, build_reference, default_xhat0, departure, error_metrics, perturbed_theta,
saturation_mask, simulate; ``workbench.estimators``: EstimatorSet,
build_estimators; ``workbench.references``: Reference, check_scenario, follow_path,
path_distance, planar_state, rate_index; ``workbench.gainlaws``: Gain, check_gain, pinv_gain;
``workbench.model``: Model; ``workbench.sampling``: check_envelope;
``workbench.augment``: is_augmented.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from . import simulation as sim
from .augment import is_augmented
from .compiled import batch
from .errors import ModelError, ParameterError, received
from .estimators import EstimatorSet, build_estimators
from .gainlaws import Gain, check_gain, pinv_gain
from .io import jsonable
from .model import Model
from .options import check_ranges, ranged
from .references import (
    Reference,
    check_scenario,
    follow_path,
    path_distance,
    planar_state,
    rate_index,
)
from .sampling import check_envelope

__all__ = ["ControlOptions", "ControlResult", "ClosedLoopRun", "Guidance", "closed_loop",
           "run"]

#: Spacing of the resampled target path the projection searches, m.
PATH_STEP_M = 25e-6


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
        check_ranges(self)
        if not isinstance(self.simulation, sim.SimulationOptions):
            raise ParameterError(received("simulation", type(self.simulation).__name__,
                                          "a SimulationOptions"))
        for key in ("envelope_phases", "rate_steps", "latency_samples"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ParameterError(received(key, v, "an integer"))
        if not isinstance(self.open_loop, bool):
            raise ParameterError(received("open_loop", self.open_loop, "true or false"))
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
            if self.simulation.scenario not in sim.SCENARIOS:
                raise ParameterError(received("waypoints_m", "with a CSV scenario",
                                              "waypoints or a scenario CSV, not both"))
            object.__setattr__(self, "waypoints_m", tuple(tuple(map(float, p)) for p in w))


# =========================================================================== the guidance law
@dataclass(frozen=True)
class Guidance:
    """The look-ahead guidance along a polyline, in numpy (one call per sensing instant).

    Attributes
    ----------
    path : ndarray, shape (M, 2)
        The target polyline, m (closed: first point = last).
    closed : bool
        A loop (traversed again and again) or open (the aim stops at its end).
    gates : ndarray, shape (W,)
        Arc lengths of the waypoints along ``path``, m (empty for a path: only its end
        for an open one).
    lookahead, acceptance, slow_radius : float
        m (see :class:`ControlOptions`).
    """

    path: np.ndarray
    closed: bool
    gates: np.ndarray
    lookahead: float
    acceptance: float
    slow_radius: float
    dense: np.ndarray = field(repr=False, default=None)
    dense_s: np.ndarray = field(repr=False, default=None)

    @classmethod
    def along(cls, path, closed: bool, waypoint_index: Sequence[int], lookahead: float,
              acceptance: float, slow_radius: float) -> Guidance:
        """The guidance along ``path`` (M, 2) m, with waypoints at the vertices
        ``waypoint_index``."""
        p = np.asarray(path, float)[:, :2]
        keep = np.concatenate([[True], np.hypot(*np.diff(p, axis=0).T) > 1e-12])
        idx = np.cumsum(keep) - 1
        p = p[keep]
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
        if s[-1] <= 0:
            raise ParameterError(received("target path", "of zero length",
                                          "a path or waypoints away from the start"))
        n = max(int(math.ceil(s[-1] / PATH_STEP_M)), 2)
        ds = np.linspace(0.0, s[-1], n + 1)
        dense = np.column_stack([np.interp(ds, s, p[:, 0]), np.interp(ds, s, p[:, 1])])
        gates = np.array([s[idx[i]] for i in waypoint_index], float)
        return cls(p, bool(closed), gates, float(lookahead), float(acceptance),
                   float(slow_radius), dense, ds)

    @property
    def length(self) -> float:
        """Arc length of the path, m."""
        return float(self.dense_s[-1])

    def point(self, sigma: float) -> np.ndarray:
        """The path point at arc length ``sigma`` (wrapped on a loop, clamped on an open
        path), m."""
        L = self.length
        q = sigma % L if self.closed else min(max(sigma, 0.0), L)
        return np.array([np.interp(q, self.dense_s, self.dense[:, 0]),
                         np.interp(q, self.dense_s, self.dense[:, 1])])

    def project(self, xy: np.ndarray, sigma: float) -> float:
        """Arc length of the path point nearest ``xy`` within [σ − Δ, σ + 3Δ + 2 mm] (Δ the
        look-ahead): progress along the path, never a jump across it, m."""
        lo, hi = sigma - self.lookahead, sigma + 3 * self.lookahead + 2e-3
        L, step = self.length, self.dense_s[1]
        if not self.closed:
            lo, hi = max(lo, 0.0), min(hi, L)
        q = np.arange(math.floor(lo / step), math.ceil(hi / step) + 1) * step
        qq = q % L if self.closed else np.clip(q, 0.0, L)
        i = np.rint(qq / step).astype(int).clip(0, len(self.dense) - 1)
        d = self.dense[i] - xy[None, :2]
        return float(q[int(np.argmin(np.einsum("ij,ij->i", d, d)))])

    def aim(self, xy: np.ndarray, state: tuple[float, int]) -> tuple[float, float, tuple]:
        """One guidance step from the estimate ``xy`` (2,) m.

        Parameters
        ----------
        state : (sigma, gate)
            Arc length of the last projection, m, and the index of the next waypoint
            not yet passed.

        Returns
        -------
        heading : float
            Direction from ``xy`` to the aim point, rad.
        to_go : float
            Distance left to the final target (inf on a loop), m: sets the slow-down.
        state : (sigma, gate)
        """
        sigma, gate = state
        while gate < len(self.gates) and \
                np.hypot(*(xy[:2] - self.point(self.gates[gate]))) <= self.acceptance:
            gate += 1
        if gate >= len(self.gates) and len(self.gates):       # past the last: hold there
            target = self.point(self.gates[-1])
            d = target - xy[:2]
            return math.atan2(d[1], d[0]), float(np.hypot(*d)), (sigma, gate)
        sigma = self.project(xy, sigma)
        cap = self.gates[gate] if gate < len(self.gates) else math.inf
        if len(self.gates):
            to_go = float(np.hypot(*(xy[:2] - self.point(self.gates[-1])))) \
                if gate == len(self.gates) - 1 else math.inf
        else:
            to_go = math.inf
        if cap - sigma <= self.lookahead:                  # the waypoint is near: aim at it
            d = self.point(cap) - xy[:2]
            return math.atan2(d[1], d[0]), to_go, (sigma, gate)
        # line of sight along the path: the tangent at the projection, turned toward the
        # path by atan(e / Δ) with e the signed cross-track error (positive to the left)
        eps = min(self.lookahead / 4, self.length / 100)
        tan = self.point(sigma + eps) - self.point(sigma - eps)
        tan = tan / max(np.hypot(*tan), 1e-15)
        off = xy[:2] - self.point(sigma)
        e = tan[0] * off[1] - tan[1] * off[0]
        return math.atan2(tan[1], tan[0]) + math.atan2(-e, self.lookahead), to_go, (sigma, gate)


# =========================================================================== result
@dataclass(frozen=True)
class ClosedLoopRun:
    """One closed loop: one estimator, one seed (SI: m, s, rad, rad/s).

    Attributes
    ----------
    estimator : str
    seed : int
    t : ndarray, shape (K,)
        Sensing instants, s.
    x : ndarray, shape (K, n_x)
        True state, m.
    xhat : ndarray, shape (K, n_x)
        The estimator's estimate at t_k (the observer's before z_k, the EKF's and LM's
        after it, as :mod:`workbench.simulation` records them), m.
    heading : ndarray, shape (K,)
        Commanded heading computed at t_k, rad.
    rate : ndarray, shape (K,) or None
        Commanded rotation rate computed at t_k, rad/s (None: the model has none).
    envelope_at_estimate : ndarray, shape (K, n_env)
        Each envelope extra at x̂ under the command (worst over the phases sampled).
    envelope_at_truth : ndarray, shape (K, n_env)
        The same at the true state, the phase in force.
    left_workspace_s : float or None
        When the plant left the workspace (the run stops there), s.
    """

    estimator: str
    seed: int
    t: np.ndarray
    x: np.ndarray
    xhat: np.ndarray
    heading: np.ndarray
    rate: np.ndarray | None
    envelope_at_estimate: np.ndarray
    envelope_at_truth: np.ndarray
    left_workspace_s: float | None = None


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


# =========================================================================== the loop
def _envelope_function(model: Model, env: Mapping[str, float], n: int) -> ca.Function | None:
    """(x, R (n_r, n), θ) -> each extra minus its bound at U(x, R[:, i], θ), (n_env, n)."""
    if not env:
        return None
    x, r, th = model.x, ca.SX.sym("r", model.U.size1_in(1)), model.theta
    u = model.U(x, r, th)
    one = ca.Function("env1", [x, r, th],
                      [ca.vertcat(*[model.extras[k](x, u, th) - b for k, b in env.items()])])
    R = ca.SX.sym("R", r.shape[0], n)
    out = one.map(n)(ca.repmat(x, 1, n), R, ca.repmat(th, 1, n))
    return ca.Function("envelope_excess", [x, R, th], [out])


class FastFunction:
    """A CasADi function called at one sample straight on numpy arrays, compiled.

    The inputs are packed into one vector and the outputs into another, and the compiled
    library is called through :func:`workbench.compiled.batch` at n = 1: a closed loop
    calls its functions once per sample, where CasADi's own argument conversions cost
    several times the compiled evaluation. Falls back to the function itself (the same
    values) when nothing can be compiled.
    """

    def __init__(self, fn: ca.Function):
        ins = fn.sx_in() if fn.is_a("SXFunction") else fn.mx_in()
        outs = fn.call(ins)
        self.shapes = [(fn.size1_out(i), fn.size2_out(i)) for i in range(fn.n_out())]
        self.in_sizes = [fn.numel_in(i) for i in range(fn.n_in())]
        packed = ca.Function(f"{fn.name()}_packed", [ca.vertcat(*[ca.vec(i) for i in ins])],
                             [ca.vertcat(*[ca.vec(ca.densify(o)) for o in outs])])
        self.fn = fn
        self.batch = batch(packed)
        self.vec = np.zeros(sum(self.in_sizes))
        self.cut = np.cumsum([0] + [r * c for r, c in self.shapes])

    def __call__(self, *args) -> list[np.ndarray]:
        """The outputs as arrays of their shapes."""
        if self.batch is None:
            res = self.fn(*args)
            res = res if isinstance(res, list | tuple) else [res]
            return [np.array(r, float).reshape(sh) for r, sh in zip(res, self.shapes,
                                                                     strict=True)]
        i = 0
        for a, sz in zip(args, self.in_sizes, strict=True):
            self.vec[i:i + sz] = np.ravel(a, order="F")
            i += sz
        out = self.batch(1, self.vec)[0].ravel()
        return [out[a:b].reshape(sh, order="F") for a, b, sh in
                zip(self.cut[:-1], self.cut[1:], self.shapes, strict=True)]


def _period_function(model: Model, sensors: sim.SensorModel, S: int, m: int | None = None
                     ) -> ca.Function:
    """One sensing period of the plant, in one call.

    Inputs (x_j, up_j, uo_j, new_j, XC (n_x, S), R (n_r, S), tau, θ_plant, θ_obs): the plant
    state at tick j (the one in force at t_k), that tick's stored inputs, whether they are
    to be computed now instead (1/0), the command points and scenario coordinates of the
    ticks j .. j+S-1 and t_k − j T_a. Outputs: the state at t_k (the partial midpoint step
    from tick j), the noiseless reading and what the estimator subtracts there
    (:func:`_sensor_function`), the plant's and the estimators' inputs of the S ticks
    (U(x_c, r, θ_plant), U(x_c, r, θ_obs); column 0 the stored ones unless ``new_j``), and
    the plant state after each of those ticks (whole midpoint steps, as
    ``simulation.simulate_plant``). Only the first ``m`` (default S) ticks are computed,
    the others repeat the m-th (segments of zero length, which nothing integrates).
    """
    m = S if m is None else m
    n, n_r = model.n_x, model.U.size1_in(1)
    xj, up0, uo0 = ca.SX.sym("x_j", n), ca.SX.sym("up_j", model.n_u), ca.SX.sym("uo_j", model.n_u)
    new = ca.SX.sym("new_j")
    XC, R = ca.SX.sym("XC", n, S), ca.SX.sym("R", n_r, S)
    tau, Ta = ca.SX.sym("tau"), ca.SX.sym("Ta")
    thp, tho = ca.SX.sym("thp", model.n_theta), ca.SX.sym("tho", model.n_theta)

    def step(x, u, dt):
        return x + dt * model.f(x + dt / 2 * model.f(x, u, thp), u, thp)

    Up = [model.U(XC[:, i], R[:, i], thp) for i in range(m)]
    Uo = [model.U(XC[:, i], R[:, i], tho) for i in range(m)]
    Up[0] = ca.if_else(new, Up[0], up0)
    Uo[0] = ca.if_else(new, Uo[0], uo0)
    xs = [step(xj, Up[0], Ta)]
    for i in range(1, m):
        xs.append(step(xs[-1], Up[i], Ta))
    Up, Uo, xs = (v + [v[-1]] * (S - m) for v in (Up, Uo, xs))
    xk = step(xj, Up[0], tau)
    y, b = _sensor_function(model, sensors)(xk, Up[0], thp)
    return ca.Function("control_period", [xj, up0, uo0, new, XC, R, tau, Ta, thp, tho],
                       [xk, y, b, ca.horzcat(*Up), ca.horzcat(*Uo), ca.horzcat(*xs)])


def _sensor_function(model: Model, sensors: sim.SensorModel) -> ca.Function:
    """(x, u_plant, θ_plant) -> (noiseless reading, what the estimator subtracts), T:
    the open-loop plant's measurement model at one instant."""
    x = model.x
    up, thp = ca.SX.sym("up", model.n_u), ca.SX.sym("thp", model.n_theta)
    sel = list(model.output_index)
    if sensors.plant_output is None:
        y = model.h(x, up, thp)
    else:
        fn = model.extras.get(sensors.plant_output)
        if fn is None or fn.n_in() != 3 or fn.size_out(0) != (len(model.all_outputs), 1):
            raise ParameterError(received("plant_output", sensors.plant_output,
                                          "a model extra (x, u, theta) -> all outputs"))
        y = fn(x, up, thp)[sel]
    comp = {"x": 0, "y": 1, "z": 2}

    def layout(v):
        return ca.DM([v[comp[s.component]] if s.component in comp else 0.0
                      for s in model.outputs])

    earth = layout(sensors.earth_field)
    cal = earth + layout(sensors.earth_calibration_error)
    amap = sensors.actuator_extra(model)
    if amap is not None:
        if amap not in model.extras:
            raise ModelError(received("actuator map", amap,
                                      f"a function among the model extras {list(model.extras)}"))
        b_true = model.extras[amap](up, thp)[sel]
    else:
        b_true = ca.DM.zeros(model.n_y)
    # what the estimator subtracts: its map, (1 + map_error) times the actuator's field,
    # and its Earth calibration (simulation.simulate_plant's b_sub)
    return ca.Function("sense", [x, up, thp],
                       [y + b_true + earth, (1 + sensors.map_error) * b_true + cal])



class GuidanceLaw:
    """The control law: estimate -> scenario coordinates by role (one call per sample).

    Holds the guidance's state (σ, the next waypoint) between calls; one per closed loop.

    Parameters
    ----------
    model : Model
    guidance : Guidance
    frequency_hz : float
        Nominal actuator rotation |Ω|/2π, Hz: the rate coordinate's wanted value and,
        without one, the phase's advance.
    envelope : dict
        ``{state extra: upper bound}`` kept at x̂ (may be empty).
    phases, rate_steps : int
        See :class:`ControlOptions`.
    """

    def __init__(self, model: Model, guidance: Guidance, frequency_hz: float,
                 envelope: Mapping[str, float], phases: int = 8, rate_steps: int = 12):
        self.model, self.guidance = model, guidance
        self.frequency_hz = float(frequency_hz)
        self.ih, self.ip = check_scenario(model)
        self.ir = rate_index(model)
        self.n_r = len(model.scenario)
        self.rate_range = None if self.ir is None else model.scenario[self.ir].range
        self.envelope = dict(envelope)
        self.bounds = np.array(list(self.envelope.values()), float)
        self.phases = np.linspace(0, 2 * np.pi, int(phases), endpoint=False) \
            if self.ip is not None else np.zeros(1)
        self.n_cand = int(rate_steps) if self.ir is not None else 1
        fn = _envelope_function(model, self.envelope, self.n_cand * len(self.phases))
        self.env_fn = None if fn is None else FastFunction(fn)
        # the wanted rate alone first: the envelope rarely binds, all candidates only then
        fn1 = _envelope_function(model, self.envelope, len(self.phases))
        self.env_fn1 = None if fn1 is None else FastFunction(fn1)
        self.theta = model.theta_nominal
        self.state = (0.0, 0)

    def wanted_rate(self, to_go: float) -> float:
        """The nominal rate, slowed within the slow-down radius, in the range, rad/s."""
        w = 2 * math.pi * self.frequency_hz
        lo, hi = self.rate_range if self.rate_range is not None else (0.0, math.inf)
        g = self.guidance
        if g.slow_radius > 0 and to_go < g.slow_radius:
            w = lo + (w - lo) * to_go / g.slow_radius
        return float(min(max(w, lo), hi))

    def __call__(self, xhat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scenario coordinates r (n_r,) (phase 0: the loop advances it) and the envelope
        extras at x̂ under them (worst over the phases sampled), (n_env,)."""
        heading, to_go, self.state = self.guidance.aim(np.asarray(xhat, float), self.state)
        r = np.zeros(self.n_r)
        r[self.ih] = heading
        cands = np.zeros(1)
        if self.ir is not None:
            w = self.wanted_rate(to_go)
            lo = self.rate_range[0] if self.rate_range is not None else 0.0
            cands = np.linspace(w, min(lo, w), self.n_cand) if self.n_cand > 1 else np.array([w])
        if self.env_fn is None:
            if self.ir is not None:
                r[self.ir] = cands[0]
            return r, np.zeros(0)
        P = len(self.phases)
        ex = None
        for fn, cc in ((self.env_fn1, cands[:1]), (self.env_fn, cands)):
            R = np.zeros((self.n_r, len(cc) * P))
            R[self.ih] = heading
            if self.ip is not None:
                R[self.ip] = np.tile(self.phases, len(cc))
            if self.ir is not None:
                R[self.ir] = np.repeat(cc, P)
            ex = fn(np.asarray(xhat, float), R, self.theta)[0].reshape(
                len(self.bounds), len(cc), P).max(axis=2)              # (n_env, C)
            if (ex[:, 0] <= 0).all() or len(cands) == 1:
                break
        ok = np.flatnonzero((ex <= 0).all(axis=0))
        i = int(ok[0]) if ok.size else len(cands) - 1
        if self.ir is not None:
            r[self.ir] = cands[i]
        return r, ex[:, i] + self.bounds


def closed_loop(model: Model, estimators: EstimatorSet, estimator: str, *, x0,
                xhat0, duration_s: float, sensing_rate_hz: float, actuation_rate_hz: float,
                sensors: sim.SensorModel, seed: int, theta_plant: np.ndarray,
                law: GuidanceLaw | None = None, replay: Reference | None = None,
                latency: int = 1, progress: Callable[[float], None] | None = None
                ) -> ClosedLoopRun:
    """Plant -> sensors -> estimator -> law -> U at the estimate -> plant, one sample at a time.

    The plant is stepped tick by tick at the actuation rate with the midpoint step and
    sampled at the sensing instants by a partial step from the last tick, its readings
    get the seed's noise (the draws of ``simulation.readings``), the quantum and the
    saturation mask, and the estimator (``estimators``: the observer (13), ``"ekf"`` or
    ``"lm"``) takes z_k. ``law`` turns the estimate after z_k into the command that
    takes effect ``latency`` sensing periods later; each actuation tick evaluates the
    feed-forward at the command's x̂ with the command's coordinates and the phase
    advanced at the rate in force.

    Parameters
    ----------
    model : Model
        The observer's model (restricted to the gain's outputs).
    estimators : EstimatorSet
        Built for the sensing period and ``S = ceil(T_s f_a) + 1`` segments.
    x0, xhat0 : (n_x,) m
        True initial state and initial estimate.
    law : GuidanceLaw, optional
        The controller (closed loop).
    replay : Reference, optional
        Instead, drive the plant with the reference's own x̄ and r at every tick: the
        open loop, in which this function reproduces ``simulation.simulate_plant`` and
        ``simulation.measure`` (tests/test_control.py).
    progress : callable, optional
        Called with the fraction done, now and then.

    Returns
    -------
    ClosedLoopRun
        The estimate recorded at t_k as :mod:`workbench.simulation` records it (the
        observer's before z_k, the EKF's posterior and the LM's solution after it).
    """
    if (law is None) == (replay is None):
        raise ParameterError(received("closed_loop", "law and replay",
                                      "exactly one of a law or a reference to replay"))
    fs, fa = float(sensing_rate_hz), float(actuation_rate_hz)
    Ts, Ta = 1.0 / fs, 1.0 / fa
    N = max(int(round(duration_s * fa)), 2) if replay is None else len(replay.t)
    K = int(math.floor(N * Ta * fs - 1e-9)) + 1
    S, est = estimators.n_seg, estimators
    n, n_r = model.n_x, len(model.scenario)
    tho = model.theta_nominal
    thp = np.asarray(theta_plant, float)
    ih, ip = check_scenario(model)
    ir = rate_index(model)
    # compiled once per machine (workbench.compiled: the same values as the interpreter)
    periods: dict[int, FastFunction] = {}       # by the number of ticks in the period
    noise = np.random.default_rng(seed).standard_normal((K, model.n_y))  # sim.readings' draws
    # per tick: computed once, by the period it falls in, with the command in force then
    Up, Uo = np.zeros((N + S, model.n_u)), np.zeros((N + S, model.n_u))
    XC, RT = np.zeros((N + S, n)), np.zeros((N + S, n_r))
    XT = np.zeros((N + S + 1, n))                     # plant state at each tick
    XT[0] = np.asarray(x0, float)
    done = np.zeros(N + S, bool)
    free_rate = 2 * math.pi * (law.frequency_hz if law is not None else 0.0)
    cmd = [np.asarray(xhat0, float).copy(), None]           # (x̂ of the command, r)
    env_names = [] if law is None else list(law.envelope)
    if law is not None:
        cmd[1] = law(cmd[0])[0]
    pending: dict[int, list] = {}
    X, XH = np.full((K, n), np.nan), np.full((K, n), np.nan)
    head = np.full(K, np.nan)
    rate = np.full(K, np.nan) if ir is not None else None
    env_est = np.full((K, len(env_names)), np.nan)
    env_true = np.full((K, len(env_names)), np.nan)
    J = np.zeros(K, int)                              # the tick in force at each sample
    var = sensors.noise_std ** 2 + sensors.quantum ** 2 / 12
    if estimator == "observer":
        s_est = np.asarray(xhat0, float).copy()
        obs = FastFunction(est.observer)
    elif estimator == "ekf":
        P0 = (est.options.ekf_p0_std ** 2) * np.eye(n).ravel(order="F")
        s_est = np.concatenate([xhat0, P0])
        ekf = FastFunction(est.ekf_factory(float(max(var, 1e-18))))
    elif estimator == "lm":
        s_est = np.append(np.asarray(xhat0, float), est.options.lm_lambda0)
        lm = FastFunction(est.lm)
    else:
        raise ParameterError(received("estimator", estimator, "observer, ekf or lm"))
    ws = np.asarray(model.workspace, float)
    wd = ws[:, 1] - ws[:, 0]
    lo_ws, hi_ws = ws[:, 0] - sim.PLANT_MARGIN * wd, ws[:, 1] + sim.PLANT_MARGIN * wd
    left, k_end = None, K
    cols = np.arange(S)
    for k in range(K):
        if k in pending:
            cmd = pending.pop(k)
        t = k * Ts
        j = min(int(math.floor(t * fa + 1e-9)), N - 1)
        ticks = j + cols
        # the command points and coordinates of ticks j .. j+S-1 not yet computed
        if replay is not None:
            jj = np.minimum(ticks, N - 1)
            xcm, rm = replay.xbar[jj], replay.r[jj]
        else:
            xcm = np.repeat(cmd[0][None, :], S, axis=0)
            rm = np.repeat(np.asarray(cmd[1], float)[None, :], S, axis=0)
            if ip is not None:
                prev = RT[j - 1] if j > 0 else None
                for i, jt in enumerate(ticks):
                    if done[jt]:
                        rm[i], prev = RT[jt], RT[jt]
                        continue
                    rm[i, ip] = 0.0 if jt == 0 else prev[ip] + Ta * (
                        prev[ir] if ir is not None else free_rate)
                    prev = rm[i]
            for i, jt in enumerate(ticks):
                if done[jt]:
                    xcm[i] = XC[jt]
        new0 = not done[j]
        # the ZOH segments of [t_k, t_k + Ts), bounded by the ticks (simulate_plant's)
        edges = (j + np.arange(1, S)) * Ta
        lo = np.concatenate([[t], np.minimum(edges, t + Ts)])
        dts = np.clip(np.concatenate([lo[1:], [t + Ts]]) - lo, 0.0, None)
        mt = int(np.flatnonzero(dts > 0).max()) + 1   # ticks with a segment in this period
        if mt not in periods:
            periods[mt] = FastFunction(_period_function(model, sensors, S, mt))
        xk, y, b, up, uo, xs = periods[mt](XT[j], Up[j], Uo[j], float(new0), xcm.T, rm.T,
                                           t - j * Ta, Ta, thp, tho)
        x = xk.ravel()
        if not (np.isfinite(x).all() and (x >= lo_ws).all() and (x <= hi_ws).all()):
            left, k_end = t, max(k, 2)
            break
        X[k] = x
        up, uo, xs = up.T, uo.T, xs.T
        # keep the ticks of this period not computed before, and the plant states after them
        act = ticks[:mt]
        keep = ~done[act]
        idx = act[keep]
        Up[idx], Uo[idx], XC[idx], RT[idx] = (v[:mt][keep] for v in (up, uo, xcm, rm))
        done[idx] = True
        XT[j + 1:j + mt + 1] = xs[:mt]
        J[k] = j
        raw = y.ravel() + sensors.noise_std * noise[k]
        if sensors.quantum > 0:
            raw = sensors.quantum * np.round(raw / sensors.quantum)
        z = raw - b.ravel()
        z[sim.saturation_mask(raw, sensors)] = np.nan
        useg = uo.T
        if estimator == "observer":
            XH[k] = s_est
            s_est = obs(s_est, z, Uo[j], XC[j], useg, dts, tho)[0].ravel()
            latest = s_est
        elif estimator == "ekf":
            s_next, xp = ekf(s_est, z, Uo[j], useg, dts, tho)
            s_est = s_next.ravel()
            latest = XH[k] = xp.ravel()
        else:
            s_est = lm(s_est, z, Uo[j], tho)[0].ravel()
            latest = XH[k] = s_est[:n]
        if law is not None:
            xc = latest.copy() if np.isfinite(latest).all() else cmd[0]
            r, e = law(xc)
            head[k] = r[ih]
            if rate is not None:
                rate[k] = r[ir]
            env_est[k] = e
            pending[k + latency] = [xc, r]
        if progress is not None and k % 5000 == 0:
            progress(k / K)
    if env_names and k_end > 0:                      # the extras at the truth, in bulk
        u = ca.SX.sym("u", model.n_u)
        fn = ca.Function("env_true", [model.x, u, model.theta], [ca.vertcat(
            *[model.extras[name](model.x, u, model.theta) for name in env_names])])
        env_true[:k_end] = np.array(fn.map(k_end)(X[:k_end].T, Up[J[:k_end]].T, thp)).T
    sl = slice(0, k_end)
    return ClosedLoopRun(estimator, int(seed), np.arange(K)[sl] / fs, X[sl], XH[sl],
                         head[sl], None if rate is None else rate[sl], env_est[sl],
                         env_true[sl], left)


# =========================================================================== the study
def _target(model: Model, options: ControlOptions, sopt: sim.SimulationOptions
            ) -> tuple[Guidance, np.ndarray | None, Reference]:
    """(guidance, waypoints (W, 2) m or None, the open-loop reference along the target)."""
    o = options
    if o.waypoints_m is None:
        ref = sim.build_reference(model, sopt)
        closed = sopt.scenario in sim.SCENARIOS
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
    est = sim.error_metrics(r.x, r.xhat, sopt.sensing_rate_hz, sopt.metric_options,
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
    thp = sim.perturbed_theta(model, sopt.delta, sopt.delta_params_for(model))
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
