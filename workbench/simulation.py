"""Simulation: plant, sensors and metrics of the estimators -> :class:`SimulationResult`.

Data flow of one run (docs/simulation.md states every choice)::

    Reference (actuation rate)  --U(x̄, r, θ_plant)-->  plant ẋ = f(x, u, θ_plant)   (ZOH, RK2)
                                --U(x̄, r, θ_obs)---->  ū for the estimators
    plant state at the sensing instants --> field h + actuator map + Earth + noise,
        quantised --> saturated readings masked (NaN: no estimator uses them, as the
        generated preprocess masks them) --> the estimator subtracts its actuator map and
        its Earth calibration --> z_k --> observer (13) | EKF | Levenberg-Marquardt

The references come from :mod:`workbench.references`, the plant and the sensors from
:mod:`workbench.plant`, the estimators from :mod:`workbench.estimators`, the metrics and
the verdict from :mod:`workbench.metrics`, the gain from :mod:`workbench.gainlaws`
(checked against the model with :func:`~workbench.gainlaws.check_gain`). The plant runs
at the actuation rate (inputs held between ticks), the sensors and the estimators at the
sensing rate; both rates are options (default the model's). Every kernel is one CasADi
function evaluated over the whole horizon with ``mapaccum`` (estimators) or ``map``
(measurements), so a 60 s run at 0.94 kHz takes about a second.

Entry points: :func:`run` (one Monte Carlo study from :class:`SimulationOptions`),
:func:`workbench.roa.run` (region of attraction, :class:`~workbench.roa.RoaOptions`) and
:func:`workbench.section3.run` (a grid of paper cases such as the milli-roller's Section
III, :class:`~workbench.section3.Section3Options`); :func:`simulate` and
:func:`~workbench.roa.region_of_attraction` are the building blocks they call.
Saving and figures: :mod:`workbench.report.simulation`.

Nothing here knows the milli-roller: the sensor constants (quantisation step, saturation,
Earth field, the MLX90393's by default), the parameters that carry the modelling error
(default: the model's ``uncertain`` ones), the actuator map (the model's
``hardware.actuator_field``) and the paper's cases (a data file of the model package)
come in as options, model facts or arguments.
"""


from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from . import augment as ag
from .definition import SensorFacts
from .errors import ParameterError, check_cost, received
from .estimators import (
    ESTIMATORS,
    EstimatorOptions,
    EstimatorSet,
    build_estimators,
    check_estimators,
    noise_floors,
    run_estimator,
)
from .gainlaws import Gain, check_gain, pinv_gain
from .io import jsonable
from .metrics import FAR_FACTOR, MetricOptions, Metrics, aggregate, error_metrics, estimate_problem
from .model import Model
from .options import check_work, ranged, simulation_work_s, validate
from .plant import (
    PlantRun,
    SensorModel,
    delta_params_on,
    masked_counts,
    measure,
    measurement_variance,
    perturbed_theta,
    simulate_plant,
)
from .references import (
    FREQUENCY_HZ,
    LOOKAHEAD,
    SCENARIOS,
    Reference,
    make_reference,
    planar_state,
    reference_from_csv,
)

__all__ = ["DEFAULT_IC_M", "MODEL", "ProgressBar", "SimulationOptions", "SimulationResult",
           "build_reference", "certified_region_of", "default_xhat0", "gain_for",
           "parameter_estimates", "run", "simulate", "workspace_centre"]

UT = 1e-6  # T per µT
#: ``SimulationOptions.saturation_T`` value that takes the model's sensor range.
MODEL = "model"
ESTIMATOR_DEFAULTS = EstimatorOptions()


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
    timing_s : float or None
        Wall time of the run, s (set by :func:`run`).
    masked : tuple of dict
        Per seed, the samples masked as saturated (:func:`masked_counts`: per output and
        per sensor; empty dicts when none).
    valid : tuple of ndarray
        Per seed, shape (K, n_y) bool: which outputs the estimators used at each sample
        (False: masked as saturated); empty when not recorded.
    """

    plant: PlantRun
    estimates: dict
    metrics: dict
    seeds: tuple[int, ...]
    config: dict
    timing_s: float | None = None
    masked: tuple = ()
    metric_options: MetricOptions = MetricOptions()
    noise_floor: dict = field(default_factory=dict)
    valid: tuple = ()

    def saturation(self) -> dict:
        """The masked (saturated) samples over the run: the range, the samples per seed,
        and per sensor and output the most masked in any seed (JSON-ready; ``metrics.json``
        ``saturation``)."""
        rng = self.config.get("sensors", {}).get("saturation_T")
        K = len(self.plant.t)
        per_sensor: dict[str, int] = {}
        per_output: dict[str, int] = {}
        for m in self.masked:
            for k, n in m.get("sensors", {}).items():
                per_sensor[str(k)] = max(per_sensor.get(str(k), 0), n)
            for k, n in m.get("outputs", {}).items():
                per_output[k] = max(per_output.get(k, 0), n)
        return {"range_T": rng, "samples_per_seed": K,
                "masked_samples_per_sensor": per_sensor,
                "masked_samples_per_output": per_output,
                "masked_fraction_per_sensor": {k: v / K for k, v in per_sensor.items()},
                "rule": "a reading with |counts| >= floor(range / quantum) (|reading| >= "
                        "range without a quantum) is masked: no estimator uses it, as the "
                        "generated preprocess (workbench.model.saturated)"}

    @property
    def notes(self) -> list[str]:
        """One sentence per thing the metrics alone would not say but that is no failure:
        saturated readings masked (which sensors, how many samples). Empty when none."""
        sat = self.saturation()
        per = sat["masked_samples_per_sensor"]
        if not per:
            return []
        K = sat["samples_per_seed"]
        worst = ", ".join(f"sensor {k}: {n} ({n / K * 100:.2g} %)" for k, n in
                          sorted(per.items(), key=lambda kv: -kv[1]))
        rng = sat["range_T"]
        return [f"{len(per)} sensor(s) read at or beyond their ±{rng * 1e3:g} mT range: those "
                f"samples were masked (left out by every estimator, as the generated C "
                f"does), most in one seed of {K}: {worst}"]

    @property
    def problems(self) -> list[str]:
        """One sentence per failure the numbers alone would hide; empty when none.

        The plant left the workspace (the run was stopped there; then only divergence is
        judged, the truncated run says nothing about convergence), or an estimator
        diverged, ends far from the truth or did not converge in some seed
        (:func:`estimate_problem`). The simulation is ok only when this is empty: every
        requested estimator converged and stayed converged (docs/simulation.md).
        """
        out = []
        left = self.plant.left_workspace
        if left is not None:
            x = ", ".join(f"{v:.3g}" for v in left["x_mm"])
            out.append(f"the plant left the workspace at t = {left['t_s']:.3g} s at ({x}) mm "
                       f"(open-loop unstable or a bad input law); the run was stopped there: "
                       f"{left['duration_s']:.3g} of {left['requested_s']:.3g} s simulated")
        for name, ms in self.metrics.items():
            if left is not None:
                ms = [m for m in ms if m.diverged]
                seeds = [s for s, m in zip(self.seeds, self.metrics[name], strict=True)
                         if m.diverged]
            else:
                seeds = self.seeds
            p = estimate_problem(name, seeds, ms, self.metric_options,
                                 self.noise_floor.get(name)) if ms else None
            if p is not None:
                out.append(p)
        return out

    @property
    def ok(self) -> bool:
        """The simulation verdict: no :attr:`problems`."""
        return not self.problems

    def to_json(self) -> dict:
        """Configuration, the plant's deviation from the reference and the metrics of every
        estimator per seed and aggregated (lengths in mm); ``problems``: see
        :attr:`problems`."""
        dev = np.linalg.norm(self.plant.x[:, :2] - self.plant.xbar[:, :2], axis=1) * 1e3
        ref = self.plant.reference
        to_path = ref.path_distance()
        return {
            "config": self.config,
            "problems": self.problems,
            "notes": self.notes,
            "saturation": self.saturation(),
            "reference": None if to_path is None else {
                "name": ref.name,
                "mean_distance_to_path_mm": float(to_path.mean() * 1e3),
                "max_distance_to_path_mm": float(to_path.max() * 1e3)},
            "plant": {"mean_deviation_from_reference_mm": float(dev.mean()),
                      "max_deviation_from_reference_mm": float(dev.max()),
                      "path_length_mm": float(np.linalg.norm(
                          np.diff(self.plant.x[:, :2], axis=0), axis=1).sum() * 1e3)},
            "estimators": {
                name: {"aggregate": aggregate(ms),
                       "per_seed": [{"seed": s, **m.to_json()}
                                    for s, m in zip(self.seeds, ms, strict=True)]}
                for name, ms in self.metrics.items()},
            "noise_floor_mm": {k: v * 1e3 for k, v in self.noise_floor.items()},
        }


def simulate(model: Model, reference: Reference, gain: Gain, *, x0: Sequence[float],
             xhat0: Sequence[float] | None = None, estimators: Sequence[str] = ESTIMATORS,
             seeds: Sequence[int] = (0,), delta: float = 0.0,
             delta_params: Sequence[str] = (), sensors: SensorModel | None = None,
             sensing_rate: float | None = None,
             options: EstimatorOptions = ESTIMATOR_DEFAULTS,
             metric_options: MetricOptions | None = None,
             bar: ProgressBar | None = None,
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
        The observer gain; ``model`` is restricted to its outputs after the identity
        check (:func:`~workbench.gainlaws.check_gain`).
    x0 : (n_x,) m
        True initial state.
    xhat0 : (n_x,) m, optional
        Initial estimate of every estimator; default the workspace centre.
    delta, delta_params
        The plant's parameters ``delta_params`` are (1 + delta) times the observer's.
    sensors : SensorModel, optional
        Default ``SensorModel()`` (the model's noise, no quantisation, no range); a noise
        left to the model (None) is the model's (:meth:`SensorModel.for_model`).
    sensing_rate : float, optional
        Sensing and estimation rate, Hz; default the model's ``sensor.sensing_rate_hz``.
    metric_options : MetricOptions, optional
        Default ``MetricOptions()``.
    bar : ProgressBar, optional
        Advanced after each (seed, estimator) run.
    estimator_set, plant : optional
        Reuse compiled estimators or a plant run (it must come from the same reference,
        x0, delta and sensor settings other than the noise, which only :func:`measure`
        uses).
    """
    model = check_gain(model, gain)
    names = check_estimators(estimators)
    seeds = tuple(int(s) for s in seeds)
    if not seeds:
        raise ParameterError(received("seeds", seeds, "at least one seed"))
    sensors = (SensorModel() if sensors is None else sensors).for_model(model)
    if sensing_rate is None:
        sensing_rate = model.sensor.sensing_rate_hz
    metric_options = MetricOptions() if metric_options is None else metric_options
    tho = model.theta_nominal
    thp = perturbed_theta(ag.plant_model(model), delta, delta_params)
    if plant is None:
        plant = simulate_plant(model, reference, x0, theta_plant=thp, theta_obs=tho,
                               sensors=sensors, sensing_rate=sensing_rate)
    est = estimator_set or build_estimators(model, gain, plant.Ts, plant.seg_dt.shape[1],
                                            options)
    xh0 = workspace_centre(model) if xhat0 is None else np.asarray(xhat0, float)
    var = measurement_variance(sensors)
    # the metrics are the true model's states; an augmented parameter's error is reported
    # on its own (config["augmented"]), in its unit
    nm = ag.plant_model(model).n_x
    estimates = {n: [] for n in names}
    metrics = {n: [] for n in names}
    masked = []
    valid = []
    for s in seeds:
        z = measure(plant, sensors, s)
        masked.append(masked_counts(model, z))
        valid.append(np.isfinite(z))
        for n in names:
            X = run_estimator(est, n, plant, z, xh0, var)
            estimates[n].append(X)
            metrics[n].append(error_metrics(plant.x[:, :nm], X[:, :nm], plant.sensing_rate,
                                            metric_options, model.workspace[:nm]))
            if bar is not None:
                bar(f"seed {s} {n}")
    config = {
        "model": model.identity, "reference": reference.name,
        "states": [{"name": s.name, "unit": s.unit} for s in model.states],
        "inputs": [{"name": s.name, "unit": s.unit} for s in model.inputs],
        "duration_s": reference.duration, "actuation_rate_hz": reference.rate,
        "plant_left_workspace": plant.left_workspace,
        "sensing_rate_hz": sensing_rate, "x0_mm": (np.asarray(x0) * 1e3).tolist(),
        "xhat0_mm": (xh0 * 1e3).tolist(), "seeds": list(seeds), "delta": delta,
        "delta_params": list(delta_params),
        "sensors": {"noise_std_T": sensors.noise_std_T, "quantum_T": sensors.quantum_T,
                    "saturation_T": sensors.saturation_T
                    if math.isfinite(sensors.saturation_T) else None,
                    "earth_field_T": list(sensors.earth_field_T),
                    "earth_calibration_error_T": list(sensors.earth_calibration_error_T),
                    "map_error": sensors.map_error,
                    "actuator_map": sensors.actuator_extra(model),
                    "plant_output": sensors.plant_output},
        "gain": {"kind": gain.kind, "alpha": gain.alpha, "source": gain.source,
                 "n_outputs": len(gain.outputs)},
        "estimator_options": {"integrator": options.integrator, "schedule": options.schedule,
                              "ekf_velocity_std_m_s": options.ekf_velocity_std_m_s,
                              "ekf_p0_std_m": options.ekf_p0_std_m,
                              "lm_iterations": options.lm_iterations},
        "metric_options": {"threshold_m": metric_options.threshold_m,
                           "window_s": metric_options.window_s,
                           "min_hold_fraction": metric_options.min_hold,
                           "steady_from": metric_options.steady_from,
                           "far_factor": FAR_FACTOR},
    }
    estimates = {k: np.array(v) for k, v in estimates.items()}
    if ag.is_augmented(model):
        config["augmented"] = parameter_estimates(model, plant, estimates, metrics)
    # what the Gaussian sensor noise alone leaves each estimator (the far-from-truth check)
    floors = noise_floors(est, plant, sensors.noise_std_T ** 2, names,
                          metric_options.steady_from, nm)
    return SimulationResult(plant, estimates, metrics, seeds, config, masked=tuple(masked),
                            metric_options=metric_options, noise_floor=floors,
                            valid=tuple(valid))


def parameter_estimates(model: Model, plant: PlantRun, estimates: Mapping[str, np.ndarray],
                        metrics: Mapping[str, Sequence[Metrics]]) -> dict:
    """The augmented parameters' true values and estimates (their SI units): for each
    estimator the mean over seeds of the estimate averaged after the position converged
    (over the final second when it did not), and its error relative to the truth."""
    nb, K = model.n_base, len(plant.t)
    truth = plant.x[0, nb:]
    last = max(int(round(plant.sensing_rate)), 1)
    out = {"names": list(model.augmented),
           "units": [s.unit for s in model.states[nb:]],
           "nominal": plant.xbar[0, nb:].tolist(), "true": truth.tolist(), "estimators": {}}
    for name, X in estimates.items():
        means = []
        for X_s, m in zip(X, metrics[name], strict=True):
            k0 = int(round(m.convergence_s * plant.sensing_rate)) if m.converged else K - last
            means.append(np.nanmean(X_s[k0:, nb:], axis=0))
        est = np.mean(means, axis=0)
        out["estimators"][name] = {"estimate": est.tolist(),
                                   "relative_error": ((est - truth) / truth).tolist()}
    return jsonable(out)


# =========================================================================== typed options
#: The initial position of a built-in reference when none is given: the paper's I.C.2, m.
DEFAULT_IC_M: tuple[float, float] = (-5e-3, 5e-3)


def finite_number(v) -> bool:
    """Whether ``v`` is a finite int or float (not a bool)."""
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def check_pair(key: str, v, unit: str) -> None:
    """Refuse ``v`` unless it is two finite numbers (x, y) in ``unit`` (one line naming
    ``key``)."""
    if not (isinstance(v, tuple | list) and len(v) == 2 and all(finite_number(c) for c in v)):
        raise ParameterError(received(key, v, f"two finite numbers (x, y) in {unit}"))


#: Largest number of simulation steps one seed may ask for (2e6 = 1000 s at 2 kHz).
MAX_STEPS = 2_000_000

@dataclass(frozen=True)
class SimulationOptions:
    """One Monte Carlo study (``workbench simulate``); its defaults are the CLI's.

    The sensor noise, quantum, range and the two rates default to the model's own
    (``None`` / :data:`MODEL`: the parameter file's ``[noise] std`` and
    ``model.sensor``, a :class:`~workbench.model.SensorFacts`; for the milli-roller the
    paper's MLX90393 array, 10 µT, 0.16 µT steps, ±5 mT, 2 kHz actuation, 0.94 kHz
    sensing); :meth:`for_model` fills them in, and every entry point calls it. The Earth
    field defaults to (0, 20, −44) µT.

    Attributes
    ----------
    scenario : str
        A built-in reference (``"circle"``, ``"square"``, ``"sine"``) through the initial
        position, or the path of a CSV file with a header naming t, x, y (s, mm).
    ic_m : tuple of float or None
        True initial position (x, y) of a built-in reference, m; None:
        :data:`DEFAULT_IC_M`. A CSV reference starts at its first point (no ``ic_m``).
    xhat0_m : tuple of float or None
        Initial estimate (x, y) of every estimator, m (further states mid-workspace);
        None: :func:`default_xhat0` (the workspace centre, moved onto the gain's
        certified region of attraction when the start lies outside it).
    duration_s : float
        Run length, s.
    frequency_hz : float
        Actuator rotation frequency |Ω|/2π, Hz (the phase coordinate advances 2π·f·t).
    lookahead_m : float
        Look-ahead distance of the reference's steering along the named path, m
        (:func:`~workbench.references.follow_path`).
    size_m : float or None
        Circle diameter / square side / sine span, m; None: 20 / 28 / 20 mm.
    delta : float
        Modelling error: the plant's ``delta_params`` are (1 + delta) times the observer's.
    delta_params : tuple of str or None
        Parameters carrying the modelling error; None: the model's ``uncertain`` ones.
    delta_on : {"all", "h", "f"}
        Of those, all, or only those the measurement h depends on (``"h"``), or only the
        others (``"f"``: they act through f or the feed-forward), see
        :func:`parameter_sides`.
    seeds, seed0 : int
        Number of Monte Carlo seeds and the first one (seeds seed0, seed0 + 1, ...).
    noise_std_T : float or None
        White Gaussian noise std per output, T; None: the model's ``noise_std``.
    quantum_T : float or None
        Quantisation step of the readings, T (0: none); None: ``model.sensor.quantum_T``.
    saturation_T : float, None or "model"
        Sensor range ±, T (None: none); :data:`MODEL`: ``model.sensor.range_T``.
    earth_field_T, earth_calibration_error_T : tuple of float
        Earth field (x, y, z) at the sensors and the error of its calibration, T.
    map_error : float
        Relative error of the estimator's actuator map, 1.
    plant_output : str or None
        The plant measures this model extra instead of h (see :class:`SensorModel`;
        milli-roller ``y_lag``: the lag of the roller's dipole behind B), None: h.
    sensing_rate_hz, actuation_rate_hz : float or None
        Sensing/estimation rate and actuation/plant rate, Hz; None: the model's
        (``model.sensor``).
    estimators : tuple of str
        Any of ``"observer"``, ``"ekf"``, ``"lm"``.
    gain_rate_per_s : float
        Rate of the least-squares gain L = rate·pinv(∂h/∂x) used when no gain is given, 1/s.
    integrator, schedule : str
        See :class:`~workbench.estimators.EstimatorOptions`.
    ekf_velocity_std_m_s, ekf_p0_std_m : float
        EKF process noise (std of unmodelled velocity, m/s) and initial std, m.
    lm_iterations : int
        Levenberg-Marquardt iterations per sample.
    threshold_m, window_s : float
        Convergence: the trailing ``window_s`` mean of ‖e‖ stays below ``threshold_m``.
    """

    scenario: str = "circle"
    ic_m: tuple[float, ...] | None = None
    xhat0_m: tuple[float, ...] | None = None
    duration_s: float = ranged(60.0, None, 1e6, "s", gt=0)
    frequency_hz: float = ranged(FREQUENCY_HZ, 0, 1e4, "Hz")
    lookahead_m: float = ranged(LOOKAHEAD, None, 1.0, "m", gt=0)
    size_m: float | None = ranged(None, None, 1.0, "m", gt=0)
    delta: float = ranged(0.0, None, 10, "1", gt=-1)
    delta_params: tuple[str, ...] | None = None
    delta_on: Literal["all", "h", "f"] = "all"
    seeds: int = ranged(5, 1)
    seed0: int = ranged(0, 0, 2**32 - 1)
    noise_std_T: float | None = ranged(None, 0, 0.1, "T")
    quantum_T: float | None = ranged(None, 0, 0.1, "T")
    saturation_T: float | Literal["model"] | None = ranged("model", None, 100, "T", gt=0)
    earth_field_T: tuple[float, float, float] = ranged((0.0, 20 * UT, -44 * UT), -1e-3, 1e-3,
                                                        "T")
    earth_calibration_error_T: tuple[float, float, float] = ranged((0.0, 0.0, 0.0), -1e-3,
                                                                   1e-3, "T")
    map_error: float = ranged(0.0, None, 10, "1", gt=-1)
    plant_output: str | None = None
    sensing_rate_hz: float | None = ranged(None, 1, 1e6, "Hz")
    actuation_rate_hz: float | None = ranged(None, 1, 1e6, "Hz")
    estimators: tuple[str, ...] = ranged(ESTIMATORS, unique=True)
    gain_rate_per_s: float = ranged(5.0, None, 1e6, "1/s", gt=0)
    integrator: Literal["zoh", "euler"] = "zoh"
    schedule: Literal["reference", "estimate"] = "reference"
    ekf_velocity_std_m_s: float = ranged(1e-3, None, 100, "m/s", gt=0)
    ekf_p0_std_m: float = ranged(10e-3, None, 10, "m", gt=0)
    lm_iterations: int = ranged(4, 1, 1000)
    threshold_m: float = ranged(1e-3, None, 1, "m", gt=0)
    window_s: float = ranged(0.5, None, 1e6, "s", gt=0)

    def __post_init__(self):
        validate(self)
        if not (
                self.scenario in SCENARIOS or self.scenario.lower().endswith(".csv")
                or Path(self.scenario).is_file()):
            raise ParameterError(received("scenario", self.scenario,
                                          f"one of {', '.join(SCENARIOS)} or a CSV file"))
        if self.ic_m is not None:
            check_pair("ic_m", self.ic_m, "m")
            if self.scenario not in SCENARIOS:
                raise ParameterError(received("ic_m", self.ic_m, "no initial position with a "
                                              "CSV reference (the plant starts at its first "
                                              "point)"))
        if self.xhat0_m is not None:
            check_pair("xhat0_m", self.xhat0_m, "m")
        # bound the run before it starts (issue #11): 200 s at 2 kHz, one seed, three
        # estimators take about 35 s and 0.6 GB (workbench simulate --duration 200 --seeds 1)
        steps = self.duration_s * max(*self._rates)
        check_cost("duration_s", self.duration_s, steps, MAX_STEPS, "simulation steps per seed "
                   "(duration x rate)", "shorten the run or lower the rates")
        check_cost("seeds", self.seeds, steps * self.seeds, MAX_STEPS * 10,
                   "simulation steps over all seeds", "use fewer seeds or a shorter run")
        check_cost("lm_iterations", self.lm_iterations, self.lm_iterations, 1000,
                   "iterations per sample")
        check_work("seeds", self.seeds, simulation_work_s(
            self.duration_s, max(*self._rates), self.seeds), "seeds x (set-up + steps)",
            "use fewer seeds or a shorter run")
        object.__setattr__(self, "estimators", check_estimators(self.estimators))

    @property
    def _rates(self) -> tuple[float, float]:
        """(actuation, sensing) rate, Hz; unresolved ones at the :class:`SensorFacts`
        defaults (for the cost bound at construction; :meth:`for_model` checks again)."""
        return (SensorFacts.actuation_rate_hz if self.actuation_rate_hz is None
                else self.actuation_rate_hz,
                SensorFacts.sensing_rate_hz if self.sensing_rate_hz is None
                else self.sensing_rate_hz)

    def for_model(self, model: Model):
        """These options with the model's sensor noise, quantum, range and rates where they
        are left to the model (None / :data:`MODEL`)."""
        facts = model.sensor
        fill = {}
        if self.noise_std_T is None:
            fill["noise_std_T"] = float(model.noise_std[0])
        if self.quantum_T is None:
            fill["quantum_T"] = facts.quantum_T
        if self.saturation_T == MODEL:
            fill["saturation_T"] = facts.range_T if math.isfinite(facts.range_T) else None
        if self.sensing_rate_hz is None:
            fill["sensing_rate_hz"] = facts.sensing_rate_hz
        if self.actuation_rate_hz is None:
            fill["actuation_rate_hz"] = facts.actuation_rate_hz
        return dataclasses.replace(self, **fill) if fill else self

    @property
    def resolved(self) -> bool:
        """Whether no value is left to the model (:meth:`for_model`)."""
        return None not in (self.noise_std_T, self.quantum_T, self.sensing_rate_hz,
                            self.actuation_rate_hz) and self.saturation_T != MODEL

    def _require_resolved(self, what: str) -> None:
        if not self.resolved:
            raise ParameterError(received(
                what, "options with the model's sensor values unresolved",
                "options.for_model(model) first (noise, quantum, range and rates default to "
                "the model's)"))

    # -- the pieces the library functions take ----------------------------------------
    @property
    def sensors(self) -> SensorModel:
        """The :class:`SensorModel` of these options (after :meth:`for_model`)."""
        self._require_resolved("sensors")
        return SensorModel(
            noise_std_T=self.noise_std_T, quantum_T=self.quantum_T,
            saturation_T=math.inf if self.saturation_T is None else self.saturation_T,
            earth_field_T=tuple(self.earth_field_T),
            earth_calibration_error_T=tuple(self.earth_calibration_error_T),
            map_error=self.map_error, plant_output=self.plant_output)

    @property
    def estimator_options(self) -> EstimatorOptions:
        return EstimatorOptions(integrator=self.integrator,
                                ekf_velocity_std_m_s=self.ekf_velocity_std_m_s,
                                ekf_p0_std_m=self.ekf_p0_std_m,
                                lm_iterations=self.lm_iterations, schedule=self.schedule)

    @property
    def metric_options(self) -> MetricOptions:
        return MetricOptions(threshold_m=self.threshold_m, window_s=self.window_s)

    @property
    def seed_list(self) -> tuple[int, ...]:
        return tuple(range(self.seed0, self.seed0 + self.seeds))

    def delta_params_for(self, model: Model) -> list[str]:
        """``delta_params`` (or the model's uncertain parameters) on the side ``delta_on``."""
        plant = ag.plant_model(model)   # an augmented model's error is its true model's
        names = list(plant.definition.uncertain if self.delta_params is None
                     else self.delta_params)
        return delta_params_on(plant, names, self.delta_on)



def build_reference(model: Model, options: SimulationOptions) -> Reference:
    """The reference of ``options``: a built-in shape from ``ic_m`` or the CSV file."""
    options = options.for_model(model)
    if options.scenario in SCENARIOS:
        ic = DEFAULT_IC_M if options.ic_m is None else options.ic_m
        return make_reference(model, options.scenario, np.array(ic),
                              duration=options.duration_s, size=options.size_m,
                              lookahead=options.lookahead_m, frequency=options.frequency_hz,
                              rate=options.actuation_rate_hz)
    return reference_from_csv(model, options.scenario, duration=options.duration_s,
                              frequency=options.frequency_hz, rate=options.actuation_rate_hz,
                              lookahead=options.lookahead_m)


class ProgressBar:
    """A tqdm progress bar on stderr (nothing when disabled), called after each run.

    The one progress convention: every ``run`` takes ``progress: bool`` and opens one of
    these (``with ProgressBar(progress, total, desc) as bar``); the building blocks it
    calls advance it (``bar(label)``).
    """

    def __init__(self, enabled: bool, total: int, desc: str):
        self.bar = None
        if enabled:
            from tqdm import tqdm
            self.bar = tqdm(total=total, desc=desc, file=sys.stderr, leave=False,
                            dynamic_ncols=True)

    def __call__(self, label: str = "") -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(label)
            self.bar.update(1)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.close()
        return False


def gain_for(model: Model, gain: Gain | None, options: SimulationOptions):
    """(model restricted to the gain's outputs, gain): the identity check, or the
    least-squares gain of ``options`` when ``gain`` is None."""
    if gain is None:
        gain = pinv_gain(model, options.gain_rate_per_s)
    return check_gain(model, gain), gain


def workspace_centre(model: Model) -> np.ndarray:
    """The middle of the model's workspace range in every state, (n_x,), state units."""
    return np.asarray(model.workspace, float).mean(axis=1)


def certified_region_of(gain: Gain, n_x: int) -> tuple[np.ndarray, float] | None:
    """(P, c) of the certified region of attraction {e : eᵀPe ≤ c} that ``gain`` carries
    (``gains.json`` → ``certificate.region``, :mod:`workbench.certificate`), or None when
    it carries none, an empty one (c = 0) or one for another state dimension."""
    info = gain.info if isinstance(gain.info, Mapping) else {}
    cert = info.get("certificate")
    region = cert.get("region") if isinstance(cert, Mapping) else None
    if not isinstance(region, Mapping):
        return None
    try:
        P = np.asarray(region.get("P"), float)
        c = float(region.get("level"))
    except (TypeError, ValueError):
        return None
    if P.shape != (n_x, n_x) or not (math.isfinite(c) and c > 0) or not np.isfinite(P).all():
        return None
    return P, c


def default_xhat0(model: Model, gain: Gain, x0: Sequence[float]) -> tuple[np.ndarray, str]:
    """The initial estimate when none is given, and the rule that chose it.

    The workspace centre (:func:`workspace_centre`: what an estimator knows before the
    first reading). When ``gain`` carries a certified region of attraction
    (:func:`certified_region_of`) and the centre lies outside it around the true start
    ``x0``, the estimate starts instead on the region's boundary on the way from ``x0``
    to the centre, x̂0 = x0 + s·(centre − x0) with s = √(c / dᵀPd): the largest initial
    error toward the centre that the certificate covers. A run from that default tests
    what the gain certifies; a start beyond it is the user's to give (``xhat0_m``).

    Returns
    -------
    xhat0 : ndarray, shape (n_x,)
        State units (m).
    rule : str
        Which rule applied (recorded as ``config["xhat0_rule"]``).
    """
    x0 = np.asarray(x0, float).ravel()
    centre = workspace_centre(model)
    region = certified_region_of(gain, model.n_x)
    if region is None:
        return centre, "workspace centre"
    P, c = region
    d = centre - x0
    v = float(d @ P @ d)
    if v <= c:
        return centre, "workspace centre (inside the gain's certified region around the start)"
    s = math.sqrt(c / v)
    return x0 + s * d, (f"the gain's certified region boundary toward the workspace centre "
                        f"({s * math.sqrt(float(d @ d)) * 1e3:.3g} of "
                        f"{math.sqrt(float(d @ d)) * 1e3:.3g} mm from the start)")


# =========================================================================== entry points
def run(model: Model, gain: Gain | None = None, options: SimulationOptions = SimulationOptions(),
        *, progress: bool = False) -> SimulationResult:
    """One Monte Carlo study as ``workbench simulate`` runs it (without writing).

    Parameters
    ----------
    model : Model
        The observer's model; it is restricted to the gain's outputs
        (:func:`~workbench.gainlaws.check_gain`).
    gain : Gain, optional
        The observer gain (e.g. ``GainDesign.to_gain()`` or ``load_gain``); default the
        least-squares gain at ``options.gain_rate_per_s``.
    options : SimulationOptions
    progress : bool
        A progress bar on stderr.

    Returns
    -------
    SimulationResult
        With ``config["scenario_arg"]``, ``config["frequency_hz"]`` and ``timing_s``.
    """
    t0 = time.perf_counter()
    options = options.for_model(model)
    model, gain = gain_for(model, gain, options)
    ref = build_reference(model, options)
    x0 = ref.xbar[0]  # every reference starts at its first point (the IC for built-in shapes)
    if options.xhat0_m is None:
        xhat0, rule = default_xhat0(model, gain, x0)
    else:
        xhat0, rule = planar_state(model, options.xhat0_m)[0], "given (xhat0_m)"
    with ProgressBar(progress, options.seeds * len(options.estimators), "simulate") as bar:
        res = simulate(model, ref, gain, x0=x0, xhat0=xhat0, estimators=options.estimators,
                       seeds=options.seed_list, delta=options.delta,
                       delta_params=options.delta_params_for(model), sensors=options.sensors,
                       sensing_rate=options.sensing_rate_hz, options=options.estimator_options,
                       metric_options=options.metric_options, bar=bar)
    config = {**res.config, "scenario_arg": options.scenario,
              "frequency_hz": options.frequency_hz, "xhat0_rule": rule}
    return dataclasses.replace(res, config=config, timing_s=time.perf_counter() - t0)


