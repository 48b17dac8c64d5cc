"""Fig. 2 of the paper: observability maps for m = 3, 6, 9, 12 outputs and the N_c(m) curve.

Panels (a)-(d) are :func:`workbench.observability.observability_maps` of growing sensor
sets (:func:`default_panel_sensors`); panel (e) is the mean condition number over the
workspace against the number of measurements, with a power-law fit
(:class:`ConditionCurve`). :func:`run` is ``workbench observability fig2`` minus the
files (:func:`workbench.report.observability.save` writes them).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .bulk import Backend
from .errors import ParameterError, SelectionError, received
from .io import jsonable
from .observability import (
    ObservabilityOptions,
    Scaling,
    index_tuple,
    observability_maps,
    options_or_default,
    sensor_outputs,
)
from .sampling import Grid, InputSet

__all__ = [
    "sensor_order_by_distance", "default_panel_sensors", "ConditionCurve", "fit_power_law",
    "Fig2Result", "fig2", "Fig2Options", "run",
]


def sensor_order_by_distance(model) -> tuple[int, ...]:
    """Sensors sorted by in-plane distance to the workspace centre (ties: by index)."""
    sensors = sorted({s for s in model.output_sensors if s is not None})
    c = np.asarray(model.workspace, float).mean(axis=1)[:2]
    pos = model.sensor_positions[:, :2]
    return tuple(sorted(sensors, key=lambda s: (round(float(np.linalg.norm(pos[s] - c)), 12), s)))



def default_panel_sensors(model, n_panels: int = 4) -> dict[int, tuple[int, ...]]:
    """Sensors of the Fig. 2 panels (the paper does not say which it used).

    The ``n_panels`` sensors nearest the workspace centre, added farthest-point first
    (each next sensor the one farthest from those already chosen; ties by index); panel j
    uses the first j. Keys: number of outputs m. For the milli-roller: 5; 5, 10; 5, 10, 6;
    5, 10, 6, 9 (m = 3, 6, 9, 12).
    """
    central = list(sensor_order_by_distance(model)[:n_panels])
    pos = model.sensor_positions[:, :2]
    seq = central[:1]
    rest = central[1:]
    while rest:
        def spread(s):
            return (round(min(float(np.linalg.norm(pos[s] - pos[c])) for c in seq), 12), -s)
        nxt = max(rest, key=spread)
        seq.append(nxt)
        rest.remove(nxt)
    return {len(sensor_outputs(model, seq[:j])): tuple(seq[:j]) for j in range(1, len(seq) + 1)}



@dataclass(frozen=True)
class ConditionCurve:
    """Mean N_c over the workspace (and input set) against the number of measurements m.

    Attributes
    ----------
    m : ndarray of int, shape (n,)
    condition_mean, condition_worst : ndarray, shape (n,)
        Mean (over observable points) of the input-mean N_c map; max of the worst map.
    sensors : tuple of tuple of int
        Sensors used for each m.
    fit : dict
        Power-law trend N_c ~ a m^b fitted in log-log by least squares: a, b, r2.
    """

    m: np.ndarray
    condition_mean: np.ndarray
    condition_worst: np.ndarray
    sensors: tuple
    fit: dict

    def trend(self, m) -> np.ndarray:
        return self.fit["a"] * np.asarray(m, float) ** self.fit["b"]

    def to_json(self) -> dict:
        """JSON-safe dict; N_c of a rank-deficient m (inf) is null."""
        return jsonable({"m": self.m, "condition_mean": self.condition_mean,
                         "condition_worst": self.condition_worst,
                         "sensors": [list(s) for s in self.sensors], "fit": self.fit})



def fit_power_law(m, y) -> dict:
    """Least-squares fit of log y = log a + b log m over finite y; JSON-safe dict."""
    m, y = np.asarray(m, float), np.asarray(y, float)
    ok = np.isfinite(y) & (y > 0)
    if ok.sum() < 2:
        return {"model": "N_c = a * m**b", "a": None, "b": None, "r2": None, "n": int(ok.sum())}
    A = np.stack([np.ones(ok.sum()), np.log(m[ok])], axis=1)
    coef, *_ = np.linalg.lstsq(A, np.log(y[ok]), rcond=None)
    res = np.log(y[ok]) - A @ coef
    tot = np.log(y[ok]) - np.log(y[ok]).mean()
    r2 = 1 - float(res @ res) / float(tot @ tot) if float(tot @ tot) > 0 else 1.0
    return {"model": "N_c = a * m**b (log-log least squares)", "a": float(np.exp(coef[0])),
            "b": float(coef[1]), "r2": r2, "n": int(ok.sum())}



@dataclass(frozen=True)
class Fig2Result:
    """Fig. 2 of the paper: maps for m = 3, 6, 9, 12 and the N_c(m) curve (2e)."""

    panels: dict  # m -> ObservabilityMap
    curve: ConditionCurve

    def to_json(self) -> dict:
        return {"panels": {str(k): v.to_json() for k, v in self.panels.items()},
                "curve": self.curve.to_json()}



def fig2(model, *, panel_sensors: Mapping[int, Sequence[int]] | None = None,
         curve_order: Sequence[int] | None = None, grid: int | Grid = 101,
         order: int | None = None, scaling: Scaling = "raw", inputs: InputSet | None = None,
         theta=None, rtol: float | None = None, backend: Backend = "numpy",
         progress: bool = False) -> Fig2Result:
    """Reproduce Fig. 2: panels (a)-(d) and the mean-N_c-versus-m curve (e).

    Parameters
    ----------
    panel_sensors : mapping label m -> sensors, default :func:`default_panel_sensors`
    curve_order : sequence of sensors, default :func:`sensor_order_by_distance`
        The curve uses the first j sensors of this order, j = 1 .. len(order), i.e.
        m = 3 j for three-axis sensors.
    """
    panel_sensors = dict(default_panel_sensors(model) if panel_sensors is None
                         else panel_sensors)
    curve_order = tuple(sensor_order_by_distance(model) if curve_order is None else curve_order)
    if not curve_order or not panel_sensors:
        raise SelectionError(received("fig2 sensors", list(curve_order),
                                      "a model with sensor outputs (Signal.sensor set)"))
    subsets = {f"panel_{k}": sensor_outputs(model, v) for k, v in panel_sensors.items()}
    for j in range(1, len(curve_order) + 1):
        subsets[f"curve_{j}"] = sensor_outputs(model, curve_order[:j])
    maps = observability_maps(model, subsets, grid=grid, order=order, scaling=scaling,
                              inputs=inputs, theta=theta, rtol=rtol, backend=backend,
                              progress=progress)
    panels = {k: maps[f"panel_{k}"] for k in panel_sensors}
    cm = [maps[f"curve_{j}"] for j in range(1, len(curve_order) + 1)]
    ms = np.array([c.m for c in cm])
    mean = np.array([c.summary()["condition_mean_over_workspace"] or np.inf for c in cm])
    worst = np.array([c.summary()["condition_worst"] or np.inf for c in cm])
    curve = ConditionCurve(ms, mean, worst, tuple(curve_order[:j] for j in
                                                  range(1, len(curve_order) + 1)),
                           fit_power_law(ms, mean))
    return Fig2Result(panels, curve)



@dataclass(frozen=True)
class Fig2Options(ObservabilityOptions):
    """Options of Fig. 2 (``workbench observability fig2``), see :class:`ObservabilityOptions`.

    Attributes
    ----------
    panel_sensors : tuple of tuple of int, or None
        The sensor set of each panel, of distinct sizes; None:
        :func:`default_panel_sensors`.
    curve_order : tuple of int, or None
        Order in which the N_c(m) curve adds sensors; None:
        :func:`sensor_order_by_distance`.
    """

    panel_sensors: tuple[tuple[int, ...], ...] | None = None
    curve_order: tuple[int, ...] | None = None

    def __post_init__(self):
        super().__post_init__()
        if self.panel_sensors is not None:
            if isinstance(self.panel_sensors, str) or not isinstance(self.panel_sensors, Sequence):
                raise ParameterError(received("panel_sensors", self.panel_sensors,
                                              "sensor sets like ((5,), (5, 10))"))
            sets = tuple(index_tuple("panel_sensors", s) for s in self.panel_sensors)
            if not sets or not all(sets):
                raise ParameterError(received("panel_sensors", self.panel_sensors,
                                              "non-empty sensor sets like ((5,), (5, 10))"))
            object.__setattr__(self, "panel_sensors", sets)
        if self.curve_order is not None:
            object.__setattr__(self, "curve_order",
                               index_tuple("curve_order", self.curve_order))



def run(model, options: Fig2Options | None = None, *, progress: bool = False) -> Fig2Result:
    """Fig. 2 of ``model``: ``workbench observability fig2`` (writes nothing)."""
    o = options_or_default(options, Fig2Options)
    panels = None
    if o.panel_sensors is not None:
        panels = {len(sensor_outputs(model, s)): s for s in o.panel_sensors}
        if len(panels) != len(o.panel_sensors):
            raise ParameterError(received("panel_sensors", [list(s) for s in o.panel_sensors],
                                          "sets of distinct sizes (one panel per m)"))
    return fig2(model, panel_sensors=panels, curve_order=o.curve_order, grid=o.grid,
                order=o.order, scaling=o.scaling, inputs=o.input_set(model), rtol=o.rtol,
                backend=o.backend, progress=progress)

