"""The plant and its sensors: the true motion, the readings, the estimators' input z.

:func:`simulate_plant` drives the plant open loop along a reference (ZOH inputs at the
actuation rate, RK2) and samples its noiseless outputs at the sensing rate
(:class:`PlantRun`); :func:`measure` adds what :class:`SensorModel` states (noise,
quantisation, the Earth field, the actuator map) and masks saturated readings.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from . import augment as ag
from .bulk import map_columns
from .errors import ModelError, ParameterError, received
from .horizons import horizons
from .metrics import PLANT_MARGIN, departure, last_finite
from .model import Model, saturated
from .options import ranged, validate
from .references import Reference, check_scenario

__all__ = ["DELTA_SIDES", "HARDWARE", "PlantRun", "SensorModel", "actuator_field",
           "delta_params_on", "masked_counts", "measure", "measurement_variance",
           "midpoint_step", "output_layout", "parameter_sides", "perturbed_theta",
           "plant_output", "readings", "saturation_mask", "simulate_plant"]

#: ``SensorModel.actuator_map`` value that takes the map the model declares
#: (``model.hardware.actuator_field``).
HARDWARE = "hardware"


@dataclass(frozen=True)
class SensorModel:
    """What the sensors add to the model's field outputs and what the estimator subtracts.

    Attributes
    ----------
    noise_std_T : float or None
        Standard deviation of the white Gaussian noise on every output, T; None: the
        model's (the parameter file's ``[noise] std``, filled by :meth:`for_model`, which
        every function that takes the model calls).
    quantum_T : float
        Quantisation step of the readings, T (0: none).
    saturation_T : float
        Sensor range ±, T (inf: none). A reading at or beyond it (in counts of
        ``quantum_T`` when that is > 0, :func:`workbench.model.saturated`, the threshold of
        the generated preprocess) is saturated: masked, no estimator uses it.
    earth_field_T : tuple of float
        Uniform background field (x, y, z) added at every sensor, T; mapped onto the
        outputs by their ``component`` letter.
    earth_calibration_error_T : tuple of float
        Error of the Earth-field calibration the estimator subtracts, T.
    map_error : float
        Relative error of the estimator's pre-calculated actuator map (the map is
        ``(1 + map_error)`` times the true actuator field), 1.
    actuator_map : str or None
        Name of the model extra ``(u, theta) -> field at every sensor`` that gives the
        actuator's field (laid out like the full output vector); :data:`HARDWARE`
        (default): the one the model declares as ``hardware.actuator_field`` (none if it
        declares none); None: no actuator field.
    plant_output : str or None
        Name of a model extra ``(x, u, theta) -> outputs`` (laid out like the full output
        vector) that the *plant* measures instead of ``h``: a modelling error of the
        measurement the estimators do not know (milli-roller: ``y_lag``, the roller's
        dipole lagging B by the angle its torque implies, while the observer keeps m ∥ B
        as eq. (16)); None: the plant measures ``h``.
    """

    noise_std_T: float | None = ranged(None, 0, None, "T")
    quantum_T: float = ranged(0.0, 0, None, "T")
    saturation_T: float = ranged(math.inf, unit="T", gt=0, finite=False)
    earth_field_T: tuple[float, float, float] = ranged((0.0, 0.0, 0.0), unit="T", finite=True)
    earth_calibration_error_T: tuple[float, float, float] = ranged((0.0, 0.0, 0.0), unit="T",
                                                                   finite=True)
    map_error: float = ranged(0.0, unit="1", gt=-1)
    actuator_map: str | None = HARDWARE
    plant_output: str | None = None

    def __post_init__(self):
        validate(self)

    def for_model(self, model: Model) -> SensorModel:
        """These sensors with the model's noise std where it is left to the model (None)."""
        if self.noise_std_T is not None:
            return self
        return dataclasses.replace(self, noise_std_T=float(model.noise_std[0]))

    def actuator_extra(self, model: Model) -> str | None:
        """The model extra that gives the actuator field, or None (see ``actuator_map``)."""
        if self.actuator_map == HARDWARE:
            return model.hardware.actuator_field
        return self.actuator_map


def measurement_variance(sensors: SensorModel) -> float:
    """Variance of one reading's error, T²: the white noise σ² plus the quantisation's
    q²/12 (uniform rounding error over one step q), what the EKF assumes and the noise
    bounds take (docs/simulation.md, "Sensors")."""
    _require_noise(sensors)
    return sensors.noise_std_T ** 2 + sensors.quantum_T ** 2 / 12


def _require_noise(sensors: SensorModel) -> None:
    if sensors.noise_std_T is None:
        raise ParameterError(received("sensors.noise_std_T", None, "a noise std in T: "
                                      "SensorModel.for_model(model) fills the model's"))


def perturbed_theta(model: Model, delta: float, names: Sequence[str],
                    theta: np.ndarray | None = None) -> np.ndarray:
    """θ with the named parameters scaled by (1 + delta): the plant's modelling error."""
    th = np.array(model.theta_nominal if theta is None else theta, float)
    if not (math.isfinite(delta) and delta > -1):
        raise ParameterError(received("delta", delta, "a relative error > -1 (0.1 = 10 %)"))
    for n in names:
        th[model.parameter_index(n)] *= 1 + delta
    return th


def parameter_sides(model: Model, names: Sequence[str]) -> dict[str, list[str]]:
    """Split parameters by where they act: ``"h"`` those the measurement h depends on
    (symbolically, on any output), ``"f"`` the others (they act through f or U only)."""
    y = model.h_full_expr
    out: dict[str, list[str]] = {"h": [], "f": []}
    for n in names:
        side = "h" if ca.depends_on(y, model.theta[model.parameter_index(n)]) else "f"
        out[side].append(n)
    return out


#: Where a modelling error acts: every parameter named, or only the h- or f-side ones
#: (:func:`parameter_sides`).
DELTA_SIDES = ("all", "h", "f")


def delta_params_on(model: Model, names: Sequence[str], side: str) -> list[str]:
    """``names`` (all), or those on one side of :func:`parameter_sides`."""
    for n in names:
        model.parameter_index(n)
    return list(names) if side == "all" else parameter_sides(model, names)[side]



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
        Noiseless total field at the sensors (the model's outputs + actuator + Earth), T.
    b_sub : ndarray, shape (K, n_y)
        What the estimator subtracts (actuator map and Earth calibration), T.
    seg_u : ndarray, shape (K, S, n_u)
        ū over the actuation segments of each sensing period (for the ZOH prediction).
    seg_dt : ndarray, shape (K, S)
        Lengths of those segments, s (zero-padded).
    x_act : ndarray, shape (N, n_x)
        True state at the actuation ticks, m.
    left_workspace : dict or None
        Where the plant left the workspace (non-finite, or :data:`PLANT_MARGIN` of the
        workspace's width outside it): ``{"t_s", "x_mm", "margin", "duration_s",
        "requested_s"}``; the run is truncated to the samples before (``duration_s`` of the
        ``requested_s``). None: it stayed inside.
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
    left_workspace: dict | None = None

    @property
    def Ts(self) -> float:
        return 1.0 / self.sensing_rate


def midpoint_step(f, x, u, th, dt):
    """One explicit midpoint (RK2) step with the input held.

    Over a 0.5 ms tick the state moves micrometres while ∂f/∂x is ~0.1 1/s, so the
    local error (∝ dt³) is far below 1e-15 m: the input's zero-order hold, not the
    state integration, is what needs care (see :func:`_prediction`).
    """
    return x + dt * f(x + dt / 2 * f(x, u, th), u, th)


def _plant_step_function(model: Model) -> ca.Function:
    dt = ca.SX.sym("dt")
    return ca.Function("plant_step", [model.x, model.u, model.theta, dt],
                       [midpoint_step(model.f, model.x, model.u, model.theta, dt)],
                       ["x", "u", "theta", "dt"], ["x_next"])


def output_layout(model: Model, vec3: Sequence[float]) -> np.ndarray:
    """A uniform field ``vec3`` = (x, y, z) mapped onto the selected outputs by their
    ``component`` letter, shape (n_y,), the unit of ``vec3`` (T); 0 for an output with no
    x/y/z component (the Earth field at every sensor, its calibration)."""
    comp = {"x": 0, "y": 1, "z": 2}
    return np.array([vec3[comp[s.component]] if s.component in comp else 0.0
                     for s in model.outputs])


def plant_output(model: Model, name: str | None) -> ca.Function:
    """``h``, or the model extra ``name`` restricted to the selected outputs: what the plant
    measures, ``(x, u, θ) -> y``, T."""
    if name is None:
        return model.h
    fn = model.extras.get(name)
    n_full = len(model.all_outputs)
    if fn is None or fn.n_in() != 3 or fn.size_out(0) != (n_full, 1):
        usable = [k for k, f in model.extras.items() if not k.startswith("_") and f.n_in() == 3
                  and f.size_out(0) == (n_full, 1)]
        raise ParameterError(received("plant_output", name,
                                      "a model extra (x, u, theta) -> all outputs: "
                                      + (", ".join(usable) or "this model has none")))
    x, u, th = (ca.SX.sym(n, fn.size1_in(i)) for i, n in enumerate(("x", "u", "theta")))
    y = fn(x, u, th)[list(model.output_index)]
    return ca.Function("h_plant", [x, u, th], [y], ["x", "u", "theta"], ["y"])


def actuator_field(model: Model, sensors: SensorModel) -> ca.Function | None:
    """The model extra ``(u, θ) -> field at every output`` (T, laid out like the full output
    vector) that ``sensors`` take as the actuator's field at the sensors, or None (no map)."""
    amap = sensors.actuator_extra(model)
    if amap is None:
        return None
    if amap not in model.extras:
        raise ModelError(received("actuator map", amap,
                                  f"a function among the model extras {list(model.extras)}"))
    fn = model.extras[amap]
    n_full = len(model.all_outputs)
    if fn.size_out(0) != (n_full, 1):
        raise ModelError(received(f"extra {amap} size", fn.size_out(0),
                                  f"({n_full}, 1), laid out like the full output vector"))
    return fn


def simulate_plant(model: Model, reference: Reference, x0: Sequence[float], *,
                   theta_plant: np.ndarray | None = None, theta_obs: np.ndarray | None = None,
                   sensors: SensorModel | None = None, sensing_rate: float | None = None
                   ) -> PlantRun:
    """Drive the plant open loop along ``reference`` and sample its noiseless outputs.

    The input u_j = U(x̄_j, r_j, θ_plant) is held over each actuation tick; the plant
    ẋ = f(x, u, θ_plant) is integrated with one midpoint (RK2) step per tick, and to
    each sensing instant with a partial step from the last tick.

    For an augmented model (:mod:`workbench.augment`) the plant is its base model with
    ``theta_plant`` (the base model's full θ, default nominal): the augmented states' true
    values are the plant's parameters, and ū is the augmented model's U at x̄ and
    ``theta_obs``.

    ``sensors`` default :class:`SensorModel` ``()`` (the model's noise); ``sensing_rate``
    (Hz) default the model's ``sensor.sensing_rate_hz``.
    """
    sensors = (SensorModel() if sensors is None else sensors).for_model(model)
    if sensing_rate is None:
        sensing_rate = model.sensor.sensing_rate_hz
    if ag.is_augmented(model):
        return _augmented_plant(model, reference, x0, theta_plant, theta_obs, sensors,
                                sensing_rate)
    check_scenario(model)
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
    Xa = horizons({}, "plant", step, 1, N, 1, x0[:, None], [Ua], [thp, Ta])[0]     # after tick j
    x_act = np.hstack([x0[:, None], Xa[:, :-1]])                                # at tick j
    K = int(math.floor(reference.duration * sensing_rate - 1e-9)) + 1
    t = np.arange(K) / sensing_rate
    j = np.minimum(np.floor(t * fa + 1e-9).astype(int), N - 1)
    tau = t - j * Ta
    xs = map_columns(step, K, x_act[:, j], Ua[:, j], thp, tau.reshape(1, -1))     # (n_x, K)
    # an unstable plant (e.g. a magnet pulled into a coil) leaves the workspace: stop there
    kd = departure(xs.T, model.workspace, PLANT_MARGIN)
    left = None
    if kd is not None:
        K = max(kd, 2)
        left = {"t_s": float(t[kd]), "x_mm": [v * 1e3 for v in last_finite(xs.T, kd)],
                "margin": PLANT_MARGIN, "duration_s": float(t[K - 1] + 1.0 / sensing_rate),
                "requested_s": float(reference.duration)}
        t, j, tau, xs = t[:K], j[:K], tau[:K], xs[:, :K]
        if not np.isfinite(xs).all():
            raise ModelError(received(
                "plant state", "non-finite within the first two samples",
                "a plant that stays finite (check f and the feed-forward law U)"))
    y_r = map_columns(plant_output(model, sensors.plant_output), K, xs, Ua[:, j], thp)
    b_true = np.zeros_like(y_r)
    fn = actuator_field(model, sensors)
    if fn is not None:
        b_true = map_columns(fn, K, Ua[:, j], thp)[list(model.output_index)]
    earth = output_layout(model, sensors.earth_field_T)[:, None]
    cal = earth + output_layout(model, sensors.earth_calibration_error_T)[:, None]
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
        sensing_rate=float(sensing_rate), reference=reference, left_workspace=left)


def _augmented_plant(model, reference, x0, theta_plant, theta_obs, sensors, sensing_rate):
    """:func:`simulate_plant` of an augmented model: the base model is the plant."""
    base = ag.plant_model(model)
    nb = base.n_x
    xbar = np.asarray(reference.xbar, float)
    tho = model.theta_nominal if theta_obs is None else np.asarray(theta_obs, float)
    thp = base.theta_nominal if theta_plant is None else np.asarray(theta_plant, float)
    if thp.size != base.n_theta:
        raise ParameterError(received("theta_plant", thp.tolist(), f"{base.n_theta} values: "
                                      "the true (un-augmented) model's parameters"))
    x0 = np.asarray(x0, float).ravel()
    if x0.size not in (nb, model.n_x):
        raise ParameterError(received("x0", x0.tolist(), f"{nb} or {model.n_x} numbers (SI)"))
    # the observer's parameter belief is the reference's augmented part (constant, θ̇ = 0)
    tho_base = ag.base_theta(model, tho, xbar[0])
    run = simulate_plant(base, dataclasses.replace(reference, xbar=xbar[:, :nb]), x0[:nb],
                         theta_plant=thp, theta_obs=tho_base, sensors=sensors,
                         sensing_rate=sensing_rate)
    K = len(run.t)
    lift = np.broadcast_to(xbar[0, nb:], (K, model.n_x - nb))
    return dataclasses.replace(
        run, x=ag.true_state(model, run.x, thp), xbar=np.hstack([run.xbar, lift]),
        x_act=ag.true_state(model, run.x_act, thp), theta_obs=tho, reference=reference)


def readings(plant: PlantRun, sensors: SensorModel, seed: int) -> np.ndarray:
    """What the sensors read, shape (K, n_y), T: clean field + N(0, σ²) noise, quantised
    to ``sensors.quantum_T`` (so ``readings / quantum_T`` are the counts the generated
    preprocess takes). Deterministic for a given ``seed``; saturated ones are not clipped
    (:func:`saturation_mask` says which)."""
    _require_noise(sensors)
    rng = np.random.default_rng(seed)
    raw = plant.y_clean + sensors.noise_std_T * rng.standard_normal(plant.y_clean.shape)
    if sensors.quantum_T > 0:
        raw = sensors.quantum_T * np.round(raw / sensors.quantum_T)
    return raw


def saturation_mask(raw: np.ndarray, sensors: SensorModel) -> np.ndarray:
    """Which readings (K, n_y) are saturated, shape (K, n_y) bool: the threshold of the
    generated preprocess (:func:`workbench.model.saturated` at ``sensors.saturation_T``
    and, as its count size, ``sensors.quantum_T``)."""
    return saturated(raw, sensors.saturation_T, sensors.quantum_T)


def measure(plant: PlantRun, sensors: SensorModel, seed: int) -> np.ndarray:
    """The estimators' input z_k, shape (K, n_y), T: readings minus map and calibration.

    Readings: :func:`readings`. A saturated one (:func:`saturation_mask`) is NaN in z:
    every estimator leaves a non-finite output out of its update for that sample (the
    observer's innovation, the EKF's update, the LM's residual), as the generated
    ``obs_step`` does with the outputs its preprocess marks invalid.
    """
    raw = readings(plant, sensors, seed)
    z = raw - plant.b_sub
    z[saturation_mask(raw, sensors)] = np.nan
    return z


def masked_counts(model: Model, z: np.ndarray) -> dict:
    """Masked (non-finite) samples of z (K, n_y) per sensor: ``{"outputs": {name: n},
    "sensors": {sensor: n of samples with any of its outputs masked}}``, only those with
    n > 0."""
    bad = ~np.isfinite(z)
    per_out = bad.sum(axis=0)
    sens: dict[int, np.ndarray] = {}
    for i, s in enumerate(model.output_sensors):
        if s is not None:
            sens[s] = sens.get(s, np.zeros(len(z), bool)) | bad[:, i]
    return {"outputs": {model.output_names[i]: int(n) for i, n in enumerate(per_out) if n},
            "sensors": {int(s): int(m.sum()) for s, m in sorted(sens.items()) if m.any()}}

