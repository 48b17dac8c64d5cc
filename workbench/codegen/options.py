"""Options of the code generator: the sensor interface, the coil law, :class:`CodegenOptions`."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, fields
from typing import Literal

import numpy as np

from ..errors import ParameterError, received
from ..model import saturation_counts
from ..options import check_ranges, ranged

#: Largest count magnitude of the signed 16-bit readings the generated preprocess takes.
INT16_MAX = 32767


@dataclass(frozen=True)
class SensorInterface:
    """How raw sensor counts map to the model's outputs.

    Attributes
    ----------
    lsb : float
        Field per count, T (model default: ``model.sensor.quantum_T``; milli-roller: the
        paper's MLX90393, 0.16 uT).
    full_scale : float
        Largest field the sensor measures, T (model default: ``model.sensor.range_T``;
        milli-roller: 5 mT). An axis whose ``|counts|`` reaches
        :func:`~workbench.model.saturation_counts` (full_scale, lsb) is saturated (the
        threshold the simulation masks with, :func:`workbench.model.saturated`); a full
        scale beyond what the int16 counts hold at this lsb (more than :data:`INT16_MAX`
        counts, or none) is refused.
    """

    lsb: float = ranged(0.16e-6, 0, 0.1, "T")
    full_scale: float = ranged(5e-3, 0, 100, "T")

    def __post_init__(self):
        check_ranges(self, "sensors.")
        v = self.lsb
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                or v <= 0:
            raise ParameterError(received("sensors.lsb", v, "a positive number (T)"))
        v = self.full_scale
        if isinstance(v, bool) or not isinstance(v, int | float) or math.isnan(v) or v <= 0:
            raise ParameterError(received("sensors.full_scale", v, "a positive number (T)"))
        n = saturation_counts(self.full_scale, self.lsb)
        if n > INT16_MAX:
            have = "no range" if math.isinf(n) else f"{n:.0f} counts"
            raise ParameterError(received(
                "sensors.full_scale", f"{v * 1e3:g} mT",
                f"a full scale the int16 counts hold at lsb {self.lsb * 1e6:g} uT, at most "
                f"{INT16_MAX} x {self.lsb * 1e6:g} uT = {INT16_MAX * self.lsb * 1e3:.4g} mT "
                f"({have}): lower the range or raise the lsb (--range-mT, --lsb-uT; the "
                "model's SensorFacts range_T, quantum_T)"))

    @classmethod
    def for_model(cls, model, *, lsb: float | None = None,
                  full_scale: float | None = None) -> SensorInterface:
        """The model's sensor (``model.sensor``): field per count its quantum (the default
        when it states none, 0), full scale its range; ``lsb``, ``full_scale`` (T) replace
        either. A range the int16 counts cannot hold at that lsb is refused."""
        facts = model.sensor
        if lsb is None:
            lsb = facts.quantum_T if facts.quantum_T > 0 else cls.lsb
        return cls(lsb=lsb, full_scale=facts.range_T if full_scale is None else full_scale)

    @property
    def saturation_counts(self) -> float:
        """Counts at or beyond which an axis is saturated
        (:func:`workbench.model.saturation_counts`; at most :data:`INT16_MAX`)."""
        return saturation_counts(self.full_scale, self.lsb)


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

    dipole_inputs: tuple[int, ...]
    mass: str
    radius: str

    def __post_init__(self):
        idx = self.dipole_inputs
        if not isinstance(idx, tuple | list) or len(idx) != 3 or not all(
                isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in idx):
            raise ParameterError(received("coil_law.dipole_inputs", idx,
                                          "three input indices >= 0"))
        object.__setattr__(self, "dipole_inputs", tuple(idx))
        for key in ("mass", "radius"):
            v = getattr(self, key)
            if not isinstance(v, str) or not v:
                raise ParameterError(received(f"coil_law.{key}", v, "a parameter name"))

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
    """Options of :func:`generate_c` (checked at construction).

    The defaults here name no hardware; :meth:`for_model` fills ``actuator_field``,
    ``coil_law`` and ``phase`` from the model's definition (what the CLI and the design
    pipeline use).

    Attributes
    ----------
    real : {"double", "float"}
        C type of ``casadi_real``.
    integrator : {"euler", "rk4"}
        Discretisation of the observer (13) over one sample.
    prefix : str or None
        C symbol prefix; default ``"<model name>_"``.
    sensors : SensorInterface
        Count conversion and saturation.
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
    dt_max : float
        Largest accepted sample time, s.
    rate_max : float
        Largest accepted actuator rotation rate |Ω|, rad/s: ``hw_set_command`` refuses a
        larger or non-finite rate and ``actuate`` flags one (status BAD_RATE, currents zero).
    loc_rate, act_rate : float
        Nominal localization and actuation rates, Hz. Model default: ``model.sensor``'s
        sensing and actuation rates (milli-roller: the paper's 0.94 kHz and 2 kHz).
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
    dt_max: float = 0.1
    rate_max: float = 1e4
    loc_rate: float = 940.0
    act_rate: float = 2000.0
    coil_map: tuple[float, ...] = (1e-3, 0, 0, 0, 1e-3, 0, 0, 0, 1e-3)
    avoid_stack: bool = False
    roll: int = ranged(4, 0, 4096)

    def __post_init__(self):
        check_ranges(self)
        if self.real not in ("double", "float"):
            raise ParameterError(received("real", self.real, "'double' or 'float'"))
        if self.integrator not in ("euler", "rk4"):
            raise ParameterError(received("integrator", self.integrator, "'euler' or 'rk4'"))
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
        for key in ("dt_max", "loc_rate", "act_rate", "rate_max"):
            v = getattr(self, key)
            if not (_is_number(v) and math.isfinite(v) and v > 0):
                raise ParameterError(received(key, v, "a positive number"))
        for key in ("loc_rate", "act_rate"):
            # the nominal period (whole us, uint32) must be >= 1 us and within dt_max, else
            # every tick would be flagged BAD_DT or the period overflows
            v = getattr(self, key)
            if not (1.0 / self.dt_max <= v <= MAX_RATE_HZ):
                raise ParameterError(received(key, v, f"a rate in Hz from 1/dt_max = "
                                              f"{1.0 / self.dt_max:g} to {MAX_RATE_HZ:g} "
                                              "(a nominal period of 1 us to dt_max)"))
        if not (_is_number(self.clamp_margin) and math.isfinite(self.clamp_margin)
                and self.clamp_margin >= 0):
            raise ParameterError(received("clamp_margin", self.clamp_margin, "a number >= 0"))
        cm = self.coil_map
        if not isinstance(cm, tuple | list) or len(cm) != 9 or not all(
                _is_number(v) and math.isfinite(v) for v in cm):
            raise ParameterError(received("coil_map", cm, "9 finite numbers (T/A)"))
        object.__setattr__(self, "coil_map", tuple(cm))
        if not isinstance(self.avoid_stack, bool):
            raise ParameterError(received("avoid_stack", self.avoid_stack, "true or false"))
        if isinstance(self.roll, bool) or not isinstance(self.roll, int | np.integer) \
                or self.roll < 0:
            raise ParameterError(received("roll", self.roll, "an integer >= 0 (sensors per "
                                          "call; 0: every sensor written out)"))
        object.__setattr__(self, "roll", int(self.roll))

    @classmethod
    def for_model(cls, model, **overrides) -> CodegenOptions:
        """The options for ``model``: its hardware facts, then ``overrides``.

        ``actuator_field`` from ``model.hardware.actuator_field``, ``coil_law`` from
        :meth:`CoilLaw.for_model`, ``phase`` the name of the scenario coordinate with role
        ``"phase"``, ``sensors`` from :meth:`SensorInterface.for_model`, ``loc_rate`` and
        ``act_rate`` the model's sensing and actuation rates; every other field its
        default. ``overrides`` are field values (None switches a hardware fact off).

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
                 "phase": None if i is None else model.scenario[i].name,
                 # only when not given: a model range the int16 counts cannot hold is
                 # refused unless the caller states another full scale
                 "sensors": overrides["sensors"] if "sensors" in overrides
                 else SensorInterface.for_model(model),
                 "loc_rate": float(model.sensor.sensing_rate_hz),
                 "act_rate": float(model.sensor.actuation_rate_hz)}
        return cls(**{**facts, **overrides})


def _is_number(v) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool)
