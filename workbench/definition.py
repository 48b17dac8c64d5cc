"""The author's schema: what a model package states in ``definition()``.

Plain data and the functions the package writes: :class:`Signal` (a named state, input,
output or scenario coordinate with its SI unit and role), :class:`ParameterSpec`,
:class:`StructureSpec`, :class:`ExtraSpec`, the hardware facts (:class:`Hardware`,
:class:`SensorFacts`, :class:`ActuationLaw`) and :class:`ModelDefinition`, which holds them
with the equations. :func:`check_definition` validates what a definition names right after
``definition()`` returns. Nothing here builds CasADi functions (:mod:`workbench.model`)
or reads a file (:mod:`workbench.params`, :mod:`workbench.registry`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ModelError, ParameterError, received, unknown
from .guard import code_location, model_code, place
from .options import ranged, validate


@dataclass(frozen=True)
class Signal:
    """A named state, input or output with its SI unit.

    ``sensor`` and ``component`` tie an output to the sensor (index) and axis that
    measures it; they are ``None`` for states, inputs and sensor-less outputs.

    ``role`` says what a scenario coordinate of the feed-forward law means, so that no
    stage depends on its name (see :data:`SCENARIO_ROLES`): ``"heading"`` the in-plane
    direction of motion (rad, from +x toward +y), ``"direction"`` a further direction
    angle (rad), ``"phase"`` the angle the actuator advances by itself at the loop rate
    (rad), ``"rate"`` the actuator's rotation rate |Ω| (rad/s; the phase advances at it),
    ``None`` any other coordinate (sampled from explicit values or its ``range``).

    ``range`` (low, high) is the operating range of a scenario coordinate that is not an
    angle (SI): the gain design samples it (endpoints included) and the references and the
    generated runtime check a commanded value against it.
    """

    name: str
    unit: str
    description: str = ""
    sensor: int | None = None
    component: str | None = None
    role: str | None = None
    range: tuple[float, float] | None = None

    def __post_init__(self):
        if self.role is not None and self.role not in SCENARIO_ROLES:
            raise ModelError(received(f"signal {self.name} role", self.role,
                                      "one of " + ", ".join(SCENARIO_ROLES) + " or None"))
        if self.range is not None and not (
                isinstance(self.range, tuple) and len(self.range) == 2
                and all(isinstance(v, int | float) and math.isfinite(v) for v in self.range)
                and self.range[0] <= self.range[1]):
            raise ModelError(received(f"signal {self.name} range", self.range,
                                      "a tuple (low, high) of finite numbers, low <= high"))
        if self.role == "rate" and self.range is None:
            raise ModelError(received(f"signal {self.name} range", None,
                                      "an operating range (low, high) in rad/s for a "
                                      "coordinate with role 'rate'"))


#: Roles a scenario coordinate may carry (:attr:`Signal.role`).
SCENARIO_ROLES = ("heading", "direction", "phase", "rate")


@dataclass(frozen=True)
class Hardware:
    """Hardware facts of a model that the generated runtime needs (all optional).

    Attributes
    ----------
    actuator_field : str or None
        Name of the extra (``ModelDefinition.extras``) that gives the actuator's own field
        at the sensors (T): the pre-calculated map subtracted on the microcontroller.
    dipole_inputs : tuple of int
        Indices in ``u`` of the actuator dipole m_a (A·m²), for a coil law such as the
        milli-roller's eq. (19); empty when the model has none.
    magnet_mass, magnet_radius : str or None
        Parameter names of the actuator magnet's mass (kg) and radius (m) that the coil
        law of eq. (19) uses.
    """

    actuator_field: str | None = None
    dipole_inputs: tuple[int, ...] = ()
    magnet_mass: str | None = None
    magnet_radius: str | None = None


@dataclass(frozen=True)
class ActuationLaw:
    """What the actuator hardware is commanded, as a function of the inputs: the law the
    generated runtime evaluates on every actuation tick and hands to the HAL.

    Attributes
    ----------
    commands : tuple of Signal
        One per actuator channel (any number), with its unit: e.g. the four coil currents
        I_0..I_3 in A.
    law : callable
        ``law(ops, u, theta) -> column of len(commands)``, written against ``ops`` like
        ``equations`` (``theta`` a mapping name -> scalar). For inputs that are the
        commands themselves (coil currents as inputs), ``lambda ops, u, th: u``.

    The milli-roller's coil law of eq. (19) needs the calibrated coil map and the rotation
    rate at run time; it stays the code generator's built-in law (:class:`Hardware`
    ``dipole_inputs``, ``magnet_mass``, ``magnet_radius``).
    """

    commands: tuple[Signal, ...]
    law: Callable[..., object]

    def __post_init__(self):
        if not self.commands or not all(isinstance(c, Signal) for c in self.commands):
            raise ModelError(received("actuation.commands", self.commands,
                                      "one Signal(name, unit) per actuator channel"))
        if not callable(self.law):
            raise ModelError(received("actuation.law", self.law,
                                      "a function law(ops, u, theta) -> commands"))


@dataclass(frozen=True)
class SensorFacts:
    """The sensor and loop rates a model's hardware has: every stage's default.

    The sensor noise is the parameter file's ``[noise] std``; these are the rest. The
    defaults are the MLX90393 array and loop of the milli-roller paper (a model package
    states its own).

    Attributes
    ----------
    quantum_T : float
        Field per count of the readings (quantisation step), T (>= 0; 0: none).
    range_T : float
        Largest field the sensor measures, ±T (> 0; inf: no limit).
    sensing_rate_hz : float
        Sensing and estimation rate, Hz.
    actuation_rate_hz : float
        Actuation rate (inputs held between ticks), Hz.
    """

    quantum_T: float = ranged(0.16e-6, 0, None, "T")
    range_T: float = ranged(5e-3, unit="T", gt=0, finite=False)
    sensing_rate_hz: float = ranged(940.0, unit="Hz", gt=0)
    actuation_rate_hz: float = ranged(2000.0, unit="Hz", gt=0)

    def __post_init__(self):
        try:
            validate(self, "sensor.")
        except ParameterError as exc:   # a model package's fact: the model's error
            raise ModelError(str(exc)) from None

    def to_json(self) -> dict:
        return {k: (v if math.isfinite(v) else None) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class ParameterSpec:
    """One scalar entry of the parameter vector ``theta``.

    Bounds follow JSON-schema naming: ``gt``/``ge`` lower, ``lt``/``le`` upper.
    ``source`` says where the nominal value comes from (paper, datasheet, choice).
    """

    name: str
    unit: str
    description: str
    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    source: str = ""

    def expected(self) -> str:
        parts = []
        if self.gt is not None:
            parts.append(f"> {self.gt:g}")
        if self.ge is not None:
            parts.append(f">= {self.ge:g}")
        if self.lt is not None:
            parts.append(f"< {self.lt:g}")
        if self.le is not None:
            parts.append(f"<= {self.le:g}")
        bound = " and ".join(parts)
        return f"a finite number{' ' + bound if bound else ''} (in {self.unit})"

    def check(self, key: str, value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ParameterError(received(key, value, self.expected()))
        v = float(value)
        ok = math.isfinite(v)
        ok = ok and (self.gt is None or v > self.gt) and (self.ge is None or v >= self.ge)
        ok = ok and (self.lt is None or v < self.lt) and (self.le is None or v <= self.le)
        if not ok:
            raise ParameterError(received(key, value, self.expected()))
        return v


@dataclass(frozen=True)
class StructureSpec:
    """An integer that fixes the shape of the model (e.g. sensor rows), not part of theta."""

    name: str
    description: str
    minimum: int = 1

    def check(self, key: str, value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value < self.minimum:
            raise ParameterError(received(key, value, f"an integer >= {self.minimum}"))
        return int(value)


@dataclass(frozen=True)
class ExtraSpec:
    """A further function a model offers beside ``f`` and ``h``: of ``(u, theta)``
    (``state=False``, e.g. the actuator's own field at the sensors) or of
    ``(x, u, theta)`` (``state=True``, e.g. a diagnostic such as the roller's spin).

    Attributes
    ----------
    name : str
        Key of the value in the dict ``equations`` returns, and the function's name in
        :attr:`Model.extras` (what ``--plant-output``, ``[gains] envelope`` and
        :attr:`Hardware.actuator_field` name).
    output : str
        Name of the function's one output (``Model.extras[name].name_out(0)``).
    unit : str
        SI unit of the value, for the reader (no stage converts it).
    description : str
        One line for the reader.
    state : bool
        True: a function of ``(x, u, theta)``; False: of ``(u, theta)``.
    """

    name: str
    output: str
    unit: str
    description: str
    state: bool = False


@dataclass(frozen=True)
class ModelDefinition:
    """Everything a model package states; plain data plus the equations.

    Attributes
    ----------
    equations : callable
        ``equations(ops, x, u, theta, structure) -> dict`` with keys ``"xdot"``
        (n_x column), ``"y"`` (n_y column), ``"sensor_positions"`` (column of 3 n_s
        entries, sensor-major, m; may be empty) and one key per entry of ``extras``. ``theta`` is a
        mapping from parameter name to a scalar symbol.
    outputs : callable
        ``outputs(structure) -> tuple[Signal, ...]`` in the order of ``y``.
    check : callable
        ``check(values, structure, workspace)`` (or ``check(values, structure)``) raises
        :class:`ParameterError` for constraints across several keys (e.g. film height below
        the roller radius, coils outside the workspace); ``workspace`` is the (n_x, 2)
        array of state bounds, SI. It also runs on every parameter vertex of a
        modelling-error study (:meth:`Model.check_vertex`).
    params_file : Path
        The package's validated parameter file.
    feedforward : callable, optional
        ``feedforward(ops, x, r, theta) -> u``: the open-loop input law u = U(x̄, r)
        of eq. (13), where ``r`` holds the scenario coordinates named in ``scenario``
        (for the milli-roller: rolling heading and actuator phase, rad). Later stages
        sweep ``r`` to cover "every input the actuator produces".
    hardware : Hardware
        Facts the generated runtime needs (actuator field map, actuation inputs, ...).
    sensor : SensorFacts
        Sensor quantum and range and the loop rates: the default of every stage
        (simulation, design, codegen); the noise std is the parameter file's.
    actuation : ActuationLaw or None
        Inputs -> actuator commands (any number of channels) for the generated runtime;
        None: the built-in coil law of eq. (19) if ``hardware`` declares one, else no
        commands (status NO_COIL_LAW).
    uncertain : tuple of str
        Parameters that modelling-error studies vary by default (gain vertices,
        simulated plant mismatch); for the milli-roller the paper's eta, R, |m|, |m_a|.
    deviations : str
        Repository path of the model's notes (equations, deviations, parameters); None
        when the model states none (test fixtures); an empty string is a ModelError.
    check_inputs : callable
        ``check_inputs(values)`` raises :class:`ParameterError` for an input vector
        that breaks the model's assumptions (e.g. a non-unit rotation axis).
    package : Path or None
        Directory of the package that stated the definition (:func:`load_model` sets
        it): the place a bug in the package's own code is reported at
        (:mod:`workbench.guard`).
    """

    name: str
    description: str
    states: tuple[Signal, ...]
    inputs: tuple[Signal, ...]
    parameters: tuple[ParameterSpec, ...]
    structure: tuple[StructureSpec, ...]
    outputs: Callable[[Mapping[str, int]], tuple[Signal, ...]]
    equations: Callable[..., dict]
    params_file: Path
    check: Callable[[Mapping[str, float], Mapping[str, int]], None] = lambda values, s: None
    check_inputs: Callable[[Mapping[str, float]], None] = lambda values: None
    extras: tuple[ExtraSpec, ...] = ()
    feedforward: Callable[..., object] | None = None
    scenario: tuple[Signal, ...] = ()
    uncertain: tuple[str, ...] = ()
    deviations: str | None = None
    hardware: Hardware = field(default_factory=Hardware)
    sensor: SensorFacts = field(default_factory=SensorFacts)
    actuation: ActuationLaw | None = None
    package: Path | None = field(default=None, compare=False)

    def __post_init__(self):
        if self.actuation is not None and not isinstance(self.actuation, ActuationLaw):
            raise ModelError(received(f"model {self.name} actuation", self.actuation,
                                      "an ActuationLaw(commands, law) or None"))
        if not isinstance(self.sensor, SensorFacts):
            raise ModelError(received(f"model {self.name} sensor", self.sensor,
                                      "a SensorFacts(quantum_T, range_T, sensing_rate_hz, "
                                      "actuation_rate_hz)"))
        if self.deviations is not None and (
                not isinstance(self.deviations, str) or not self.deviations.strip()):
            raise ModelError(received(
                f"model {self.name} deviations", self.deviations,
                "the path of the model's notes (e.g. 'docs/model-NAME.md'): every model states "
                "its equations, choices and deviations somewhere a reader can find them"))
        for name in self.uncertain:
            if name not in [p.name for p in self.parameters]:
                raise unknown(name, [p.name for p in self.parameters],
                               f"model {self.name} uncertain ", "parameter", ModelError)

    def run_check(self, values: Mapping[str, float], structure: Mapping[str, int],
                  workspace: np.ndarray) -> None:
        """Call :attr:`check` with the workspace if it takes one (three arguments)."""
        try:
            import inspect  # (imported where used: import time)

            n = len(inspect.signature(self.check).parameters)
        except (TypeError, ValueError):
            n = 2
        with self.guard("check()", self.check):
            if n >= 3:
                self.check(values, structure, np.asarray(workspace, float))
            else:
                self.check(values, structure)

    def guard(self, function: str, fn: Callable | None = None):
        """The guard (:func:`workbench.guard.model_code`) around a call of this package's
        ``function`` (its bug becomes one ModelError line naming the file and line)."""
        return model_code(self.name, function, self.package, fn)

    def signals_out(self, structure: Mapping[str, int]) -> tuple[Signal, ...]:
        """``outputs(structure)``, called through the guard and validated (names, types)."""
        with self.guard("outputs()", self.outputs):
            outputs = self.outputs(structure)
            outputs = tuple(outputs)
        _check_signals(self, "outputs()", self.outputs, outputs, "output")
        return outputs


def _check_signals(d: ModelDefinition, function: str, fn, signals, what: str,
                   kind: type = Signal) -> None:
    """Each of ``signals`` a ``kind`` with a non-empty name, no name twice."""
    where = place(d.name, function, code_location(fn))
    if isinstance(signals, str | bytes) or not isinstance(signals, Sequence):
        raise ModelError(received(f"{where}: {what}s", signals,
                                  f"a tuple of {kind.__name__}"))
    names = []
    for s in signals:
        if not isinstance(s, kind):
            raise ModelError(received(f"{where}: {what}s", s, f"a {kind.__name__} per {what}"))
        if not isinstance(s.name, str) or not s.name.strip() or s.name != s.name.strip():
            raise ModelError(received(f"{where}: {what} name", s.name,
                                      "a non-empty name without surrounding spaces"))
        names.append(s.name)
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ModelError(received(f"{where}: {what} names", names,
                                  f"each name once ({', '.join(twice)} given twice)"))


def check_definition(d: ModelDefinition, fn: Callable | None = None) -> None:
    """Validate what a definition names, right after ``definition()``: a non-empty model
    name, and states, inputs, parameters, structure, scenario and extras each with
    non-empty, distinct names (``fn``, the package's ``definition``, is the place named).

    Raises
    ------
    ModelError
        ``model NAME: definition() at FILE:LINE: <key>: expected ...; instead received ...``
    """
    if not isinstance(d.name, str) or not d.name.strip():
        raise ModelError(received(place(str(d.package or "?"), "definition()",
                                        code_location(fn)) + ": name", d.name,
                                  "a non-empty model name"))
    fn = fn if fn is not None else d.equations
    for what, signals, kind in (("state", d.states, Signal), ("input", d.inputs, Signal),
                                ("parameter", d.parameters, ParameterSpec),
                                ("structure entry", d.structure, StructureSpec),
                                ("scenario coordinate", d.scenario, Signal),
                                ("extra", d.extras, ExtraSpec)):
        _check_signals(d, "definition()", fn, signals, what, kind)
    if not d.states:
        raise ModelError(received(place(d.name, "definition()", code_location(fn)) + ": states",
                                  d.states, "at least one state"))
    where = place(d.name, "definition()", code_location(fn))
    for e in d.extras:
        if e.name in ("xdot", "y", "sensor_positions") or e.name.startswith("_"):
            raise ModelError(received(f"{where}: extra name", e.name,
                                      "a name other than xdot, y, sensor_positions that does "
                                      "not start with _"))
    for key in ("equations", "outputs", "check", "check_inputs"):
        if not callable(getattr(d, key)):
            raise ModelError(received(f"{where}: {key}", getattr(d, key), "a function"))
    if d.feedforward is not None and not callable(d.feedforward):
        raise ModelError(received(f"{where}: feedforward", d.feedforward, "a function or None"))

__all__ = [
    "Signal", "SCENARIO_ROLES", "Hardware", "ActuationLaw", "SensorFacts", "ParameterSpec",
    "StructureSpec", "ExtraSpec", "ModelDefinition", "check_definition",
]
