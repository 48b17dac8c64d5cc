"""Observability: Lie derivatives, the observability matrix (17) and workspace maps.

For a model ``xdot = f(x, u, theta)``, ``y = h(x, u, theta)`` the observability matrix of
eq. (17) is

    O(x, u, theta) = d/dx [h; L_f h; L_f^2 h; ...; L_f^k h],   L_f^{j+1} h = (d L_f^j h / dx) f

with the input ``u`` held constant while differentiating (inputs are piecewise constant,
so ``L_f`` is the Lie derivative along ``f(., u, theta)`` for frozen ``u``; for the
milli-roller ``f`` depends on ``u`` and ``u`` is then fed from the input law ``U(x, r, theta)``
of eq. (13) *after* differentiation). The order ``k`` defaults to ``n_x - 1`` as in (17).

From its singular values sigma_1 >= ... >= sigma_n this module reports the condition
number N_c = sigma_max / sigma_min, sigma_min itself and a numerical rank (singular values
above ``rtol * sigma_max``). A point whose rank is below ``n_x`` is *unobservable* (rank
deficient): its N_c is ``inf`` in the arrays, ``null`` in JSON, and flagged in a mask.

Scaling is part of the answer (``scaling``):

* ``"raw"``: SI states and outputs, the paper's form;
* ``"noise"``: every output row divided by its sensor noise std (``model.noise_std``) and
  states of unit ``m`` expressed in mm, so that sigma is in "noise standard deviations per
  mm" and the Gram matrix O^T O is the (Lie-extended) Fisher information per mm^2.

Grids are evaluated in bulk, never in a Python loop over points: the CasADi SX function
of O is either mapped (``casadi.Function.map``, ``backend="map"``) or run by
:class:`workbench.bulk.VectorizedFunction`, which executes its instruction list once on
numpy arrays that hold every grid point (``backend="numpy"``, the default, about 4x faster
here because subexpressions of ``u`` and ``theta`` alone are evaluated once, not once per point).

The stage entry points are :func:`run` (a map with :class:`ObservabilityOptions`, what
``workbench observability`` computes); Fig. 2 is :mod:`workbench.fig2`, the
sensor readings and their range :mod:`workbench.readings`, the bulk evaluators
:mod:`workbench.bulk`. Sensor selection lives in :mod:`workbench.sensors`, the figures and
the saving of these results in :mod:`workbench.report.observability`; grids and input sets
come from :mod:`workbench.sampling`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import casadi as ca
import numpy as np

from .bulk import BACKENDS, Backend, bulk_evaluator
from .errors import ParameterError, SelectionError, check_cost, received
from .io import jsonable
from .options import ranged, validate
from .readings import RangeCheck, check_range, saturated_outputs
from .sampling import (
    Grid,
    InputSet,
    default_inputs,
    default_sample_counts,
    nominal_inputs,
    scenario_inputs,
    workspace_grid,
)

__all__ = [
    "Scaling", "InputKind", "SCALINGS", "INPUT_KINDS", "check_order", "check_scaling",
    "sensor_outputs", "MAX_LIE_NODES", "MAX_SWEEP_GB", "lie_derivatives", "observability_expr",
    "observability_function", "scale_factors", "SingularValues", "singular_value_summary",
    "ObservabilityAnalysis", "analyse", "ObservabilityMap", "SCALING_TEXT", "Sweep", "sweep",
    "output_rows", "observability_maps", "observability_map", "index_tuple", "SweepOptions",
    "ObservabilityOptions", "options_or_default", "run",
]

Scaling = Literal["raw", "noise"]
InputKind = Literal["scenario", "nominal"]
SCALINGS = ("raw", "noise")
INPUT_KINDS = ("scenario", "nominal")


# --------------------------------------------------------------------------- checks
def check_order(model, order) -> int:
    """The Lie derivative order k of ``model``: ``order`` checked (an integer >= 0), or
    n_x - 1 (eq. (17)) for None; else one ParameterError."""
    if order is None:
        return max(model.n_x - 1, 0)
    return _check_order_value(order)


def _check_order_value(order) -> int:
    if isinstance(order, bool) or not isinstance(order, int | np.integer) or order < 0:
        raise ParameterError(received("order", order, "an integer >= 0 (Lie derivative order k)"))
    return int(order)


def check_scaling(scaling) -> str:
    """``scaling`` if it is one of :data:`SCALINGS`, else one ParameterError."""
    if scaling not in SCALINGS:
        raise ParameterError(received("scaling", scaling, "one of " + ", ".join(SCALINGS)))
    return scaling


def _check_backend(backend) -> str:
    if backend not in BACKENDS:
        raise ParameterError(received("backend", backend, "one of " + ", ".join(BACKENDS)))
    return backend


def _check_rtol(rtol, rows: int, n_x: int) -> float:
    if rtol is None:
        # numpy.linalg.matrix_rank's default: max(M, N) * eps relative to sigma_max.
        return float(max(rows, n_x) * np.finfo(float).eps)
    return _check_rtol_value(rtol)


def _check_rtol_value(rtol) -> float:
    if isinstance(rtol, bool) or not isinstance(rtol, int | float) or not 0 < rtol < 1:
        raise ParameterError(received("rtol", rtol, "a number in (0, 1)"))
    return float(rtol)


def _check_outputs(model, outputs) -> tuple[int, ...]:
    """Validate a subset of output indices of ``model`` (current selection)."""
    if outputs is None:
        return tuple(range(model.n_y))
    out = []
    for i in outputs:
        if isinstance(i, bool) or not isinstance(i, int | np.integer) or not 0 <= i < model.n_y:
            raise SelectionError(received("output", i, f"an output index in 0..{model.n_y - 1}"))
        out.append(int(i))
    if not out:
        raise SelectionError(received("outputs", list(outputs), "at least one output"))
    if len(set(out)) != len(out):
        raise SelectionError(received("outputs", out, "no output selected twice"))
    return tuple(out)


def sensor_outputs(model, sensors: Sequence[int]) -> tuple[int, ...]:
    """Output indices (of ``model``'s current selection) of every component of ``sensors``."""
    known = sorted({s for s in model.output_sensors if s is not None})
    if len(sensors) == 0:
        raise SelectionError(received("sensors", list(sensors), "at least one sensor"))
    idx = []
    for s in sensors:
        if isinstance(s, bool) or not isinstance(s, int | np.integer) or s not in known:
            raise SelectionError(received(
                "sensor", s, f"a sensor index in {known[0]}..{known[-1]}" if known
                else "a model with sensor outputs"))
        idx += [i for i, si in enumerate(model.output_sensors) if si == s]
    return _check_outputs(model, idx)


#: Largest symbolic Lie derivative (expression nodes) and sweep (GB of O) a request may need.
MAX_LIE_NODES = 300_000
MAX_SWEEP_GB = 4.0

# --------------------------------------------------------------------------- symbolic O
def lie_derivatives(model, order: int | None = None) -> list[ca.SX]:
    """``[h, L_f h, ..., L_f^k h]`` as SX columns in ``model.x``, ``model.u``, ``model.theta``.

    ``u`` is a free symbol held constant: L_f^{j+1} h = (d L_f^j h / dx) f(x, u, theta).
    """
    k = check_order(model, order)
    x, u, th = model.x, model.u, model.theta
    fx = model.f(x, u, th)
    out = [model.h(x, u, th)]
    for j in range(k):
        # each order multiplies the expression (milli-roller: x 3.3 per order; order 6 =
        # 0.6 M nodes, about 30 s to build O): refuse before the next step would pass the limit
        nodes = ca.n_nodes(out[-1])
        growth = max(nodes / max(ca.n_nodes(out[-2]), 1) if j else 1.0, 1.0)
        top = j + int(math.log(MAX_LIE_NODES / nodes) / math.log(growth)) if growth > 1 else k
        check_cost("order", order, nodes * growth ** (k - j), MAX_LIE_NODES,
                   "expression nodes of L_f^k h", f"this model allows at most order {top}")
        out.append(ca.jtimes(out[-1], x, fx))
    return out


def observability_expr(model, order: int | None = None) -> ca.SX:
    """O(x, u, theta) of eq. (17), shape ((k + 1) n_y, n_x), SI units."""
    return ca.densify(ca.vertcat(*[ca.jacobian(L, model.x) for L in lie_derivatives(model, order)]))


def observability_function(model, order: int | None = None, input_law: bool = False
                           ) -> ca.Function:
    """CasADi function of O, eq. (17).

    Parameters
    ----------
    input_law : bool
        False: ``O(x, u, theta)``. True: ``O_r(x, r, theta) = O(x, U(x, r, theta), theta)``,
        u taken from the model's feed-forward law (13) *after* differentiation.
    """
    O = observability_expr(model, order)
    x, th = model.x, model.theta
    opts = {"cse": True}
    if not input_law:
        return ca.Function("O", [x, model.u, th], [O], ["x", "u", "theta"], ["O"], opts)
    if model.U is None:
        raise ParameterError(received("inputs", "scenario", "a model with an input law U"))
    r = ca.SX.sym("r", model.U.size1_in(1))
    Ofn = ca.Function("O", [x, model.u, th], [O])
    Or = ca.densify(Ofn(x, model.U(x, r, th), th))
    return ca.Function("O_r", [x, r, th], [Or], ["x", "r", "theta"], ["O"], opts)


# --------------------------------------------------------------------------- scaling, SVD
def scale_factors(model, order: int, scaling: str) -> tuple[np.ndarray, np.ndarray, str]:
    """Row and column scale of O, and the unit of its singular values.

    Returns ``(row_scale ((k+1) n_y,), col_scale (n_x,), unit)``; scaled O is
    ``row_scale[:, None] * O * col_scale[None, :]``.
    """
    scaling = check_scaling(scaling)
    if scaling == "raw":
        return (np.ones((order + 1) * model.n_y), np.ones(model.n_x),
                "SI: output unit / state unit (x 1/s^j in Lie block j)")
    col = np.array([1e-3 if unit == "m" else 1.0 for unit in model.state_units])
    row = np.tile(1.0 / np.asarray(model.noise_std, float), order + 1)
    per = "mm" if all(u == "m" for u in model.state_units) else "state unit (m as mm)"
    return row, col, f"noise std / {per} (x 1/s^j in Lie block j)"


@dataclass(frozen=True)
class SingularValues:
    """Singular-value summary of a stack of observability matrices.

    Attributes
    ----------
    singular_values : ndarray, shape (..., n_x)
        Descending; zero-padded when O has fewer rows than n_x.
    condition_number : ndarray, shape (...)
        sigma_max / sigma_min; ``inf`` where rank < n_x.
    sigma_min, sigma_max : ndarray, shape (...)
    rank : ndarray of int, shape (...)
        Number of singular values above ``tolerance``.
    tolerance : ndarray, shape (...)
        Absolute rank tolerance, ``rtol * sigma_max``.
    rtol : float
    """

    singular_values: np.ndarray
    condition_number: np.ndarray
    sigma_min: np.ndarray
    sigma_max: np.ndarray
    rank: np.ndarray
    tolerance: np.ndarray
    rtol: float


# Below this sigma_min / sigma_max the 2-column closed form (error ~ eps / ratio^2 relative)
# hands over to LAPACK.
_CLOSED_FORM_MIN_RATIO = 1e-3


def _svd_values(O: np.ndarray) -> np.ndarray:
    """Singular values of a stack (..., rows, n), descending.

    For n = 2 (and rows >= 2) the eigenvalues of the 2x2 Gram matrix in closed form, about
    3x faster than batched LAPACK; points with sigma_min / sigma_max below
    ``_CLOSED_FORM_MIN_RATIO`` (where squaring loses digits) are recomputed with LAPACK.
    """
    if O.shape[-1] != 2 or O.shape[-2] < 2:
        return np.linalg.svd(O, compute_uv=False)
    a = np.einsum("...r,...r->...", O[..., 0], O[..., 0])
    c = np.einsum("...r,...r->...", O[..., 1], O[..., 1])
    b = np.einsum("...r,...r->...", O[..., 0], O[..., 1])
    mid, rad = 0.5 * (a + c), np.sqrt(0.25 * (a - c) ** 2 + b * b)
    hi = mid + rad
    with np.errstate(divide="ignore", invalid="ignore"):
        lo = np.where(hi > 0, (a * c - b * b) / hi, 0.0)  # det / lambda_max: no cancellation
    s = np.sqrt(np.stack([hi, np.maximum(lo, 0.0)], axis=-1))
    bad = ~(s[..., 1] >= _CLOSED_FORM_MIN_RATIO * s[..., 0]) | ~np.isfinite(s).all(axis=-1)
    if bad.any():
        s[bad] = np.linalg.svd(O[bad], compute_uv=False)
    return s


def singular_value_summary(O: np.ndarray, rtol: float | None = None) -> SingularValues:
    """Singular values, N_c, sigma_min and numerical rank of O, shape (..., rows, n_x)."""
    O = np.asarray(O, float)
    if O.ndim < 2:
        raise ParameterError(received("O shape", O.shape, "(..., rows, n_x)"))
    rows, n_x = O.shape[-2:]
    rtol = _check_rtol(rtol, rows, n_x)
    if not np.isfinite(O).all():
        raise ParameterError("observability matrix: non-finite entries (a model singularity "
                             "inside the grid?); expected finite derivatives everywhere")
    s = _svd_values(O)
    if s.shape[-1] < n_x:
        s = np.concatenate([s, np.zeros((*s.shape[:-1], n_x - s.shape[-1]))], axis=-1)
    smax, smin = s[..., 0], s[..., -1]
    tol = rtol * smax
    rank = np.sum(s > tol[..., None], axis=-1) * (smax > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        nc = np.where(rank == n_x, smax / np.where(smin > 0, smin, 1.0), np.inf)
    return SingularValues(s, nc, smin, smax, rank, tol, rtol)


# --------------------------------------------------------------------------- pointwise API
@dataclass(frozen=True)
class ObservabilityAnalysis:
    """O and its singular values at a set of points (one input each).

    Attributes
    ----------
    O : ndarray, shape (N, (k+1) n_y, n_x)
        Scaled observability matrices.
    svd : SingularValues
    order : int
    scaling : str
    outputs : tuple of str
    """

    O: np.ndarray
    svd: SingularValues
    order: int
    scaling: str
    outputs: tuple[str, ...]

    condition_number = property(lambda self: self.svd.condition_number)
    sigma_min = property(lambda self: self.svd.sigma_min)
    rank = property(lambda self: self.svd.rank)


def analyse(model, x, u=None, theta=None, *, order: int | None = None, scaling: Scaling = "raw",
            rtol: float | None = None, backend: Backend = "numpy") -> ObservabilityAnalysis:
    """Observability at points ``x`` (n_x,) or (n_x, N) for inputs u (n_u,) or (n_u, N).

    ``u`` defaults to ``model.u_nominal``, ``theta`` to ``model.theta_nominal``.
    """
    order = check_order(model, order)
    _check_backend(backend)
    x = np.asarray(x, float)
    if x.ndim not in (1, 2) or x.shape[0] != model.n_x:
        raise ParameterError(received("x shape", x.shape, f"({model.n_x},) or ({model.n_x}, N)"))
    x = x.reshape(model.n_x, -1)
    u = model.u_nominal if u is None else np.asarray(u, float)
    th = model.theta_nominal if theta is None else np.asarray(theta, float)
    fn = observability_function(model, order)
    O = bulk_evaluator(fn, backend, {})(x, u, th)
    row, col, _ = scale_factors(model, order, scaling)
    O = row[None, :, None] * O * col[None, None, :]
    return ObservabilityAnalysis(O, singular_value_summary(O, rtol), order, scaling,
                                 tuple(model.output_names))


# --------------------------------------------------------------------------- maps
@dataclass(frozen=True)
class ObservabilityMap:
    """Condition number and sigma_min of O, eq. (17), over a workspace grid.

    Arrays have shape (n_y_grid, n_x_grid) (row = second gridded state). Statistics over
    the input set: ``*_mean`` is the mean over input samples, ``*_worst`` the worst
    (largest N_c, smallest sigma_min). ``condition_*`` is ``inf`` where O is rank
    deficient; ``deficient`` counts the rank-deficient input samples per point.

    Attributes
    ----------
    grid : Grid
    condition_mean, condition_worst : ndarray
    sigma_min_mean, sigma_min_worst : ndarray
        In ``sigma_unit``.
    deficient : ndarray of int
        Number of input samples (of ``inputs.n_samples``) at which rank O < n_x.
    order, scaling, rtol, sigma_unit : parameters of the analysis
    inputs : InputSet
    outputs : tuple of str
        Output names whose Lie derivatives form O.
    sensors : tuple of int
        Sensors those outputs come from.
    sensor_positions : ndarray, shape (n_s, 3)
        All sensor positions of the model (m), for plots.
    identity : dict
        Model identity (``model.identity``) with the outputs used.
    theta : ndarray, shape (n_theta,)
    state_names, state_units : tuple of str
    range_check : RangeCheck or None
        Where the readings of these outputs reach the sensor range (None: not checked).
    """

    grid: Grid
    condition_mean: np.ndarray
    condition_worst: np.ndarray
    sigma_min_mean: np.ndarray
    sigma_min_worst: np.ndarray
    deficient: np.ndarray
    order: int
    scaling: str
    rtol: float
    sigma_unit: str
    inputs: InputSet
    outputs: tuple[str, ...]
    sensors: tuple[int, ...]
    sensor_positions: np.ndarray
    identity: dict
    theta: np.ndarray
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    label: str = ""
    extra: dict = field(default_factory=dict)
    range_check: RangeCheck | None = None

    @property
    def m(self) -> int:
        """Number of measurements (outputs) used."""
        return len(self.outputs)

    def saturation_text(self, most: int = 4) -> str:
        """One sentence on where the readings reach the sensor range ("" when nowhere or
        not checked): the fraction of the workspace, the sensors (largest share first,
        at most ``most`` named with their in-plane position, mm) and the peak reading."""
        rc = self.range_check
        if rc is None or not rc.saturated.any():
            return ""
        order = sorted(rc.sensor_fraction.items(), key=lambda kv: -kv[1])
        ps = self.sensor_positions

        def at(k):
            return (f" at ({ps[k][0] * 1e3:.3g}, {ps[k][1] * 1e3:.3g}) mm"
                    if 0 <= k < len(ps) else "")
        named = ", ".join(f"{k}{at(k)} ({f * 100:.2g} %)" for k, f in order[:most])
        more = f" and {len(order) - most} more" if len(order) > most else ""
        return (f"the readings reach the ±{rc.range_T * 1e3:g} mT sensor range at "
                f"{rc.fraction * 100:.3g} % of the workspace grid (peak "
                f"{rc.max_reading_T * 1e3:.3g} mT), near sensor(s) {named}{more}: there "
                "those samples are masked and the map's outputs are not all measured")

    @property
    def unobservable_any(self) -> np.ndarray:
        """Points rank deficient for at least one input sample."""
        return self.deficient > 0

    @property
    def unobservable_all(self) -> np.ndarray:
        """Points rank deficient for every input sample."""
        return self.deficient == self.inputs.n_samples

    def summary(self) -> dict:
        """Statistics over the observable points (JSON-safe; None where undefined)."""
        ok = ~self.unobservable_any
        nm, nw = self.condition_mean[ok], self.condition_worst[ok]
        return {
            "m": self.m,
            "n_points": int(self.deficient.size),
            "n_unobservable_any_input": int(self.unobservable_any.sum()),
            "n_unobservable_all_inputs": int(self.unobservable_all.sum()),
            "observable_everywhere": bool(ok.all()),
            "condition_mean_over_workspace": jsonable(nm.mean()) if nm.size else None,
            "condition_median_over_workspace": jsonable(np.median(nm)) if nm.size else None,
            "condition_min": jsonable(nm.min()) if nm.size else None,
            "condition_worst": jsonable(nw.max()) if nw.size else None,
            "sigma_min_worst": float(self.sigma_min_worst.min()),
            "sigma_min_mean_over_workspace": float(self.sigma_min_mean.mean()),
            "note": ("statistics of N_c over observable points only; "
                     f"{int(self.unobservable_any.sum())} rank-deficient points are excluded "
                     "and flagged in 'unobservable'") if not ok.all() else "",
            "sensor_range": None if self.range_check is None else self.range_check.summary(),
        }

    def to_json(self) -> dict:
        """JSON-safe dict: grid axes in m, per-point maps, summary; inf -> null + mask."""
        return jsonable({
            "label": self.label,
            "model": self.identity,
            "theta": dict(zip(self.identity.get("parameter_names", []), self.theta.tolist(),
                              strict=False)) or self.theta.tolist(),
            "order": self.order,
            "scaling": self.scaling,
            "scaling_description": SCALING_TEXT[self.scaling],
            "sigma_unit": self.sigma_unit,
            "rank_rtol": self.rtol,
            "rank_rule": "rank = #{sigma_i > rank_rtol * sigma_max}; unobservable if rank < n_x",
            "inputs": self.inputs.to_json(),
            "outputs": list(self.outputs),
            "sensors": list(self.sensors),
            "grid": {
                "states": [self.state_names[a] for a in self.grid.axes],
                "units": [self.state_units[a] for a in self.grid.axes],
                "x_axis_m": self.grid.x_axis.tolist(),
                "y_axis_m": self.grid.y_axis.tolist(),
                "fixed_states": self.grid.fixed.tolist(),
                "layout": "maps[i][j] at (x_axis[j], y_axis[i])",
            },
            "summary": self.summary(),
            "maps": {
                "condition_mean": np.asarray(self.condition_mean, float),
                "condition_worst": np.asarray(self.condition_worst, float),
                "sigma_min_mean": np.asarray(self.sigma_min_mean, float),
                "sigma_min_worst": np.asarray(self.sigma_min_worst, float),
                "deficient_samples": self.deficient.astype(int).tolist(),
                "unobservable": self.unobservable_any.astype(int).tolist(),
                **({} if self.range_check is None else {
                    "saturated": self.range_check.saturated.astype(int).tolist()}),
            },
            **self.extra,
        })


SCALING_TEXT = {
    "raw": "raw: states and outputs in the model's SI units, as in eq. (17)",
    "noise": "noise-normalised: outputs divided by their noise std, states of unit m in mm",
}


@dataclass(frozen=True)
class Sweep:
    """Scaled O of the full output vector at every grid point and input sample.

    Maps (:func:`observability_maps`) and sensor selection (:mod:`workbench.sensors`)
    take row subsets of it (:func:`output_rows`).

    Attributes
    ----------
    O : list of ndarray, shape (N, (k+1) n_y, n_x)
        One stack per input sample, N grid points, scaled (:func:`scale_factors`).
    order : int
        Lie derivative order k.
    scaling : str
    sigma_unit : str
        Unit of the singular values of the scaled O.
    """

    O: list
    order: int
    scaling: str
    sigma_unit: str


def sweep(model, grid: Grid, order: int, scaling: str, inputs: InputSet, theta=None,
          backend: Backend = "numpy", progress: bool = False, desc: str = "observability"
          ) -> Sweep:
    """Evaluate the scaled O of every output at every point of ``grid`` and input of ``inputs``.

    ``order`` and ``scaling`` as checked by the callers (an int, one of :data:`SCALINGS`);
    ``theta`` (n_theta,) defaults to ``model.theta_nominal``.
    """
    from tqdm import tqdm

    # O of every point and input is kept in memory: bound it before evaluating (the
    # default 101 x 101 grid x 32 inputs of the milli-roller, order 1, is about 0.5 GB)
    n_eval = grid.x_axis.size * grid.y_axis.size * inputs.n_samples
    check_cost("grid", grid.shape, n_eval * (order + 1) * model.n_y * model.n_x * 8 / 1e9,
               MAX_SWEEP_GB, "GB of observability matrices (points x inputs x rows x n_x)",
               "use a coarser grid, fewer input samples or a lower order")
    pts = grid.points()
    th = model.theta_nominal if theta is None else np.asarray(theta, float)
    row, col, unit = scale_factors(model, order, scaling)
    if inputs.kind == "scenario":
        run = _runner(model, order, True, backend)
        samples = list(inputs.r)
        call = lambda r: run(pts, np.asarray(r, float), th)  # noqa: E731
    else:
        run = _runner(model, order, False, backend)
        samples = [inputs.u]
        call = lambda u: run(pts, u, th)  # noqa: E731
    out = []
    for s in tqdm(samples, desc=desc, unit="input", disable=not progress, file=None, leave=False):
        O = call(s)
        if not (np.all(row == 1) and np.all(col == 1)):
            O = row[None, :, None] * O * col[None, None, :]
        out.append(O)
    return Sweep(out, order, scaling, unit)


_RUNNERS: dict = {}


def _runner(model, order: int, input_law: bool, backend: str) -> Callable:
    """Bulk evaluator of O for a model, cached (the cache pins the functions it keys on)."""
    key = (id(model.f), id(model.h), id(model.U), order, input_law, backend)
    hit = _RUNNERS.get(key)
    if hit is None:
        fn = observability_function(model, order, input_law=input_law)
        hit = (model.f, model.h, model.U, bulk_evaluator(fn, backend, {}))
        if len(_RUNNERS) >= 16:
            _RUNNERS.pop(next(iter(_RUNNERS)))
        _RUNNERS[key] = hit
    return hit[3]


def output_rows(n_y: int, order: int, outputs: Sequence[int]) -> np.ndarray:
    """Rows of O (all Lie blocks 0..order of n_y rows each) that belong to ``outputs``."""
    return np.array([j * n_y + i for j in range(order + 1) for i in outputs], dtype=int)


def _map_from_sweep(model, grid, sw: Sweep, inputs, outputs, theta, rtol, label="",
                    reach: tuple[np.ndarray, np.ndarray] | None = None) -> ObservabilityMap:
    rows = output_rows(model.n_y, sw.order, outputs)
    rtol = _check_rtol(rtol, rows.size, model.n_x)
    nc, sm, deficient = [], [], 0
    for O in sw.O:
        full = rows.size == O.shape[1] and np.array_equal(rows, np.arange(rows.size))
        sv = singular_value_summary(O if full else O[:, rows, :], rtol)
        nc.append(sv.condition_number)
        sm.append(sv.sigma_min)
        deficient = deficient + (sv.rank < model.n_x)
    nc, sm = np.array(nc), np.array(sm)
    shape = grid.shape
    with np.errstate(invalid="ignore"):
        nc_mean = nc.mean(axis=0)
    names = [model.output_names[i] for i in outputs]
    sensors = tuple(sorted({model.output_sensors[i] for i in outputs
                            if model.output_sensors[i] is not None}))
    ident = dict(model.identity)
    ident["outputs"] = names
    ident["parameter_names"] = list(model.parameter_names)
    return ObservabilityMap(
        grid=grid, condition_mean=nc_mean.reshape(shape), condition_worst=nc.max(0).reshape(shape),
        sigma_min_mean=sm.mean(0).reshape(shape), sigma_min_worst=sm.min(0).reshape(shape),
        deficient=np.asarray(deficient).reshape(shape), order=sw.order, scaling=sw.scaling,
        rtol=rtol, sigma_unit=sw.sigma_unit, inputs=inputs, outputs=tuple(names),
        sensors=sensors, sensor_positions=model.sensor_positions_at(
            model.theta_nominal if theta is None else np.asarray(theta, float)),
        identity=ident, theta=np.asarray(model.theta_nominal if theta is None else theta, float),
        state_names=tuple(model.state_names), state_units=tuple(model.state_units), label=label,
        range_check=None if reach is None else check_range(model, grid, *reach, outputs))


def observability_maps(model, subsets: Mapping[str, Sequence[int]] | None = None, *,
                       grid: int | Grid = 101, order: int | None = None,
                       scaling: Scaling = "raw", inputs: InputSet | None = None,
                       theta=None, rtol: float | None = None, backend: Backend = "numpy",
                       progress: bool = False) -> dict[str, ObservabilityMap]:
    """Maps for several output subsets from one bulk evaluation of the full O.

    Parameters
    ----------
    subsets : mapping label -> output indices of ``model``; default ``{"all": all outputs}``
    grid : int or Grid
        Points per axis over ``model.workspace`` (>= 2), or a :class:`Grid`.
    order : int, optional
        Lie derivative order k (default n_x - 1, eq. (17)).
    inputs : InputSet, optional
        Default :func:`default_inputs`.
    """
    order = check_order(model, order)
    scaling = check_scaling(scaling)
    backend = _check_backend(backend)
    subsets = {"all": tuple(range(model.n_y))} if subsets is None else dict(subsets)
    if not subsets:
        raise SelectionError(received("subsets", {}, "at least one output subset"))
    checked = {k: _check_outputs(model, v) for k, v in subsets.items()}
    g = grid if isinstance(grid, Grid) else workspace_grid(model, grid)
    inputs = default_inputs(model) if inputs is None else inputs
    sw = sweep(model, g, order, scaling, inputs, theta, backend, progress)
    reach = saturated_outputs(model, g, inputs, theta, backend)
    return {k: _map_from_sweep(model, g, sw, inputs, v, theta, rtol, label=k, reach=reach)
            for k, v in checked.items()}


def observability_map(model, *, grid: int | Grid = 101, order: int | None = None,
                      scaling: Scaling = "raw", inputs: InputSet | None = None, theta=None,
                      rtol: float | None = None, backend: Backend = "numpy",
                      progress: bool = False, outputs: Sequence[int] | None = None
                      ) -> ObservabilityMap:
    """N_c and sigma_min of O, eq. (17), over a workspace grid for ``model``'s outputs.

    Select sensors or components with ``model.select(...)`` first (or pass ``outputs``,
    indices into the current selection). See :func:`observability_maps` for the options.
    """
    sub = {"selected": tuple(range(model.n_y)) if outputs is None else tuple(outputs)}
    return observability_maps(model, sub, grid=grid, order=order, scaling=scaling,
                              inputs=inputs, theta=theta, rtol=rtol, backend=backend,
                              progress=progress)["selected"]


# --------------------------------------------------------------------------- stage options
def index_tuple(name: str, value) -> tuple[int, ...]:
    """``value`` as a tuple of integers (sensor indices), else one ParameterError."""
    if isinstance(value, str | bytes) or not isinstance(value, Sequence) or any(
            isinstance(i, bool) or not isinstance(i, int | np.integer) for i in value):
        raise ParameterError(received(name, value, "a sequence of integer sensor indices"))
    return tuple(int(i) for i in value)


@dataclass(frozen=True)
class SweepOptions:
    """Grid, Lie order, scaling, input set and backend of a sweep of O over the workspace.

    The defaults are those of ``workbench observability``; the CLI and the design config
    read them from here.

    Attributes
    ----------
    grid : int
        Points per axis over ``model.workspace`` (>= 2).
    order : int or None
        Lie derivative order k (>= 0); None: n_x - 1 as in eq. (17).
    scaling : {"raw", "noise"}
        See :func:`scale_factors`.
    inputs : {"scenario", "nominal"}
        ``scenario``: the input law U(x, r, theta) of eq. (13) at full-factorial samples of
        its coordinates r (mean and worst over them); ``nominal``: ``model.u_nominal``.
    samples : mapping str -> int, stored as a tuple of (str, int)
        Samples per scenario coordinate over [0, 2 pi) rad, e.g. ``{"phase": 8}``,
        overriding :func:`~workbench.sampling.default_sample_counts`; the names are
        checked against the model by :meth:`input_set`.
    backend : {"numpy", "map"}
        Bulk evaluator: :class:`workbench.bulk.VectorizedFunction` or ``casadi.Function.map``.
    """

    grid: int = ranged(101, 2, why="points per axis")
    order: int | None = ranged(None, 0, why="the Lie derivative order k")
    scaling: Scaling = "raw"
    inputs: InputKind = "scenario"
    samples: Mapping[str, int] | tuple[tuple[str, int], ...] = ()
    backend: Backend = "numpy"

    def __post_init__(self):
        validate(self)
        object.__setattr__(self, "grid", int(self.grid))
        if self.order is not None:
            object.__setattr__(self, "order", int(self.order))
        items = self.samples.items() if isinstance(self.samples, Mapping) else self.samples
        try:
            pairs = tuple((k, n) for k, n in items)
        except (TypeError, ValueError):
            pairs = None
        if pairs is None or any(not isinstance(k, str) or isinstance(n, bool)
                                or not isinstance(n, int | np.integer) or n < 1
                                for k, n in pairs):
            raise ParameterError(received("samples", self.samples,
                                          "scenario coordinate names with counts >= 1, "
                                          "e.g. {'phase': 8}"))
        object.__setattr__(self, "samples", tuple((k, int(n)) for k, n in pairs))

    def input_set(self, model) -> InputSet:
        """The :class:`~workbench.sampling.InputSet` these options select for ``model``."""
        if self.inputs == "nominal":
            return nominal_inputs(model)
        if model.U is None:
            raise ParameterError(received("inputs", "scenario",
                                          "a model with an input law U (or inputs 'nominal', "
                                          "--inputs nominal)"))
        if not self.samples:
            return default_inputs(model)
        counts = default_sample_counts(model)
        counts.update(self.samples)
        return scenario_inputs(model, counts)


@dataclass(frozen=True)
class ObservabilityOptions(SweepOptions):
    """Options of the observability map (``workbench observability``), see :class:`SweepOptions`.

    Attributes
    ----------
    rtol : float or None
        Relative rank tolerance in (0, 1): rank = #{sigma > rtol sigma_max}; None:
        max(rows, n_x) * machine eps (numpy's ``matrix_rank`` rule).
    """

    rtol: float | None = ranged(None, unit="1", gt=0, lt=1)

    def __post_init__(self):
        super().__post_init__()
        if self.rtol is not None:
            object.__setattr__(self, "rtol", float(self.rtol))


def options_or_default(options, cls):
    """``options`` of the options class ``cls``, or ``cls()`` for None; anything else is
    one ParameterError naming the class expected."""
    if options is None:
        return cls()
    if not isinstance(options, cls):
        raise ParameterError(received("options", type(options).__name__, cls.__name__))
    return options


def run(model, options: ObservabilityOptions | None = None, *, progress: bool = False
        ) -> ObservabilityMap:
    """The observability map of ``model``'s selected outputs: ``workbench observability``.

    Select sensors or components with ``model.select(...)`` first. Writes nothing: save
    the map with :func:`workbench.report.observability.save`.
    """
    o = options_or_default(options, ObservabilityOptions)
    return observability_map(model, grid=o.grid, order=o.order, scaling=o.scaling,
                             inputs=o.input_set(model), rtol=o.rtol, backend=o.backend,
                             progress=progress)


