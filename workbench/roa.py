"""Region of attraction: which initial estimation errors each estimator recovers from.

:class:`RoaOptions` -> :func:`run` -> :class:`RegionOfAttraction` (``workbench simulate
roa``); :func:`region_of_attraction` is the building block on a given reference.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from . import augment as ag
from .errors import ParameterError, check_cost, received
from .estimators import (
    ESTIMATORS,
    EstimatorOptions,
    build_estimators,
    check_estimators,
    run_estimator,
)
from .gainlaws import Gain, check_gain
from .io import jsonable
from .metrics import MetricOptions, convergence_index
from .model import Model
from .options import check_work, ranged, simulation_work_s
from .plant import SensorModel, measure, measurement_variance, perturbed_theta, simulate_plant
from .references import Reference
from .simulation import (
    ESTIMATOR_DEFAULTS,
    MAX_STEPS,
    ProgressBar,
    SimulationOptions,
    build_reference,
    gain_for,
)

__all__ = ["RegionOfAttraction", "RoaOptions", "region_of_attraction", "run"]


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
        The scenario option it ran (set by :func:`run`).
    timing_s : float or None
        Wall time, s (set by :func:`run`).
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
                         sensors: SensorModel | None = None,
                         sensing_rate: float | None = None,
                         options: EstimatorOptions = ESTIMATOR_DEFAULTS,
                         threshold: float = 1e-3, delta: float = 0.0,
                         delta_params: Sequence[str] = (),
                         bar: ProgressBar | None = None) -> RegionOfAttraction:
    """Run every estimator from an n x n grid of initial errors in [-extent, extent]².

    All grid points see the same plant and the same noisy measurements (one ``map``
    over the grid per estimator). Converged: the mean |e| over the final second is
    below ``threshold`` (m). ``sensors`` default ``SensorModel()`` (the model's noise),
    ``sensing_rate`` (Hz) default the model's ``sensor.sensing_rate_hz``; ``bar`` is
    advanced after each estimator.
    """
    model = check_gain(model, gain)
    sensors = (SensorModel() if sensors is None else sensors).for_model(model)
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
    var = measurement_variance(sensors)
    last = max(int(round(plant.sensing_rate)), 1)
    conv, fin, frac, tconv = {}, {}, {}, {}
    K = len(plant.t)
    for name in names:
        X = run_estimator(est, name, plant, z, starts, var)             # (G, K, n_x)
        en = np.linalg.norm(X[..., :nm] - plant.x[None, :, :nm], axis=2)  # (G, K)
        fin[name] = en[:, -last:].mean(axis=1).reshape(n, n)
        conv[name] = fin[name] < threshold
        k = convergence_index(en, plant.sensing_rate,
                              MetricOptions(threshold_m=threshold, window_s=0.5))
        tconv[name] = np.where((k < K) & conv[name].ravel(), k / plant.sensing_rate,
                               np.nan).reshape(n, n)
        frac[name] = float(conv[name].mean())
        if bar is not None:
            bar(name)
    config = {"model": model.identity, "reference": reference.name,
              "duration_s": reference.duration, "x0_mm": (np.asarray(x0) * 1e3).tolist(),
              "extent_mm": extent * 1e3, "grid": n, "seed": seed, "threshold_mm": threshold * 1e3,
              "noise_std_T": sensors.noise_std_T, "delta": delta,
              "delta_params": list(delta_params),
              "schedule": options.schedule,
              "gain": {"kind": gain.kind, "source": gain.source}}
    cert = (gain.info or {}).get("certificate") if isinstance(gain.info, Mapping) else None
    if cert and cert.get("region"):  # drawn over the map (workbench.certificate)
        config["gain"]["certified_region"] = cert["region"]
    return RegionOfAttraction(off, conv, fin, tconv, frac, config)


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

    duration_s: float = ranged(15.0, None, 1e6, "s", gt=0)
    extent_m: float = ranged(25e-3, None, 1, "m", gt=0)
    grid: int = ranged(9, 2, 1000)

    def __post_init__(self):
        super().__post_init__()
        steps = self.duration_s * max(*self._rates)
        check_cost("grid", self.grid, steps * self.grid ** 2, MAX_STEPS * 10,
                   "simulation steps over the grid (grid^2 runs)", "use a coarser grid")
        check_work("grid", self.grid, simulation_work_s(
            self.duration_s, max(*self._rates), 1, self.grid ** 2), "grid^2 runs",
            "use a coarser grid")


def run(model: Model, gain: Gain | None = None, options: RoaOptions = RoaOptions(), *,
        progress: bool = False) -> RegionOfAttraction:
    """The region-of-attraction map as ``workbench simulate roa`` runs it (without writing).

    Every estimator starts from an ``options.grid``² grid of initial errors within
    ±``options.extent_m`` around the reference's first point, on one plant and one noise
    realisation (seed ``options.seed0``); ``gain`` as in :func:`workbench.simulation.run`.
    """
    t0 = time.perf_counter()
    options = options.for_model(model)
    model, gain = gain_for(model, gain, options)
    ref = build_reference(model, options)
    with ProgressBar(progress, len(options.estimators), "region of attraction") as bar:
        roa = region_of_attraction(
            model, ref, gain, x0=ref.xbar[0], extent=options.extent_m, n=options.grid,
            estimators=options.estimators, seed=options.seed0, sensors=options.sensors,
            sensing_rate=options.sensing_rate_hz, options=options.estimator_options,
            threshold=options.threshold_m, delta=options.delta,
            delta_params=options.delta_params_for(model), bar=bar)
    return dataclasses.replace(roa, scenario=options.scenario,
                               timing_s=time.perf_counter() - t0)

