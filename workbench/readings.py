"""What the sensors read over a workspace grid, and where that reaches their range.

A reading is the model's output plus the actuator's field at that output
(:func:`reading_function`); :class:`RangeCheck` says where the noiseless readings saturate
(:func:`workbench.model.saturated`), i.e. where an observability map counts outputs that
are not all measured. :mod:`workbench.observability` attaches one to every map.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .bulk import Backend, bulk_evaluator
from .io import jsonable
from .model import saturated
from .sampling import Grid, InputSet

__all__ = [
    "RangeCheck", "reading_function", "saturated_outputs", "check_range",
]


@dataclass(frozen=True)
class RangeCheck:
    """Where the noiseless sensor readings reach the sensor range over a workspace grid.

    A reading is the model's output plus the actuator's field at that output (the model
    extra ``hardware.actuator_field``), without noise or an Earth field; it is saturated
    by :func:`workbench.model.saturated` at the model's ``sensor.range_T`` and
    ``sensor.quantum_T``, the threshold the simulation masks with and the generated
    preprocess flags. Such a sample is masked: near those points the outputs that the
    observability map counts are not all measured.

    Attributes
    ----------
    range_T, quantum_T : float
        The sensor range ±, T (inf: none), and count size, T.
    saturated : ndarray of bool, shape of the grid
        Some output reaches the range for some input sample at that point.
    sensor_fraction : dict int -> float
        Per sensor with any, the fraction of grid points at which one of its outputs
        reaches the range for some input sample.
    max_reading_T : float
        Largest |reading| over grid, inputs and outputs, T.
    actuator_field : str or None
        The model extra added as the actuator's field (None: none).
    """

    range_T: float
    quantum_T: float
    saturated: np.ndarray
    sensor_fraction: dict
    max_reading_T: float
    actuator_field: str | None = None

    @property
    def fraction(self) -> float:
        """Fraction of the grid points at which some output reaches the range."""
        return float(self.saturated.mean()) if self.saturated.size else 0.0

    def summary(self) -> dict:
        """JSON-safe figures: range, fraction of the workspace, the sensors, peak reading."""
        return jsonable({
            "range_T": self.range_T, "max_reading_T": self.max_reading_T,
            "saturated_fraction": self.fraction,
            "saturated_points": int(self.saturated.sum()),
            "saturated_sensors": {str(k): v for k, v in self.sensor_fraction.items()},
            "reading": "noiseless output + actuator field ("
                       f"{self.actuator_field or 'none'}), no Earth field; saturated: "
                       "|counts| >= floor(range / quantum) for some input sample "
                       "(workbench.model.saturated)"})



def reading_function(model, input_law: bool) -> ca.Function:
    """The noiseless field the sensors read at the model's outputs, T: ``h`` plus the
    actuator's field (the model extra ``hardware.actuator_field``, when it has one).

    ``input_law``: ``(x, r, theta)`` with u = U(x, r, theta); else ``(x, u, theta)``.
    """
    x, th = model.x, model.theta
    r = ca.SX.sym("r", model.U.size1_in(1)) if input_law else None
    u = model.U(x, r, th) if input_law else model.u
    y = model.h(x, u, th)
    amap = model.hardware.actuator_field
    fn = model.extras.get(amap) if amap else None
    if fn is not None:
        y = y + fn(u, th)[list(model.output_index)]
    return ca.Function("reading", [x, r if input_law else model.u, th], [y])



def saturated_outputs(model, grid: Grid, inputs: InputSet, theta=None,
                       backend: Backend = "numpy") -> tuple[np.ndarray, np.ndarray]:
    """Per grid point and output, whether the reading reaches the range for some input
    sample, shape (N, n_y) bool; and the largest |reading| per output, shape (n_y,), T."""
    facts = model.sensor
    pts = grid.points()
    N = pts.shape[1]
    th = model.theta_nominal if theta is None else np.asarray(theta, float)
    scen = inputs.kind == "scenario"
    run = bulk_evaluator(reading_function(model, scen), backend, {})
    hit = np.zeros((N, model.n_y), bool)
    peak = np.zeros(model.n_y)
    for s in (inputs.r if scen else [inputs.u]):
        y = run(pts, np.asarray(s, float), th)[:, :, 0]                   # (N, n_y)
        hit |= saturated(y, facts.range_T, facts.quantum_T)
        peak = np.maximum(peak, np.abs(y).max(axis=0))
    return hit, peak



def check_range(model, grid: Grid, hit: np.ndarray, peak: np.ndarray, outputs
                 ) -> RangeCheck:
    """:class:`RangeCheck` of the outputs ``outputs`` from :func:`saturated_outputs`."""
    idx = list(outputs)
    frac = {}
    for s in sorted({model.output_sensors[i] for i in idx
                     if model.output_sensors[i] is not None}):
        mine = [i for i in idx if model.output_sensors[i] == s]
        f = float(hit[:, mine].any(axis=1).mean())
        if f > 0:
            frac[int(s)] = f
    return RangeCheck(range_T=float(model.sensor.range_T),
                      quantum_T=float(model.sensor.quantum_T),
                      saturated=hit[:, idx].any(axis=1).reshape(grid.shape),
                      sensor_fraction=frac,
                      max_reading_T=float(peak[idx].max()) if idx else 0.0,
                      actuator_field=model.hardware.actuator_field)

