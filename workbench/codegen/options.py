"""Options of the code generator: the sensor interface, the coil law, :class:`CodegenOptions`."""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Literal

import numpy as np

from ..errors import ParameterError, received
from ..model import SensorFacts, saturation_counts
from ..options import ranged, validate

__all__ = ["INT16_MAX", "MAX_RATE_HZ", "CodegenOptions", "CoilLaw", "SensorInterface"]

#: Largest count magnitude of the signed 16-bit readings the generated preprocess takes.
INT16_MAX = 32767


@dataclass(frozen=True)
class SensorInterface:
    """How raw sensor counts map to the model's outputs.

    Both fields are model facts: None until :meth:`resolve` fills them from the model's
    :class:`~workbench.model.SensorFacts` (what :func:`workbench.codegen.run` does).

    Attributes
    ----------
    lsb_T : float or None
        Field per count, T (model default: ``model.sensor.quantum_T``, or the
        :class:`~workbench.model.SensorFacts` default when the model states none, 0).
    full_scale_T : float or None
        Largest field the sensor measures, T (model default: ``model.sensor.range_T``). An
        axis whose ``|counts|`` reaches :func:`~workbench.model.saturation_counts`
        (full_scale_T, lsb_T) is saturated (the threshold the simulation masks with,
        :func:`workbench.model.saturated`); a full scale beyond what the int16 counts hold
        at this lsb (more than :data:`INT16_MAX` counts, or none) is refused.
    """

    lsb_T: float | None = ranged(None, None, 0.1, "T", gt=0)
    full_scale_T: float | None = ranged(None, None, 100, "T", gt=0)

    def __post_init__(self):
        validate(self, "sensors.")
        v = self.full_scale_T
        if self.lsb_T is None or self.full_scale_T is None:
            return
        n = saturation_counts(self.full_scale_T, self.lsb_T)
        if n > INT16_MAX:
            have = "no range" if math.isinf(n) else f"{n:.0f} counts"
            lsb = self.lsb_T
            raise ParameterError(received(
                "sensors.full_scale_T", f"{v * 1e3:g} mT",
                f"a full scale the int16 counts hold at lsb {lsb * 1e6:g} uT, at most "
                f"{INT16_MAX} x {lsb * 1e6:g} uT = {INT16_MAX * lsb * 1e3:.4g} mT "
                f"({have}): lower the range or raise the lsb (--range-mT, --lsb-uT; the "
                "model's SensorFacts range_T, quantum_T)"))

    def resolve(self, model) -> SensorInterface:
        """These fields with the model's sensor facts (``model.sensor``) where None: field
        per count its quantum (the :class:`~workbench.model.SensorFacts` default when it
        states none, 0), full scale its range. A range the int16 counts cannot hold at
        that lsb is refused."""
        facts = model.sensor
        lsb = self.lsb_T
        if lsb is None:
            lsb = facts.quantum_T if facts.quantum_T > 0 else SensorFacts.quantum_T
        full = facts.range_T if self.full_scale_T is None else self.full_scale_T
        return SensorInterface(lsb_T=lsb, full_scale_T=full)

    @property
    def resolved(self) -> bool:
        """Both fields stated (after :meth:`resolve`)."""
        return self.lsb_T is not None and self.full_scale_T is not None

    @property
    def saturation_counts(self) -> float:
        """Counts at or beyond which an axis is saturated
        (:func:`workbench.model.saturation_counts`; at most :data:`INT16_MAX`)."""
        if not self.resolved:
            raise ParameterError(received("sensors", self, "resolved sensor facts "
                                          "(SensorInterface.resolve(model))"))
        return saturation_counts(self.full_scale_T, self.lsb_T)


@dataclass(frozen=True)
class CoilLaw:
    """Which model quantities enter the coil currents of eq. (19).

    Attributes
    ----------
    dipole_inputs : tuple of int
        Indices into ``u`` of the actuator dipole m_a (A·m²), three entries.
    mass : str
        Name of the parameter holding the actuator magnet's mass M_a (kg).
    radius : str
        Name of the parameter holding the actuator magnet's radius R_a (m).
    """

    dipole_inputs: tuple[int, ...] = field(metadata={"range": (0, None), "unit": ""})
    mass: str
    radius: str

    def __post_init__(self):
        validate(self, "coil_law.")
        idx = self.dipole_inputs
        if len(idx) != 3:
            raise ParameterError(received("coil_law.dipole_inputs", idx,
                                          "three input indices >= 0"))
        object.__setattr__(self, "dipole_inputs", tuple(idx))
        for key in ("mass", "radius"):
            if not getattr(self, key):
                raise ParameterError(received(f"coil_law.{key}", getattr(self, key),
                                              "a parameter name"))

    @classmethod
    def for_model(cls, model) -> CoilLaw | None:
        """The coil law of the model's hardware facts, or None when it declares none
        (no dipole inputs, or no magnet mass or radius parameter)."""
        hw = model.hardware
        if not (hw.dipole_inputs and hw.magnet_mass and hw.magnet_radius):
            return None
        return cls(tuple(hw.dipole_inputs), hw.magnet_mass, hw.magnet_radius)


#: Fastest nominal tick rate, Hz: a period of 1 us (the runtime's clock resolution).
MAX_RATE_HZ = 1e6

@dataclass(frozen=True)
class CodegenOptions:
    """Options of :func:`workbench.codegen.run` (checked at construction).

    The defaults here name no hardware; :meth:`for_model` fills ``actuator_field``,
    ``coil_law`` and ``phase`` from the model's definition (what the CLI and the design
    pipeline use). The model facts ``loc_rate_hz``, ``act_rate_hz`` and the fields of
    ``sensors`` are None until :meth:`resolve` fills them from the model's
    :class:`~workbench.model.SensorFacts` (inside :func:`workbench.codegen.run`, whatever
    the entry point).

    Attributes
    ----------
    real : {"double", "float"}
        C type of ``casadi_real``.
    integrator : {"euler", "rk4"}
        Discretisation of the observer (13) over one sample.
    prefix : str or None
        C symbol prefix; default ``"<model name>_"``.
    sensors : SensorInterface
        Count conversion and saturation (model facts: :meth:`SensorInterface.resolve`).
    actuator_field : str or None
        Name of the model extra ``(u, theta) -> field at every output`` (T) subtracted from
        the measurement; None subtracts nothing. Model default:
        ``model.hardware.actuator_field``.
    coil_law : CoilLaw or None
        Quantities of eq. (19); None generates zero currents (status NO_COIL_LAW). Model
        default: :meth:`CoilLaw.for_model`.
    phase : str or None
        Name of the scenario coordinate (rad) the actuation tick advances at the commanded
        rotation rate |Ω| (rad/s); None leaves r as commanded. Model default: the
        coordinate with role ``"phase"`` (``model.scenario_index("phase")``).
    clamp_margin : float
        The observer state is clamped to the workspace widened by this fraction of its
        width on each side.
    dt_max_s : float
        Largest accepted sample time, s.
    rate_max_rad_s : float
        Largest accepted actuator rotation rate |Ω|, rad/s: ``hw_set_command`` refuses a
        larger or non-finite rate and ``actuate`` flags one (status BAD_RATE, currents zero).
    loc_rate_hz, act_rate_hz : float or None
        Nominal localization and actuation rates, Hz. None: the model's
        ``model.sensor.sensing_rate_hz`` and ``actuation_rate_hz`` (:meth:`resolve`).
    coil_map : tuple of float
        Default coil map 𝓑 (T/A, 3x3 row-major) written by ``init``; replace it with the
        calibrated map of the actuator through ``<prefix>hw_set_coil_map``.
    avoid_stack : bool
        CasADi's ``avoid_stack``: intermediates in the work array ``w`` (in the loop state
        struct) instead of local variables. Default off, by measurement
        (``benchmarks/codegen_bench.py --avoid-stack true|false``, docs/codegen.md): the
        locals let the compiler keep temporaries in registers (M4F -O2 obs_step 6 384
        instead of 7 577 instructions, 61 kB instead of 75 kB flash, host 424 instead of
        526 ns) for 176 B more stack.
    roll : int
        Sensors per call: n >= 1 evaluates the per-sensor part of an Euler ``obs_step``
        with a ``diagonal-jt`` gain as one C function of n sensors called for each block
        of sensors (:func:`rolled_observer_step_function`; the largest divisor of the
        sensor count up to n; when the model's h rolls over its sensors,
        :func:`workbench.rolling.roll`); 0 writes every sensor out (one function).
        Default 4, by measurement (``benchmarks/codegen_bench.py --handwritten --roll N``,
        docs/codegen.md): the milli-roller's M4F -O2 ``obs_step`` takes 12.9 kB of .text
        and 824 B of stack + work array instead of 30.6 kB and 1 048 B unrolled, for
        7 156 instead of 6 440 instructions per step (the hand-written step: 5 797).
    """

    real: Literal["double", "float"] = "double"
    integrator: Literal["euler", "rk4"] = "euler"
    prefix: str | None = ranged(None, length=(1, 32),
                                why="a C symbol prefix; file names and symbols carry it")
    sensors: SensorInterface = field(default_factory=SensorInterface)
    actuator_field: str | None = None
    coil_law: CoilLaw | None = None
    phase: str | None = None
    clamp_margin: float = ranged(0.5, 0, 100, "1", why="fraction of the workspace width")
    dt_max_s: float = ranged(0.1, unit="s", gt=0)
    rate_max_rad_s: float = ranged(1e4, unit="rad/s", gt=0)
    loc_rate_hz: float | None = ranged(None, unit="Hz", gt=0)
    act_rate_hz: float | None = ranged(None, unit="Hz", gt=0)
    coil_map: tuple[float, ...] = ranged((1e-3, 0, 0, 0, 1e-3, 0, 0, 0, 1e-3), unit="T/A",
                                         finite=True)
    avoid_stack: bool = False
    roll: int = ranged(4, 0, 4096)

    def __post_init__(self):
        validate(self)
        if self.prefix is not None and not (isinstance(self.prefix, str) and re.fullmatch(
                r"[A-Za-z][A-Za-z0-9_]*", self.prefix)):
            raise ParameterError(received("prefix", self.prefix, "a C identifier prefix"))
        if not isinstance(self.sensors, SensorInterface):
            raise ParameterError(received("sensors", self.sensors, "a SensorInterface"))
        for key in ("actuator_field", "phase"):
            v = getattr(self, key)
            if v is not None and not (isinstance(v, str) and v):
                raise ParameterError(received(key, v, "a name or None"))
        if self.coil_law is not None and not isinstance(self.coil_law, CoilLaw):
            raise ParameterError(received("coil_law", self.coil_law, "a CoilLaw or None"))
        for key in ("loc_rate_hz", "act_rate_hz"):
            # the nominal period (whole us, uint32) must be >= 1 us and within dt_max, else
            # every tick would be flagged BAD_DT or the period overflows
            v = getattr(self, key)
            if v is not None and not (1.0 / self.dt_max_s <= v <= MAX_RATE_HZ):
                raise ParameterError(received(key, v, f"a rate in Hz from 1/dt_max = "
                                              f"{1.0 / self.dt_max_s:g} to {MAX_RATE_HZ:g} "
                                              "(a nominal period of 1 us to dt_max)"))
        if len(self.coil_map) != 9:
            raise ParameterError(received("coil_map", self.coil_map, "9 finite numbers (T/A)"))
        object.__setattr__(self, "coil_map", tuple(self.coil_map))
        object.__setattr__(self, "roll", int(self.roll))

    @classmethod
    def for_model(cls, model, **overrides) -> CodegenOptions:
        """The options for ``model``: its hardware facts, then ``overrides``, resolved.

        ``actuator_field`` from ``model.hardware.actuator_field``, ``coil_law`` from
        :meth:`CoilLaw.for_model`, ``phase`` the name of the scenario coordinate with role
        ``"phase"``; every other field its default; then the model facts filled by
        :meth:`resolve`. ``overrides`` are field values (None switches a hardware fact
        off; a model fact left None is the model's).

        Raises
        ------
        ParameterError
            For an unknown field or a value that fails the checks.
        """
        names = [f.name for f in fields(cls)]
        for key in overrides:
            if key not in names:
                raise ParameterError(received("codegen option", key, "one of " + ", ".join(names)))
        i = model.scenario_index("phase")
        facts = {"actuator_field": model.hardware.actuator_field,
                 "coil_law": CoilLaw.for_model(model),
                 "phase": None if i is None else model.scenario[i].name}
        return cls(**{**facts, **overrides}).resolve(model)

    def resolve(self, model) -> CodegenOptions:
        """These options with every model fact that is None filled from ``model``: the
        loop rates from ``model.sensor`` (``sensing_rate_hz``, ``actuation_rate_hz``) and
        the sensor interface (:meth:`SensorInterface.resolve`); checked again.

        Raises
        ------
        ParameterError
            For a model fact the other options refuse (e.g. a sensing rate below
            1/``dt_max_s``, a range the int16 counts cannot hold).
        """
        facts = model.sensor
        return replace(
            self, sensors=self.sensors.resolve(model),
            loc_rate_hz=(float(facts.sensing_rate_hz) if self.loc_rate_hz is None
                         else self.loc_rate_hz),
            act_rate_hz=(float(facts.actuation_rate_hz) if self.act_rate_hz is None
                         else self.act_rate_hz))

    @property
    def resolved(self) -> bool:
        """Every model fact stated (after :meth:`resolve`)."""
        return (self.loc_rate_hz is not None and self.act_rate_hz is not None
                and self.sensors.resolved)

    def to_json(self) -> dict:
        """The options as plain data (the manifest's ``options``; tuples as lists)."""
        o = asdict(self)
        o["coil_map"] = [float(v) for v in self.coil_map]
        if self.coil_law is not None:
            o["coil_law"]["dipole_inputs"] = list(self.coil_law.dipole_inputs)
        return o


def _is_number(v) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool)
