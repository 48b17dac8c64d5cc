"""Simulation: plant, sensors and metrics of the estimators -> :class:`SimulationResult`.

Data flow of one run (docs/simulation.md states every choice)::

    Reference (actuation rate)  --U(x̄, r, θ_plant)-->  plant ẋ = f(x, u, θ_plant)   (ZOH, RK2)
                                --U(x̄, r, θ_obs)---->  ū for the estimators
    plant state at the sensing instants --> field h + actuator map + Earth + noise,
        quantised --> saturated readings masked (NaN: no estimator uses them, as the
        generated preprocess masks them) --> the estimator subtracts its actuator map and
        its Earth calibration --> z_k --> observer (13) | EKF | Levenberg-Marquardt

The references come from :mod:`workbench.references`, the estimators from
:mod:`workbench.estimators`, the gain from :mod:`workbench.gainlaws` (checked against the
model with :func:`~workbench.gainlaws.check_gain`). The plant runs at the actuation rate
(inputs held between ticks), the sensors and the estimators at the sensing rate; both
rates are options. Every kernel is one CasADi function evaluated over the whole horizon
with ``mapaccum`` (estimators) or ``map`` (measurements), so a 60 s run at 0.94 kHz takes
about a second.

Entry points: :func:`run` (one Monte Carlo study from :class:`SimulationOptions`),
:func:`run_roa` (region of attraction, :class:`RoaOptions`) and :func:`run_section3`
(a grid of paper cases such as the milli-roller's Section III, :class:`Section3Options`);
:func:`simulate` and :func:`region_of_attraction` are the building blocks they call.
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
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import casadi as ca
import numpy as np

from . import augment as ag
from .bulk import map_columns
from .errors import ModelError, ParameterError, check_cost, received
from .estimators import (
    ESTIMATORS,
    EstimatorOptions,
    EstimatorSet,
    build_estimators,
    check_estimators,
    horizons,
    mean_norm,
    noise_bound,
    run_estimator,
)
from .gainlaws import Gain, check_gain, pinv_gain
from .io import jsonable, read_toml
from .model import Model, SensorFacts, saturated
from .options import check_ranges, check_work, ranged, simulation_work_s
from .references import (
    FREQUENCY_HZ,
    LOOKAHEAD,
    SCENARIOS,
    Reference,
    check_scenario,
    make_reference,
    planar_state,
    reference_from_csv,
)

#: ``SensorModel.actuator_map`` value that takes the map the model declares
#: (``model.hardware.actuator_field``).
HARDWARE = "hardware"
UT = 1e-6  # T per µT
#: ``SimulationOptions.saturation_T`` value that takes the model's sensor range.
MODEL = "model"
ESTIMATOR_DEFAULTS = EstimatorOptions()


# =========================================================================== sensors and metrics
@dataclass(frozen=True)
class SensorModel:
    """What the sensors add to the model's field outputs and what the estimator subtracts.

    Attributes
    ----------
    noise_std : float
        Standard deviation of the white Gaussian noise on every output, T.
    quantum : float
        Quantisation step of the readings, T (0: none).
    saturation : float
        Sensor range ±, T (inf: none). A reading at or beyond it (in counts of
        ``quantum`` when that is > 0, :func:`workbench.model.saturated`, the threshold of
        the generated preprocess) is saturated: masked, no estimator uses it.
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

    noise_std: float = 10e-6
    quantum: float = 0.0
    saturation: float = math.inf
    earth_field: tuple[float, float, float] = (0.0, 0.0, 0.0)
    earth_calibration_error: tuple[float, float, float] = (0.0, 0.0, 0.0)
    map_error: float = 0.0
    actuator_map: str | None = HARDWARE
    plant_output: str | None = None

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

    def actuator_extra(self, model: Model) -> str | None:
        """The model extra that gives the actuator field, or None (see ``actuator_map``)."""
        if self.actuator_map == HARDWARE:
            return model.hardware.actuator_field
        return self.actuator_map


#: ``Metrics.ss_mae`` is the mean ‖e‖ from this fraction of the run on: the steady state
#: after the transient (docs/simulation.md, "Metrics").
STEADY_FROM = 0.5
#: An estimate *ends far from the truth* when the mean ‖e‖ over the run's final window
#: exceeds this many times the larger of its noise floor and the convergence threshold
#: (:func:`far_limit`; why 5: docs/simulation.md, "Metrics").
FAR_FACTOR = 5.0


@dataclass(frozen=True)
class MetricOptions:
    """Convergence and the steady-state window of the metrics.

    Attributes
    ----------
    threshold : float
        Converged: the trailing ``window`` mean of ‖e‖ stays below this, m ...
    window : float
        ... over this many seconds ...
    min_hold : float
        ... to the end of the run, for at least this fraction of it (so that a wandering
        error that dips below the threshold just before the end does not count).
    steady_from : float
        ``ss_mae`` averages ‖e‖ from this fraction of the run on (0 < f < 1).
    """

    threshold: float = 1e-3
    window: float = 0.5
    min_hold: float = 0.1
    steady_from: float = STEADY_FROM

    def __post_init__(self):
        def number(v):
            return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        for key, unit in (("threshold", "m"), ("window", "s")):
            v = getattr(self, key)
            if not (number(v) and v > 0):
                raise ParameterError(received(key, v, f"a number > 0 in {unit}"))
        if not (number(self.min_hold) and 0 <= self.min_hold < 1):
            raise ParameterError(received("min_hold", self.min_hold, "a fraction 0 <= f < 1"))
        if not (number(self.steady_from) and 0 < self.steady_from < 1):
            raise ParameterError(received("steady_from", self.steady_from,
                                          "a fraction 0 < f < 1 of the run"))


@dataclass(frozen=True)
class Metrics:
    """Errors of one estimate against the truth (SI: m, s).

    ``mae`` is the paper's MAE = mean ‖e‖ (Euclidean) over the whole run; ``mae_xy`` the
    mean |e_i| per state and ``std_xy`` the standard deviation of e_i; ``ss_mae`` the
    steady-state error, mean ‖e‖ over the run from ``MetricOptions.steady_from`` (the
    second half; :func:`steady_mae`), whether or not the estimate converged;
    ``convergence_s`` the convergence time (nan if it never converged) and ``converged``
    whether it did; ``final_window_error`` the mean ‖e‖ over the final
    ``MetricOptions.window`` (what :data:`FAR_FACTOR` is checked on).
    ``diverged_s`` is the first instant the estimate was non-finite or far outside the
    workspace (:func:`departure`, margin :data:`ESTIMATE_MARGIN`), nan if never;
    ``diverged_at`` the last finite estimate there (m).
    """

    mae: float
    mae_xy: tuple[float, ...]
    std_xy: tuple[float, ...]
    ss_mae: float
    convergence_s: float
    converged: bool
    max_error: float
    final_error: float
    diverged_s: float = math.nan
    diverged_at: tuple[float, ...] | None = None
    final_window_error: float = math.nan

    @property
    def diverged(self) -> bool:
        return not math.isnan(self.diverged_s)

    def to_json(self) -> dict:
        """JSON-ready (lengths in mm, NaN as None)."""
        return jsonable({
            "diverged": self.diverged,
            "diverged_at_s": self.diverged_s,
            "diverged_at_mm": None if self.diverged_at is None
            else [v * 1e3 for v in self.diverged_at],
            "mae_mm": self.mae * 1e3,
            "mae_xy_mm": [v * 1e3 for v in self.mae_xy],
            "std_xy_mm": [v * 1e3 for v in self.std_xy],
            "ss_mae_mm": self.ss_mae * 1e3,
            "convergence_s": self.convergence_s,
            "converged": self.converged,
            "max_error_mm": self.max_error * 1e3,
            "final_error_mm": self.final_error * 1e3,
            "final_window_error_mm": self.final_window_error * 1e3,
        })


def steady_start(n_samples: int, fraction: float = STEADY_FROM) -> int:
    """Index of the first sample of the steady-state window: round(fraction · K)."""
    return min(int(round(fraction * n_samples)), max(n_samples - 1, 0))


def steady_mae(x_true: np.ndarray, x_hat: np.ndarray, fraction: float = STEADY_FROM) -> float:
    """The steady-state error: mean ‖x − x̂‖ over the samples from ``fraction`` of the run
    on (:func:`steady_start`) and over any leading axes of ``x_hat`` (seeds), m.

    This is ``Metrics.ss_mae``, the one definition every report, table and the trade-off
    use (docs/simulation.md, "Metrics").

    Parameters
    ----------
    x_true : ndarray, shape (K, n_x)
        True states, state units (m).
    x_hat : ndarray, shape (..., K, n_x)
        Estimates, e.g. (n_seeds, K, n_x).
    """
    x_true, x_hat = np.asarray(x_true, float), np.asarray(x_hat, float)
    k0 = steady_start(x_true.shape[0], fraction)
    return float(np.linalg.norm(x_hat[..., k0:, :] - x_true[k0:], axis=-1).mean())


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


#: The plant has left the workspace when it is this fraction of the workspace's width
#: outside it (on any state); an estimate has diverged at :data:`ESTIMATE_MARGIN` widths.
PLANT_MARGIN = 0.25
ESTIMATE_MARGIN = 1.0


def departure(x: np.ndarray, workspace: np.ndarray, margin: float) -> int | None:
    """First row of ``x`` (K, n_x) that is non-finite or outside ``workspace`` (n_x, 2)
    widened by ``margin`` times its width on each side; None if every row is inside."""
    ws = np.asarray(workspace, float)
    w = ws[:, 1] - ws[:, 0]
    lo, hi = ws[:, 0] - margin * w, ws[:, 1] + margin * w
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(x).all(axis=1) | (x < lo).any(axis=1) | (x > hi).any(axis=1)
    return int(np.argmax(bad)) if bad.any() else None


def _last_finite(x: np.ndarray, k: int) -> tuple[float, ...]:
    """The state at row k, or the last finite one before it (m)."""
    for i in range(k, -1, -1):
        if np.isfinite(x[i]).all():
            return tuple(map(float, x[i]))
    return tuple(math.nan for _ in x[0])


def error_metrics(x_true: np.ndarray, x_hat: np.ndarray, rate: float,
                  options: MetricOptions = MetricOptions(),
                  workspace: np.ndarray | None = None) -> Metrics:
    """Metrics of an estimate (K, n_x) against the truth (K, n_x), both m; with
    ``workspace`` (n_x, 2) also where the estimate diverged (:data:`ESTIMATE_MARGIN`)."""
    kd = None if workspace is None else departure(x_hat, workspace, ESTIMATE_MARGIN)
    e = x_true - x_hat
    en = np.linalg.norm(e, axis=1)
    k = int(convergence_index(en, rate, options))
    K = len(en)
    conv = k < K and (K - k) >= options.min_hold * K
    w = min(max(int(round(options.window * rate)), 1), K)
    return Metrics(
        mae=float(en.mean()), mae_xy=tuple(map(float, np.abs(e).mean(axis=0))),
        std_xy=tuple(map(float, e.std(axis=0))),
        ss_mae=steady_mae(x_true, x_hat, options.steady_from),
        convergence_s=k / rate if conv else math.nan, converged=bool(conv),
        max_error=float(en.max()), final_error=float(en[-1]),
        diverged_s=math.nan if kd is None else kd / rate,
        diverged_at=None if kd is None else _last_finite(x_hat, kd),
        final_window_error=float(en[-w:].mean()))


def aggregate(metrics: Sequence[Metrics]) -> dict:
    """Mean and standard deviation over seeds (nan-aware: a seed without a convergence
    time, or with a non-finite error, is left out of that key's mean)."""
    js = [m.to_json() for m in metrics]
    out = {"n_seeds": len(js), "converged_fraction": float(np.mean([m.converged for m in metrics])),
           "diverged_fraction": float(np.mean([m.diverged for m in metrics]))}
    for key in ("mae_mm", "mae_xy_mm", "std_xy_mm", "ss_mae_mm", "convergence_s",
                "max_error_mm", "final_error_mm", "final_window_error_mm"):
        a = np.array([np.nan if j[key] is None else j[key] for j in js], float)
        ok = ~np.isnan(a).any(axis=tuple(range(1, a.ndim))) if a.ndim > 1 else ~np.isnan(a)
        if not ok.any():
            out[key] = {"mean": None, "std": None}
            continue
        mean, std = a[ok].mean(axis=0), a[ok].std(axis=0)
        out[key] = {"mean": mean.tolist(), "std": std.tolist()}
    return out


def _noise_covariance_step(est: EstimatorSet) -> ca.Function:
    """``(vec P_k, x_k, ū_k, x̄_k, ū segments, dt segments, θ, r) -> vec P_{k+1}``:
    P⁺ = M P Mᵀ + r G Gᵀ with M = ∂x̂⁺/∂x̂ and G = ∂x̂⁺/∂z of the observer's own step
    (:func:`~workbench.estimators.observer_step`) at x̂ = x_k, z = h(x_k, ū_k, θ)."""
    model = est.model
    n, ny = model.n_x, model.n_y
    xh, z, x = ca.SX.sym("xhat", n), ca.SX.sym("z", ny), ca.SX.sym("x", n)
    u, xbar = ca.SX.sym("u", model.n_u), ca.SX.sym("xbar", n)
    useg, dtseg = ca.SX.sym("useg", model.n_u, est.n_seg), ca.SX.sym("dtseg", est.n_seg)
    th, r, P = ca.SX.sym("theta", model.n_theta), ca.SX.sym("r"), ca.SX.sym("P", n * n)
    xn = est.observer(xh, z, u, xbar, useg, dtseg, th)
    M, G = ca.substitute([ca.jacobian(xn, xh), ca.jacobian(xn, z)], [xh, z],
                         [x, model.h(x, u, th)])
    Pm = ca.reshape(P, n, n)
    Pn = M @ Pm @ M.T + r * (G @ G.T)
    return ca.Function("noise_cov_step", [P, x, u, xbar, useg, dtseg, th, r],
                       [ca.vec((Pn + Pn.T) / 2)])


def observer_noise_covariance(est: EstimatorSet, plant: PlantRun, noise_var: float
                              ) -> np.ndarray:
    """Covariance of the observer's error from the sensor noise alone, at every sample.

    The observer's step linearised at the true state, e_{k+1} = M_k e_k + G_k n_k with
    M_k = ∂x̂⁺/∂x̂ and G_k = ∂x̂⁺/∂z (= T_s L_k) of the step that runs, n_k white with
    variance ``noise_var`` per output, gives P_{k+1} = M_k P_k M_kᵀ + r G_k G_kᵀ from a
    known start, P_0 = 0: exact for the linearised sampled error, along this run
    (no frozen or averaged rate). One CasADi ``mapaccum`` over the run (no Python loop).

    Parameters
    ----------
    est : EstimatorSet
    plant : PlantRun
    noise_var : float
        Variance of the white noise on every output, T².

    Returns
    -------
    ndarray, shape (K, n_x, n_x)
        P_k of the estimate at t_k (before z_k is used), state units².
    """
    K, n = len(plant.t), est.model.n_x
    key = "noise_cov"
    if key not in est.cache:
        est.cache[key] = _noise_covariance_step(est)
    useg = np.ascontiguousarray(
        plant.seg_u.transpose(2, 1, 0).reshape(est.model.n_u, -1, order="F"))
    out = horizons(est.cache, key, est.cache[key], 1, K, 1, np.zeros((n * n, 1)),
                   [plant.x.T, plant.u_obs.T, plant.xbar.T, useg, plant.seg_dt.T],
                   [plant.theta_obs, float(noise_var)])[0]
    P = out.T.reshape(K, n, n).transpose(0, 2, 1)   # column-major vec -> (K, n, n)
    return np.concatenate([np.zeros((1, n, n)), P[:-1]], axis=0)


def mean_error_norm(cov: np.ndarray, max_points: int = 2000) -> float:
    """Mean over samples of E‖e_k‖, e_k ~ N(0, cov_k), cov (K, n, n); exact per sample for
    n ≤ 2 (:func:`~workbench.estimators.mean_norm`), on ≤ ``max_points`` evenly spaced
    samples for n > 2 (its Monte Carlo form is memory-bound)."""
    cov = np.asarray(cov, float)
    if cov.shape[1] > 2 and len(cov) > max_points:
        cov = cov[np.unique(np.linspace(0, len(cov) - 1, max_points).astype(int))]
    return float(np.mean(np.concatenate([mean_norm(c) for c in
                                         np.array_split(cov, max(1, len(cov) // 200))])))


def noise_floors(est: EstimatorSet, plant: PlantRun, noise_var: float,
                 names: Sequence[str], fraction: float = STEADY_FROM,
                 n_states: int | None = None) -> dict[str, float]:
    """The noise floor of each estimator: E‖e‖ the sensor noise alone leaves it, m.

    * observer: the mean over the steady-state window (from ``fraction`` of the run,
      the samples ``ss_mae`` averages) of E‖e_k‖ under the exact linearised covariance
      of :func:`observer_noise_covariance`. With e = b + n, b the deterministic part
      (transient, modelling error) and n the symmetric noise part, ‖b + n‖ + ‖b − n‖ ≥
      2‖n‖ gives E‖e‖ ≥ E‖n‖: a lower bound of the expected ``ss_mae`` of that gain on
      that run, to first order in the error: valid while the sampled error map contracts
      along the run (what a sampled-time certificate guarantees). Where the one-step map
      expands, the linear covariance grows where the nonlinear error saturates, and the
      floor can exceed the simulation (the coils' 159 1/s gain at 200 Hz: 1.0 mm against
      a simulated 0.34 mm, issue #23 item 1). The quantisation, white only where the noise
      dithers it, is left out.
    * ekf, lm: :func:`~workbench.estimators.noise_bound` (the EKF's steady Riccati error
      at the run's mean information; the LM's per-sample Cramér–Rao covariance), means
      over the run: estimates, not bounds.

    ``n_states``: the error is taken over the first n states (the true model's, for
    parameters as states); default all.
    """
    names = check_estimators(names)
    out: dict[str, float] = {}
    if noise_var <= 0:
        return {n: 0.0 for n in names}
    m = est.model.n_x if n_states is None else n_states
    if "observer" in names:
        P = observer_noise_covariance(est, plant, noise_var)
        k0 = steady_start(len(P), fraction)
        out["observer"] = mean_error_norm(P[k0:, :m, :m])
    rest = [n for n in names if n != "observer"]
    if rest:
        nb = noise_bound(est, plant, noise_var)
        out.update({n: float(nb[n]["mae_m"]) for n in rest})
    return out


def far_limit(noise_floor: float | None, threshold: float) -> float:
    """Final-window error above which an estimate *ends far from the truth*, m:
    :data:`FAR_FACTOR` × max(noise floor, convergence threshold)."""
    floor = 0.0 if noise_floor is None or not math.isfinite(noise_floor) else noise_floor
    return FAR_FACTOR * max(floor, threshold)


def estimate_problem(name: str, seeds: Sequence[int], metrics: Sequence[Metrics],
                     options: MetricOptions, noise_floor: float | None = None) -> str | None:
    """One sentence on what is wrong with an estimator's seeds, or None.

    In order: it diverged (:data:`ESTIMATE_MARGIN`); it ends far from the truth (the
    final-window mean ‖e‖ above :func:`far_limit`); it did not converge (the trailing
    mean did not stay below the threshold to the end for ``min_hold`` of the run). The
    first that applies to any seed is reported, with the seed count and the first seed.
    """
    pairs = list(zip(seeds, metrics, strict=True))
    n = len(pairs)
    bad = [(s, m) for s, m in pairs if m.diverged]
    if bad:
        s, m = bad[0]
        x = ", ".join(f"{v * 1e3:.3g}" for v in m.diverged_at)
        return (f"the {name} estimate diverged (non-finite or far outside the workspace) in "
                f"{len(bad)} of {n} seeds, first at t = {m.diverged_s:.3g} s near ({x}) mm "
                f"(seed {s})")
    thr, w = options.threshold, options.window
    fl = "" if noise_floor is None else f"its noise floor {noise_floor * 1e3:.3g} mm, "
    limit = far_limit(noise_floor, thr)
    bad = [(s, m) for s, m in pairs if not m.final_window_error <= limit]
    if bad:
        s, m = bad[0]
        return (f"the {name} estimate ends far from the truth in {len(bad)} of {n} seeds: "
                f"mean error {m.final_window_error * 1e3:.3g} mm over the final {w:g} s "
                f"(seed {s}), above {FAR_FACTOR:g} x max({fl or 'noise floor, '}"
                f"threshold {thr * 1e3:g} mm) = {limit * 1e3:.3g} mm: it settled on a wrong "
                "solution or never converged")
    bad = [(s, m) for s, m in pairs if not m.converged]
    if bad:
        s, m = bad[0]
        hint = ("; its noise floor is above half the threshold: the noise this estimator "
                "passes on this run does not allow the threshold (a quieter gain or sensor, "
                "or a larger threshold_m, --threshold)"
                ) if noise_floor is not None and noise_floor > thr / 2 else ""
        return (f"the {name} estimate did not converge in {len(bad)} of {n} seeds (the "
                f"trailing {w:g}-s mean error must stay below {thr * 1e3:g} mm to the end, "
                f"for at least {options.min_hold:.0%} of the run): "
                f"{m.final_window_error * 1e3:.3g} mm over the final {w:g} s (seed {s}"
                + (f", {fl[:-2]}" if fl else "") + ")" + hint)
    return None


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


def _plant_output(model: Model, name: str | None) -> ca.Function:
    """``h``, or the model extra ``name`` restricted to the selected outputs."""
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


def simulate_plant(model: Model, reference: Reference, x0: Sequence[float], *,
                   theta_plant: np.ndarray | None = None, theta_obs: np.ndarray | None = None,
                   sensors: SensorModel = SensorModel(), sensing_rate: float = 940.0
                   ) -> PlantRun:
    """Drive the plant open loop along ``reference`` and sample its noiseless outputs.

    The input u_j = U(x̄_j, r_j, θ_plant) is held over each actuation tick; the plant
    ẋ = f(x, u, θ_plant) is integrated with one midpoint (RK2) step per tick, and to
    each sensing instant with a partial step from the last tick.

    For an augmented model (:mod:`workbench.augment`) the plant is its base model with
    ``theta_plant`` (the base model's full θ, default nominal): the augmented states' true
    values are the plant's parameters, and ū is the augmented model's U at x̄ and
    ``theta_obs``.
    """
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
        left = {"t_s": float(t[kd]), "x_mm": [v * 1e3 for v in _last_finite(xs.T, kd)],
                "margin": PLANT_MARGIN, "duration_s": float(t[K - 1] + 1.0 / sensing_rate),
                "requested_s": float(reference.duration)}
        t, j, tau, xs = t[:K], j[:K], tau[:K], xs[:, :K]
        if not np.isfinite(xs).all():
            raise ModelError(received(
                "plant state", "non-finite within the first two samples",
                "a plant that stays finite (check f and the feed-forward law U)"))
    y_r = map_columns(_plant_output(model, sensors.plant_output), K, xs, Ua[:, j], thp)
    b_true = np.zeros_like(y_r)
    amap = sensors.actuator_extra(model)
    if amap is not None:
        if amap not in model.extras:
            raise ModelError(received("actuator map", amap,
                                      f"a function among the model extras {list(model.extras)}"))
        fn = model.extras[amap]
        n_full = len(model.all_outputs)
        if fn.size_out(0) != (n_full, 1):
            raise ModelError(received(f"extra {amap} size", fn.size_out(0),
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
    to ``sensors.quantum`` (so ``readings / quantum`` are the counts the generated
    preprocess takes). Deterministic for a given ``seed``; saturated ones are not clipped
    (:func:`saturation_mask` says which)."""
    rng = np.random.default_rng(seed)
    raw = plant.y_clean + sensors.noise_std * rng.standard_normal(plant.y_clean.shape)
    if sensors.quantum > 0:
        raw = sensors.quantum * np.round(raw / sensors.quantum)
    return raw


def saturation_mask(raw: np.ndarray, sensors: SensorModel) -> np.ndarray:
    """Which readings (K, n_y) are saturated, shape (K, n_y) bool: the threshold of the
    generated preprocess (:func:`workbench.model.saturated` at ``sensors.saturation`` and,
    as its count size, ``sensors.quantum``)."""
    return saturated(raw, sensors.saturation, sensors.quantum)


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
             delta_params: Sequence[str] = (), sensors: SensorModel = SensorModel(),
             sensing_rate: float = 940.0, options: EstimatorOptions = ESTIMATOR_DEFAULTS,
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
        The observer gain; ``model`` is restricted to its outputs after the identity
        check (:func:`~workbench.gainlaws.check_gain`).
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
    model = check_gain(model, gain)
    names = check_estimators(estimators)
    seeds = tuple(int(s) for s in seeds)
    if not seeds:
        raise ParameterError(received("seeds", seeds, "at least one seed"))
    tho = model.theta_nominal
    thp = perturbed_theta(ag.plant_model(model), delta, delta_params)
    if plant is None:
        plant = simulate_plant(model, reference, x0, theta_plant=thp, theta_obs=tho,
                               sensors=sensors, sensing_rate=sensing_rate)
    est = estimator_set or build_estimators(model, gain, plant.Ts, plant.seg_dt.shape[1],
                                            options)
    xh0 = workspace_centre(model) if xhat0 is None else np.asarray(xhat0, float)
    var = sensors.noise_std ** 2 + sensors.quantum ** 2 / 12
    # the metrics are the true model's states; an augmented parameter's error is reported
    # on its own (config["augmented"]), in its unit
    nm = ag.plant_model(model).n_x
    estimates = {n: [] for n in names}
    metrics = {n: [] for n in names}
    masked = []
    for s in seeds:
        z = measure(plant, sensors, s)
        masked.append(masked_counts(model, z))
        for n in names:
            X = run_estimator(est, n, plant, z, xh0, var)
            estimates[n].append(X)
            metrics[n].append(error_metrics(plant.x[:, :nm], X[:, :nm], plant.sensing_rate,
                                            metric_options, model.workspace[:nm]))
            if progress is not None:
                progress(f"seed {s} {n}")
    config = {
        "model": model.identity, "reference": reference.name,
        "states": [{"name": s.name, "unit": s.unit} for s in model.states],
        "duration_s": reference.duration, "actuation_rate_hz": reference.rate,
        "plant_left_workspace": plant.left_workspace,
        "sensing_rate_hz": sensing_rate, "x0_mm": (np.asarray(x0) * 1e3).tolist(),
        "xhat0_mm": (xh0 * 1e3).tolist(), "seeds": list(seeds), "delta": delta,
        "delta_params": list(delta_params),
        "sensors": {"noise_std_T": sensors.noise_std, "quantum_T": sensors.quantum,
                    "saturation_T": sensors.saturation if math.isfinite(sensors.saturation)
                    else None, "earth_field_T": list(sensors.earth_field),
                    "earth_calibration_error_T": list(sensors.earth_calibration_error),
                    "map_error": sensors.map_error,
                    "actuator_map": sensors.actuator_extra(model),
                    "plant_output": sensors.plant_output},
        "gain": {"kind": gain.kind, "alpha": gain.alpha, "source": gain.source,
                 "n_outputs": len(gain.outputs)},
        "estimator_options": {"integrator": options.integrator, "schedule": options.schedule,
                              "ekf_velocity_std_m_s": options.ekf_velocity_std,
                              "ekf_p0_std_m": options.ekf_p0_std,
                              "lm_iterations": options.lm_iterations},
        "metric_options": {"threshold_m": metric_options.threshold,
                           "window_s": metric_options.window,
                           "min_hold_fraction": metric_options.min_hold,
                           "steady_from": metric_options.steady_from,
                           "far_factor": FAR_FACTOR},
    }
    estimates = {k: np.array(v) for k, v in estimates.items()}
    if ag.is_augmented(model):
        config["augmented"] = parameter_estimates(model, plant, estimates, metrics)
    # what the Gaussian sensor noise alone leaves each estimator (the far-from-truth check)
    floors = noise_floors(est, plant, sensors.noise_std ** 2, names,
                          metric_options.steady_from, nm)
    return SimulationResult(plant, estimates, metrics, seeds, config, masked=tuple(masked),
                            metric_options=metric_options, noise_floor=floors)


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
    config : dict
        Everything needed to repeat the map (JSON-ready).
    scenario : str
        The scenario option it ran (set by :func:`run_roa`).
    timing_s : float or None
        Wall time, s (set by :func:`run_roa`).
    """

    offsets: np.ndarray
    converged: dict
    final_error: dict
    convergence_s: dict
    fraction: dict
    config: dict
    scenario: str = ""
    timing_s: float | None = None

    def to_json(self) -> dict:
        """JSON-ready (lengths in mm, NaN as None)."""
        return jsonable({"config": self.config,
                         "offsets_mm": self.offsets * 1e3,
                         "fraction": self.fraction,
                         "converged": self.converged,
                         "final_error_mm": {k: v * 1e3 for k, v in self.final_error.items()},
                         "convergence_s": self.convergence_s})


def region_of_attraction(model: Model, reference: Reference, gain: Gain, *,
                         x0: Sequence[float], extent: float = 25e-3, n: int = 9,
                         estimators: Sequence[str] = ESTIMATORS, seed: int = 0,
                         sensors: SensorModel = SensorModel(), sensing_rate: float = 940.0,
                         options: EstimatorOptions = ESTIMATOR_DEFAULTS,
                         threshold: float = 1e-3, delta: float = 0.0,
                         delta_params: Sequence[str] = (),
                         progress: Callable[[str], None] | None = None) -> RegionOfAttraction:
    """Run every estimator from an n x n grid of initial errors in [-extent, extent]².

    All grid points see the same plant and the same noisy measurements (one ``map``
    over the grid per estimator). Converged: the mean |e| over the final second is
    below ``threshold`` (m).
    """
    model = check_gain(model, gain)
    names = check_estimators(estimators)
    if not (isinstance(n, int) and n >= 2):
        raise ParameterError(received("grid points", n, "an integer >= 2"))
    thp = perturbed_theta(ag.plant_model(model), delta, delta_params)
    plant = simulate_plant(model, reference, x0, theta_plant=thp, sensors=sensors,
                           sensing_rate=sensing_rate)
    nm = ag.plant_model(model).n_x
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
        en = np.linalg.norm(X[..., :nm] - plant.x[None, :, :nm], axis=2)  # (G, K)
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
    cert = (gain.info or {}).get("certificate") if isinstance(gain.info, Mapping) else None
    if cert and cert.get("region"):  # drawn over the map (workbench.certificate)
        config["gain"]["certified_region"] = cert["region"]
    return RegionOfAttraction(off, conv, fin, tconv, frac, config)


# =========================================================================== typed options
#: The initial position of a built-in reference when none is given: the paper's I.C.2, m.
DEFAULT_IC_M: tuple[float, float] = (-5e-3, 5e-3)


def _finite(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _pair(key: str, v, unit: str) -> None:
    if not (isinstance(v, tuple | list) and len(v) == 2 and all(_finite(c) for c in v)):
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
    duration_s: float = ranged(60.0, 0, 1e6, "s")
    frequency_hz: float = ranged(FREQUENCY_HZ, 0, 1e4, "Hz")
    lookahead_m: float = ranged(LOOKAHEAD, 0, 1.0, "m")
    size_m: float | None = ranged(None, 0, 1.0, "m")
    delta: float = ranged(0.0, -1, 10, "1")
    delta_params: tuple[str, ...] | None = None
    delta_on: Literal["all", "h", "f"] = "all"
    seeds: int = ranged(5, 1)
    seed0: int = ranged(0, 0, 2**32 - 1)
    noise_std_T: float | None = ranged(None, 0, 0.1, "T")
    quantum_T: float | None = ranged(None, 0, 0.1, "T")
    saturation_T: float | str | None = ranged("model", 0, 100, "T")
    earth_field_T: tuple[float, ...] = ranged((0.0, 20 * UT, -44 * UT), -1e-3, 1e-3, "T")
    earth_calibration_error_T: tuple[float, ...] = ranged((0.0, 0.0, 0.0), -1e-3, 1e-3, "T")
    map_error: float = ranged(0.0, -1, 10, "1")
    plant_output: str | None = None
    sensing_rate_hz: float | None = ranged(None, 1, 1e6, "Hz")
    actuation_rate_hz: float | None = ranged(None, 1, 1e6, "Hz")
    estimators: tuple[str, ...] = ranged(ESTIMATORS, unique=True)
    gain_rate_per_s: float = ranged(5.0, 0, 1e6, "1/s")
    integrator: Literal["zoh", "euler"] = "zoh"
    schedule: Literal["reference", "estimate"] = "reference"
    ekf_velocity_std_m_s: float = ranged(1e-3, 0, 100, "m/s")
    ekf_p0_std_m: float = ranged(10e-3, 0, 10, "m")
    lm_iterations: int = ranged(4, 1, 1000)
    threshold_m: float = ranged(1e-3, 0, 1, "m")
    window_s: float = ranged(0.5, 0, 1e6, "s")

    def __post_init__(self):
        check_ranges(self)
        if not isinstance(self.scenario, str) or not (
                self.scenario in SCENARIOS or self.scenario.lower().endswith(".csv")
                or Path(self.scenario).is_file()):
            raise ParameterError(received("scenario", self.scenario,
                                          f"one of {', '.join(SCENARIOS)} or a CSV file"))
        if self.ic_m is not None:
            _pair("ic_m", self.ic_m, "m")
            if self.scenario not in SCENARIOS:
                raise ParameterError(received("ic_m", self.ic_m, "no initial position with a "
                                              "CSV reference (the plant starts at its first "
                                              "point)"))
        if self.xhat0_m is not None:
            _pair("xhat0_m", self.xhat0_m, "m")
        positive = {"duration_s": "s", "gain_rate_per_s": "1/s", "ekf_velocity_std_m_s": "m/s",
                    "ekf_p0_std_m": "m", "threshold_m": "m", "window_s": "s",
                    "lookahead_m": "m"}
        for key, unit in positive.items():
            v = getattr(self, key)
            if not (_finite(v) and v > 0):
                raise ParameterError(received(key, v, f"a number > 0 in {unit}"))
        for key in ("sensing_rate_hz", "actuation_rate_hz"):
            v = getattr(self, key)
            if v is not None and not (_finite(v) and v > 0):
                raise ParameterError(received(key, v, "a number > 0 in Hz, or none for the "
                                              "model's"))
        for key, unit in {"size_m": "m", "saturation_T": "T"}.items():
            v = getattr(self, key)
            if v is not None and v != MODEL and not (_finite(v) and v > 0):
                raise ParameterError(received(key, v, f"a number > 0 in {unit}, or none"))
        for key, unit in {"frequency_hz": "Hz", "noise_std_T": "T", "quantum_T": "T"}.items():
            v = getattr(self, key)
            if key != "frequency_hz" and v is None:
                continue
            if not (_finite(v) and v >= 0):
                raise ParameterError(received(key, v, f"a number >= 0 in {unit}"))
        for key in ("delta", "map_error"):
            v = getattr(self, key)
            if not (_finite(v) and v > -1):
                raise ParameterError(received(key, v, "a relative error > -1 (0.1 = 10 %)"))
        for key in ("earth_field_T", "earth_calibration_error_T"):
            v = getattr(self, key)
            if not (isinstance(v, tuple | list) and len(v) == 3 and all(_finite(c) for c in v)):
                raise ParameterError(received(key, v, "three finite numbers (x, y, z) in T"))
        if self.delta_params is not None and not (
                isinstance(self.delta_params, tuple | list)
                and all(isinstance(n, str) for n in self.delta_params)):
            raise ParameterError(received("delta_params", self.delta_params,
                                          "parameter names, or none for the model's uncertain"))
        if self.delta_on not in DELTA_SIDES:
            raise ParameterError(received("delta_on", self.delta_on, "'all', 'h' or 'f'"))
        for key, low in (("seeds", 1), ("seed0", 0), ("lm_iterations", 1)):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ParameterError(received(key, v, f"an integer >= {low}"))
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
        if isinstance(self.estimators, str):
            raise ParameterError(received("estimators", self.estimators, "a list of names"))
        object.__setattr__(self, "estimators", check_estimators(self.estimators))
        if self.integrator not in ("zoh", "euler"):
            raise ParameterError(received("integrator", self.integrator, "'zoh' or 'euler'"))
        if self.schedule not in ("reference", "estimate"):
            raise ParameterError(received("schedule", self.schedule,
                                          "'reference' or 'estimate'"))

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
            noise_std=self.noise_std_T, quantum=self.quantum_T,
            saturation=math.inf if self.saturation_T is None else self.saturation_T,
            earth_field=tuple(self.earth_field_T),
            earth_calibration_error=tuple(self.earth_calibration_error_T),
            map_error=self.map_error, plant_output=self.plant_output)

    @property
    def estimator_options(self) -> EstimatorOptions:
        return EstimatorOptions(integrator=self.integrator,
                                ekf_velocity_std=self.ekf_velocity_std_m_s,
                                ekf_p0_std=self.ekf_p0_std_m,
                                lm_iterations=self.lm_iterations, schedule=self.schedule)

    @property
    def metric_options(self) -> MetricOptions:
        return MetricOptions(self.threshold_m, self.window_s)

    @property
    def seed_list(self) -> tuple[int, ...]:
        return tuple(range(self.seed0, self.seed0 + self.seeds))

    def delta_params_for(self, model: Model) -> list[str]:
        """``delta_params`` (or the model's uncertain parameters) on the side ``delta_on``."""
        plant = ag.plant_model(model)   # an augmented model's error is its true model's
        names = list(plant.definition.uncertain if self.delta_params is None
                     else self.delta_params)
        return delta_params_on(plant, names, self.delta_on)


@dataclass(frozen=True)
class RoaOptions(SimulationOptions):
    """A region-of-attraction map (``workbench simulate roa``).

    As :class:`SimulationOptions` (``seeds`` unused: one noise realisation, ``seed0``), with
    a shorter default run and the grid of initial errors.

    Attributes
    ----------
    extent_m : float
        Initial estimation errors up to ±extent in x and y, m.
    grid : int
        Grid points per axis (≥ 2).
    """

    duration_s: float = ranged(15.0, 0, 1e6, "s")
    extent_m: float = ranged(25e-3, 0, 1, "m")
    grid: int = ranged(9, 2, 1000)

    def __post_init__(self):
        super().__post_init__()
        if not (_finite(self.extent_m) and self.extent_m > 0):
            raise ParameterError(received("extent_m", self.extent_m, "a number > 0 in m"))
        if isinstance(self.grid, bool) or not isinstance(self.grid, int) or self.grid < 2:
            raise ParameterError(received("grid", self.grid, "an integer >= 2"))
        steps = self.duration_s * max(*self._rates)
        check_cost("grid", self.grid, steps * self.grid ** 2, MAX_STEPS * 10,
                   "simulation steps over the grid (grid^2 runs)", "use a coarser grid")
        check_work("grid", self.grid, simulation_work_s(
            self.duration_s, max(*self._rates), 1, self.grid ** 2), "grid^2 runs",
            "use a coarser grid")


@dataclass(frozen=True)
class Section3Options(SimulationOptions):
    """A grid of paper cases (``workbench simulate section3``).

    As :class:`SimulationOptions`; each case sets its own scenario, initial position,
    noise and modelling error (``scenario``, ``ic_m``, ``noise_std_T``, ``delta``,
    ``size_m`` are unused) and the estimators start at the workspace centre.

    Attributes
    ----------
    seeds : int
        Seeds per case (2; a case marked ``first_seed_only`` runs the first one).
    quick : bool
        Skip the cases marked ``optional`` (the milli-roller's Fig. 3(e) noise sweep).
    """

    seeds: int = ranged(2, 1)
    quick: bool = False

    def __post_init__(self):
        super().__post_init__()
        if not isinstance(self.quick, bool):
            raise ParameterError(received("quick", self.quick, "true or false"))


def delta_params_on(model: Model, names: Sequence[str], side: str) -> list[str]:
    """``names`` (all), or those on one side of :func:`parameter_sides`."""
    for n in names:
        model.parameter_index(n)
    return list(names) if side == "all" else parameter_sides(model, names)[side]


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


class _Bar:
    """A tqdm progress bar on stderr (nothing when disabled), called after each run."""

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


def _gain_for(model: Model, gain: Gain | None, options: SimulationOptions):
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
    model, gain = _gain_for(model, gain, options)
    ref = build_reference(model, options)
    x0 = ref.xbar[0]  # every reference starts at its first point (the IC for built-in shapes)
    if options.xhat0_m is None:
        xhat0, rule = default_xhat0(model, gain, x0)
    else:
        xhat0, rule = planar_state(model, options.xhat0_m)[0], "given (xhat0_m)"
    with _Bar(progress, options.seeds * len(options.estimators), "simulate") as bar:
        res = simulate(model, ref, gain, x0=x0, xhat0=xhat0, estimators=options.estimators,
                       seeds=options.seed_list, delta=options.delta,
                       delta_params=options.delta_params_for(model), sensors=options.sensors,
                       sensing_rate=options.sensing_rate_hz, options=options.estimator_options,
                       metric_options=options.metric_options, progress=bar)
    config = {**res.config, "scenario_arg": options.scenario,
              "frequency_hz": options.frequency_hz, "xhat0_rule": rule}
    return dataclasses.replace(res, config=config, timing_s=time.perf_counter() - t0)


def run_roa(model: Model, gain: Gain | None = None, options: RoaOptions = RoaOptions(), *,
            progress: bool = False) -> RegionOfAttraction:
    """The region-of-attraction map as ``workbench simulate roa`` runs it (without writing).

    Every estimator starts from an ``options.grid``² grid of initial errors within
    ±``options.extent_m`` around the reference's first point, on one plant and one noise
    realisation (seed ``options.seed0``); ``gain`` as in :func:`run`.
    """
    t0 = time.perf_counter()
    options = options.for_model(model)
    model, gain = _gain_for(model, gain, options)
    ref = build_reference(model, options)
    with _Bar(progress, len(options.estimators), "region of attraction") as bar:
        roa = region_of_attraction(
            model, ref, gain, x0=ref.xbar[0], extent=options.extent_m, n=options.grid,
            estimators=options.estimators, seed=options.seed0, sensors=options.sensors,
            sensing_rate=options.sensing_rate_hz, options=options.estimator_options,
            threshold=options.threshold_m, delta=options.delta,
            delta_params=options.delta_params_for(model), progress=bar)
    return dataclasses.replace(roa, scenario=options.scenario,
                               timing_s=time.perf_counter() - t0)


# =========================================================================== paper cases
#: The file of a model package that holds its paper's Section III cases (beside its
#: parameter file; see :func:`section3_cases`).
SECTION3_FILE = "section3.toml"
_CASE_FLAGS = ("all_estimators", "first_seed_only", "optional")
_CASE_KEYS = ("id", "figure", "scenario", "ic", "noise_T", "delta", "paper", "delta_on",
              "note", *_CASE_FLAGS)


def load_section3_cases(path: str | Path) -> list[dict]:
    """Read a grid of paper cases from a TOML file.

    The file holds ``[initial_conditions]`` (name = [x, y], m) and one ``[[case]]`` table
    per case with ``id``, ``figure``, ``scenario`` (a built-in shape), ``ic`` (a name of
    ``initial_conditions``), ``noise_T`` (T), ``delta``, optionally ``paper`` (what the
    paper reports, e.g. ``mae_xy_mm = [x, y]``), ``delta_on`` (``"all"``, ``"h"`` or
    ``"f"``: which of the modelling-error parameters carry ``delta``, see
    :func:`parameter_sides`; default all), ``note`` (a remark) and the flags
    ``all_estimators`` (run
    every estimator; else the observer only), ``first_seed_only`` and ``optional``
    (skipped by a quick run), all false by default.

    Returns
    -------
    list of dict
        One per case, in file order, SI units. Keys: id, figure, scenario, ic (tuple, m),
        ic_name, noise (T), delta, delta_on, note, paper, all_estimators, first_seed_only,
        optional.

    Raises
    ------
    ParameterError
        Missing or unreadable file, an unknown or missing key, a bad value.
    """
    p = Path(path)
    raw = read_toml(p, "paper cases")
    ics = raw.get("initial_conditions")
    if not isinstance(ics, dict) or not ics:
        raise ParameterError(received(f"{p}: initial_conditions", ics,
                                      "a table of name = [x, y] in m"))
    for name, v in ics.items():
        _pair(f"{p}: initial_conditions.{name}", v, "m")
    cases = raw.get("case")
    if not isinstance(cases, list) or not cases:
        raise ParameterError(received(f"{p}: case", cases, "one [[case]] table per case"))
    out: list[dict] = []
    for i, c in enumerate(cases):
        where = f"{p}: case {i + 1}"
        unknown = [k for k in c if k not in _CASE_KEYS]
        missing = [k for k in _CASE_KEYS[:6] if k not in c]
        if unknown or missing:
            raise ParameterError(received(where, sorted(c), f"the keys {', '.join(_CASE_KEYS)} "
                                          f"(missing {missing}, unknown {unknown})"))
        for key in ("id", "figure"):
            if not isinstance(c[key], str) or not c[key]:
                raise ParameterError(received(f"{where}.{key}", c[key], "a non-empty string"))
        if c["scenario"] not in SCENARIOS:
            raise ParameterError(received(f"{where}.scenario", c["scenario"],
                                          f"one of {', '.join(SCENARIOS)}"))
        if c["ic"] not in ics:
            raise ParameterError(received(f"{where}.ic", c["ic"],
                                          f"one of the initial_conditions {list(ics)}"))
        if not (_finite(c["noise_T"]) and c["noise_T"] >= 0):
            raise ParameterError(received(f"{where}.noise_T", c["noise_T"], "a std >= 0 in T"))
        if not (_finite(c["delta"]) and c["delta"] > -1):
            raise ParameterError(received(f"{where}.delta", c["delta"], "a number > -1"))
        paper = c.get("paper", {})
        if not isinstance(paper, dict):
            raise ParameterError(received(f"{where}.paper", paper, "a table of reported values"))
        delta_on = c.get("delta_on", "all")
        if delta_on not in DELTA_SIDES:
            raise ParameterError(received(f"{where}.delta_on", delta_on, "'all', 'h' or 'f'"))
        note = c.get("note", "")
        if not isinstance(note, str):
            raise ParameterError(received(f"{where}.note", note, "a string"))
        flags = {k: c.get(k, False) for k in _CASE_FLAGS}
        for k, v in flags.items():
            if not isinstance(v, bool):
                raise ParameterError(received(f"{where}.{k}", v, "true or false"))
        out.append(dict(id=c["id"], figure=c["figure"], scenario=c["scenario"],
                        ic=tuple(float(v) for v in ics[c["ic"]]), ic_name=c["ic"],
                        noise=float(c["noise_T"]), delta=float(c["delta"]), delta_on=delta_on,
                        note=note, paper=dict(paper), **flags))
    ids = [c["id"] for c in out]
    if len(set(ids)) != len(ids):
        raise ParameterError(received(f"{p}: case ids", ids, "unique ids"))
    return out


def section3_cases(model: Model) -> list[dict]:
    """The paper cases of ``model``'s package: :data:`SECTION3_FILE` beside its
    parameter file (:func:`load_section3_cases`).

    Raises
    ------
    ModelError
        The model package has no such file.
    """
    path = Path(model.definition.params_file).parent / SECTION3_FILE
    if not path.is_file():
        raise ModelError(received(f"model {model.name}", f"no {SECTION3_FILE} in {path.parent}",
                                  "a model package that states its paper's Section III cases"))
    return load_section3_cases(path)


@dataclass(frozen=True)
class Section3Result:
    """A grid of paper cases run with one gain: the paper's numbers beside ours.

    Attributes
    ----------
    rows : tuple of dict
        One per case: id, figure, scenario, ic_name, ic_mm, noise_T, delta, paper (as the
        case states it) and ours (estimator -> ``{"aggregate", "per_seed"}`` as in
        ``metrics.json``).
    estimators : tuple of str
    options : Section3Options
    model : dict
        ``Model.identity`` of the observer's model.
    gain : dict
        kind, alpha, source of the gain.
    delta_params : tuple of str
    timing_s : float
    traces : dict
        Case id -> ``(t (K,), x (K, n_x), x_hat (K, n_x))``: the plant and the observer's
        estimate of the first seed at (at most ~2000 of) the sensing instants, s and m;
        for the paper's figure panels. Not part of the JSON.
    """

    rows: tuple[dict, ...]
    estimators: tuple[str, ...]
    options: Section3Options
    model: dict
    gain: dict
    delta_params: tuple[str, ...]
    timing_s: float
    traces: dict = field(default_factory=dict, repr=False, compare=False)

    def to_json(self) -> dict:
        o, s = self.options, self.options.sensors
        return jsonable({
            "model": self.model, "gain": self.gain, "seeds": list(o.seed_list),
            "duration_s": o.duration_s, "frequency_hz": o.frequency_hz,
            "sensors": {"quantum_T": s.quantum, "saturation_T": s.saturation,
                        "earth_field_T": list(s.earth_field), "map_error": s.map_error},
            "delta_params": list(self.delta_params),
            "estimator_options": dataclasses.asdict(o.estimator_options),
            "timing_s": self.timing_s, "cases": list(self.rows)})


def run_section3(model: Model, gain: Gain | None, cases: Sequence[Mapping],
                 options: Section3Options = Section3Options(), *,
                 progress: bool = False) -> Section3Result:
    """Run a grid of paper cases (:func:`load_section3_cases`) with one gain.

    Every case runs the observer (all of ``options.estimators`` where the case says
    ``all_estimators``) on ``options.seeds`` seeds (the first only where it says
    ``first_seed_only``), estimators starting at ``options.xhat0_m`` (default the
    workspace centre, as the paper's (0, 0)). Cases that share
    a trajectory, initial position and modelling error share the plant; cases that also
    share the noise share the results. Each row also carries the noise-limited bound of
    every estimator it ran (:func:`~workbench.estimators.noise_bound`, on the case's
    plant and noise).
    """
    t0 = time.perf_counter()
    options = options.for_model(model)
    model, gain = _gain_for(model, gain, options)
    names = options.estimators
    cases = [c for c in cases if not (options.quick and c.get("optional", False))]
    seeds = list(options.seed_list)
    sensors0 = options.sensors
    opts = options.estimator_options
    dparams = options.delta_params_for(model)
    xhat0 = workspace_centre(model) if options.xhat0_m is None else \
        planar_state(model, options.xhat0_m)[0]
    mopts = options.metric_options
    plants: dict = {}
    done: dict = {}
    traces: dict = {}       # (scenario, ic, noise, delta, side) -> observer trace, seed 1
    row_traces: dict = {}   # case id -> trace
    est = None
    n_runs = sum((1 if c.get("first_seed_only") else len(seeds))
                 * (len(names) if c.get("all_estimators") else 1) for c in cases)
    rows = []
    with _Bar(progress, n_runs, "section III") as bar:
        for c in cases:
            ic = tuple(c["ic"])
            side = c.get("delta_on", "all")
            cparams = delta_params_on(ag.plant_model(model), dparams, side)
            key = (c["scenario"], ic, c["noise"], c["delta"], side)
            ests = names if c.get("all_estimators") else ("observer",)
            pkey = (c["scenario"], ic, c["delta"], side)
            if pkey not in plants:
                ref = make_reference(model, c["scenario"], ic, duration=options.duration_s,
                                     frequency=options.frequency_hz,
                                     lookahead=options.lookahead_m,
                                     rate=options.actuation_rate_hz)
                thp = perturbed_theta(ag.plant_model(model), c["delta"], cparams)
                plants[pkey] = simulate_plant(model, ref, ref.xbar[0], theta_plant=thp,
                                              sensors=sensors0,
                                              sensing_rate=options.sensing_rate_hz)
            plant = plants[pkey]
            if est is None:
                est = build_estimators(model, gain, plant.Ts, plant.seg_dt.shape[1], opts)
            sensors = dataclasses.replace(sensors0, noise_std=c["noise"])
            todo = [e for e in ests if (key, e) not in done]
            if todo:
                res = simulate(model, plant.reference, gain, x0=plant.x[0], xhat0=xhat0,
                               estimators=todo,
                               seeds=seeds[:1] if c.get("first_seed_only") else seeds,
                               delta=c["delta"], delta_params=cparams, sensors=sensors,
                               sensing_rate=options.sensing_rate_hz, options=opts,
                               metric_options=mopts, progress=bar, estimator_set=est,
                               plant=plant)
                js = res.to_json()["estimators"]
                if "observer" in todo:
                    step = max(1, len(res.plant.t) // 2000)
                    traces[key] = (res.plant.t[::step], res.plant.x[::step],
                                   res.estimates["observer"][0][::step])
                var = sensors.noise_std ** 2 + sensors.quantum ** 2 / 12
                bound = noise_bound(est, plant, var) if var > 0 else {}
                for e in todo:
                    done[(key, e)] = {**js[e], "bound": bound.get(e)}
            rows.append({"id": c["id"], "figure": c["figure"], "scenario": c["scenario"],
                         "ic_name": c["ic_name"], "ic_mm": [v * 1e3 for v in ic],
                         "noise_T": c["noise"], "delta": c["delta"], "delta_on": side,
                         "delta_params": cparams, "note": c.get("note", ""),
                         "paper": c["paper"],
                         "plant_reference_mm": float(np.mean(np.linalg.norm(
                             plant.x[:, :2] - plant.xbar[:, :2], axis=1)) * 1e3),
                         "ours": {e: done[(key, e)] for e in ests}})
            if key in traces:
                row_traces[c["id"]] = traces[key]
    return Section3Result(tuple(rows), tuple(names), options, model.identity,
                          {"kind": gain.kind, "alpha": gain.alpha, "source": gain.source},
                          tuple(dparams), time.perf_counter() - t0, row_traces)
