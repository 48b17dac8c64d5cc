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
:class:`VectorizedFunction`, which executes its instruction list once on numpy arrays that
hold every grid point (``backend="numpy"``, the default, about 4x faster here because
subexpressions of ``u`` and ``theta`` alone are evaluated once, not once per point).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import casadi as ca
import numpy as np

from .errors import ParameterError, SelectionError, received
from .sampling import (  # noqa: F401  (re-export)
    Grid,
    InputSet,
    default_inputs,
    default_sample_counts,
    nominal_inputs,
    scenario_inputs,
    workspace_grid,
)

Scaling = Literal["raw", "noise"]
Backend = Literal["numpy", "map"]
SCALINGS = ("raw", "noise")
BACKENDS = ("numpy", "map")


# --------------------------------------------------------------------------- checks
def _check_order(model, order) -> int:
    if order is None:
        return max(model.n_x - 1, 0)
    if isinstance(order, bool) or not isinstance(order, int | np.integer) or order < 0:
        raise ParameterError(received("order", order, "an integer >= 0 (Lie derivative order k)"))
    return int(order)


def _check_scaling(scaling) -> str:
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


# --------------------------------------------------------------------------- symbolic O
def lie_derivatives(model, order: int | None = None) -> list[ca.SX]:
    """``[h, L_f h, ..., L_f^k h]`` as SX columns in ``model.x``, ``model.u``, ``model.theta``.

    ``u`` is a free symbol held constant: L_f^{j+1} h = (d L_f^j h / dx) f(x, u, theta).
    """
    k = _check_order(model, order)
    x, u, th = model.x, model.u, model.theta
    fx = model.f(x, u, th)
    out = [model.h(x, u, th)]
    for _ in range(k):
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


# --------------------------------------------------------------------------- bulk kernel
_UNARY = {
    ca.OP_NEG: np.negative, ca.OP_EXP: np.exp, ca.OP_LOG: np.log, ca.OP_SQRT: np.sqrt,
    ca.OP_SQ: np.square, ca.OP_SIN: np.sin, ca.OP_COS: np.cos, ca.OP_TAN: np.tan,
    ca.OP_ASIN: np.arcsin, ca.OP_ACOS: np.arccos, ca.OP_ATAN: np.arctan, ca.OP_SINH: np.sinh,
    ca.OP_COSH: np.cosh, ca.OP_TANH: np.tanh, ca.OP_ASINH: np.arcsinh,
    ca.OP_ACOSH: np.arccosh, ca.OP_ATANH: np.arctanh, ca.OP_FABS: np.abs,
    ca.OP_SIGN: np.sign, ca.OP_INV: np.reciprocal, ca.OP_FLOOR: np.floor, ca.OP_CEIL: np.ceil,
    ca.OP_LOG1P: np.log1p, ca.OP_EXPM1: np.expm1, ca.OP_TWICE: lambda a: a + a,
    ca.OP_ASSIGN: lambda a: a, ca.OP_NOT: lambda a: np.logical_not(a) * 1.0,
}
_BINARY = {
    ca.OP_ADD: np.add, ca.OP_SUB: np.subtract, ca.OP_MUL: np.multiply, ca.OP_DIV: np.divide,
    ca.OP_POW: np.power, ca.OP_CONSTPOW: np.power, ca.OP_ATAN2: np.arctan2,
    ca.OP_FMIN: np.fmin, ca.OP_FMAX: np.fmax, ca.OP_HYPOT: np.hypot, ca.OP_FMOD: np.fmod,
    ca.OP_COPYSIGN: np.copysign,
    ca.OP_LT: lambda a, b: np.less(a, b) * 1.0, ca.OP_LE: lambda a, b: np.less_equal(a, b) * 1.0,
    ca.OP_EQ: lambda a, b: np.equal(a, b) * 1.0, ca.OP_NE: lambda a, b: np.not_equal(a, b) * 1.0,
    ca.OP_AND: lambda a, b: np.logical_and(a, b) * 1.0,
    ca.OP_OR: lambda a, b: np.logical_or(a, b) * 1.0,
    ca.OP_IF_ELSE_ZERO: lambda c, a: np.where(np.asarray(c) != 0, a, 0.0),
}


class VectorizedFunction:
    """Run a CasADi SX function on many points at once with numpy.

    The function's instruction list (``Function.instruction_id`` ...) is executed once,
    each instruction on arrays that hold all points of a chunk (``chunk`` points, to stay
    in cache); values that depend only on inputs given as single vectors (``u``,
    ``theta``) stay Python scalars, so they cost one scalar operation per chunk. Ops
    without a numpy twin raise :class:`NotImplementedError` at construction (then use
    ``Function.map``).

    Calling it with arrays of shape (n_i,) (shared) or (n_i, N) per input returns one
    array of shape (nnz_out, N) per output (column-major nonzeros; dense outputs).
    """

    def __init__(self, fn: ca.Function, chunk: int = 2048):
        if not fn.is_a("SXFunction"):
            raise NotImplementedError(f"{fn.name()}: not an SX function")
        prog = []
        for k in range(fn.n_instructions()):
            op, i, o = fn.instruction_id(k), fn.instruction_input(k), fn.instruction_output(k)
            if op == ca.OP_INPUT:
                prog.append((0, o[0], i[0], i[1]))
            elif op == ca.OP_OUTPUT:
                prog.append((1, i[0], o[0], o[1]))
            elif op == ca.OP_CONST:
                prog.append((2, o[0], float(fn.instruction_constant(k)), None))
            elif op in _UNARY:
                prog.append((3, o[0], _UNARY[op], i[0]))
            elif op in _BINARY:
                prog.append((4, o[0], _BINARY[op], (i[0], i[1])))
            else:
                raise NotImplementedError(f"{fn.name()}: CasADi op {op} has no numpy kernel")
        self.fn, self.prog, self.chunk = fn, prog, int(chunk)
        self.n_work = fn.sz_w()

    def __call__(self, *args) -> list[np.ndarray]:
        fn = self.fn
        if len(args) != fn.n_in():
            raise ParameterError(received(f"{fn.name()} arguments", len(args), f"{fn.n_in()}"))
        cols = []
        for a in args:
            a = np.asarray(a, dtype=float)
            cols.append(a.reshape(a.shape[0], -1) if a.ndim else a.reshape(1, 1))
        n = max(a.shape[1] for a in cols)
        for j, a in enumerate(cols):
            if a.shape[0] != fn.nnz_in(j) or a.shape[1] not in (1, n):
                raise ParameterError(received(
                    f"{fn.name()} input {fn.name_in(j)} shape", a.shape,
                    f"({fn.nnz_in(j)},) or ({fn.nnz_in(j)}, {n})"))
        args = [[row if a.shape[1] > 1 else float(row[0]) for row in a] for a in cols]
        outs = [np.zeros((fn.nnz_out(j), n)) for j in range(fn.n_out())]
        with np.errstate(all="ignore"):
            for s in range(0, n, self.chunk):
                sl = slice(s, min(n, s + self.chunk))
                w: list = [0.0] * self.n_work
                for kind, a, b, c in self.prog:
                    if kind == 4:
                        w[a] = b(w[c[0]], w[c[1]])
                    elif kind == 3:
                        w[a] = b(w[c])
                    elif kind == 0:
                        v = args[b][c]
                        w[a] = v if isinstance(v, float) else v[sl]
                    elif kind == 2:
                        w[a] = b
                    else:
                        outs[b][c, sl] = w[a]
        return outs


def _bulk(fn: ca.Function, backend: str, kernel_cache: dict) -> Callable:
    """A callable ``(*args) -> O array (N, rows, n_x)`` evaluating ``fn`` on many points."""
    rows, cols = fn.size_out(0)

    def to3(flat: np.ndarray, n: int) -> np.ndarray:
        # dense column-major nonzeros (rows * cols, N) -> (N, rows, cols)
        return flat.reshape(cols, rows, n).transpose(2, 1, 0)

    if backend == "numpy":
        try:
            kern = kernel_cache.setdefault(fn.name(), VectorizedFunction(fn))
        except NotImplementedError:
            backend = "map"
        else:
            def run(*args):
                n = max(np.asarray(a).reshape(np.shape(a)[0], -1).shape[1] for a in args)
                return to3(kern(*args)[0], n)
            return run

    def run_map(*args):
        n = max(np.asarray(a).reshape(np.shape(a)[0], -1).shape[1] for a in args)
        out = np.asarray(fn.map(n)(*args))  # (rows, cols * N), point-major blocks of cols
        return out.reshape(rows, n, cols).transpose(1, 0, 2)
    return run_map


# --------------------------------------------------------------------------- scaling, SVD
def scale_factors(model, order: int, scaling: str) -> tuple[np.ndarray, np.ndarray, str]:
    """Row and column scale of O, and the unit of its singular values.

    Returns ``(row_scale ((k+1) n_y,), col_scale (n_x,), unit)``; scaled O is
    ``row_scale[:, None] * O * col_scale[None, :]``.
    """
    scaling = _check_scaling(scaling)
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
    order = _check_order(model, order)
    _check_backend(backend)
    x = np.asarray(x, float)
    if x.ndim not in (1, 2) or x.shape[0] != model.n_x:
        raise ParameterError(received("x shape", x.shape, f"({model.n_x},) or ({model.n_x}, N)"))
    x = x.reshape(model.n_x, -1)
    u = model.u_nominal if u is None else np.asarray(u, float)
    th = model.theta_nominal if theta is None else np.asarray(theta, float)
    fn = observability_function(model, order)
    O = _bulk(fn, backend, {})(x, u, th)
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

    @property
    def m(self) -> int:
        """Number of measurements (outputs) used."""
        return len(self.outputs)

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
        fin = lambda a: float(a) if np.isfinite(a) else None  # noqa: E731
        nm, nw = self.condition_mean[ok], self.condition_worst[ok]
        return {
            "m": self.m,
            "n_points": int(self.deficient.size),
            "n_unobservable_any_input": int(self.unobservable_any.sum()),
            "n_unobservable_all_inputs": int(self.unobservable_all.sum()),
            "observable_everywhere": bool(ok.all()),
            "condition_mean_over_workspace": fin(nm.mean()) if nm.size else None,
            "condition_median_over_workspace": fin(np.median(nm)) if nm.size else None,
            "condition_min": fin(nm.min()) if nm.size else None,
            "condition_worst": fin(nw.max()) if nw.size else None,
            "sigma_min_worst": float(self.sigma_min_worst.min()),
            "sigma_min_mean_over_workspace": float(self.sigma_min_mean.mean()),
            "note": ("statistics of N_c over observable points only; "
                     f"{int(self.unobservable_any.sum())} rank-deficient points are excluded "
                     "and flagged in 'unobservable'") if not ok.all() else "",
        }

    def to_json(self) -> dict:
        """JSON-safe dict: grid axes in m, per-point maps, summary; inf -> null + mask."""
        def arr(a):
            a = np.asarray(a, float)
            return [[float(v) if np.isfinite(v) else None for v in row] for row in a]
        return {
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
                "condition_mean": arr(self.condition_mean),
                "condition_worst": arr(self.condition_worst),
                "sigma_min_mean": arr(self.sigma_min_mean),
                "sigma_min_worst": arr(self.sigma_min_worst),
                "deficient_samples": self.deficient.astype(int).tolist(),
                "unobservable": self.unobservable_any.astype(int).tolist(),
            },
            **self.extra,
        }


SCALING_TEXT = {
    "raw": "raw: states and outputs in SI units (m, T for the roller), as in eq. (17)",
    "noise": "noise-normalised: outputs divided by their noise std, states in mm",
}


@dataclass(frozen=True)
class _Sweep:
    """Scaled O of the full output vector at every grid point and input sample."""

    O: list  # per input sample: ndarray (N, rows, n_x), scaled
    order: int
    scaling: str
    sigma_unit: str


def _sweep(model, grid: Grid, order: int, scaling: str, inputs: InputSet, theta, backend,
           progress: bool, desc: str = "observability") -> _Sweep:
    from tqdm import tqdm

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
    return _Sweep(out, order, scaling, unit)


_RUNNERS: dict = {}


def _runner(model, order: int, input_law: bool, backend: str) -> Callable:
    """Bulk evaluator of O for a model, cached (the cache pins the functions it keys on)."""
    key = (id(model.f), id(model.h), id(model.U), order, input_law, backend)
    hit = _RUNNERS.get(key)
    if hit is None:
        fn = observability_function(model, order, input_law=input_law)
        hit = (model.f, model.h, model.U, _bulk(fn, backend, {}))
        if len(_RUNNERS) >= 16:
            _RUNNERS.pop(next(iter(_RUNNERS)))
        _RUNNERS[key] = hit
    return hit[3]


def _rows(n_y: int, order: int, outputs: Sequence[int]) -> np.ndarray:
    """Rows of O (all Lie blocks) that belong to the given outputs."""
    return np.array([j * n_y + i for j in range(order + 1) for i in outputs], dtype=int)


def _map_from_sweep(model, grid, sw: _Sweep, inputs, outputs, theta, rtol, label="",
                    ) -> ObservabilityMap:
    rows = _rows(model.n_y, sw.order, outputs)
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
        state_names=tuple(model.state_names), state_units=tuple(model.state_units), label=label)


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
    order = _check_order(model, order)
    scaling = _check_scaling(scaling)
    backend = _check_backend(backend)
    subsets = {"all": tuple(range(model.n_y))} if subsets is None else dict(subsets)
    if not subsets:
        raise SelectionError(received("subsets", {}, "at least one output subset"))
    checked = {k: _check_outputs(model, v) for k, v in subsets.items()}
    g = grid if isinstance(grid, Grid) else workspace_grid(model, grid)
    inputs = default_inputs(model) if inputs is None else inputs
    sw = _sweep(model, g, order, scaling, inputs, theta, backend, progress)
    return {k: _map_from_sweep(model, g, sw, inputs, v, theta, rtol, label=k)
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


# --------------------------------------------------------------------------- Fig. 2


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
        fin = lambda v: float(v) if np.isfinite(v) else None  # noqa: E731
        return {"m": self.m.tolist(), "condition_mean": [fin(v) for v in self.condition_mean],
                "condition_worst": [fin(v) for v in self.condition_worst],
                "sensors": [list(s) for s in self.sensors], "fit": self.fit}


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


# --------------------------------------------------------------------------- sensor selection
@dataclass(frozen=True)
class SensorSelection:
    """Choice of k sensors maximising the worst-case sigma_min (noise-normalised).

    Attributes
    ----------
    order : tuple of int
        Sensors in the order the greedy search added them.
    sigma_min_worst : ndarray, shape (n_s,)
        Worst case over grid and inputs of sigma_min of the first k greedy sensors.
    full : float
        The same for every sensor of the model.
    k95 : int
        Fewest sensors (best set found) reaching 95 % of ``full``.
    best_sets : tuple of tuple of int
        For each k, the greedy prefix improved by single-swap local search.
    best_sigma_min_worst : ndarray, shape (n_s,)
        Its worst-case sigma_min.
    compare : dict
        Label -> (sensors, worst-case sigma_min) for given reference choices.
    relaxation : dict or None
        Convex relaxation (cvxpy) result per k, if requested.
    """

    order: tuple[int, ...]
    sigma_min_worst: np.ndarray
    full: float
    k95: int
    compare: dict
    grid_points: int
    n_input_samples: int
    scaling: str
    order_k: int
    best_sets: tuple = ()
    best_sigma_min_worst: np.ndarray | None = None
    exact_k: tuple = ()
    relaxation: dict | None = None

    def to_json(self) -> dict:
        return {"greedy_order": list(self.order),
                "sigma_min_worst": self.sigma_min_worst.tolist(),
                "best_sets": [list(b) for b in self.best_sets],
                "best_sigma_min_worst": np.asarray(self.best_sigma_min_worst).tolist(),
                "exact_k": list(self.exact_k),
                "fraction_of_full": ((np.asarray(self.best_sigma_min_worst) / self.full).tolist()
                                     if self.full > 0 else None),  # unobservable array
                "full_array_sigma_min_worst": self.full, "k95": self.k95,
                "criterion": "max over sensor sets of min over grid points and input samples "
                             "of sigma_min(O), noise-normalised scaling" if self.scaling == "noise"
                             else "worst-case sigma_min, raw scaling",
                "compare": self.compare, "grid_points": self.grid_points,
                "n_input_samples": self.n_input_samples, "lie_order": self.order_k,
                "relaxation": self.relaxation}


def _sensor_grams(model, sw: _Sweep, sensors) -> np.ndarray:
    """Per-sensor Gram contributions O_s^T O_s, shape (n_s, n_samples * N, n_x, n_x)."""
    O = np.concatenate(sw.O, axis=0)  # (S*N, rows, n_x)
    out = []
    for s in sensors:
        rows = _rows(model.n_y, sw.order, [i for i, si in enumerate(model.output_sensors)
                                           if si == s])
        Os = O[:, rows, :]
        out.append(np.einsum("pri,prj->pij", Os, Os))
    return np.array(out)


def _worst_sigma(G: np.ndarray) -> float:
    """sqrt of the smallest eigenvalue over a stack of Gram matrices (P, n, n)."""
    if G.shape[-1] == 2:  # closed form, same result as eigvalsh, ~10x faster
        a, b, c = G[:, 0, 0], G[:, 0, 1], G[:, 1, 1]
        lam = 0.5 * (a + c) - np.sqrt(0.25 * (a - c) ** 2 + b * b)
    else:
        lam = np.linalg.eigvalsh(G)[:, 0]
    return float(np.sqrt(max(lam.min(), 0.0)))


def select_sensors(model, *, grid: int | Grid = 21, order: int | None = None,
                   scaling: Scaling = "noise", inputs: InputSet | None = None, theta=None,
                   compare: Mapping[str, Sequence[int]] | None = None,
                   relaxation_k: Sequence[int] = (), max_exhaustive: int = 2000,
                   backend: Backend = "numpy", progress: bool = False) -> SensorSelection:
    """Greedy sensor selection on the worst-case sigma_min of O over workspace and inputs.

    sigma_min^2 = lambda_min(sum_s O_s^T O_s), so adding a sensor never lowers it and the
    worst case over points and inputs is evaluated from per-sensor Gram blocks. With
    ``relaxation_k`` a convex relaxation is solved for each k with cvxpy (Clarabel):
    maximise t s.t. sum_s w_s G_s(p) >= t I at every point p, sum w = k, 0 <= w <= 1;
    its top-k weights are rounded to a sensor set. For every k with at most
    ``max_exhaustive`` subsets all are evaluated, so ``best_sets[k-1]`` is then optimal on
    the grid (``exact_k`` lists those k).
    """
    order = _check_order(model, order)
    scaling = _check_scaling(scaling)
    sensors = sorted({s for s in model.output_sensors if s is not None})
    if not sensors:
        raise SelectionError(received("model outputs", model.output_names, "outputs of sensors"))
    g = grid if isinstance(grid, Grid) else workspace_grid(model, grid)
    inputs = default_inputs(model) if inputs is None else inputs
    sw = _sweep(model, g, order, scaling, inputs, theta, backend, progress, desc="selection")
    G = _sensor_grams(model, sw, sensors)
    chosen: list[int] = []
    acc = np.zeros(G.shape[1:])
    values = []
    remaining = list(range(len(sensors)))
    while remaining:
        scores = [_worst_sigma(acc + G[j]) for j in remaining]
        best = remaining[int(np.argmax(scores))]
        chosen.append(best)
        remaining.remove(best)
        acc = acc + G[best]
        values.append(max(scores))
    full = _worst_sigma(G.sum(axis=0))
    values = np.array(values)
    relax = {int(k): _relaxation(G, sensors, k) for k in relaxation_k}
    # Greedy is not optimal for a max-min criterion: improve each k by single-swap local
    # search from several seeds (greedy prefix, previous best plus one, rounded relaxation,
    # the reference choices) and keep the best set found.
    refs = [[sensors.index(s) for s in ss] for ss in (compare or {}).values()
            if all(s in sensors for s in ss)]
    improved, improved_values, prev, exact = [], [], [], []
    for k in range(1, len(sensors) + 1):
        seeds = [list(chosen[:k])]
        if prev:
            rest = [j for j in range(len(sensors)) if j not in prev]
            add = max(rest, key=lambda j: _worst_sigma(G[prev + [j]].sum(axis=0)))
            seeds.append(prev + [add])
        if k in relax and "rounded" in relax[k]:
            seeds.append([sensors.index(s) for s in relax[k]["rounded"]])
        seeds += [r for r in refs if len(r) == k]
        found = [_swap_search(G, sd, _worst_sigma(G[sd].sum(axis=0))) for sd in seeds]
        if math.comb(len(sensors), k) <= max_exhaustive:
            found += [(list(c), _worst_sigma(G[list(c)].sum(axis=0)))
                      for c in itertools.combinations(range(len(sensors)), k)]
            exact.append(k)
        best_set, best = max(found, key=lambda t: t[1])
        prev = list(best_set)
        improved.append(tuple(sorted(sensors[j] for j in best_set)))
        improved_values.append(best)
    improved_values = np.array(improved_values)
    k95 = int(np.argmax(improved_values >= 0.95 * full - 1e-15 * full) + 1)
    cmp = {}
    for label, ss in (compare or {}).items():
        idx = [sensors.index(s) for s in ss if s in sensors]
        if len(idx) != len(ss):
            raise SelectionError(received(f"compare[{label}]", list(ss), f"sensors in {sensors}"))
        cmp[label] = {"sensors": list(ss), "sigma_min_worst": _worst_sigma(G[idx].sum(axis=0)),
                      "greedy_same_k": float(values[len(ss) - 1]),
                      "best_same_k": float(improved_values[len(ss) - 1]),
                      "best_sensors": list(improved[len(ss) - 1]),
                      "greedy_sensors": [sensors[j] for j in chosen[:len(ss)]]}
    relax = {str(k): v for k, v in relax.items()} or None
    return SensorSelection(tuple(sensors[j] for j in chosen), values, full, k95, cmp,
                           int(np.prod(g.shape)), inputs.n_samples, scaling, order,
                           tuple(improved), improved_values, tuple(exact), relax)


def _swap_search(G: np.ndarray, chosen: list[int], value: float, max_rounds: int = 20):
    """Best-improvement single-swap local search from ``chosen`` (indices into G)."""
    n_s = G.shape[0]
    for _ in range(max_rounds):
        base = G[chosen].sum(axis=0)
        best_move, best_val = None, value
        for i in chosen:
            for j in range(n_s):
                if j in chosen:
                    continue
                v = _worst_sigma(base - G[i] + G[j])
                if v > best_val * (1 + 1e-12):
                    best_move, best_val = (i, j), v
        if best_move is None:
            break
        chosen = [best_move[1] if c == best_move[0] else c for c in chosen]
        value = best_val
    return chosen, value


def _relaxation(G: np.ndarray, sensors, k: int) -> dict:
    """Convex relaxation of worst-case sigma_min selection, vectorised for n_x = 2."""
    import cvxpy as cp

    n_s, P, n, _ = G.shape
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or not 1 <= k <= n_s:
        raise ParameterError(received("relaxation k", k, f"an integer in 1..{n_s}"))
    if n != 2:
        raise ParameterError(received("relaxation n_x", n, "2 states (vectorised 2x2 LMI as SOC)"))
    scale = float(np.abs(G).max()) or 1.0
    a, b, c = (G[:, :, 0, 0].T / scale, G[:, :, 0, 1].T / scale, G[:, :, 1, 1].T / scale)
    w, t = cp.Variable(n_s), cp.Variable()
    A, B, C = a @ w, b @ w, c @ w
    # [[A - t, B], [B, C - t]] >= 0  <=>  A + C - 2t >= ||(A - C, 2B)||
    cons = [cp.SOC(A + C - 2 * t, cp.vstack([A - C, 2 * B]), axis=0),
            cp.sum(w) == k, w >= 0, w <= 1]
    prob = cp.Problem(cp.Maximize(t), cons)
    prob.solve(solver=cp.CLARABEL)
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return {"status": prob.status}
    wv = np.asarray(w.value).ravel()
    top = sorted(np.argsort(-wv)[:k].tolist())
    return {"status": prob.status, "bound_sigma_min": float(math.sqrt(max(t.value, 0) * scale)),
            "weights": wv.round(4).tolist(), "rounded": [sensors[j] for j in top],
            "rounded_sigma_min_worst": _worst_sigma(G[top].sum(axis=0))}


# --------------------------------------------------------------------------- plots
def plot_map(omap: ObservabilityMap, quantity: str = "condition_mean", ax=None, log=True,
             title: str | None = None):
    """Draw one map (axes in mm, sensors drawn, rank-deficient points marked)."""
    import matplotlib.colors as mcolors
    import matplotlib.pyplot as plt

    labels = {
        "condition_mean": "N_c, mean over inputs",
        "condition_worst": "N_c, worst over inputs",
        "sigma_min_mean": "sigma_min, mean over inputs",
        "sigma_min_worst": "sigma_min, worst over inputs",
    }
    if quantity not in labels:
        raise ParameterError(received("quantity", quantity, "one of " + ", ".join(labels)))
    if ax is None:
        _, ax = plt.subplots(figsize=(5.2, 4.4))
    data = np.asarray(getattr(omap, quantity), float)
    bad = omap.unobservable_any if quantity.startswith("condition") else np.zeros_like(data, bool)
    masked = np.ma.masked_where(bad | ~np.isfinite(data), data)
    g = omap.grid
    to_mm = [1e3 if omap.state_units[a] == "m" else 1.0 for a in g.axes]
    ext = [g.x_axis[0] * to_mm[0], g.x_axis[-1] * to_mm[0], g.y_axis[0] * to_mm[1],
           g.y_axis[-1] * to_mm[1]]
    vals = masked.compressed()
    norm = None
    if log and vals.size and vals.min() > 0 and vals.max() > 10 * vals.min():
        norm = mcolors.LogNorm(vals.min(), vals.max())
    cmap = plt.get_cmap("viridis").with_extremes(bad="0.6")
    im = ax.imshow(masked, origin="lower", extent=ext, cmap=cmap, norm=norm, aspect="equal",
                   interpolation="nearest")
    unit = "" if quantity.startswith("condition") else f" [{omap.sigma_unit}]"
    cb = ax.figure.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    cb.set_label(f"{labels[quantity]}{unit}\n{omap.scaling} scaling", fontsize=7)
    ps = omap.sensor_positions
    if ps.size:
        used = list(omap.sensors)
        ax.scatter(ps[:, 0] * 1e3, ps[:, 1] * 1e3, marker="s", s=18, facecolors="none",
                   edgecolors="0.3", linewidths=0.6, label="sensors")
        if used:
            ax.scatter(ps[used, 0] * 1e3, ps[used, 1] * 1e3, marker="s", s=26, c="k",
                       label="sensors used")
        for i, (px, py) in enumerate(ps[:, :2] * 1e3):
            ax.annotate(str(i), (px, py), fontsize=5, xytext=(2, 2), textcoords="offset points")
    if bad.any():
        ax.plot([], [], "s", color="0.6", label=f"rank deficient ({int(bad.sum())} pts)")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=3, fontsize=6, frameon=False)
    shown = ["mm" if omap.state_units[a] == "m" else omap.state_units[a] for a in g.axes]
    names = [f"{omap.state_names[a]} [{u}]" for a, u in zip(g.axes, shown, strict=True)]
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    note = " (rank deficient everywhere)" if omap.unobservable_all.all() else ""
    ax.set_title((title or f"m = {omap.m}, Lie order {omap.order}") + note, fontsize=9)
    return ax


def save_map_figure(omap: ObservabilityMap, path, quantities=("condition_mean", "condition_worst",
                                                             "sigma_min_worst")) -> None:
    """Save a labelled PNG with one panel per quantity and the input set in the caption."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(quantities), figsize=(5.0 * len(quantities), 4.6))
    for ax, q in zip(np.atleast_1d(axes), quantities, strict=True):
        plot_map(omap, q, ax=ax)
    fig.suptitle(f"{omap.identity.get('model', '')}: observability (17), m = {omap.m} outputs, "
                 f"Lie order {omap.order}, {SCALING_TEXT[omap.scaling]}", fontsize=9)
    fig.text(0.01, 0.01, "inputs: " + omap.inputs.description, fontsize=6, wrap=True)
    fig.tight_layout(rect=(0, 0.05, 1, 0.95))
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_condition_curve(curve: ConditionCurve, ax, tag: str = "") -> None:
    """Fig. 2(e): mean N_c over the workspace against the number of measurements m."""
    ax.plot(curve.m, curve.condition_mean, "o", ms=4, label="mean N_c over workspace")
    if curve.fit["a"] is not None:
        mm = np.linspace(curve.m.min(), curve.m.max(), 200)
        ax.plot(mm, curve.trend(mm), "k-", lw=1,
                label=f"fit {curve.fit['a']:.3g} m^{curve.fit['b']:.3g}")
    ax.set_xlabel("number of field measurements m")
    ax.set_ylabel("mean condition number N_c")
    ax.set_title(f"{tag} N_c against m".strip(), fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)


def plot_fig2(res: Fig2Result, scaling: str = "raw"):
    """Fig. 2 reproduced: the N_c maps of every panel and the N_c(m) curve, one figure."""
    import matplotlib.pyplot as plt

    n = len(res.panels)
    fig, axes = plt.subplots(1, n + 1, figsize=(4.4 * (n + 1), 4.2))
    for i, (ax, pm) in enumerate(zip(axes, res.panels.values(), strict=False)):
        plot_map(pm, "condition_mean", ax=ax,
                 title=f"({'abcdefgh'[i]}) m = {pm.m}, sensors {list(pm.sensors)}")
    plot_condition_curve(res.curve, axes[-1], f"({'abcdefgh'[n]})")
    pm0 = next(iter(res.panels.values()))
    fig.suptitle(f"Fig. 2 reproduction: N_c of O (17), Lie order {pm0.order}, "
                 f"{SCALING_TEXT[scaling]}", fontsize=9)
    fig.text(0.01, 0.01, "inputs: " + pm0.inputs.description, fontsize=6)
    fig.tight_layout(rect=(0, 0.04, 1, 0.95))
    return fig
