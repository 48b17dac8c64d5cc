"""The built model: CasADi symbols and functions, names, units and nominal values.

:func:`build_model` turns a :class:`~workbench.definition.ModelDefinition` and its
validated parameter values (:mod:`workbench.params`) into a frozen :class:`Model` with
the CasADi functions

    f(x, u, theta) -> xdot        eq. (12), first line
    h(x, u, theta) -> y           eq. (12), second line

The parameters ``theta`` are a symbolic input, so modelling-error studies and generated
code change them without rebuilding. :func:`saturation_counts` and :func:`saturated` are
the one saturation threshold of a sensor; :func:`workbench.registry.load_model` finds,
validates and builds a model package in one call.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np

from .definition import (
    SCENARIO_ROLES,
    Hardware,
    ModelDefinition,
    ParameterSpec,
    SensorFacts,
    Signal,
    check_definition,
)
from .errors import ModelError, ParameterError, SelectionError, received, unknown
from .guard import code_location, place
from .params import VERTEX
from .symbolic import CasadiOps, DisplayOps, Equation, SympyOps, sp, sympy_matrix


# The one saturation threshold: the simulation's sensors (workbench.plant.measure),
# the observability map's range check and the generated preprocess (workbench.codegen)
# all decide "saturated" with these two functions.
def saturation_counts(range_T: float, lsb_T: float) -> float:
    """Counts at or beyond which a reading of a sensor with range ±``range_T`` is saturated.

    Parameters
    ----------
    range_T : float
        Sensor range ±, T (> 0; inf: none).
    lsb_T : float
        Field per count, T (> 0).

    Returns
    -------
    float
        floor(range_T / lsb_T) (a relative 1e-12 absorbs the rounding of the division, so
        5 mT at 0.16 µT is 31 250 counts), inf for no range.
    """
    if not math.isfinite(range_T):
        return math.inf
    return float(math.floor(range_T / lsb_T * (1 + 1e-12)))


def saturated(reading_T, range_T: float, lsb_T: float = 0.0) -> np.ndarray:
    """Which readings the sensor reports as saturated (at or beyond its range).

    With a count size ``lsb_T`` > 0 a reading is ``counts = rint(reading_T / lsb_T)`` and is
    saturated when ``|counts| >= saturation_counts(range_T, lsb_T)``: exactly the test of
    the generated preprocess, which masks these samples. Without one (``lsb_T = 0``, an
    unquantised simulation) when ``|reading_T| >= range_T``.

    Parameters
    ----------
    reading_T : array_like
        Readings, T (any shape).
    range_T : float
        Sensor range ±, T (inf: nothing saturates).
    lsb_T : float
        Field per count, T (0: no counts).

    Returns
    -------
    ndarray of bool, the shape of ``reading_T``
    """
    r = np.asarray(reading_T, float)
    if not math.isfinite(range_T):
        return np.zeros(r.shape, bool)
    if lsb_T > 0:
        return np.abs(np.rint(r / lsb_T)) >= saturation_counts(range_T, lsb_T)
    return np.abs(r) >= range_T


class CheckedFunction(ca.Function):
    """A ``casadi.Function`` that refuses a numeric argument of the wrong size.

    CasADi broadcasts a scalar (or a 1-element list) to a whole input vector, so
    ``U(x, [0], theta)`` would silently mean r = (0, 0). Symbolic arguments pass through
    unchanged; ``map``, ``mapaccum`` and every other method are the Function's own.
    """

    def __call__(self, *args, **kwargs):
        for i, a in enumerate(args[:self.n_in()]):
            if isinstance(a, list | tuple | np.ndarray | ca.DM | int | float) \
                    and not isinstance(a, bool):
                n = int(np.size(np.asarray(a.full() if isinstance(a, ca.DM) else a,
                                           dtype=object)))
                if n != self.nnz_in(i):
                    value = a.full().ravel().tolist() if isinstance(a, ca.DM) else (
                        np.asarray(a).ravel().tolist() if np.ndim(a) else a)
                    raise ParameterError(received(
                        f"{self.name()} input {self.name_in(i)}", value,
                        f"{self.nnz_in(i)} values (shape {self.size_in(i)}); CasADi would "
                        "broadcast a short argument silently"))
        return super().__call__(*args, **kwargs)


# --------------------------------------------------------------------------- the model
@dataclass(frozen=True)
class Model:
    """A model with its CasADi functions, names, units and nominal parameters.

    Attributes
    ----------
    f : casadi.Function
        ``f(x, u, theta) -> xdot``, eq. (12).
    h : casadi.Function
        ``h(x, u, theta) -> y`` restricted to the selected outputs.
    U : casadi.Function or None
        ``U(x, r, theta) -> u``, the feed-forward input law of eq. (13) over the
        scenario coordinates ``r`` (see :attr:`scenario`).
    extras : dict of casadi.Function
        Further functions of ``(u, theta)`` (for the milli-roller ``b_act``, the
        actuator field at every sensor: the map the estimator subtracts).
    theta_nominal : ndarray, shape (n_theta,)
        Nominal parameters in SI units, order of ``parameter_names``.
    workspace : ndarray, shape (n_x, 2)
        Lower and upper bound of each state over the workspace (SI).
    noise_std : ndarray, shape (n_y,)
        Sensor noise standard deviation of each selected output (output unit).
    u_nominal : ndarray, shape (n_u,)
        Nominal operating input of the parameter file (for quick looks and plots).
    output_index : tuple of int
        Rows of the full output vector kept by :meth:`select`.
    """

    definition: ModelDefinition
    theta_nominal: np.ndarray
    structure: dict
    workspace: np.ndarray
    noise_std: np.ndarray
    u_nominal: np.ndarray
    output_index: tuple[int, ...]
    x: ca.SX
    u: ca.SX
    theta: ca.SX
    xdot: ca.SX
    y: ca.SX
    f: ca.Function
    h: ca.Function
    extras: dict
    sensor_function: ca.Function
    U: ca.Function | None
    params_source: str
    all_outputs: tuple[Signal, ...] = field(repr=False, default=())
    actuation: ca.Function | None = field(repr=False, default=None)

    # -- names and sizes ------------------------------------------------------------
    @property
    def name(self) -> str:
        return self.definition.name

    @property
    def states(self) -> tuple[Signal, ...]:
        return self.definition.states

    @property
    def inputs(self) -> tuple[Signal, ...]:
        return self.definition.inputs

    @property
    def outputs(self) -> tuple[Signal, ...]:
        return tuple(self.all_outputs[i] for i in self.output_index)

    @property
    def parameters(self) -> tuple[ParameterSpec, ...]:
        return self.definition.parameters

    @property
    def scenario(self) -> tuple[Signal, ...]:
        """Names and units of the scenario coordinates ``r`` of :attr:`U`."""
        return self.definition.scenario

    def scenario_index(self, role: str) -> int | None:
        """Index in ``r`` of the (first) scenario coordinate with ``role``, or None."""
        if role not in SCENARIO_ROLES:
            raise ParameterError(received("role", role, "one of " + ", ".join(SCENARIO_ROLES)))
        return next((i for i, s in enumerate(self.scenario) if s.role == role), None)

    @property
    def hardware(self) -> Hardware:
        """The model's hardware facts (:class:`Hardware`)."""
        return self.definition.hardware

    @property
    def sensor(self) -> SensorFacts:
        """The model's sensor and loop facts (:class:`SensorFacts`)."""
        return self.definition.sensor

    state_names = property(lambda self: [s.name for s in self.states])
    state_units = property(lambda self: [s.unit for s in self.states])
    input_names = property(lambda self: [s.name for s in self.inputs])
    input_units = property(lambda self: [s.unit for s in self.inputs])
    output_names = property(lambda self: [s.name for s in self.outputs])
    output_units = property(lambda self: [s.unit for s in self.outputs])
    parameter_names = property(lambda self: [p.name for p in self.parameters])
    parameter_units = property(lambda self: [p.unit for p in self.parameters])
    n_x = property(lambda self: self.x.numel())
    n_u = property(lambda self: self.u.numel())
    n_y = property(lambda self: len(self.output_index))
    n_theta = property(lambda self: self.theta.numel())

    @property
    def sensor_positions(self) -> np.ndarray:
        """Positions of all sensors at nominal theta, shape (n_s, 3), m."""
        return self.sensor_positions_at(self.theta_nominal)

    def sensor_positions_at(self, theta) -> np.ndarray:
        """Positions of all sensors for a parameter vector, shape (n_s, 3), m."""
        return np.array(self.sensor_function(theta)).reshape(-1, 3)

    @property
    def output_sensors(self) -> tuple[int | None, ...]:
        """Sensor index of each selected output (None for sensor-less outputs)."""
        return tuple(s.sensor for s in self.outputs)

    @property
    def selected_sensors(self) -> tuple[int, ...]:
        return tuple(sorted({s for s in self.output_sensors if s is not None}))

    # -- parameters -----------------------------------------------------------------
    def theta_vector(self, **overrides: float) -> np.ndarray:
        """Nominal theta with some entries replaced (validated against their spec)."""
        specs = {p.name: (i, p) for i, p in enumerate(self.parameters)}
        th = self.theta_nominal.copy()
        for key, value in overrides.items():
            if key not in specs:
                raise unknown(key, list(specs), "override ")
            i, spec = specs[key]
            th[i] = spec.check(key, value)
        return th

    def check_vertex(self, theta, label: str, delta: float | None = None) -> None:
        """Validate a modelling-error vertex θ like the parameter file (bounds and ``check``).

        Raises
        ------
        ParameterError
            Naming the vertex (``"eta+ R-"``, each parameter at nominal × (1 ± Δ)), the
            offending key, the vertex value and its nominal value.
        """
        th = np.asarray(theta, float).ravel()
        where = f"parameter vertex {label!r}" + (f" (Δ = {delta:g})" if delta is not None
                                                  else "")
        for i, spec in enumerate(self.parameters):
            try:
                spec.check(f"parameters.{spec.name}", float(th[i]))
            except ParameterError as exc:
                nominal = float(self.theta_nominal[i])
                ratio = th[i] / nominal if nominal else float("nan")
                raise ParameterError(
                    f"{where}: {exc} (nominal {nominal:g} x {ratio:.3g}); {VERTEX}: reduce "
                    f"delta or leave {spec.name} out of vary") from None
        try:
            self.definition.run_check(self.theta_dict(th), self.structure, self.workspace)
        except ParameterError as exc:
            raise ParameterError(f"{where}: {exc}; {VERTEX}: reduce delta or leave the "
                                 "parameter out of vary") from None

    def theta_dict(self, theta=None) -> dict[str, float]:
        th = self.theta_nominal if theta is None else np.asarray(theta, float).ravel()
        if th.size != self.n_theta:
            names = ", ".join(self.parameter_names)
            raise ParameterError(received("theta", np.asarray(theta).tolist(),
                                          f"{self.n_theta} values ({names})"))
        return dict(zip(self.parameter_names, map(float, th), strict=True))

    def parameter_index(self, name: str) -> int:
        try:
            return self.parameter_names.index(name)
        except ValueError:
            raise unknown(name, self.parameter_names, "parameter ") from None

    @property
    def identity(self) -> dict:
        """Model name, output selection and hashes of equations and parameters."""
        import hashlib

        ph = hashlib.sha256(np.ascontiguousarray(self.theta_nominal).tobytes()).hexdigest()
        fh = hashlib.sha256((self.f.serialize() + self.h.serialize()).encode()).hexdigest()
        return {
            "model": self.name,
            "outputs": list(self.output_names),
            "parameter_hash": ph[:16],
            "function_hash": fh[:16],
            "params_source": self.params_source,
        }

    def with_noise(self, std: float) -> Model:
        """The same model with sensor noise std ``std`` (output units) on every output:
        what a design "for the noise level of a run" is made on."""
        if isinstance(std, bool) or not isinstance(std, int | float) \
                or not (math.isfinite(std) and std > 0):
            raise ParameterError(received("noise std", std, "a std > 0 in output units"))
        return replace(self, noise_std=np.full(len(self.noise_std), float(std)))

    # -- selection ------------------------------------------------------------------
    def select(self, sensors: Sequence[int] | None = None,
               components: Sequence[int | str] | None = None) -> Model:
        """Keep a subset of the outputs.

        Parameters
        ----------
        sensors : sequence of int, optional
            Sensor indices; all components of each are kept, in the order given.
        components : sequence of int or str, optional
            Output indices into the *current* output vector, or output names
            (``"B_s5_z"``). Applied after ``sensors``.
        """
        index = list(self.output_index)
        for key, v in (("sensors", sensors), ("components", components)):
            if v is not None and (isinstance(v, str | bytes) or not isinstance(v, Sequence)):
                raise SelectionError(received(key, v, "a list of indices (or names), or None"))
        if sensors is not None:
            known = {s.sensor for s in self.outputs if s.sensor is not None}
            picked = []
            for s in sensors:
                if isinstance(s, bool) or not isinstance(s, int | np.integer) or s not in known:
                    raise SelectionError(received(
                        "sensor", s, f"a sensor index in 0..{max(known) if known else -1}"))
                picked += [i for i in index if self.all_outputs[i].sensor == s]
            index = picked
        if components is not None:
            names = [self.all_outputs[i].name for i in index]
            picked = []
            for c in components:
                if isinstance(c, str) and c in names:
                    picked.append(index[names.index(c)])
                elif isinstance(c, int | np.integer) and not isinstance(c, bool) \
                        and 0 <= c < len(index):
                    picked.append(index[c])
                else:
                    raise SelectionError(received(
                        "component", c, f"an output name or an index in 0..{len(index) - 1}"))
            index = picked
        if not index:
            raise SelectionError(received("selection", [], "at least one output"))
        if len(set(index)) != len(index):
            twice = sorted({self.all_outputs[i].name for i in index if index.count(i) > 1})
            given = {"sensors": list(sensors) if sensors is not None else None,
                     "components": list(components) if components is not None else None}
            raise SelectionError(received(
                "sensors/components", {k: v for k, v in given.items() if v is not None},
                f"each output selected once ({', '.join(twice)} selected twice)"))
        y_full = self.h_full_expr
        y = y_full[index]
        h = CheckedFunction(ca.Function("h", [self.x, self.u, self.theta], [y],
                                        ["x", "u", "theta"], ["y"]))
        noise = np.full(len(index), float(self.noise_std[0]))
        return replace(self, output_index=tuple(index), y=y, h=h, noise_std=noise)

    @property
    def h_full_expr(self) -> ca.SX:
        return self.extras["_y_full"](self.x, self.u, self.theta)

    # -- other views ----------------------------------------------------------------
    def sympy_model(self) -> dict:
        """The same equations as plain sympy expressions (independent reference).

        Returns a dict with sympy ``x``, ``u``, ``theta`` symbol matrices and the
        ``xdot`` and ``y`` expressions (selected outputs), fully substituted.
        """
        d = self.definition
        xs = sp.Matrix(sp.symbols(f"x0:{self.n_x}", real=True))
        us = sp.Matrix(sp.symbols(f"u0:{self.n_u}", real=True))
        ths = sp.Matrix(sp.symbols(self.parameter_names, real=True))
        with d.guard("equations(ops=sympy)", d.equations):
            out = d.equations(SympyOps, sympy_matrix(xs), sympy_matrix(us),
                              dict(zip(self.parameter_names, ths, strict=True)), self.structure)
        _check_out(d, "equations(ops=sympy)", out, ("xdot", "y"))
        with d.guard("equations(ops=sympy)", d.equations):
            y, xdot = sp.Matrix(out["y"]), sp.Matrix(out["xdot"])
        return {"x": xs, "u": us, "theta": ths, "xdot": xdot,
                "y": y[list(self.output_index), :]}

    def equations(self) -> list[Equation]:
        """The model's named definitions in order, as sympy equations (for display)."""
        ops = DisplayOps()
        d = self.definition
        xs = sp.Matrix([sp.Symbol(n) for n in self.state_names])
        us = sp.Matrix([sp.Symbol(n) for n in self.input_names])
        th = {p.name: sp.Symbol(p.name) for p in self.parameters}
        with d.guard("equations(ops=display)", d.equations):
            d.equations(ops, sympy_matrix(xs), sympy_matrix(us), th, self.structure)
        return ops.equations

    def describe(self) -> dict:
        """Machine-readable description (what ``workbench model show --json`` prints)."""
        sig = lambda s: {k: v for k, v in s.__dict__.items() if v not in (None, "")}  # noqa: E731
        return {
            "model": self.name,
            "description": self.definition.description,
            "identity": self.identity,
            "states": [sig(s) for s in self.states],
            "inputs": [sig(s) for s in self.inputs],
            "outputs": [sig(s) for s in self.outputs],
            "parameters": [
                {"name": p.name, "unit": p.unit, "nominal": float(v),
                 "description": p.description, "source": p.source}
                for p, v in zip(self.parameters, self.theta_nominal, strict=True)
            ],
            "structure": dict(self.structure),
            "workspace": {s: list(map(float, b))
                          for s, b in zip(self.state_names, self.workspace, strict=True)},
            "noise_std": float(self.noise_std[0]),
            "sensor": self.sensor.to_json(),
            "u_nominal": dict(zip(self.input_names, map(float, self.u_nominal), strict=True)),
            "sensor_positions_m": self.sensor_positions.tolist(),
            "scenario": [sig(s) for s in self.scenario],
            "functions": {
                "f": _signature(self.f), "h": _signature(self.h),
                **({"U": _signature(self.U)} if self.U is not None else {}),
                **{k: _signature(v) for k, v in self.extras.items() if not k.startswith("_")},
            },
            "equations": [
                {"name": e.name, "eq": e.eq, "description": e.description, "latex": e.latex()}
                for e in self.equations()
            ],
        }


def _signature(fn: ca.Function) -> dict:
    return {
        "inputs": {fn.name_in(i): list(fn.size_in(i)) for i in range(fn.n_in())},
        "outputs": {fn.name_out(i): list(fn.size_out(i)) for i in range(fn.n_out())},
    }


def _check_out(d: ModelDefinition, function: str, out, keys: Sequence[str]) -> None:
    """What ``equations`` returned is a dict with every key the definition promises."""
    where = place(d.name, function, code_location(d.equations))
    if not isinstance(out, Mapping):
        raise ModelError(received(f"{where}: return value", type(out).__name__,
                                  "a dict with keys " + ", ".join(keys)))
    missing = [k for k in keys if k not in out]
    if missing:
        raise ModelError(received(f"{where}: return value keys", sorted(map(str, out)),
                                  "the keys " + ", ".join(keys) + f" ({', '.join(missing)} "
                                  "missing)"))


def _column(d: ModelDefinition, function: str, key: str, value, fn=None) -> ca.SX:
    """One entry of ``equations``' result as a CasADi column (a row or a matrix is not a
    column: refused, so no layout is guessed)."""
    where = place(d.name, function, code_location(fn or d.equations))
    try:
        v = ca.SX(value) if not isinstance(value, ca.SX) else value
    except Exception:  # noqa: BLE001 - whatever it is, it is not an expression
        v = None
    if v is None or (v.size2() != 1 and v.numel() > 0):
        raise ModelError(received(f"{where}: {key}", type(value).__name__ if v is None
                                  else f"a {v.size1()}x{v.size2()} matrix",
                                  "a column (ops.vec(...) or ops.stack([...]))"))
    return v


#: How many workspace points :func:`check_outputs` probes (the centre first).
PROBE_POINTS = 5


def probe_points(workspace: np.ndarray, n: int = PROBE_POINTS) -> np.ndarray:
    """``n`` fixed points inside the workspace, shape (n_x, n), SI: the centre, then points
    that step each state by a different golden-ratio fraction (not all on one diagonal)."""
    ws = np.asarray(workspace, float)
    k = np.arange(n)[None, :]
    i = np.arange(len(ws))[:, None]
    frac = np.clip((0.5 + 0.381966 * k * (i + 1)) % 1.0, 0.05, 0.95)
    return ws[:, :1] + frac * (ws[:, 1:] - ws[:, :1])


def check_outputs(model: Model, n: int = PROBE_POINTS) -> None:
    """Refuse an output map ``h`` that no observer can use, before any stage solves:
    non-finite at a workspace point, or not depending on the state at all (dh/dx = 0 at
    every point probed: a constant h). A few points (:func:`probe_points`) at the nominal
    parameters and input keep it cheap.

    Raises
    ------
    ModelError
        Naming the model, the equations' place, the output and the point (SI).
    """
    d = model.definition
    where = place(d.name, "equations(ops=casadi)", code_location(d.equations))
    pts = probe_points(model.workspace, n)
    probe = ca.Function("probe", [model.x, model.u, model.theta],
                        [model.y, ca.jacobian(model.y, model.x)])
    y, J = probe.map(n)(pts, model.u_nominal, model.theta_nominal)
    y = np.asarray(y, float)                                   # (n_y, n)
    J = np.asarray(J, float).reshape(model.n_y, n, model.n_x)  # (n_y, n, n_x)

    def at(j):
        return "x = (" + ", ".join(f"{s}={v:.6g}" for s, v in
                                   zip(model.state_names, pts[:, j], strict=True)) + ") SI"

    for what, values in (("h", y), ("dh/dx", J.reshape(model.n_y, n, -1))):
        bad = np.argwhere(~np.isfinite(values))
        if bad.size:
            row, j = int(bad[0][0]), int(bad[0][1])
            raise ModelError(received(
                f"{where}: {what} of output {model.output_names[row]}",
                float(values[row, j].ravel()[~np.isfinite(values[row, j].ravel())][0]),
                f"a finite value at {at(j)} (the nominal parameters and input)"))
    if not np.any(J):
        raise ModelError(received(
            f"{where}: h", "dh/dx = 0 at every point probed",
            f"outputs that depend on the state (a constant h is not observable; probed at "
            f"{n} workspace points, e.g. {at(0)})"))


def build_model(d: ModelDefinition, values: Mapping[str, float], structure: Mapping[str, int],
                workspace: np.ndarray, noise: float, u_nominal: np.ndarray,
                source: str = "") -> Model:
    """Build the CasADi functions of a definition (values already validated)."""
    check_definition(d)
    names = [p.name for p in d.parameters]
    x = ca.SX.sym("x", len(d.states))
    u = ca.SX.sym("u", len(d.inputs))
    theta = ca.SX.sym("theta", len(names))
    th = {n: theta[i] for i, n in enumerate(names)}
    eqs = "equations(ops=casadi)"
    with d.guard(eqs, d.equations):
        out = d.equations(CasadiOps, x, u, th, structure)
    outputs = d.signals_out(structure)
    _check_out(d, eqs, out, ("xdot", "y", "sensor_positions", *(e.name for e in d.extras)))
    out = {k: _column(d, eqs, k, out[k]) for k in
           ("xdot", "y", "sensor_positions", *(e.name for e in d.extras))}
    y = out["y"]
    if y.numel() != len(outputs) or out["xdot"].numel() != len(d.states):
        raise ModelError(
            f"{place(d.name, eqs, code_location(d.equations))}: equations give "
            f"{out['xdot'].numel()} state derivatives and {y.numel()} outputs; the definition "
            f"names {len(d.states)} and {len(outputs)}")
    if out["sensor_positions"].numel() % 3:
        raise ModelError(received(f"{place(d.name, eqs, code_location(d.equations))}: "
                                  "sensor_positions", out["sensor_positions"].numel(),
                                  "3 entries per sensor (x, y, z, sensor-major)"))
    with d.guard(eqs, d.equations):  # e.g. a symbol of its own: CasADi's free variables
        f = CheckedFunction(ca.Function("f", [x, u, theta], [out["xdot"]], ["x", "u", "theta"],
                                        ["xdot"]))
        h = CheckedFunction(ca.Function("h", [x, u, theta], [y], ["x", "u", "theta"], ["y"]))
        extras = {"_y_full": ca.Function("y_full", [x, u, theta], [y])}
        for e in d.extras:
            args = ([x, u, theta], ["x", "u", "theta"]) if e.state else ([u, theta],
                                                                         ["u", "theta"])
            extras[e.name] = ca.Function(e.name, args[0], [out[e.name]], args[1], [e.output])
        sensors = ca.Function("sensor_positions", [theta], [out["sensor_positions"]],
                              ["theta"], ["p_s"])
    U = None
    if d.feedforward is not None:
        r = ca.SX.sym("r", len(d.scenario))
        ff = "feedforward(ops=casadi)"
        with d.guard(ff, d.feedforward):
            u_ff = d.feedforward(CasadiOps, x, r, th)
        u_ff = _column(d, ff, "u", u_ff, d.feedforward)
        if u_ff.numel() != len(d.inputs):
            raise ModelError(received(
                f"{place(d.name, ff, code_location(d.feedforward))}: u entries", u_ff.numel(),
                f"{len(d.inputs)} (one per input: {', '.join(s.name for s in d.inputs)})"))
        with d.guard(ff, d.feedforward):
            U = CheckedFunction(ca.Function("U", [x, r, theta], [u_ff], ["x", "r", "theta"],
                                            ["u"]))
    act = None
    if d.actuation is not None:
        with d.guard("actuation.law(ops=casadi)", d.actuation.law):
            cmd = ca.vertcat(d.actuation.law(CasadiOps, u, th))
        if cmd.numel() != len(d.actuation.commands):
            raise ModelError(
                f"model {d.name}: the actuation law gives {cmd.numel()} commands; the "
                f"definition names {len(d.actuation.commands)}")
        act = ca.Function("actuation", [u, theta], [cmd], ["u", "theta"], ["command"])
    return Model(
        definition=d,
        theta_nominal=np.array([values[n] for n in names]),
        structure=dict(structure),
        workspace=workspace,
        noise_std=np.full(len(outputs), noise),
        u_nominal=np.asarray(u_nominal, float),
        output_index=tuple(range(len(outputs))),
        x=x, u=u, theta=theta, xdot=out["xdot"], y=y, f=f, h=h, extras=extras,
        sensor_function=sensors, U=U, params_source=source, all_outputs=outputs,
        actuation=act,
    )


def velocity_field(model: Model, r, n: int = 21, theta=None):
    """The plant's velocity over the workspace for one scenario ``r`` of ``model.U``.

    Parameters
    ----------
    r : array_like, shape (n_r,)
        Scenario coordinates of the feed-forward law (milli-roller: heading, phase, rad).
    n : int
        Grid points per axis over the first two states' workspace bounds; further
        states sit at the middle of their workspace range.

    Returns
    -------
    X, Y : ndarray, shape (n, n)
        Grid of the first two states (SI).
    V : ndarray, shape (n_x, n, n)
        ``f(x, U(x, r, theta), theta)`` at each grid point (SI).
    """
    if model.U is None:
        raise ModelError(f"model {model.name}: has no feed-forward law U to drive the plant")
    th = model.theta_nominal if theta is None else np.asarray(theta, float)
    xs = [np.linspace(lo, hi, n) for lo, hi in model.workspace[:2]]
    X, Y = np.meshgrid(*xs, indexing="xy")
    pts = np.repeat(model.workspace.mean(axis=1)[:, None], n * n, axis=1)  # others mid-range
    pts[0], pts[1] = X.ravel(), Y.ravel()
    u = model.U.map(n * n)(pts, np.asarray(r, float), th)
    V = np.array(model.f.map(n * n)(pts, u, th)).reshape(model.n_x, n, n)
    return X, Y, V


def model_json(model: Model) -> str:
    return json.dumps(model.describe(), indent=2)

__all__ = [
    "Model", "CheckedFunction", "build_model", "check_outputs", "probe_points", "PROBE_POINTS",
    "saturated", "saturation_counts", "velocity_field", "model_json",
]
