"""Simulation: plant, sensors, estimators and metrics -> :class:`SimulationResult`.

Data flow of one run (docs/simulation.md states every choice)::

    Reference (actuation rate)  --U(x̄, r, θ_plant)-->  plant ẋ = f(x, u, θ_plant)   (ZOH, RK2)
                                --U(x̄, r, θ_obs)---->  ū for the estimators
    plant state at the sensing instants --> field h + actuator map + Earth + noise,
        quantised and saturated --> the estimator subtracts its actuator map and its
        Earth calibration --> z_k --> observer (13) | EKF | Levenberg-Marquardt

The plant runs at the actuation rate (inputs held between ticks), the sensors and the
estimators at the sensing rate; both rates are options. Every kernel is one CasADi
function evaluated over the whole horizon with ``mapaccum`` (estimators) or ``map``
(measurements), so a 60 s run at 0.94 kHz takes about a second.

Nothing here knows the milli-roller: the sensor constants (quantisation step,
saturation, Earth field) and the names of the parameters that carry the modelling
error come in as arguments; the CLI supplies the milli-roller values as defaults.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import casadi as ca
import numpy as np

from .errors import ModelError, ParameterError, received
from .gainlaws import Gain, diagonal_gain, load_gain, pinv_gain  # noqa: F401  (re-export)
from .model import Model
from .sampling import map_columns

ESTIMATORS: tuple[str, ...] = ("observer", "ekf", "lm")
SCENARIOS: tuple[str, ...] = ("circle", "square", "sine")
CHUNK = 1024  # samples per map/mapaccum call: building one for a whole horizon costs more


# =========================================================================== options
@dataclass(frozen=True)
class SensorModel:
    """What the sensors add to the roller field and what the estimator subtracts.

    Attributes
    ----------
    noise_std : float
        Standard deviation of the white Gaussian noise on every output, T.
    quantum : float
        Quantisation step of the readings, T (0: none).
    saturation : float
        Readings are clipped to ±saturation, T (inf: none).
    earth_field : tuple of float
        Uniform background field (x, y, z) added at every sensor, T; mapped onto the
        outputs by their ``component`` letter.
    earth_calibration_error : tuple of float
        Error of the Earth-field calibration the estimator subtracts, T.
    map_error : float
        Relative error of the estimator's pre-calculated actuator map (the map is
        ``(1 + map_error)`` times the true actuator field), 1.
    actuator_map : str or None
        Name of the model extra ``(u, theta) -> field at every sensor`` that gives the
        actuator's field (laid out like the full output vector); None: no actuator field.
    """

    noise_std: float = 10e-6
    quantum: float = 0.0
    saturation: float = math.inf
    earth_field: tuple[float, float, float] = (0.0, 0.0, 0.0)
    earth_calibration_error: tuple[float, float, float] = (0.0, 0.0, 0.0)
    map_error: float = 0.0
    actuator_map: str | None = "b_act"

    def __post_init__(self):
        if not (math.isfinite(self.noise_std) and self.noise_std >= 0):
            raise ParameterError(received("noise", self.noise_std, "a noise std >= 0 in T"))
        if not (math.isfinite(self.quantum) and self.quantum >= 0):
            raise ParameterError(received("quantum", self.quantum, "a step >= 0 in T"))
        if not self.saturation > 0:
            raise ParameterError(received("saturation", self.saturation, "a limit > 0 in T"))
        for key in ("earth_field", "earth_calibration_error"):
            v = getattr(self, key)
            if len(v) != 3 or not all(math.isfinite(c) for c in v):
                raise ParameterError(received(key, v, "three finite numbers (x, y, z) in T"))
        if not (math.isfinite(self.map_error) and self.map_error > -1):
            raise ParameterError(received("map_error", self.map_error, "a number > -1"))


@dataclass(frozen=True)
class EstimatorOptions:
    """Discretisation and tuning of the three estimators.

    Attributes
    ----------
    integrator : {"zoh", "euler"}
        Prediction over one sensing period: ``"zoh"`` follows the actuation segments
        the period spans (one Euler step per segment with its command; the commands
        are known in advance in open loop); ``"euler"`` is one forward-Euler step with
        the command in force at the sample (what a minimal firmware does).
    ekf_velocity_std : float
        EKF process noise: std of the unmodelled velocity, m/s (Q = (σ_v T_s)² I).
    ekf_p0_std : float
        EKF initial covariance std, m.
    lm_iterations : int
        Levenberg-Marquardt iterations per sample.
    lm_lambda0 : float
        Initial LM damping (relative to diag(JᵀJ)).
    schedule : {"reference", "estimate"}
        Where the observer gain is evaluated: at the reference x̄ as in eq. (13)
        (the paper's), or at the current estimate x̂.
    """

    integrator: Literal["zoh", "euler"] = "zoh"
    ekf_velocity_std: float = 1e-3
    ekf_p0_std: float = 10e-3
    lm_iterations: int = 4
    lm_lambda0: float = 1e-2
    schedule: Literal["reference", "estimate"] = "reference"

    def __post_init__(self):
        if self.integrator not in ("zoh", "euler"):
            raise ParameterError(received("integrator", self.integrator, "'zoh' or 'euler'"))
        if self.schedule not in ("reference", "estimate"):
            raise ParameterError(received("schedule", self.schedule,
                                          "'reference' or 'estimate'"))
        if not self.ekf_velocity_std > 0 or not self.ekf_p0_std > 0:
            raise ParameterError(received("ekf stds", (self.ekf_velocity_std, self.ekf_p0_std),
                                          "positive numbers (m/s, m)"))
        if not (isinstance(self.lm_iterations, int) and self.lm_iterations >= 1):
            raise ParameterError(received("lm_iterations", self.lm_iterations, "an integer >= 1"))


@dataclass(frozen=True)
class MetricOptions:
    """Convergence: the trailing ``window`` s mean of |e| stays below ``threshold`` m.

    It must stay there for at least ``min_hold`` of the run (fraction), so that a
    wandering error that dips below the threshold just before the end does not count.
    """

    threshold: float = 1e-3
    window: float = 0.5
    min_hold: float = 0.1


# =========================================================================== reference
@dataclass(frozen=True)
class Reference:
    """A reference trajectory sampled at the actuation rate.

    Attributes
    ----------
    name : str
    t : ndarray, shape (N,)
        Actuation instants, s (uniform, from 0).
    xbar : ndarray, shape (N, n_x)
        Reference state x̄ (the feed-forward and the gain are evaluated there), m.
    r : ndarray, shape (N, n_r)
        Scenario coordinates of the feed-forward law U(x̄, r, θ).
    """

    name: str
    t: np.ndarray
    xbar: np.ndarray
    r: np.ndarray

    @property
    def rate(self) -> float:
        return 1.0 / float(self.t[1] - self.t[0])

    @property
    def duration(self) -> float:
        return float(self.t[-1] + (self.t[1] - self.t[0]))


def _check_scenario(model: Model) -> None:
    """References are planar paths in the first two states: U's scenario coordinates must
    be (in-plane heading, [further direction angles, held at 0], phase)."""
    if model.U is None:
        raise ModelError(f"model {model.name}: no feed-forward law U(x, r, theta) to drive it")
    names = [s.name for s in model.scenario]
    if model.n_x < 2 or len(names) < 2 or names[0] not in ("heading", "azimuth") \
            or names[-1] != "phase":
        raise ModelError(received(
            f"model {model.name} scenario coordinates", names,
            "(heading or azimuth, [further direction angles], phase) for the planar "
            "trajectory references"))


def scenario_r(model: Model, heading: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """Scenario coordinates (N, n_r): heading, 0 for the further direction angles, phase."""
    heading = np.asarray(heading, float).reshape(-1)
    mid = np.zeros((heading.size, len(model.scenario) - 2))
    return np.column_stack([heading, mid, np.broadcast_to(phase, heading.shape)])


def planar_state(model: Model, xy) -> np.ndarray:
    """Full states (N, n_x) from planar points (N, 2), m: further states at mid-workspace."""
    xy = np.atleast_2d(np.asarray(xy, float))
    x = np.repeat(model.workspace.mean(axis=1)[None, :], len(xy), axis=0)
    x[:, :2] = xy[:, :2]
    return x


def _path(kind: str, start: np.ndarray, centre: np.ndarray, size: float) -> np.ndarray:
    """Closed polyline (M, 2) of a built-in shape through ``start``, m."""
    toward = centre - start
    nrm = np.hypot(*toward)
    if kind == "circle":
        # radius size/2; centre on the line from the start toward the workspace centre
        rad = size / 2
        u = toward / nrm if nrm > 1e-12 else np.array([1.0, 0.0])
        c = start + rad * u
        a0 = math.atan2(*(start - c)[::-1])
        a = a0 + np.linspace(0, 2 * np.pi, 721)
        return c + rad * np.column_stack([np.cos(a), np.sin(a)])
    if kind == "square":
        # side `size`, one corner at the start, the square lying toward the centre
        sx = 1.0 if toward[0] >= 0 else -1.0
        sy = 1.0 if toward[1] >= 0 else -1.0
        c = np.array([[0, 0], [sx, 0], [sx, sy], [0, sy], [0, 0]], float)
        return start + size * c
    if kind == "sine":
        # back and forth over a span of `size` along x toward the centre,
        # amplitude size/5, wavelength size/2 (two periods each way)
        sx = 1.0 if toward[0] >= 0 else -1.0
        s = np.linspace(0, 1, 401)
        xs = start[0] + sx * size * s
        ys = start[1] + size / 5 * np.sin(2 * np.pi * 2 * s)
        fwd = np.column_stack([xs, ys])
        return np.vstack([fwd, fwd[-2::-1]])
    raise ParameterError(received("scenario", kind, f"one of {', '.join(SCENARIOS)} or a CSV"))


def nominal_speed(model: Model, x: np.ndarray, heading: float, theta=None, n: int = 64) -> float:
    """Phase-averaged speed along ``heading`` of the model under its own feed-forward, m/s."""
    _check_scenario(model)
    th = model.theta_nominal if theta is None else np.asarray(theta, float)
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = scenario_r(model, np.full(n, heading), phi).T
    X = np.tile(planar_state(model, np.asarray(x, float).ravel()[:2]).reshape(-1, 1), (1, n))
    u = model.U.map(n)(X, r, th)
    v = np.array(model.f.map(n)(X, u, th))
    return float(np.mean(v[0] * math.cos(heading) + v[1] * math.sin(heading)))


def _in_workspace(model: Model, pts: np.ndarray, what: str) -> None:
    ws = model.workspace[:2]
    bad = (pts < ws[:, 0] - 1e-12) | (pts > ws[:, 1] + 1e-12)
    if bad.any():
        i = int(np.argmax(bad.any(axis=1)))
        raise ParameterError(received(
            what, f"point ({pts[i, 0] * 1e3:.3g}, {pts[i, 1] * 1e3:.3g}) mm",
            "every reference point inside the workspace "
            f"x in [{ws[0, 0] * 1e3:g}, {ws[0, 1] * 1e3:g}] mm, "
            f"y in [{ws[1, 0] * 1e3:g}, {ws[1, 1] * 1e3:g}] mm"))


def make_reference(model: Model, kind: str, start: Sequence[float], *, duration: float = 60.0,
                   size: float | None = None, speed: float | None = None,
                   frequency: float = 1.0, rate: float = 2000.0) -> Reference:
    """A built-in reference through ``start`` at constant speed, sampled at ``rate``.

    Parameters
    ----------
    kind : {"circle", "square", "sine"}
        circle: diameter ``size`` (default 20 mm), counter-clockwise, its centre on
        the line from ``start`` toward the workspace centre. square: side ``size``
        (default 28 mm, the paper's), one corner at ``start``. sine: back and forth
        along x over ``size`` (default 20 mm), amplitude size/5, two periods.
    start : (2,) m
        First reference point (= the plant's initial position).
    speed : float, optional
        Reference speed, m/s; default :func:`nominal_speed` at the start along the
        first heading (the nominal roller's own phase-averaged speed there).
    frequency : float
        Actuator rotation frequency |Ω|/2π, Hz (phase = 2π·frequency·t).
    """
    _check_scenario(model)
    if not (math.isfinite(duration) and duration > 0):
        raise ParameterError(received("duration", duration, "a duration > 0 in s"))
    if not (math.isfinite(frequency) and frequency >= 0):
        raise ParameterError(received("frequency", frequency, "a frequency >= 0 in Hz"))
    if not (math.isfinite(rate) and rate > 0):
        raise ParameterError(received("actuation rate", rate, "a rate > 0 in Hz"))
    size = {"circle": 20e-3, "square": 28e-3, "sine": 20e-3}.get(kind, 0.0) \
        if size is None else float(size)
    if not size > 0:
        raise ParameterError(received("size", size, "a size > 0 in m"))
    start = np.asarray(start, float).ravel()[:2]
    centre = model.workspace[:2].mean(axis=1)
    path = _path(kind, start, centre, size)
    _in_workspace(model, path, f"{kind} reference")
    seg = np.hypot(*np.diff(path, axis=0).T)
    s_path = np.concatenate([[0.0], np.cumsum(seg)])
    if speed is None:
        d0 = path[1] - path[0]
        speed = nominal_speed(model, start, math.atan2(d0[1], d0[0]))
    if not (math.isfinite(speed) and speed > 0):
        raise ParameterError(received("speed", speed, "a reference speed > 0 in m/s"))
    t = np.arange(int(round(duration * rate))) / rate
    s = np.mod(speed * t, s_path[-1])
    xbar = np.column_stack([np.interp(s, s_path, path[:, 0]), np.interp(s, s_path, path[:, 1])])
    # heading along the path tangent at s (not the chord between samples: at the wrap
    # of a closed path the chord is still the tangent)
    k = np.clip(np.searchsorted(s_path, s, side="right") - 1, 0, len(seg) - 1)
    tang = path[k + 1] - path[k]
    r = scenario_r(model, np.arctan2(tang[:, 1], tang[:, 0]), 2 * np.pi * frequency * t)
    return Reference(kind, t, planar_state(model, xbar), r)


def reference_from_csv(model: Model, path: str | Path, *, duration: float | None = None,
                       frequency: float = 1.0, rate: float = 2000.0) -> Reference:
    """A reference from a CSV file with a header naming ``t`` (s), ``x`` and ``y`` (mm).

    The samples are interpolated linearly onto the actuation grid; the heading is the
    direction from the reference position toward the next CSV point. The run lasts
    the CSV's span (or ``duration`` s if shorter).

    Raises
    ------
    ParameterError
        Missing file or columns, non-numeric values, fewer than two rows, times not
        strictly increasing, or points outside the workspace.
    """
    _check_scenario(model)
    p = Path(path)
    if not p.is_file():
        raise ParameterError(received("scenario CSV", str(p), "an existing CSV file"))
    with p.open(newline="") as fh:
        rows = list(csv.reader(fh))
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise ParameterError(received(f"{p}", "an empty file", "a header t,x,y and rows"))
    header = [c.strip().lower() for c in rows[0]]
    missing = [c for c in ("t", "x", "y") if c not in header]
    if missing:
        raise ParameterError(received(f"{p}: header", rows[0],
                                      f"columns t (s), x (mm), y (mm); missing {missing}"))
    cols = [header.index(c) for c in ("t", "x", "y")]
    try:
        data = np.array([[float(r[c]) for c in cols] for r in rows[1:]])
    except (ValueError, IndexError):
        raise ParameterError(f"{p}: expected numbers in columns t, x, y on every row") from None
    if data.shape[0] < 2 or not np.isfinite(data).all():
        raise ParameterError(received(f"{p}: rows", data.shape[0], "at least two finite rows"))
    tt, pts = data[:, 0] - data[0, 0], data[:, 1:] * 1e-3
    bad = np.flatnonzero(np.diff(tt) <= 0)
    if bad.size:
        raise ParameterError(received(f"{p}: t at row {bad[0] + 3}", data[bad[0] + 1, 0],
                                      f"strictly increasing times (> {data[bad[0], 0]:g} s)"))
    _in_workspace(model, pts, f"{p}")
    span = float(tt[-1])
    dur = span if duration is None else min(float(duration), span)
    t = np.arange(max(int(math.floor(dur * rate)), 2)) / rate
    xbar = np.column_stack([np.interp(t, tt, pts[:, 0]), np.interp(t, tt, pts[:, 1])])
    # heading toward the next CSV point
    k = np.clip(np.searchsorted(tt, t, side="right"), 1, len(tt) - 1)
    d = pts[k] - xbar
    close = np.hypot(d[:, 0], d[:, 1]) < 1e-12
    d[close] = (pts[k] - pts[k - 1])[close]
    r = scenario_r(model, np.arctan2(d[:, 1], d[:, 0]), 2 * np.pi * frequency * t)
    return Reference(p.stem, t, planar_state(model, xbar), r)


# =========================================================================== plant
def perturbed_theta(model: Model, delta: float, names: Sequence[str],
                    theta: np.ndarray | None = None) -> np.ndarray:
    """θ with the named parameters scaled by (1 + delta): the plant's modelling error."""
    th = np.array(model.theta_nominal if theta is None else theta, float)
    if not (math.isfinite(delta) and delta > -1):
        raise ParameterError(received("delta", delta, "a relative error > -1 (0.1 = 10 %)"))
    for n in names:
        th[model.parameter_index(n)] *= 1 + delta
    return th


@dataclass(frozen=True)
class PlantRun:
    """The true motion and the noiseless sensor data at the sensing instants.

    Attributes
    ----------
    t : ndarray, shape (K,)
        Sensing instants k / f_s, s.
    x : ndarray, shape (K, n_x)
        True state at the sensing instants, m.
    xbar : ndarray, shape (K, n_x)
        Reference state at the actuation tick in force, m.
    u_obs : ndarray, shape (K, n_u)
        The estimators' input ū (feed-forward with θ_obs) in force at each sample.
    y_clean : ndarray, shape (K, n_y)
        Noiseless total field at the sensors (roller + actuator + Earth), T.
    b_sub : ndarray, shape (K, n_y)
        What the estimator subtracts (actuator map and Earth calibration), T.
    seg_u : ndarray, shape (K, S, n_u)
        ū over the actuation segments of each sensing period (for the ZOH prediction).
    seg_dt : ndarray, shape (K, S)
        Lengths of those segments, s (zero-padded).
    x_act : ndarray, shape (N, n_x)
        True state at the actuation ticks, m.
    """

    t: np.ndarray
    x: np.ndarray
    xbar: np.ndarray
    u_obs: np.ndarray
    y_clean: np.ndarray
    b_sub: np.ndarray
    seg_u: np.ndarray
    seg_dt: np.ndarray
    x_act: np.ndarray
    theta_plant: np.ndarray
    theta_obs: np.ndarray
    sensing_rate: float
    reference: Reference = field(repr=False)

    @property
    def Ts(self) -> float:
        return 1.0 / self.sensing_rate


def _midpoint(f, x, u, th, dt):
    """One explicit midpoint (RK2) step with the input held.

    Over a 0.5 ms tick the state moves micrometres while ∂f/∂x is ~0.1 1/s, so the
    local error (∝ dt³) is far below 1e-15 m: the input's zero-order hold, not the
    state integration, is what needs care (see :func:`_prediction`).
    """
    return x + dt * f(x + dt / 2 * f(x, u, th), u, th)


def _plant_step_function(model: Model) -> ca.Function:
    dt = ca.SX.sym("dt")
    return ca.Function("plant_step", [model.x, model.u, model.theta, dt],
                       [_midpoint(model.f, model.x, model.u, model.theta, dt)],
                       ["x", "u", "theta", "dt"], ["x_next"])


def _output_layout(model: Model, vec3: Sequence[float]) -> np.ndarray:
    """A uniform (x, y, z) field mapped onto the selected outputs by component letter."""
    comp = {"x": 0, "y": 1, "z": 2}
    return np.array([vec3[comp[s.component]] if s.component in comp else 0.0
                     for s in model.outputs])


def simulate_plant(model: Model, reference: Reference, x0: Sequence[float], *,
                   theta_plant: np.ndarray | None = None, theta_obs: np.ndarray | None = None,
                   sensors: SensorModel = SensorModel(), sensing_rate: float = 940.0
                   ) -> PlantRun:
    """Drive the plant open loop along ``reference`` and sample its noiseless outputs.

    The input u_j = U(x̄_j, r_j, θ_plant) is held over each actuation tick; the plant
    ẋ = f(x, u, θ_plant) is integrated with one midpoint (RK2) step per tick, and to
    each sensing instant with a partial step from the last tick.
    """
    _check_scenario(model)
    if not (math.isfinite(sensing_rate) and sensing_rate > 0):
        raise ParameterError(received("sensing rate", sensing_rate, "a rate > 0 in Hz"))
    thp = model.theta_nominal if theta_plant is None else np.asarray(theta_plant, float)
    tho = model.theta_nominal if theta_obs is None else np.asarray(theta_obs, float)
    x0 = np.asarray(x0, float).ravel()
    if x0.size != model.n_x:
        raise ParameterError(received("x0", x0.tolist(), f"{model.n_x} numbers in m"))
    N = len(reference.t)
    fa = reference.rate
    Ta = 1.0 / fa
    Ua = map_columns(model.U, N, reference.xbar.T, reference.r.T, thp)           # (n_u, N)
    Uo = Ua if np.array_equal(thp, tho) else \
        map_columns(model.U, N, reference.xbar.T, reference.r.T, tho)
    step = _plant_step_function(model)
    Xa = _horizon({}, "plant", step, 1, N, 1, x0[:, None], [Ua], [thp, Ta])[0]     # after tick j
    x_act = np.hstack([x0[:, None], Xa[:, :-1]])                                # at tick j
    K = int(math.floor(reference.duration * sensing_rate - 1e-9)) + 1
    t = np.arange(K) / sensing_rate
    j = np.minimum(np.floor(t * fa + 1e-9).astype(int), N - 1)
    tau = t - j * Ta
    xs = map_columns(step, K, x_act[:, j], Ua[:, j], thp, tau.reshape(1, -1))     # (n_x, K)
    y_r = map_columns(model.h, K, xs, Ua[:, j], thp)                              # (n_y, K)
    b_true = np.zeros_like(y_r)
    if sensors.actuator_map is not None:
        if sensors.actuator_map not in model.extras:
            raise ModelError(received("actuator map", sensors.actuator_map,
                                      f"a function among the model extras {list(model.extras)}"))
        fn = model.extras[sensors.actuator_map]
        n_full = len(model.all_outputs)
        if fn.size_out(0) != (n_full, 1):
            raise ModelError(received(f"extra {sensors.actuator_map} size", fn.size_out(0),
                                      f"({n_full}, 1), laid out like the full output vector"))
        b_true = map_columns(fn, K, Ua[:, j], thp)[list(model.output_index)]
    earth = _output_layout(model, sensors.earth_field)[:, None]
    cal = earth + _output_layout(model, sensors.earth_calibration_error)[:, None]
    # ZOH segments of each sensing period [t_k, t_k + Ts): boundaries at the ticks
    Ts = 1.0 / sensing_rate
    S = int(math.ceil(Ts * fa)) + 1
    edges = (j[:, None] + np.arange(1, S)[None, :]) * Ta                       # (K, S-1)
    lo = np.concatenate([t[:, None], np.minimum(edges, (t + Ts)[:, None])], axis=1)
    hi = np.concatenate([lo[:, 1:], (t + Ts)[:, None]], axis=1)
    seg_dt = np.clip(hi - lo, 0.0, None)
    seg_j = np.minimum(j[:, None] + np.arange(S)[None, :], N - 1)
    seg_u = Uo.T[seg_j]                                                          # (K, S, n_u)
    return PlantRun(
        t=t, x=xs.T, xbar=reference.xbar[j], u_obs=Uo[:, j].T,
        y_clean=(y_r + b_true + earth).T, b_sub=((1 + sensors.map_error) * b_true + cal).T,
        seg_u=seg_u, seg_dt=seg_dt, x_act=x_act.T, theta_plant=thp, theta_obs=tho,
        sensing_rate=float(sensing_rate), reference=reference)


def measure(plant: PlantRun, sensors: SensorModel, seed: int) -> np.ndarray:
    """The estimators' input z_k, shape (K, n_y), T: readings minus map and calibration.

    Readings = clean field + N(0, σ²) noise, quantised to ``sensors.quantum`` and
    clipped to ±``sensors.saturation``. Deterministic for a given ``seed``.
    """
    rng = np.random.default_rng(seed)
    raw = plant.y_clean + sensors.noise_std * rng.standard_normal(plant.y_clean.shape)
    if sensors.quantum > 0:
        raw = sensors.quantum * np.round(raw / sensors.quantum)
    if math.isfinite(sensors.saturation):
        raw = np.clip(raw, -sensors.saturation, sensors.saturation)
    return raw - plant.b_sub


# =========================================================================== estimators
def _prediction(model: Model, x, useg, dtseg, u0, Ts, integrator: str):
    """x over one sensing period: ``"euler"`` with the sample's input, or ``"zoh"``.

    ``"zoh"`` takes one forward-Euler step per actuation segment, each with the input
    held during it: the commands change every 0.5 ms and f with them (the actuator
    phase), whereas the state dependence of f over a segment is negligible (local
    error ~ ½ |∂f/∂x| |f| dt² ≈ 1e-13 m).
    """
    if integrator == "euler":
        return x + Ts * model.f(x, u0, model.theta)
    for s in range(useg.shape[1]):
        x = x + dtseg[s] * model.f(x, useg[:, s], model.theta)
    return x


def _seg_symbols(model: Model, n_seg: int):
    return ca.SX.sym("useg", model.n_u, n_seg), ca.SX.sym("dtseg", n_seg)


def observer_step(model: Model, gain: Gain, Ts: float, n_seg: int,
                  integrator: str = "zoh", schedule: str = "reference") -> ca.Function:
    """One sensing period of the observer (13).

    x̂⁺ = Φ(x̂; ū segments) + T_s · L(x̄, ū, θ)·(z − h(x̂, ū, θ)) with Φ the prediction
    (per actuation segment, or one forward-Euler step); ``schedule="estimate"``
    evaluates L at x̂ instead of x̄. Inputs (xhat, z, u, xbar, useg, dtseg, theta).
    """
    x, u, th = model.x, model.u, model.theta
    z = ca.SX.sym("z", model.n_y)
    xbar = ca.SX.sym("xbar", model.n_x)
    useg, dtseg = _seg_symbols(model, n_seg)
    innov = z - model.h(x, u, th)
    at = xbar if schedule == "reference" else x
    xn = _prediction(model, x, useg, dtseg, u, Ts, integrator) + Ts * gain.L(at, u, th) @ innov
    return ca.Function("observer_step", [x, z, u, xbar, useg, dtseg, th], [xn],
                       ["xhat", "z", "u", "xbar", "useg", "dtseg", "theta"], ["xhat_next"])


def ekf_step(model: Model, Ts: float, n_seg: int, noise_var: float, q_var: float,
             integrator: str = "zoh") -> ca.Function:
    """Measurement update at z_k then prediction to k+1 of an EKF on (f, h).

    State s = (x⁻, vec P⁻) (the prior); output (s_next, x⁺) with x⁺ the posterior
    estimate at k. Information form of the update (R = noise_var·I), so only
    n_x x n_x matrices are inverted.
    """
    n = model.n_x
    x, u, th = model.x, model.u, model.theta
    s = ca.SX.sym("s", n + n * n)
    xm, Pm = s[:n], ca.reshape(s[n:], n, n)
    z = ca.SX.sym("z", model.n_y)
    useg, dtseg = _seg_symbols(model, n_seg)
    H = ca.jacobian(model.h(x, u, th), x)
    Hf = ca.Function("H", [x, u, th], [H])
    Hk = Hf(xm, u, th)
    r = z - model.h(xm, u, th)
    Pp = ca.inv(ca.inv(Pm) + Hk.T @ Hk / noise_var)
    Pp = (Pp + Pp.T) / 2
    xp = xm + Pp @ Hk.T @ r / noise_var
    xq = ca.SX.sym("xq", n)
    phi = _prediction(model, xq, useg, dtseg, u, Ts, integrator)
    Phi = ca.Function("Phi", [xq, u, useg, dtseg, th], [phi, ca.jacobian(phi, xq)])
    xn, F = Phi(xp, u, useg, dtseg, th)
    Pn = F @ Pp @ F.T + q_var * ca.DM.eye(n)
    out = ca.vertcat(xn, ca.vec(Pn))
    return ca.Function("ekf_step", [s, z, u, useg, dtseg, th], [out, xp],
                       ["s", "z", "u", "useg", "dtseg", "theta"], ["s_next", "xhat"])


def lm_step(model: Model, iterations: int) -> ca.Function:
    """Levenberg-Marquardt inversion of h for one sample, warm-started.

    State s = (x, λ); ``iterations`` damped Gauss-Newton steps on |z − h(x, ū, θ)|²,
    each accepted only if it lowers the cost (λ/10 then, else λ·10, λ in [1e-9, 1e9]).
    """
    n = model.n_x
    x, u, th = model.x, model.u, model.theta
    s = ca.SX.sym("s", n + 1)
    z = ca.SX.sym("z", model.n_y)
    hf = ca.Function("hh", [x, u, th], [model.h(x, u, th), ca.jacobian(model.h(x, u, th), x)])
    xi, lam = s[:n], s[n]
    for _ in range(iterations):
        hx, J = hf(xi, u, th)
        rr = z - hx
        A = J.T @ J
        dx = ca.solve(A + lam * ca.diag(ca.diag(A)) + 1e-30 * ca.DM.eye(n), J.T @ rr)
        hn, _ = hf(xi + dx, u, th)
        better = ca.sumsqr(z - hn) < ca.sumsqr(rr)
        xi = ca.if_else(better, xi + dx, xi)
        lam = ca.if_else(better, ca.fmax(lam / 10, 1e-9), ca.fmin(lam * 10, 1e9))
    return ca.Function("lm_step", [s, z, u, th], [ca.vertcat(xi, lam)],
                       ["s", "z", "u", "theta"], ["s_next"])


def lm_solve(model: Model, z: np.ndarray, u: np.ndarray, x0: Sequence[float],
             theta: np.ndarray | None = None, iterations: int = 50,
             lambda0: float = 1e-2) -> np.ndarray:
    """Invert h for one measurement z (n_y,) from x0: the LM of Son et al. 2016, m."""
    th = model.theta_nominal if theta is None else theta
    s = np.array(lm_step(model, iterations)(np.append(np.asarray(x0, float), lambda0),
                                            z, u, th)).ravel()
    return s[:model.n_x]


@dataclass(frozen=True)
class EstimatorSet:
    """The three estimators compiled for one model, gain and sensing rate."""

    model: Model
    gain: Gain
    options: EstimatorOptions
    Ts: float
    n_seg: int
    observer: ca.Function
    lm: ca.Function
    ekf_factory: Callable[[float], ca.Function]
    cache: dict = field(default_factory=dict, repr=False, compare=False)


def build_estimators(model: Model, gain: Gain, Ts: float, n_seg: int,
                     options: EstimatorOptions = EstimatorOptions()) -> EstimatorSet:
    """Compile the step functions (the EKF per measurement-noise variance, lazily)."""
    if tuple(gain.outputs) != tuple(model.output_names):
        raise ParameterError(received("gain outputs", list(gain.outputs),
                                      f"the model's outputs {model.output_names}"))
    cache: dict[float, ca.Function] = {}

    def ekf(var: float) -> ca.Function:
        if var not in cache:
            q = (options.ekf_velocity_std * Ts) ** 2
            cache[var] = ekf_step(model, Ts, n_seg, var, q, options.integrator)
        return cache[var]

    return EstimatorSet(model, gain, options, Ts, n_seg,
                        observer_step(model, gain, Ts, n_seg, options.integrator,
                                      options.schedule),
                        lm_step(model, options.lm_iterations), ekf)


def _horizon(cache: dict, key: str, step: ca.Function, n_accum: int, K: int, G: int,
             s0: np.ndarray, seq: Sequence[np.ndarray], const: Sequence[np.ndarray]) -> list:
    """Evaluate ``step`` over K samples with ``mapaccum`` in chunks of :data:`CHUNK`.

    ``seq`` hold one column per sample (``seq[i]`` shape (rows, K·w_i) with w_i columns
    per sample), ``const`` are the same at every sample. G > 1 maps the horizon over
    G initial states ``s0`` (columns). Returns every output, shape (rows, G·K) ordered
    [g0 samples..., g1 samples...].
    """
    widths = [a.shape[1] // K for a in seq]
    outs: list[list[np.ndarray]] = []
    state = s0
    k = 0
    while k < K:
        M = min(CHUNK, K - k)
        fkey = (key, M, G)
        if fkey not in cache:
            body = step.mapaccum(f"{step.name()}_h{M}", M, n_accum)
            cache[fkey] = body.map(G, "serial") if G > 1 else body
        fn = cache[fkey]
        args = [a[:, k * w:(k + M) * w] for a, w in zip(seq, widths, strict=True)]
        # (with G > 1 the per-sample data of one instance is broadcast to all of them)
        res = fn(state, *args, *const)
        res = [np.array(r) for r in (res if isinstance(res, list | tuple) else [res])]
        # the last accumulated column of each instance is the next chunk's state
        last = np.arange(1, G + 1) * M - 1
        state = res[0][:, last]
        outs.append([r.reshape(r.shape[0], G, M) for r in res])
        k += M
    return [np.concatenate([o[i] for o in outs], axis=2).reshape(outs[0][i].shape[0], -1)
            for i in range(len(outs[0]))]


def run_estimator(est: EstimatorSet, name: str, plant: PlantRun, z: np.ndarray,
                  xhat0: np.ndarray, noise_var: float) -> np.ndarray:
    """Run one estimator over the horizon (CasADi ``mapaccum``, no Python loop per sample).

    Parameters
    ----------
    xhat0 : ndarray, shape (n_x,) or (n_x, G)
        Initial estimate(s); G > 1 runs G estimators on the same data (one ``map``).
    noise_var : float
        Measurement noise variance the EKF assumes, T².

    Returns
    -------
    ndarray, shape (K, n_x) or (G, K, n_x)
        Estimate at every sensing instant, m.
    """
    K = len(plant.t)
    n = est.model.n_x
    single = np.ndim(xhat0) == 1
    x0 = np.asarray(xhat0, float).reshape(n, -1)
    G = x0.shape[1]
    th = plant.theta_obs
    Z, Uo, Xb = z.T, plant.u_obs.T, plant.xbar.T
    useg = np.ascontiguousarray(
        plant.seg_u.transpose(2, 1, 0).reshape(est.model.n_u, -1, order="F"))
    dtseg = plant.seg_dt.T
    if name == "observer":
        res = _horizon(est.cache, "observer", est.observer, 1, K, G, x0,
                       [Z, Uo, Xb, useg, dtseg], [th])
        X = res[0]                                   # x̂ after each step = x̂_{k+1}
    elif name == "ekf":
        step = est.ekf_factory(float(max(noise_var, 1e-18)))
        P0 = (est.options.ekf_p0_std ** 2) * np.eye(n).ravel(order="F")
        s0 = np.vstack([x0, np.tile(P0[:, None], (1, G))])
        res = _horizon(est.cache, f"ekf{noise_var!r}", step, 1, K, G, s0,
                       [Z, Uo, useg, dtseg], [th])
        X = res[1]                                   # posterior at each k (uses z_k)
    elif name == "lm":
        s0 = np.vstack([x0, np.full((1, G), est.options.lm_lambda0)])
        res = _horizon(est.cache, "lm", est.lm, 1, K, G, s0, [Z, Uo], [th])
        X = res[0][:n]                               # solution at each k (uses z_k)
    else:
        raise ParameterError(received("estimator", name, f"one of {', '.join(ESTIMATORS)}"))
    X = X.reshape(n, G, K).transpose(1, 2, 0)
    if name == "observer":                           # estimate at t_k: before using z_k
        X = np.concatenate([x0.T[:, None, :], X[:, :-1, :]], axis=1)
    return X[0] if single else X


# =========================================================================== metrics
@dataclass(frozen=True)
class Metrics:
    """Errors of one estimate against the truth (SI: m, s).

    ``mae`` is the paper's MAE = mean |e| (Euclidean); ``mae_xy`` the mean |e_i| per
    state and ``std_xy`` the standard deviation of e_i; ``ss_mae`` the MAE after
    convergence (nan if never converged); ``convergence_s`` the convergence time.
    """

    mae: float
    mae_xy: tuple[float, ...]
    std_xy: tuple[float, ...]
    ss_mae: float
    convergence_s: float
    converged: bool
    max_error: float
    final_error: float

    def to_json(self) -> dict:
        nan = lambda v: None if not math.isfinite(v) else v  # noqa: E731
        return {
            "mae_mm": self.mae * 1e3,
            "mae_xy_mm": [v * 1e3 for v in self.mae_xy],
            "std_xy_mm": [v * 1e3 for v in self.std_xy],
            "ss_mae_mm": nan(self.ss_mae * 1e3),
            "convergence_s": nan(self.convergence_s),
            "converged": self.converged,
            "max_error_mm": self.max_error * 1e3,
            "final_error_mm": self.final_error * 1e3,
        }


def convergence_index(err: np.ndarray, rate: float, options: MetricOptions = MetricOptions()
                      ) -> np.ndarray:
    """First sample after which the trailing-mean error stays below the threshold.

    Parameters
    ----------
    err : ndarray, shape (..., K)
        Error norms, m.

    Returns
    -------
    ndarray of int, shape (...)
        Index, or K where it never converges.
    """
    K = err.shape[-1]
    w = max(int(round(options.window * rate)), 1)
    c = np.cumsum(np.concatenate([np.zeros(err.shape[:-1] + (1,)), err], axis=-1), axis=-1)
    lo = np.maximum(np.arange(1, K + 1) - w, 0)
    mean = (c[..., 1:] - c[..., lo]) / (np.arange(1, K + 1) - lo)
    above = mean >= options.threshold
    # last index above threshold, +1; 0 if never above
    last = np.where(above.any(axis=-1), K - np.argmax(above[..., ::-1], axis=-1), 0)
    return last


def error_metrics(x_true: np.ndarray, x_hat: np.ndarray, rate: float,
                  options: MetricOptions = MetricOptions()) -> Metrics:
    """Metrics of an estimate (K, n_x) against the truth (K, n_x), both m."""
    e = x_true - x_hat
    en = np.linalg.norm(e, axis=1)
    k = int(convergence_index(en, rate, options))
    K = len(en)
    conv = k < K and (K - k) >= options.min_hold * K
    return Metrics(
        mae=float(en.mean()), mae_xy=tuple(map(float, np.abs(e).mean(axis=0))),
        std_xy=tuple(map(float, e.std(axis=0))),
        ss_mae=float(en[k:].mean()) if conv else math.nan,
        convergence_s=k / rate if conv else math.nan, converged=bool(conv),
        max_error=float(en.max()), final_error=float(en[-1]))


def aggregate(metrics: Sequence[Metrics]) -> dict:
    """Mean and standard deviation over seeds (nan-aware for ss_mae and convergence)."""
    js = [m.to_json() for m in metrics]
    out = {"n_seeds": len(js), "converged_fraction": float(np.mean([m.converged for m in metrics]))}
    for key in ("mae_mm", "mae_xy_mm", "std_xy_mm", "ss_mae_mm", "convergence_s",
                "max_error_mm", "final_error_mm"):
        a = np.array([np.nan if j[key] is None else j[key] for j in js], float)
        ok = ~np.isnan(a).any(axis=tuple(range(1, a.ndim))) if a.ndim > 1 else ~np.isnan(a)
        if not ok.any():
            out[key] = {"mean": None, "std": None}
            continue
        mean, std = a[ok].mean(axis=0), a[ok].std(axis=0)
        out[key] = {"mean": mean.tolist(), "std": std.tolist()}
    return out


# =========================================================================== one study
@dataclass(frozen=True)
class SimulationResult:
    """Estimates and metrics of a Monte Carlo run over seeds.

    Attributes
    ----------
    plant : PlantRun
    estimates : dict str -> ndarray, shape (n_seeds, K, n_x)
        Estimates at the sensing instants, m.
    metrics : dict str -> list of Metrics
        One per seed.
    seeds : tuple of int
    config : dict
        Everything needed to repeat the run (JSON-ready).
    """

    plant: PlantRun
    estimates: dict
    metrics: dict
    seeds: tuple[int, ...]
    config: dict

    def to_json(self) -> dict:
        dev = np.linalg.norm(self.plant.x[:, :2] - self.plant.xbar[:, :2], axis=1) * 1e3
        return {
            "config": self.config,
            "plant": {"mean_deviation_from_reference_mm": float(dev.mean()),
                      "max_deviation_from_reference_mm": float(dev.max()),
                      "path_length_mm": float(np.linalg.norm(
                          np.diff(self.plant.x[:, :2], axis=0), axis=1).sum() * 1e3)},
            "estimators": {
                name: {"aggregate": aggregate(ms),
                       "per_seed": [{"seed": s, **m.to_json()}
                                    for s, m in zip(self.seeds, ms, strict=True)]}
                for name, ms in self.metrics.items()},
        }


def check_estimators(names: Sequence[str]) -> tuple[str, ...]:
    out = tuple(n.strip() for n in names if n.strip())
    for n in out:
        if n not in ESTIMATORS:
            raise ParameterError(received("estimator", n, f"one of {', '.join(ESTIMATORS)}"))
    if not out:
        raise ParameterError(received("estimators", list(names), "at least one estimator"))
    return out


def simulate(model: Model, reference: Reference, gain: Gain, *, x0: Sequence[float],
             xhat0: Sequence[float] | None = None, estimators: Sequence[str] = ESTIMATORS,
             seeds: Sequence[int] = (0,), delta: float = 0.0,
             delta_params: Sequence[str] = (), sensors: SensorModel = SensorModel(),
             sensing_rate: float = 940.0, options: EstimatorOptions = EstimatorOptions(),
             metric_options: MetricOptions = MetricOptions(),
             progress: Callable[[str], None] | None = None,
             estimator_set: EstimatorSet | None = None,
             plant: PlantRun | None = None) -> SimulationResult:
    """Plant, sensors and estimators over seeds: one Monte Carlo study.

    Parameters
    ----------
    model : Model
        The observer's model (its outputs are the measured ones; θ_obs = nominal).
    reference : Reference
        At the actuation rate (see :func:`make_reference`, :func:`reference_from_csv`).
    gain : Gain
        The observer gain for ``model``'s outputs.
    x0 : (n_x,) m
        True initial state.
    xhat0 : (n_x,) m, optional
        Initial estimate of every estimator; default the workspace centre.
    delta, delta_params
        The plant's parameters ``delta_params`` are (1 + delta) times the observer's.
    progress : callable, optional
        Called with a label after each (seed, estimator) run.
    estimator_set, plant : optional
        Reuse compiled estimators or a plant run (it must come from the same reference,
        x0, delta and sensor settings other than the noise, which only :func:`measure`
        uses).
    """
    names = check_estimators(estimators)
    seeds = tuple(int(s) for s in seeds)
    if not seeds:
        raise ParameterError(received("seeds", seeds, "at least one seed"))
    tho = model.theta_nominal
    thp = perturbed_theta(model, delta, delta_params)
    if plant is None:
        plant = simulate_plant(model, reference, x0, theta_plant=thp, theta_obs=tho,
                               sensors=sensors, sensing_rate=sensing_rate)
    est = estimator_set or build_estimators(model, gain, plant.Ts, plant.seg_dt.shape[1],
                                            options)
    xh0 = model.workspace.mean(axis=1) if xhat0 is None else np.asarray(xhat0, float)
    var = sensors.noise_std ** 2 + sensors.quantum ** 2 / 12
    estimates = {n: [] for n in names}
    metrics = {n: [] for n in names}
    for s in seeds:
        z = measure(plant, sensors, s)
        for n in names:
            X = run_estimator(est, n, plant, z, xh0, var)
            estimates[n].append(X)
            metrics[n].append(error_metrics(plant.x, X, plant.sensing_rate, metric_options))
            if progress is not None:
                progress(f"seed {s} {n}")
    config = {
        "model": model.identity, "reference": reference.name,
        "duration_s": reference.duration, "actuation_rate_hz": reference.rate,
        "sensing_rate_hz": sensing_rate, "x0_mm": (np.asarray(x0) * 1e3).tolist(),
        "xhat0_mm": (xh0 * 1e3).tolist(), "seeds": list(seeds), "delta": delta,
        "delta_params": list(delta_params),
        "sensors": {"noise_std_T": sensors.noise_std, "quantum_T": sensors.quantum,
                    "saturation_T": sensors.saturation if math.isfinite(sensors.saturation)
                    else None, "earth_field_T": list(sensors.earth_field),
                    "earth_calibration_error_T": list(sensors.earth_calibration_error),
                    "map_error": sensors.map_error, "actuator_map": sensors.actuator_map},
        "gain": {"kind": gain.kind, "alpha": gain.alpha, "source": gain.source,
                 "n_outputs": len(gain.outputs)},
        "estimator_options": {"integrator": options.integrator, "schedule": options.schedule,
                              "ekf_velocity_std_m_s": options.ekf_velocity_std,
                              "ekf_p0_std_m": options.ekf_p0_std,
                              "lm_iterations": options.lm_iterations},
        "metric_options": {"threshold_m": metric_options.threshold,
                           "window_s": metric_options.window,
                           "min_hold_fraction": metric_options.min_hold},
    }
    return SimulationResult(plant, {k: np.array(v) for k, v in estimates.items()}, metrics,
                            seeds, config)


# =========================================================================== region of attraction
@dataclass(frozen=True)
class RegionOfAttraction:
    """Which initial estimation errors each estimator recovers from.

    Attributes
    ----------
    offsets : ndarray, shape (G, G, 2)
        Initial estimation error x̂(0) − x(0) on the grid, m.
    converged : dict str -> ndarray of bool, shape (G, G)
        Whether the mean error over the final second is below the threshold.
    final_error : dict str -> ndarray, shape (G, G)
        That final-second mean error, m.
    convergence_s : dict str -> ndarray, shape (G, G)
        Convergence time (trailing 0.5 s mean below the threshold to the end), s; nan
        where it does not converge.
    fraction : dict str -> float
    """

    offsets: np.ndarray
    converged: dict
    final_error: dict
    convergence_s: dict
    fraction: dict
    config: dict

    def to_json(self) -> dict:
        nan = lambda a: [[None if not math.isfinite(v) else v for v in r] for r in a]  # noqa: E731
        return {"config": self.config,
                "offsets_mm": (self.offsets * 1e3).tolist(),
                "fraction": self.fraction,
                "converged": {k: v.tolist() for k, v in self.converged.items()},
                "final_error_mm": {k: (v * 1e3).tolist() for k, v in self.final_error.items()},
                "convergence_s": {k: nan(v.tolist()) for k, v in self.convergence_s.items()}}


def region_of_attraction(model: Model, reference: Reference, gain: Gain, *,
                         x0: Sequence[float], extent: float = 25e-3, n: int = 9,
                         estimators: Sequence[str] = ESTIMATORS, seed: int = 0,
                         sensors: SensorModel = SensorModel(), sensing_rate: float = 940.0,
                         options: EstimatorOptions = EstimatorOptions(),
                         threshold: float = 1e-3, delta: float = 0.0,
                         delta_params: Sequence[str] = (),
                         progress: Callable[[str], None] | None = None) -> RegionOfAttraction:
    """Run every estimator from an n x n grid of initial errors in [-extent, extent]².

    All grid points see the same plant and the same noisy measurements (one ``map``
    over the grid per estimator). Converged: the mean |e| over the final second is
    below ``threshold`` (m).
    """
    names = check_estimators(estimators)
    if not (isinstance(n, int) and n >= 2):
        raise ParameterError(received("grid points", n, "an integer >= 2"))
    thp = perturbed_theta(model, delta, delta_params)
    plant = simulate_plant(model, reference, x0, theta_plant=thp, sensors=sensors,
                           sensing_rate=sensing_rate)
    est = build_estimators(model, gain, plant.Ts, plant.seg_dt.shape[1], options)
    z = measure(plant, sensors, seed)
    g = np.linspace(-extent, extent, n)
    off = np.stack(np.meshgrid(g, g, indexing="xy"), axis=-1)          # [iy, ix, :]
    starts = np.repeat(np.asarray(x0, float).reshape(-1, 1), n * n, axis=1)
    starts[:2] += off.reshape(-1, 2).T
    var = sensors.noise_std ** 2 + sensors.quantum ** 2 / 12
    last = max(int(round(plant.sensing_rate)), 1)
    conv, fin, frac, tconv = {}, {}, {}, {}
    K = len(plant.t)
    for name in names:
        X = run_estimator(est, name, plant, z, starts, var)             # (G, K, n_x)
        en = np.linalg.norm(X - plant.x[None], axis=2)                   # (G, K)
        fin[name] = en[:, -last:].mean(axis=1).reshape(n, n)
        conv[name] = fin[name] < threshold
        k = convergence_index(en, plant.sensing_rate, MetricOptions(threshold, 0.5))
        tconv[name] = np.where((k < K) & conv[name].ravel(), k / plant.sensing_rate,
                               np.nan).reshape(n, n)
        frac[name] = float(conv[name].mean())
        if progress is not None:
            progress(name)
    config = {"model": model.identity, "reference": reference.name,
              "duration_s": reference.duration, "x0_mm": (np.asarray(x0) * 1e3).tolist(),
              "extent_mm": extent * 1e3, "grid": n, "seed": seed, "threshold_mm": threshold * 1e3,
              "noise_std_T": sensors.noise_std, "delta": delta, "delta_params": list(delta_params),
              "schedule": options.schedule,
              "gain": {"kind": gain.kind, "source": gain.source}}
    return RegionOfAttraction(off, conv, fin, tconv, frac, config)


def section3_cases(paper: Mapping | None = None) -> list[dict]:
    """The Section III grid (Figs. 3 and 4): one dict per case (SI units).

    Keys: id, figure, scenario, ic (m), noise (T), delta, paper (what the paper reports).
    """
    ic = {"IC1": (0.0, 0.0), "IC2": (-5e-3, 5e-3), "IC3": (-9e-3, 9e-3)}
    cases = [
        dict(id="fig3a", figure="3(a)", scenario="circle", ic="IC2", noise=10e-6, delta=0.0,
             paper={"mae_xy_mm": [2.03, 0.66]}),
        dict(id="fig3b", figure="3(b)", scenario="circle", ic="IC2", noise=80e-6, delta=0.0,
             paper={"mae_xy_mm": [3.35, 4.41]}),
        dict(id="fig3c", figure="3(c)", scenario="square", ic="IC3", noise=10e-6, delta=0.0,
             paper={"mae_xy_mm": [0.35, 0.33]}),
        dict(id="fig3d", figure="3(d)", scenario="square", ic="IC3", noise=80e-6, delta=0.0,
             paper={"mae_xy_mm": [0.94, 0.88]}),
    ]
    fig4 = {
        ("IC1", 0.0): ([0.24, 0.23], [0.8, 0.9]), ("IC1", 0.1): ([0.26, 0.27], [0.84, 0.87]),
        ("IC1", 0.2): ([0.28, 0.38], [1.05, 0.87]), ("IC1", 0.5): ([0.38, 0.42], [0.83, 0.86]),
        ("IC2", 0.0): ([0.76, 0.34], [1.03, 1.91]), ("IC2", 0.1): ([0.78, 0.35], [1.23, 2.07]),
        ("IC2", 0.2): ([0.81, 0.42], [1.28, 2.31]), ("IC2", 0.5): ([0.97, 0.62], [1.4, 2.57]),
    }
    for (icn, d), (mae, std) in fig4.items():
        panel = "abcd"[[0.0, 0.1, 0.2, 0.5].index(d)] if icn == "IC1" else \
            "efgh"[[0.0, 0.1, 0.2, 0.5].index(d)]
        cases.append(dict(id=f"fig4{panel}", figure=f"4({panel})", scenario="circle", ic=icn,
                          noise=10e-6, delta=d, paper={"mae_xy_mm": mae, "std_xy_mm": std}))
    for icn in ("IC1", "IC2", "IC3"):
        for sig in (10e-6, 20e-6, 40e-6, 80e-6):
            cases.append(dict(id=f"fig3e_{icn}_{int(sig * 1e6)}uT", figure="3(e)",
                              scenario="circle", ic=icn, noise=sig, delta=0.0, paper={}))
    for c in cases:
        c["ic_name"] = c["ic"]
        c["ic"] = ic[c["ic"]]
    return cases

# --------------------------------------------------------------------------- figures
COLOURS = {"observer": "tab:red", "ekf": "tab:blue", "lm": "tab:green"}


def plot_paths(result: SimulationResult, title: str = ""):
    """True path, reference and each estimator's estimate (first seed), in mm, like Fig. 3."""
    from matplotlib.figure import Figure

    p = result.plant
    fig = Figure(figsize=(6, 5.5))
    ax = fig.add_subplot()
    ref = p.reference.xbar * 1e3
    ax.plot(ref[:, 0], ref[:, 1], "--", color="0.6", lw=1, label="reference")
    ax.plot(p.x[:, 0] * 1e3, p.x[:, 1] * 1e3, "k-", lw=1.5, label="true path")
    for name, X in reversed(list(result.estimates.items())):   # observer drawn last, on top
        ax.plot(X[0][:, 0] * 1e3, X[0][:, 1] * 1e3, ":", color=COLOURS.get(name), lw=1.2,
                alpha=0.5 if name == "lm" else 1.0,
                label=f"{name} estimate (seed {result.seeds[0]})")
    ax.plot(*p.x[0, :2] * 1e3, "ko", ms=5, label="true start")
    for name, X in result.estimates.items():
        ax.plot(*X[0][0, :2] * 1e3, "s", color=COLOURS.get(name), ms=4)
    ax.set_xlabel("p_x (mm)")
    ax.set_ylabel("p_y (mm)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def plot_errors(result: SimulationResult, title: str = ""):
    """Estimation error over time (norm and per axis, mm, first seed), like Fig. 4."""
    from matplotlib.figure import Figure

    p = result.plant
    fig = Figure(figsize=(7, 7))
    axs = fig.subplots(3, 1, sharex=True)
    for name, X in reversed(list(result.estimates.items())):
        e = (p.x - X[0]) * 1e3
        c = COLOURS.get(name)
        axs[0].plot(p.t, np.linalg.norm(e, axis=1), color=c, lw=0.8, label=name)
        axs[1].plot(p.t, e[:, 0], color=c, lw=0.8, label=name)
        axs[2].plot(p.t, e[:, 1], color=c, lw=0.8, label=name)
        conv = result.metrics[name][0].convergence_s
        if math.isfinite(conv):
            axs[0].axvline(conv, color=c, ls="--", lw=0.8)
    axs[0].set_yscale("log")
    axs[0].set_ylabel("|e| (mm)")
    axs[1].set_ylabel("e_x (mm)")
    axs[2].set_ylabel("e_y (mm)")
    axs[2].set_xlabel("t (s)")
    axs[0].set_title(title + "  (dashed: convergence time)", fontsize=9)
    axs[0].legend(fontsize=7)
    for a in axs:
        a.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def plot_roa(roa: RegionOfAttraction, title: str = ""):
    """Region of attraction: convergence time per initial error, red where it fails."""
    import matplotlib
    from matplotlib.figure import Figure

    names = list(roa.converged)
    fig = Figure(figsize=(4.2 * len(names), 4.2))
    axs = fig.subplots(1, len(names), squeeze=False)
    off = roa.offsets * 1e3
    ext = [off[..., 0].min(), off[..., 0].max(), off[..., 1].min(), off[..., 1].max()]
    step = (off[0, 1, 0] - off[0, 0, 0]) / 2
    ext = [ext[0] - step, ext[1] + step, ext[2] - step, ext[3] + step]
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="tab:red")
    vmax = max([np.nanmax(v) for v in roa.convergence_s.values() if np.isfinite(v).any()],
               default=1.0)
    for a, name in zip(axs[0], names, strict=True):
        im = a.imshow(np.ma.masked_invalid(roa.convergence_s[name]), origin="lower", extent=ext,
                      cmap=cmap, vmin=0, vmax=vmax)
        a.set_title(f"{name}: {roa.fraction[name] * 100:.0f} % converge (red: not)", fontsize=9)
        a.set_xlabel("initial error e_x(0) (mm)")
        a.set_ylabel("initial error e_y(0) (mm)")
        fig.colorbar(im, ax=a, label="convergence time (s)", shrink=0.8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig
