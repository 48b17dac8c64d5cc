"""C generation of the embedded observer and the hardware loop -> :class:`GeneratedCode`.

From any :class:`~workbench.model.Model` and a :class:`~workbench.gainlaws.Gain`
``L(x̄, u, θ)`` (checked against the model by :func:`~workbench.gainlaws.check_gain`) this
module builds three CasADi functions and writes them as C99 with ``casadi.CodeGenerator``:

``obs_step(x_hat, x_bar, u, y, valid, theta, dt) -> (x_next, y_hat, status)``
    One sample of the observer (13), x̂' = f(x̂, ū, θ) + L(x̄, ū, θ)(y − h(x̂, ū, θ)),
    integrated over ``dt`` with explicit Euler or classical RK4 (y, ū, x̄ held over the
    step). Outputs with ``valid = 0`` (saturated or non-finite) do not enter the residual.
``preprocess(counts, b_earth, u, theta) -> (y, valid, status)``
    Raw sensor counts -> field in tesla (``counts * lsb``), minus the Earth-field
    calibration, minus the actuator's field at each sensor (the model extra named by
    ``Hardware.actuator_field``: the paper's "pre-calculated map", eq. (1)), with
    saturation flags.
``actuate(x, r, rate, coil_map, theta) -> (u, current, status)``
    The feed-forward input u = U(x, r, θ) of eq. (13) (for the milli-roller: actuator
    dipole m̂_d and rotation axis Ω̂ = H ω̂ / |H ω̂|), and the actuator commands
    (:func:`actuator_commands`, ``NCMD`` of them): with a :class:`CoilLaw` the coil currents
    of eq. (19), I = 𝓑⁻¹ (2 M_a R_a² |Ω|² / (5 |m_a|)) m̂_d, with 𝓑 (T/A) a run-time input
    and M_a, R_a entries of θ (the milli-roller's); else the model's own
    :class:`~workbench.model.ActuationLaw` ``(u, θ) -> commands`` (e.g. the coils' four
    currents); else three zeros (status NO_COIL_LAW).

The hardware facts (actuator field, coil law, phase coordinate) come from the model's
definition (:class:`~workbench.model.Hardware`, the scenario coordinate with role
``"phase"``) through :meth:`CodegenOptions.for_model`; nothing here names a model.

Every function guards its results: a non-finite or out-of-range value never reaches an
output; a status bit mask (a real holding an integer, bits in :data:`STATUS_BITS`) says
what was replaced. Beside them a hand-written runtime (``templates/hw.c``) holds the loop
state, an actuation tick and a localization tick at the model's loop rates (the
milli-roller: 2 kHz and 0.94 kHz) with user HAL hooks.

Collect, then emit: :func:`write_c` writes into an existing empty directory (a pipeline's
staging directory), :func:`generate_c` into an output directory of its own
(:class:`workbench.io.OutputDir`); :func:`build_shared` compiles the result and
:func:`check_c` compares the compiled C with CasADi (a double build through
``casadi.external``, a float build through its own C API with float buffers,
:func:`c_function`, within :func:`float_bound`), :func:`record_check` writes the verdict
into ``manifest.json`` (what ``workbench codegen`` does unless ``--no-check``). Generation
is deterministic: the same model, gain and options give byte-identical files (no time
stamps, no absolute paths), so ``generated/`` is checked for drift by a test.
"""

from __future__ import annotations

import hashlib
import math
import re
import shutil
import subprocess
import tempfile
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from string import Template
from typing import Literal

import casadi as ca
import numpy as np

from . import io
from .errors import ModelError, ParameterError, WorkbenchError, received
from .gainlaws import Gain, check_gain, cholesky_whitener, diagonal_jt_factors, gain_apply
from .model import saturation_counts
from .options import check_ranges, ranged
from .rolling import Rolled, roll
from .sampling import operating_inputs

TEMPLATES = Path(__file__).parent / "templates"

#: Bits of the ``status`` output of each generated function.
STATUS_BITS = {
    "obs_step": {
        "NONFINITE": (1, "the step gave a non-finite state; the previous state is kept"),
        "CLAMPED": (2, "x_next differs from the unclamped update: the incoming state or the "
                       "step's result was outside the clamp box"),
        "MASKED": (4, "some outputs were invalid (saturated, non-finite) and left out"),
        "NO_MEASUREMENT": (8, "every output invalid: prediction only"),
        "BAD_STATE": (16, "the incoming state was non-finite; reset to the box centre"),
        "BAD_DT": (32, "dt not in [1e-30, dt_max] (non-finite, <= 0, denormal or too "
                       "large); the state is held"),
        "BAD_INPUT": (64, "x_bar, u or theta non-finite or beyond +-1e30; the state is held"),
        "HELD": (128, "the step was not taken (NONFINITE, BAD_DT or BAD_INPUT): x_next is the "
                      "incoming state (clamped, or the box centre)"),
    },
    "preprocess": {
        "SATURATED": (1, "at least one count at or beyond the sensor range"),
        "NONFINITE": (2, "a non-finite field (actuator map or calibration); output invalid"),
    },
    "actuate": {
        "NONFINITE": (1, "non-finite input law; u and currents replaced by zeros"),
        "SINGULAR_COIL_MAP": (2, "coil map singular or non-finite; currents zero"),
        "NO_COIL_LAW": (4, "no actuation law (coil law or the model's own); commands zero"),
        "BAD_RATE": (8, "rate non-finite or |rate| > rate_max (its square would overflow); "
                        "currents zero"),
        "BAD_MAGNET": (16, "magnet mass or radius in theta, or the dipole |m_a| from u, not "
                       "in [1e-30, 1e30] (<= 0, denormal, non-finite); currents zero"),
        "BAD_CURRENT": (32, "the coil law (or the model's actuation law) gave non-finite "
                            "commands; commands zero"),
    },
}

# Magnitudes above this count as non-finite: the test |v| <= BIG is false for NaN and
# +-inf, and CasADi does not simplify it away (unlike v - v == 0). Below FLT_MAX.
BIG = 1e30
#: Smallest magnitude taken as a physical value (dt, magnet mass, radius, dipole): 1/BIG,
#: a normal number in float and double (a denormal or zero is refused).
TINY = 1 / BIG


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


@dataclass(frozen=True)
class GeneratedCode:
    """What :func:`write_c` / :func:`generate_c` wrote.

    Attributes
    ----------
    out : Path
        Directory holding the files.
    files : tuple of str
        File names written, relative to ``out``, sorted (the ownership marker of
        :class:`workbench.io.OutputDir` is not among them).
    functions : dict of casadi.Function
        The generated functions by short name (``obs_step``, ``preprocess``, ``actuate``);
        the C symbol is ``prefix + name``.
    manifest : dict
        Content of ``manifest.json``.
    prefix : str
        C symbol prefix.
    check : dict or None
        The :func:`check_c` result when the build was checked (:func:`record_check`),
        else None.
    """

    out: Path
    files: tuple[str, ...]
    functions: dict
    manifest: dict
    prefix: str
    check: dict | None = None

    def c_sources(self) -> list[Path]:
        """The C files to compile (generated functions and the runtime)."""
        return [self.out / f for f in self.files if f.endswith(".c")]


# --------------------------------------------------------------------------- functions
def _finite(v):
    """1 where |v| <= BIG (false for NaN and inf), elementwise."""
    return ca.fabs(v) <= BIG


def _all(c):
    out = c[0]
    for i in range(1, c.numel()):
        out = ca.logic_and(out, c[i])
    return out


def _any(c):
    out = c[0]
    for i in range(1, c.numel()):
        out = ca.logic_or(out, c[i])
    return out


def _clamp(v, lo, hi):
    return ca.fmin(ca.fmax(v, lo), hi)


def clamp_box(model, margin: float) -> np.ndarray:
    """Workspace widened by ``margin`` times its width on each side, shape (n_x, 2)."""
    ws = np.asarray(model.workspace, float)
    w = ws[:, 1] - ws[:, 0]
    return np.column_stack([ws[:, 0] - margin * w, ws[:, 1] + margin * w])


def observer_step_function(model, L: ca.Function, options: CodegenOptions,
                           apply: ca.Function | None = None) -> ca.Function:
    """The guarded observer sample ``obs_step`` (see the module docstring).

    Parameters
    ----------
    model : Model
        Outputs selected as the gain's columns.
    L : casadi.Function
        ``L(x̄, u, θ)``, shape (n_x, n_y).
    options : CodegenOptions
    apply : casadi.Function, optional
        ``apply(x̄, u, θ, e) = L(x̄, u, θ)·e`` without forming L
        (:func:`workbench.gainlaws.gain_apply`); used by the Euler step, whose one
        residual it multiplies (RK4 applies L to four residuals: L is formed once).

    Returns
    -------
    casadi.Function
        ``obs_step(x_hat[n_x] m, x_bar[n_x], u[n_u], y[n_y] T, valid[n_y] (1/0), theta,
        dt s) -> (x_next[n_x], y_hat[n_y] = h(x_hat), status)``, SX.
    """
    nx, ny = model.n_x, model.n_y
    xh = ca.SX.sym("x_hat", nx)
    xb = ca.SX.sym("x_bar", nx)
    u = ca.SX.sym("u", model.n_u)
    y = ca.SX.sym("y", ny)
    valid = ca.SX.sym("valid", ny)
    th = ca.SX.sym("theta", model.n_theta)
    dt = ca.SX.sym("dt")
    bits = {k: v[0] for k, v in STATUS_BITS["obs_step"].items()}

    box = clamp_box(model, options.clamp_margin)
    lo, hi = ca.DM(box[:, 0]), ca.DM(box[:, 1])
    centre = ca.DM(box.mean(axis=1))
    x_ok = _all(_finite(xh))
    x0 = ca.if_else(x_ok, _clamp(xh, lo, hi), centre)
    in_clamped = ca.logic_and(x_ok, _any(ca.logic_or(xh < lo, xh > hi)))
    in_ok = _all(_finite(ca.vertcat(xb, u, th)))

    mask = ca.logic_and(valid > 0.5, _finite(y))
    y0 = ca.if_else(mask, y, 0)
    dt_ok = ca.logic_and(dt >= TINY, dt <= options.dt_max)
    dt0 = ca.if_else(ca.logic_and(dt_ok, in_ok), dt, 0)
    use_apply = apply is not None and options.integrator == "euler"
    Lv = None if use_apply else L(xb, u, th)

    def rhs(x):
        r = ca.if_else(mask, y0 - model.h(x, u, th), 0)
        return model.f(x, u, th) + (apply(xb, u, th, r) if use_apply else Lv @ r)

    if options.integrator == "euler":
        x1 = x0 + dt0 * rhs(x0)
    else:
        k1 = rhs(x0)
        k2 = rhs(x0 + dt0 / 2 * k1)
        k3 = rhs(x0 + dt0 / 2 * k2)
        k4 = rhs(x0 + dt0 * k3)
        x1 = x0 + dt0 / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    step_ok = _all(_finite(x1))
    taken = ca.logic_and(ca.logic_and(step_ok, in_ok), dt_ok)
    x2 = ca.if_else(taken, x1, x0)
    x_next = _clamp(x2, lo, hi)
    clamped = ca.logic_or(in_clamped, _any(ca.logic_or(x2 < lo, x2 > hi)))
    yh = model.h(x0, u, th)
    y_hat = ca.if_else(_finite(yh), yh, 0)
    n_valid = ca.sum1(ca.if_else(mask, 1, 0))
    status = (bits["NONFINITE"] * ca.logic_and(in_ok, ca.logic_not(step_ok))
              + bits["CLAMPED"] * clamped
              + bits["MASKED"] * (n_valid < ny)
              + bits["NO_MEASUREMENT"] * (n_valid < 0.5)
              + bits["BAD_STATE"] * ca.logic_not(x_ok)
              + bits["BAD_DT"] * ca.logic_not(dt_ok)
              + bits["BAD_INPUT"] * ca.logic_not(in_ok)
              + bits["HELD"] * ca.logic_not(taken))
    return ca.Function("obs_step", [xh, xb, u, y, valid, th, dt], [x_next, y_hat, status],
                       ["x_hat", "x_bar", "u", "y", "valid", "theta", "dt"],
                       ["x_next", "y_hat", "status"])


def output_groups(model) -> list[list[int]] | None:
    """Indices of the selected outputs of each sensor (sensor order), or None when some
    output has no sensor or the sensors measure different numbers of outputs."""
    sensors = model.output_sensors
    if not sensors or any(s is None for s in sensors):
        return None
    groups = {}
    for i, s in enumerate(sensors):
        groups.setdefault(s, []).append(i)
    out = [groups[s] for s in sorted(groups)]
    return out if len(out) >= 2 and len({len(g) for g in out}) == 1 else None


def rolled_output(model) -> Rolled | None:
    """The model's h rolled over its sensors (:func:`workbench.rolling.roll`), or None."""
    groups = output_groups(model)
    if groups is None:
        return None
    x0 = np.asarray(model.workspace, float).mean(axis=1)
    return roll(model.h, groups, [x0, model.u_nominal, model.theta_nominal])


def _block_size(n_groups: int, per_call: int) -> int:
    """The largest divisor of ``n_groups`` that is at most ``per_call`` (every call the same)."""
    return max(d for d in range(1, max(min(per_call, n_groups), 1) + 1) if n_groups % d == 0)


def rolled_observer_step_function(model, options: CodegenOptions, lam, w,
                                  rolled: Rolled, whitened: bool = False) -> ca.Function:
    """``obs_step`` of an Euler observer with a ``diagonal-jt`` or ``whitened-jt`` gain,
    per-sensor work in a loop.

    The same sample as :func:`observer_step_function` (same guards, status bits and
    signature) with h(x) = G(x, S(x), c_g) per sensor (``rolled``): a pre-step ``S`` at x̂
    and x̄ and f; one function per sensor giving its y_hat, its masked residual and its
    share of J_hᵀ (w e) (reverse mode through G, by x̄ and by the shared values), called
    once per sensor (one C function, its inputs passed by pointer); a
    post-step that adds the shared values' share (∂S/∂x̄)ᵀ and applies Λ. It rounds
    differently from the unrolled step (the sensors' shares are summed in another order).

    Whitened (L = diag(Λ) W̄ J_hᵀ diag(w)): each block computes its rows of J_h = J_z T
    (J_z = ∂G/∂z, z = (x̄, S_dep(x̄)), T = [I; ∂S_dep/∂x̄] passed in from the pre-step) by
    forward mode along T's n_x columns, and from them its share of J_hᵀ(w e) and of the
    information Γ̄ = J_hᵀ diag(w) J_h (the upper triangle appended, summed with it); the
    post-step forms W̄ = R̄⁻ᵀ, Γ̄ = R̄ᵀR̄ (:func:`~workbench.gainlaws.cholesky_whitener`'s
    formula). Forward mode along 2 directions costs less than the reverse sweep plus the
    Jacobian by z (n_x + n_dep columns) it replaces.
    Γ̄ is taken over every output, valid or not: it is part of the gain L(x̄), a function of
    x̄ alone, so that the step applies the same L as the unrolled one and a masked
    measurement only drops its residual (masking Γ̄ too would change the gain with the mask
    and could leave Γ̄ singular). A Γ̄ that is not positive definite makes Le non-finite:
    the step holds the state (NONFINITE), as for any other non-finite Le.

    Parameters
    ----------
    lam, w : numpy.ndarray
        Λ (n_x) and the output weights (n_y) of L = diag(Λ) J_hᵀ diag(w)
        (or diag(Λ) W̄ J_hᵀ diag(w)).
    rolled : Rolled
        ``model.h`` rolled over the output groups (:func:`rolled_output`).
    whitened : bool
        The ``whitened-jt`` law (W̄ from the blocks' information shares).
    """
    nx, ny = model.n_x, model.n_y
    bits = {k: v[0] for k, v in STATUS_BITS["obs_step"].items()}
    box = clamp_box(model, options.clamp_margin)
    lo, hi = ca.DM(box[:, 0]), ca.DM(box[:, 1])
    centre = ca.DM(box.mean(axis=1))
    S, G = rolled.shared, rolled.per_group
    ns, nc = S.size1_out(0), G.size1_in(4)
    groups = [list(g) for g in rolled.groups]
    ng, k = len(groups), len(groups[0])
    perm = [i for g in groups for i in g]
    per_call = options.roll

    # pre: guarded state and dt, f, shared values at x0 and x_bar, dS/dx_bar
    xh = ca.SX.sym("x_hat", nx)
    xb = ca.SX.sym("x_bar", nx)
    u = ca.SX.sym("u", model.n_u)
    th = ca.SX.sym("theta", model.n_theta)
    dt = ca.SX.sym("dt")
    x_ok = _all(_finite(xh))
    x0 = ca.if_else(x_ok, _clamp(xh, lo, hi), centre)
    in_clamped = ca.logic_and(x_ok, _any(ca.logic_or(xh < lo, xh > hi)))
    in_ok = _all(_finite(ca.vertcat(xb, u, th)))
    dt_ok = ca.logic_and(dt >= TINY, dt <= options.dt_max)
    dt0 = ca.if_else(ca.logic_and(dt_ok, in_ok), dt, 0)
    sb = S(xb, u, th)
    # only the shared values that depend on the state carry an adjoint back to x_bar
    dep = sorted(set(ca.jacobian(sb, xb).sparsity().row()))
    nd = len(dep)
    pre = ca.Function("obs_pre", [xh, xb, u, th, dt],
                      [x0, ca.vertcat(x_ok, dt_ok, dt0, in_ok, in_clamped),
                       model.f(x0, u, th), S(x0, u, th),
                       sb, ca.jacobian(sb[dep], xb)],
                      ["x_hat", "x_bar", "u", "theta", "dt"],
                      ["x0", "flags", "f0", "s0", "sb", "dsb"], {"cse": True})

    # a block of b sensors: y_hat, residual, their share of J^T (w e)
    b = _block_size(ng, per_call)
    x0s, s0s = ca.SX.sym("x0", nx), ca.SX.sym("s0", ns)
    sbs, cs = ca.SX.sym("sb", ns), ca.SX.sym("c", nc * b)
    yg, vg, wg = ca.SX.sym("y", k * b), ca.SX.sym("valid", k * b), ca.SX.sym("w", k * b)
    # equal weights (one noise level for every output): a constant, not an input per call
    w = np.asarray(w, float)
    uniform = bool(np.all(w == w[0]))
    weight = ca.DM(w[0]) if uniform else wg
    mask = ca.logic_and(vg > 0.5, _finite(yg))
    y0 = ca.if_else(mask, yg, 0)
    yh = ca.vertcat(*[G(x0s, u, th, s0s, cs[j * nc:(j + 1) * nc]) for j in range(b)])
    r = ca.if_else(mask, y0 - yh, 0)
    yb = ca.vertcat(*[G(xb, u, th, sbs, cs[j * nc:(j + 1) * nc]) for j in range(b)])
    z = ca.vertcat(xb, sbs[dep])
    dsbs = ca.SX.sym("dsb", nd, nx)
    upper = [(i, j) for i in range(nx) for j in range(i, nx)] if whitened else []
    if whitened:
        # the block's rows of J_h = J_z T, T = [I; ∂S_dep/∂x̄] (the chain rule), by forward
        # mode along the n_x columns of T; then its share of J_hᵀ (w e) from them (no reverse
        # sweep) and of the information J_hᵀ diag(w) J_h over all its outputs (valid or
        # not), the upper triangle row by row after it in the same output (one vector summed
        # over the calls: no call's share waits in the work array)
        Jx = ca.jtimes(yb, z, ca.vertcat(ca.SX.eye(nx), dsbs))
        gx = Jx.T @ ca.diag(weight * ca.DM.ones(k * b)) @ Jx
        jt = ca.vertcat(Jx.T @ (weight * r), *[gx[i, j] for i, j in upper])
    else:
        jt = ca.jtimes(yb, z, weight * r, True)
    one = ca.Function("obs_sensors", [x0s, s0s, xb, sbs, u, th, cs, yg, vg,
                                      *([dsbs] if whitened else []),
                                      *([] if uniform else [wg])],
                      [ca.if_else(_finite(yh), yh, 0), jt, ca.sum1(ca.if_else(mask, 1, 0))],
                      ["x0", "s0", "x_bar", "sb", "u", "theta", "c", "y", "valid",
                       *(["dsb"] if whitened else []), *([] if uniform else ["w"])],
                      ["y_hat", "jt", "n_valid"], {"cse": True})

    # post: Euler step, guards, clamp, status
    x0p, fl, f0 = ca.SX.sym("x0", nx), ca.SX.sym("flags", 5), ca.SX.sym("f0", nx)
    dsb, nv = ca.SX.sym("dsb", nd, nx), ca.SX.sym("n_valid")
    if whitened:
        jtp = ca.SX.sym("jt", nx + len(upper))
        Gam = ca.SX.zeros(nx, nx)
        for g_ij, (i, j) in zip(ca.vertsplit(jtp[nx:]), upper, strict=True):
            Gam[i, j] = Gam[j, i] = g_ij
        jx = cholesky_whitener(Gam) @ jtp[:nx]
    else:
        jtp = ca.SX.sym("jt", nx + nd)
        jx = jtp[:nx] + dsb.T @ jtp[nx:]
    Le = ca.DM(lam) * jx
    x1 = x0p + fl[2] * (f0 + Le)
    step_ok = _all(_finite(x1))
    taken = ca.logic_and(ca.logic_and(step_ok, fl[3]), fl[1])
    x2 = ca.if_else(taken, x1, x0p)
    clamped = ca.logic_or(fl[4], _any(ca.logic_or(x2 < lo, x2 > hi)))
    status = (bits["NONFINITE"] * ca.logic_and(fl[3], ca.logic_not(step_ok))
              + bits["CLAMPED"] * clamped
              + bits["MASKED"] * (nv < ny)
              + bits["NO_MEASUREMENT"] * (nv < 0.5)
              + bits["BAD_STATE"] * ca.logic_not(fl[0])
              + bits["BAD_DT"] * ca.logic_not(fl[1])
              + bits["BAD_INPUT"] * ca.logic_not(fl[3])
              + bits["HELD"] * ca.logic_not(taken))
    post = ca.Function("obs_post", [x0p, fl, f0, dsb, jtp, nv],
                       [_clamp(x2, lo, hi), status],
                       ["x0", "flags", "f0", "dsb", "jt", "n_valid"], ["x_next", "status"],
                       {"cse": True})

    Xh, Xb = ca.MX.sym("x_hat", nx), ca.MX.sym("x_bar", nx)
    U, Y, V = ca.MX.sym("u", model.n_u), ca.MX.sym("y", ny), ca.MX.sym("valid", ny)
    Th, Dt = ca.MX.sym("theta", model.n_theta), ca.MX.sym("dt")
    p = pre(Xh, Xb, U, Th, Dt)
    # one call per sensor (the same C function; shared values passed by pointer, not
    # copied), shares summed in sensor order
    yh_g, jt_sum, nv_sum = [], 0, 0
    for g0 in range(0, ng, b):
        idx = [i for g in groups[g0:g0 + b] for i in g]
        yh, jt, nv = one(p[0], p[3], Xb, p[4], U, Th,
                         ca.DM(rolled.table[:, g0:g0 + b].T.ravel()), Y[idx], V[idx],
                         *([p[5]] if whitened else []),
                         *([] if uniform else [ca.DM(w[idx])]))
        yh_g.append(yh)
        jt_sum, nv_sum = jt_sum + jt, nv_sum + nv
    x_next, status = post(p[0], p[1], p[2], p[5], jt_sum, nv_sum)
    y_hat = ca.vertcat(*yh_g)[list(np.argsort(perm))]
    return ca.Function("obs_step", [Xh, Xb, U, Y, V, Th, Dt], [x_next, y_hat, status],
                       ["x_hat", "x_bar", "u", "y", "valid", "theta", "dt"],
                       ["x_next", "y_hat", "status"])


def preprocess_function(model, options: CodegenOptions) -> ca.Function:
    """Counts -> the model's outputs, ``preprocess`` (see the module docstring).

    Returns
    -------
    casadi.Function
        ``preprocess(counts[n_y] (integers as reals), b_earth[n_y] T, u[n_u], theta)
        -> (y[n_y] T, valid[n_y] 1/0, status)``, SX.
    """
    ny = model.n_y
    counts = ca.SX.sym("counts", ny)
    b_earth = ca.SX.sym("b_earth", ny)
    u = ca.SX.sym("u", model.n_u)
    th = ca.SX.sym("theta", model.n_theta)
    bits = {k: v[0] for k, v in STATUS_BITS["preprocess"].items()}
    if options.actuator_field is None:
        b_act = ca.SX.zeros(ny)
    else:
        fn = model.extras.get(options.actuator_field)
        if fn is None or options.actuator_field.startswith("_"):
            raise ParameterError(received(
                "actuator_field", options.actuator_field,
                "the name of a model extra: "
                + ", ".join(k for k in model.extras if not k.startswith("_"))))
        full = fn(u, th)
        if full.numel() != len(model.all_outputs):
            raise ParameterError(received(
                "actuator_field", options.actuator_field,
                f"an extra with one value per model output ({len(model.all_outputs)}); "
                f"it has {full.numel()}"))
        b_act = full[list(model.output_index)]
    sat = options.sensors.saturation_counts
    field_ = counts * options.sensors.lsb - b_earth - b_act
    in_range = ca.logic_and(ca.fabs(counts) < sat, _finite(counts))
    fin = ca.logic_and(_finite(field_), ca.logic_and(_finite(b_act), _finite(b_earth)))
    ok = ca.logic_and(in_range, fin)
    y = ca.if_else(ok, field_, 0)
    valid = ca.if_else(ok, 1, 0)
    status = (bits["SATURATED"] * _any(ca.logic_not(in_range))
              + bits["NONFINITE"] * _any(ca.logic_not(fin)))
    return ca.Function("preprocess", [counts, b_earth, u, th], [y, valid, status],
                       ["counts", "b_earth", "u", "theta"], ["y", "valid", "status"])


def actuator_commands(model, options: CodegenOptions) -> tuple[tuple[str, str, str], ...]:
    """(name, unit, description) of each actuator command the runtime writes: the three
    coil currents of eq. (19) with a coil law, else the model's ``actuation`` commands,
    else three unused zeros (status NO_COIL_LAW)."""
    if options.coil_law is not None:
        return tuple((f"I_{i}", "A", "coil current of eq. (19)") for i in range(3))
    act = model.definition.actuation
    if act is not None:
        return tuple((c.name, c.unit, c.description) for c in act.commands)
    return tuple((f"unused_{i}", "-", "zero: no actuation law") for i in range(3))


def actuation_function(model, options: CodegenOptions) -> ca.Function:
    """Feed-forward input and actuator commands, ``actuate`` (see the module docstring).

    The commands (:func:`actuator_commands`): with ``options.coil_law`` the coil currents
    of eq. (19) (the milli-roller's); else the model's ``actuation`` law ``(u, theta) ->
    commands`` (any number of channels; non-finite commands are zeroed with BAD_CURRENT);
    else three zeros with NO_COIL_LAW.

    Returns
    -------
    casadi.Function
        ``actuate(x[n_x] m, r[n_r], rate rad/s, coil_map[9] T/A row-major, theta)
        -> (u[n_u], current[n_cmd], status)``, SX. A scenario coordinate with role
        ``"rate"`` takes ``rate`` (its entry of ``r`` is not read).
    """
    if model.U is None:
        raise ModelError(received("model", model.name, "a model with a feed-forward law U"))
    nr = model.U.size1_in(1)
    x = ca.SX.sym("x", model.n_x)
    r = ca.SX.sym("r", nr)
    rate = ca.SX.sym("rate")
    Bv = ca.SX.sym("coil_map", 9)
    B = ca.reshape(Bv, 3, 3).T  # row-major in C: coil_map[3*i + j] = B_ij
    th = ca.SX.sym("theta", model.n_theta)
    bits = {k: v[0] for k, v in STATUS_BITS["actuate"].items()}
    ir = model.scenario_index("rate")
    # a "rate" coordinate of U is the commanded rotation rate: its r entry is ignored
    r_u = r if ir is None else ca.vertcat(r[:ir], rate, r[ir + 1:])
    u_raw = model.U(x, r_u, th)
    u_ok = _all(_finite(u_raw))
    u = ca.if_else(u_ok, u_raw, 0)
    law = options.coil_law
    if law is None and model.actuation is not None:
        c_raw = model.actuation(u, th)
        c_fin = _all(_finite(c_raw))
        current = ca.if_else(ca.logic_and(u_ok, c_fin), c_raw, 0)
        status = (bits["NONFINITE"] * ca.logic_not(u_ok)
                  + bits["BAD_CURRENT"] * ca.logic_and(u_ok, ca.logic_not(c_fin)))
    elif law is None:
        current = ca.SX.zeros(3)
        status = bits["NONFINITE"] * ca.logic_not(u_ok) + bits["NO_COIL_LAW"]
    else:
        idx = list(law.dipole_inputs)
        if len(idx) != 3 or not all(isinstance(i, int) and 0 <= i < model.n_u for i in idx):
            raise ParameterError(received("coil_law.dipole_inputs", law.dipole_inputs,
                                          f"three input indices in 0..{model.n_u - 1}"))
        Ma = th[model.parameter_index(law.mass)]
        Ra = th[model.parameter_index(law.radius)]
        m_a = u[idx]
        m_norm = ca.norm_2(m_a)
        # physical magnet facts: positive normal numbers below BIG (false for NaN)
        mag_ok = _all(ca.logic_and(ca.vertcat(Ma, Ra, m_norm) >= TINY,
                                   ca.vertcat(Ma, Ra, m_norm) <= BIG))
        rate_ok = ca.fabs(rate) <= options.rate_max       # false for NaN and +-inf
        m_ok = m_norm > 0
        m_safe = ca.if_else(m_ok, m_norm, 1)
        # eq. (19): I = B^-1 (2 M_a R_a^2 |Omega|^2 / (5 |m_a|)) m_hat_d, m_hat_d = m_a/|m_a|
        b_c = 2 * Ma * Ra**2 * rate**2 / (5 * m_safe) * (m_a / m_safe)
        det = ca.det(B)
        B_ok = ca.logic_and(_all(_finite(ca.vec(B))), ca.fabs(det) > 1e-12 * ca.fmax(
            ca.mmax(ca.fabs(ca.vec(B))) ** 3, 1e-30))
        det_safe = ca.if_else(B_ok, det, 1)
        adj = _adjugate3(B)
        I_raw = adj @ b_c / det_safe
        inputs_ok = ca.logic_and(ca.logic_and(u_ok, m_ok), ca.logic_and(rate_ok, mag_ok))
        I_fin = _all(_finite(I_raw))
        current = ca.if_else(ca.logic_and(ca.logic_and(I_fin, inputs_ok), B_ok), I_raw, 0)
        # every way the currents are zeroed sets a bit (BAD_CURRENT: none of the others)
        status = (bits["NONFINITE"] * ca.logic_not(u_ok)
                  + bits["SINGULAR_COIL_MAP"] * ca.logic_not(B_ok)
                  + bits["BAD_RATE"] * ca.logic_not(rate_ok)
                  + bits["BAD_MAGNET"] * ca.logic_not(mag_ok)
                  + bits["BAD_CURRENT"] * ca.logic_and(ca.logic_and(inputs_ok, B_ok),
                                                       ca.logic_not(I_fin)))
    return ca.Function("actuate", [x, r, rate, Bv, th], [u, current, status],
                       ["x", "r", "rate", "coil_map", "theta"], ["u", "current", "status"])


def _adjugate3(B):
    """Adjugate of a 3x3 matrix (B⁻¹ = adj(B)/det(B)) without pivoting branches."""
    c = lambda i, j: (B[(i + 1) % 3, (j + 1) % 3] * B[(i + 2) % 3, (j + 2) % 3]  # noqa: E731
                      - B[(i + 1) % 3, (j + 2) % 3] * B[(i + 2) % 3, (j + 1) % 3])
    return ca.vertcat(*[ca.horzcat(*[c(j, i) for j in range(3)]) for i in range(3)])


def _renamed(fn: ca.Function, name: str) -> ca.Function:
    """``fn`` under its C name, with common subexpressions merged (~25 % fewer operations
    for the observer step: the gain and the model share subexpressions of ū and θ)."""
    args = fn.sx_in() if fn.is_a("SXFunction") else fn.mx_in()
    return ca.Function(name, args, fn.call(args), fn.name_in(), fn.name_out(), {"cse": True})


def build_functions(model, gain: Gain, options: CodegenOptions) -> dict:
    """The three functions of the embedded loop, by short name.

    ``model`` is restricted to the gain's outputs first (:func:`~workbench.gainlaws.check_gain`).
    """
    model = check_gain(model, gain)
    factors = diagonal_jt_factors(model, gain) if options.integrator == "euler" else None
    rolled = None if factors is None or options.roll < 1 else rolled_output(model)
    if rolled is not None:
        obs = rolled_observer_step_function(model, options, *factors[:2], rolled,
                                            whitened=factors[2])
    else:
        obs = observer_step_function(model, gain.L, options, gain_apply(model, gain))
    return {
        "obs_step": obs,
        "preprocess": preprocess_function(model, options),
        "actuate": actuation_function(model, options),
    }


# --------------------------------------------------------------------------- emit
_MATH = ("sqrt", "sin", "cos", "tan", "asin", "acos", "atan", "atan2", "exp", "log", "pow",
         "fabs", "floor", "ceil", "fmin", "fmax", "sinh", "cosh", "tanh", "erf", "log1p",
         "expm1", "cbrt", "fmod", "copysign", "hypot")
_MATH_RE = re.compile(r"(?<![A-Za-z0-9_])(" + "|".join(_MATH) + r")\(")
_SIG_RE = re.compile(r"^(static int casadi_f\d+|int \w+)\(const casadi_real\*\* arg, "
                     r"casadi_real\*\* res, casadi_int\* iw, casadi_real\* w, int mem\) \{$")


def _polish(text: str, real: str) -> str:
    """Make CasADi's C clean under -Wall -Wextra -Werror -pedantic (and float-only maths).

    Marks unused work arguments ``(void)`` and, for ``float``, calls the C99 float maths
    (``sqrtf``...) so that nothing is promoted to double (``-Wdouble-promotion``) and the
    Cortex-M4F never runs software double arithmetic.
    """
    out = []
    for line in text.splitlines():
        out.append(line)
        if _SIG_RE.match(line):
            out.append("  (void)arg; (void)res; (void)iw; (void)w; (void)mem;")
        elif re.match(r"^void \w+_release\(int mem\) \{$", line):
            out.append("  (void)mem;")
        elif re.match(r"^casadi_real \w+_default_in\(casadi_int i\) \{$", line):
            out.append("  (void)i;")
    text = "\n".join(out) + "\n"
    if real == "float":
        text = _MATH_RE.sub(lambda mm: mm.group(1) + "f(", text)
        # literal constants stay double in the source but are assigned to float
        # variables (an exact compile-time conversion); make the intent explicit
        text = re.sub(r"=(-?\d\.\d+e[+-]\d+);", r"=(casadi_real)\1;", text)
        text = text.replace("(2.*", "((casadi_real)2*").replace("(1./", "((casadi_real)1/")
    return text


_BODY_RE = re.compile(r"^(?:static )?int (\w+)\(const casadi_real\*\* arg, casadi_real\*\* res, "
                      r"casadi_int\* iw, casadi_real\* w, int mem\) ?\{\n(.*?)^\}", re.S | re.M)
_ENTRY_RE = re.compile(r"^int (\w+)\(const casadi_real\*\* arg, casadi_real\*\* res, "
                       r"casadi_int\* iw, casadi_real\* w, int mem\)\{\n  return (\w+)\(arg, res, "
                       r"iw, w, mem\);\n\}", re.M)


def _compact_work(text: str) -> str:
    """Drop the callees' share of a wrapper's work array when no callee uses it.

    A CasADi MX function keeps its buffers in ``w`` after room for its callees' own work
    (their ``sz_w``); an SX callee generated without ``avoid_stack`` keeps its temporaries
    in locals and never touches ``w``, so that room is never used. Where exactly one
    function of the file addresses ``w`` (``w+N``) and every other one leaves it alone
    (only ``(void)w;`` and passing it on), its offsets are moved down by the unused room
    and its entry's ``_work``/``_work_bytes`` report the smaller size. Otherwise the text
    is returned unchanged.
    """
    bodies = {m.group(1): m for m in _BODY_RE.finditer(text)}
    users = {}
    for name, m in bodies.items():
        body = m.group(2).replace("(void)w;", "")
        body = re.sub(r"\(arg1?, res1?, iw, w, (?:0|mem)\)", "", body)
        offsets = [int(v) for v in re.findall(r"(?<![\w.])w\+(\d+)", body)]
        if offsets:
            users[name] = offsets
        elif re.search(r"(?<![\w.])w(?![\w])", body):
            return text                       # some function uses w otherwise
    if len(users) != 1:
        return text
    (name, offsets), = users.items()
    m0 = min(offsets)
    entries = [e.group(1) for e in _ENTRY_RE.finditer(text) if e.group(2) == name]
    if m0 == 0 or len(entries) != 1:
        return text
    m = bodies[name]
    body = re.sub(r"(?<![\w.])w\+(\d+)", lambda v: f"w+{int(v.group(1)) - m0}", m.group(2))
    text = text[:m.start(2)] + body + text[m.end(2):]
    sym = re.escape(entries[0])
    for suffix in ("_work", "_work_bytes"):
        pat = re.compile(r"(int " + sym + suffix + r"\(.*?\*sz_w = )(\d+)", re.S)
        text = pat.sub(lambda v: v.group(1) + str(int(v.group(2)) - m0), text, 1)
    return text


def _normalised_gain_info(info: dict) -> dict:
    """The gain record without what differs between runs or machines (timings, paths)."""
    info = {k: v for k, v in info.items() if not k.startswith("timings")}
    ident = info.get("model")
    if isinstance(ident, dict) and "params_source" in ident:
        info["model"] = {**ident, "params_source": Path(str(ident["params_source"])).name}
    return info


def _identity(model) -> dict:
    ident = dict(model.identity)
    ident["params_source"] = Path(str(ident.get("params_source", ""))).name
    return ident


def _hash_bytes(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()[:16]


def _c_array(values) -> str:
    return "{" + ", ".join(repr(float(v)) for v in values) + "}"


def _sorted(data):
    """``data`` with every mapping's keys in sorted order (deterministic JSON files)."""
    if isinstance(data, dict):
        return {str(k): _sorted(data[k]) for k in sorted(data, key=str)}
    if isinstance(data, list | tuple):
        return [_sorted(v) for v in data]
    return data


def _gain_record(model, gain: Gain) -> dict:
    """The ``gain/gains.json`` of a build: the gain's own record without timings and
    absolute paths, or, for a gain made in memory, what is known of it."""
    if gain.info:
        return _normalised_gain_info(gain.info)
    ident = dict(gain.model_identity or model.identity)
    ident["params_source"] = Path(str(ident.get("params_source", ""))).name
    return {"outputs": list(gain.outputs), "model": ident, "structure": gain.structure,
            "alpha": gain.alpha, "verdict": "not certified" if gain.alpha is None else "unknown"}


def _phase_index(model, options: CodegenOptions) -> int:
    """Index in ``r`` of ``options.phase`` (-1 for none)."""
    if options.phase is None:
        return -1
    names = [s.name for s in model.scenario]
    if options.phase not in names:
        raise ParameterError(received("phase", options.phase,
                                      "a scenario coordinate: " + (", ".join(names) or "none")))
    return names.index(options.phase)


def write_c(model, gain: Gain, directory: str | Path, options: CodegenOptions | None = None,
            *, command: str = "", gain_command: str = "") -> GeneratedCode:
    """Generate the embedded observer and hardware loop into the existing empty ``directory``.

    Everything is checked (the gain against the model, the options against the model)
    before the first file is written.

    Parameters
    ----------
    model : Model
        The model the gain was made for; restricted to the gain's outputs
        (:func:`~workbench.gainlaws.check_gain`, which refuses a gain of another model,
        other parameters or another output selection).
    gain : Gain
        ``L(x̄, u, θ) -> (n_x, n_y)``; ``L`` and its record (``gain.info``) are copied to
        ``gain/gain.casadi`` and ``gain/gains.json``.
    directory : path
        An existing, empty directory (a staging directory of :class:`workbench.io.OutputDir`
        or of the design pipeline).
    options : CodegenOptions, optional
        Default :meth:`CodegenOptions.for_model` (the model's hardware facts).
    command : str
        The command that produced the build, recorded in the manifest.
    gain_command : str
        The command that produced the gain, recorded in the manifest.

    Returns
    -------
    GeneratedCode
        With ``out = directory``.

    Raises
    ------
    ParameterError, ModelError, SelectionError
    """
    d = Path(directory)
    if not d.is_dir() or any(d.iterdir()):
        raise ParameterError(received("codegen directory", str(d), "an existing empty directory"))
    options = CodegenOptions.for_model(model) if options is None else options
    if not isinstance(options, CodegenOptions):
        raise ParameterError(received("options", options, "a CodegenOptions"))
    model = check_gain(model, gain)
    _check_certified_rate(gain, options)
    prefix = options.prefix or f"{model.name}_"
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", prefix):
        raise ParameterError(received("prefix", prefix, "a C identifier prefix"))
    fns = {name: _renamed(fn, prefix + name)
           for name, fn in build_functions(model, gain, options).items()}
    phase_index = _phase_index(model, options)
    files, manifest = _emit(model, gain, fns, options, prefix, phase_index, d, command,
                            gain_command)
    return GeneratedCode(out=d, files=tuple(files), functions=fns, manifest=manifest,
                         prefix=prefix)


def _check_certified_rate(gain: Gain, options: CodegenOptions) -> None:
    """Refuse a loop slower than the sensing rate the gain's sampled certificate holds for.

    A designed gain records the period T_s of its sampled certificate (gains.json
    ``sampled_update``, docs/gains.md eq. (S1)); an Euler step of any dt <= T_s contracts
    too (I + dt A_cl is a convex combination of I and I + T_s A_cl), a longer one may
    not. Gains without that record (hand-written, older) are not checked.
    """
    rec = (gain.info or {}).get("sampled_update") if isinstance(gain.info, dict) else None
    ts = rec.get("sensing_period_s") if isinstance(rec, dict) else None
    if isinstance(ts, int | float) and ts > 0 and 1.0 / options.loc_rate > ts * (1 + 1e-9):
        raise ParameterError(received(
            "loc_rate", options.loc_rate,
            f"at least {1 / ts:g} Hz, the sensing rate the gain's sampled certificate holds "
            f"for (gains.json sampled_update; a slower loop is not certified: redesign the "
            f"gain at this rate)"))


def generate_c(model, gain: Gain, out: str | Path, options: CodegenOptions | None = None,
               *, command: str = "", gain_command: str = "", check: int = 0,
               cc: str = "gcc") -> GeneratedCode:
    """Generate the embedded observer and hardware loop into the output directory ``out``.

    :func:`write_c` inside :class:`workbench.io.OutputDir` (command ``"codegen"``): ``out``
    must be new, empty or an earlier ``workbench codegen`` output; it is replaced whole
    (with the ownership marker) or, on any error, left as it was. With ``check`` the
    build is compiled and compared with CasADi (:func:`check_c`, ``check`` inputs per
    function) before it is installed, and the verdict is recorded in ``manifest.json``
    (:func:`record_check`; a failed check is recorded and installed too, for inspection:
    ``code.check["ok"]`` says which).

    Parameters
    ----------
    model, gain, options, command, gain_command
        As in :func:`write_c`.
    out : path
        Output directory.
    check : int
        Inputs per function of the C-vs-CasADi check (:data:`CHECKS` in ``workbench
        codegen``); 0 skips it (recorded as skipped, "not requested").
    cc : str
        C compiler of the check; when it is not on ``PATH`` the check is recorded as
        skipped.

    Returns
    -------
    GeneratedCode
        With ``out`` the installed output directory and ``check`` the check's result.
    """
    output = io.OutputDir(out, "codegen")
    with output as tmp:
        code = write_c(model, gain, tmp, options, command=command, gain_command=gain_command)
        if isinstance(check, bool) or not isinstance(check, int | np.integer) or check < 0:
            raise ParameterError(received("check", check, "an integer >= 0 (0: no check)"))
        if check == 0:
            code = record_check(code, None, "not requested")
        elif shutil.which(cc) is None:
            code = record_check(code, None, f"no C compiler ({cc})")
        else:
            code = record_check(code, check_c(code, model, checks=int(check), cc=cc))
    return replace(code, out=output.out)


def record_check(code: GeneratedCode, check: dict | None, why: str = "") -> GeneratedCode:
    """``code`` with the check recorded in its ``manifest.json`` (key ``check``,
    :func:`check_record`) and in ``code.check``; ``check=None`` records a skipped check
    and ``why``."""
    manifest = _sorted({**code.manifest, "check": check_record(check, why)})
    io.write_json(code.out / "manifest.json", manifest)
    return replace(code, manifest=manifest, check=check)


def _emit(model, gain: Gain, fns, options, prefix, phase_index, d: Path, command,
          gain_command) -> tuple[list[str], dict]:
    real = options.real
    base = f"{prefix}funcs"
    cg = ca.CodeGenerator(f"{base}.c", {
        "with_header": True, "casadi_real": real, "avoid_stack": options.avoid_stack,
        "prefix": prefix,
        "with_export": False, "verbose": False, "indent": 2,
    })
    for fn in fns.values():
        cg.add(fn)
    with tempfile.TemporaryDirectory() as raw:
        cg.generate(raw + "/")
        for ext in (".c", ".h"):
            text = (Path(raw) / f"{base}{ext}").read_text()
            text = _polish(text, real)
            (d / f"{base}{ext}").write_text(_compact_work(text) if ext == ".c" else text)
    for name, fn in fns.items():
        fn.save(str(d / f"{prefix}{name}.casadi"))
    gain_info = _gain_record(model, gain)
    gain_sub = d / "gain"
    gain_sub.mkdir()
    io.write_gain_dir(gain_sub, gain.L, _sorted(gain_info))

    work = {k: max(int(getattr(fn, k)()) for fn in fns.values())
            for k in ("sz_arg", "sz_res", "sz_iw")}
    # the work array the C uses, as its own <fn>_work states it (an SX function without
    # avoid_stack keeps its temporaries in locals: 0, where Function.sz_w() counts them)
    c_text = (d / f"{base}.c").read_text()
    work["sz_w"] = max(_c_work_size(c_text, prefix + name) for name in fns)
    nr = fns["actuate"].size1_in(1)
    commands = actuator_commands(model, options)
    if fns["actuate"].size1_out(1) != len(commands):
        raise ModelError(received("actuate commands", fns["actuate"].size1_out(1),
                                  f"{len(commands)} ({', '.join(c[0] for c in commands)})"))
    P = prefix.upper()
    x0 = clamp_box(model, 0.0).mean(axis=1)
    subs = {
        "prefix": prefix, "P": P, "funcs_h": f"{base}.h",
        "model": model.name, "n_x": model.n_x, "n_u": model.n_u, "n_y": model.n_y,
        "n_theta": model.n_theta, "n_r": nr, "phase_index": phase_index,
        "n_cmd": len(commands),
        "command_doc": _wrap_names([f"{n} [{u}]" for n, u, _ in commands]),
        "command_what": ("coil currents of eq. (19), A; coil_map[9] T/A, row-major 3x3 "
                         "(B_c = coil_map I)" if options.coil_law is not None else
                         "the model's actuation law (u, theta) -> commands"
                         if model.definition.actuation is not None else
                         "zeros: the model declares no actuation law (status NO_COIL_LAW)"),
        "output_what": "model outputs, actuator map subtracted",
        "sz_arg": work["sz_arg"], "sz_res": work["sz_res"], "sz_iw": max(work["sz_iw"], 1),
        "sz_w": max(work["sz_w"], 1),
        "loc_period_us": int(round(1e6 / options.loc_rate)),
        "act_period_us": int(round(1e6 / options.act_rate)),
        "dt_max": repr(float(options.dt_max)),
        "rate_max": repr(float(options.rate_max)),
        "theta_nominal": _c_array(model.theta_nominal),
        "x_init": _c_array(x0),
        "x_lo": _c_array(clamp_box(model, options.clamp_margin)[:, 0]),
        "x_hi": _c_array(clamp_box(model, options.clamp_margin)[:, 1]),
        "coil_map": _c_array(options.coil_map),
        "state_doc": ", ".join(f"{n} [{u}]" for n, u in zip(model.state_names,
                                                             model.state_units, strict=True)),
        "input_doc": ", ".join(f"{n} [{u}]" for n, u in zip(model.input_names,
                                                             model.input_units, strict=True)),
        "output_doc": _wrap_names(model.output_names),
        "theta_doc": _wrap_names([f"{n} [{u}]" for n, u in zip(
            model.parameter_names, model.parameter_units, strict=True)]),
        "scenario_doc": ", ".join(f"{s.name} [{s.unit}]" for s in model.scenario) or "none",
        "lsb": repr(float(options.sensors.lsb)),
        "sat_counts": int(options.sensors.saturation_counts),
        "status_defines": _status_defines(P),
        "integrator": options.integrator,
        "real": real,
        "fabs": "fabsf" if real == "float" else "fabs",
        "fmod": "fmodf" if real == "float" else "fmod",
    }
    for tname in ("hw.h", "hw.c"):
        text = Template((TEMPLATES / tname).read_text()).substitute(subs)
        (d / f"{prefix}{tname}").write_text(text)

    files = sorted(str(p.relative_to(d)) for p in d.rglob("*") if p.is_file())
    hashes = {f: _hash_bytes((d / f).read_bytes()) for f in files}
    gain_bytes = (gain_sub / io.GAIN_FILE).read_bytes()
    manifest = {
        "generator": "workbench.codegen",
        "command": command,
        "casadi_version": ca.__version__,
        "model": _identity(model),
        "theta_nominal": [float(v) for v in model.theta_nominal],
        "gain": {
            "hash": _hash_bytes(gain_bytes),
            "command": gain_command,
            "structure": gain_info.get("structure"),
            "alpha": gain_info.get("alpha"),
            "verdict": gain_info.get("verdict"),
            "outputs": list(model.output_names),
        },
        "options": _options_json(options),
        "prefix": prefix,
        "real": real,
        "sizes": {"n_x": model.n_x, "n_u": model.n_u, "n_y": model.n_y,
                  "n_theta": model.n_theta, "n_r": nr, **work},
        "functions": {
            name: {"symbol": prefix + name,
                   "inputs": {fn.name_in(i): list(fn.size_in(i)) for i in range(fn.n_in())},
                   "outputs": {fn.name_out(i): list(fn.size_out(i))
                               for i in range(fn.n_out())},
                   "n_instructions": int(fn.n_instructions()),
                   "status_bits": {k: v[0] for k, v in STATUS_BITS[name].items()}}
            for name, fn in fns.items()
        },
        "clamp_box": clamp_box(model, options.clamp_margin).tolist(),
        "phase_index": phase_index,
        "commands": [{"name": n, "unit": u, "description": t} for n, u, t in commands],
        "files": hashes,
    }
    manifest = _sorted(io.jsonable(manifest))
    io.write_json(d / "manifest.json", manifest)
    return sorted([*files, "manifest.json"]), manifest


def _c_work_size(c_text: str, symbol: str) -> int:
    """Reals of work array the generated ``symbol`` needs (its ``<symbol>_work``)."""
    m = re.search(r"int " + re.escape(symbol) + r"_work\(.*?\*sz_w = (\d+);", c_text, re.S)
    if m is None:
        raise WorkbenchError(f"generated C without {symbol}_work: cannot size its work array")
    return int(m.group(1))


def _options_json(options: CodegenOptions) -> dict:
    o = asdict(options)
    o["coil_map"] = [float(v) for v in options.coil_map]
    if options.coil_law is not None:
        o["coil_law"]["dipole_inputs"] = list(options.coil_law.dipole_inputs)
    return o


def _wrap_names(names, width=86) -> str:
    lines, cur = [], ""
    for n in names:
        if cur and len(cur) + len(n) + 2 > width:
            lines.append(cur + ",")
            cur = n
        else:
            cur = f"{cur}, {n}" if cur else n
    lines.append(cur)
    return "\n *     ".join(lines)


def _status_defines(P: str) -> str:
    lines = []
    for fn, bits in STATUS_BITS.items():
        for name, (bit, doc) in bits.items():
            lines.append(f"#define {P}{fn.upper()}_{name} {bit}u  /* {doc} */")
    return "\n".join(lines)


# --------------------------------------------------------------------------- build helpers
STRICT_FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]


def compile_flags(real: str) -> list[str]:
    """The strict warning set; ``-Wdouble-promotion`` for float builds."""
    return STRICT_FLAGS + (["-Wdouble-promotion"] if real == "float" else [])


def build_shared(code: GeneratedCode, target: str | Path, *, cc: str = "gcc",
                 extra: tuple[str, ...] = (), opt: str = "-O2") -> Path:
    """Compile the generated C (functions and runtime) into a shared library.

    Raises
    ------
    RuntimeError
        With the compiler's output if compilation fails.
    """
    target = Path(target)
    cmd = [cc, *compile_flags(code.manifest["real"]), opt, "-fPIC", "-shared",
           *extra, *map(str, code.c_sources()), "-o", str(target), "-lm"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}\n{res.stdout}{res.stderr}")
    return target


# --------------------------------------------------------------------------- C == CasADi
#: What :func:`check_c` draws its inputs from (:func:`workbench.sampling.operating_inputs`).
CHECK_INPUTS = "states over the workspace, u = U(x, r), y = h(x), theta within 1 %"
#: Inputs per function of :func:`check_c` (``workbench codegen``, the design pipeline).
CHECKS = 200
#: Bound of a double build, relative: |C − CasADi| ≤ DOUBLE_RTOL · max |CasADi| per
#: output and input (the C evaluates CasADi's operations in CasADi's type: measured 0).
DOUBLE_RTOL = 1e-9
#: Unit roundoff of IEEE binary32 (``float``), 2⁻²⁴ ≈ 6.0e-8.
FLOAT_EPS = 2.0 ** -24
#: Safety factor of :func:`float_bound` on its first-order rounding estimate (the longest
#: chain of operations that is not a plain sum is ~40 long; docs/codegen.md).
FLOAT_FACTOR = 64.0
#: Smallest normal float, added to the float bound (an exact 0 against a denormal).
FLT_MIN = 1.1754944e-38
#: Outputs that hold integers (status bit masks, valid flags): C and CasADi must agree
#: exactly, in either type (the check's inputs lie away from every threshold).
DISCRETE_OUTPUTS = ("status", "valid")
#: The criterion of :func:`check_c` for each ``casadi_real``, as it records it.
CHECK_BOUNDS = {
    "double": f"|C - CasADi| <= {DOUBLE_RTOL:g} * max|CasADi| per output and input; "
              f"{', '.join(DISCRETE_OUTPUTS)} exact",
    "float": f"|C - CasADi| <= {FLOAT_FACTOR:g} eps (sum_j |dF_i/dz_j| |z_j| + |F_i|) + "
             f"FLT_MIN per entry, eps = 2^-24 (codegen.float_bound), CasADi in double on the "
             f"float-rounded inputs; {', '.join(DISCRETE_OUTPUTS)} exact",
}


def float_bound(fn: ca.Function, inputs: list[np.ndarray]) -> list[np.ndarray]:
    """Bound on |C float − CasADi double| per output entry and sample.

    First-order rounding analysis: rounding every input z_j to float perturbs it by at
    most ε|z_j| (ε = :data:`FLOAT_EPS` = 2⁻²⁴), which moves output i by at most
    ε Σ_j |∂F_i/∂z_j| |z_j|; every internal operation adds a rounding of the same kind, at
    most ε times the magnitude of the intermediate it rounds, propagated by the same
    sensitivities. The sum is bounded by :data:`FLOAT_FACTOR` (64; the longest chain that
    is not a plain sum is ~40 operations) times ε (Σ_j |J_ij| |z_j| + |F_i|), plus float's
    smallest normal number :data:`FLT_MIN`. An argued safety factor on a first-order
    analysis, not a rigorous worst case (docs/codegen.md).

    Parameters
    ----------
    fn : casadi.Function
        A generated function (SX, or MX of SX calls: expanded here).
    inputs : list of ndarray
        One array per input of ``fn``, shape (numel_in(i), n): one column per sample.

    Returns
    -------
    list of ndarray
        One per output of ``fn``, shape (numel_out(k), n), in the output's unit.
    """
    # an MX step (calls of SX functions) has the same operations as its expansion
    sx = fn if fn.is_a("SXFunction") else fn.expand()
    args = sx.sx_in()
    outs = sx.call(args)
    n = inputs[0].shape[1]
    z = ca.vertcat(*[ca.vec(a) for a in args])
    sens = ca.Function("sens", args, [ca.mtimes(ca.fabs(ca.jacobian(ca.vec(o), z)),
                                                ca.fabs(z)) for o in outs]).map(n)
    S = [np.array(s) for s in sens(*inputs)]
    F = [np.array(v).reshape(-1, n, order="F") if v.size2() != n else np.array(v)
         for v in fn.map(n)(*inputs)]
    return [FLOAT_FACTOR * FLOAT_EPS * (s + np.abs(f)) + FLT_MIN
            for s, f in zip(S, F, strict=True)]


def c_function(lib, symbol: str, fn: ca.Function, real: str):
    """The generated C function ``symbol`` called through its own C API, from Python.

    The buffers are ``casadi_real`` as the build declares it (``float32`` for a float
    build, which ``casadi.external`` cannot call: it passes doubles), the work arrays
    sized by the C's own ``<symbol>_work``; the C's ``n_in``/``n_out`` and sparsity must
    be ``fn``'s.

    Parameters
    ----------
    lib : ctypes.CDLL or path
        The shared library (:func:`build_shared`).
    symbol : str
        C symbol (``prefix + name``).
    fn : casadi.Function
        The function the symbol was generated from (its inputs and outputs).
    real : {"double", "float"}
        ``casadi_real`` of the build.

    Returns
    -------
    callable
        ``call(*inputs) -> list of ndarray``: inputs shaped like ``fn``'s (any float
        array, rounded to ``real``), outputs dense float64 arrays of ``fn``'s shapes.

    Raises
    ------
    WorkbenchError
        If the library's function does not have ``fn``'s signature.
    """
    import ctypes

    dll = lib if isinstance(lib, ctypes.CDLL) else ctypes.CDLL(str(lib))
    dt = {"float": np.float32, "double": np.float64}[real]
    cint = ctypes.c_longlong                    # casadi_int: long long int
    cfun = getattr(dll, symbol)
    cfun.restype = ctypes.c_int
    for suffix in ("_n_in", "_n_out"):
        getattr(dll, symbol + suffix).restype = cint
    work = getattr(dll, symbol + "_work")
    work.restype = ctypes.c_int
    sz = [cint(0) for _ in range(4)]
    if work(*[ctypes.byref(v) for v in sz]) != 0:
        raise WorkbenchError(f"{symbol}_work failed")
    sz_arg, sz_res, sz_iw, sz_w = (int(v.value) for v in sz)

    def sparsity(kind, i):
        f = getattr(dll, f"{symbol}_sparsity_{kind}")
        f.restype = ctypes.POINTER(cint)
        p = f(i)
        nrow, ncol = int(p[0]), int(p[1])
        if ncol > 0 and int(p[2]) == 1:         # CasADi's compact form of a dense pattern
            return ca.Sparsity.dense(nrow, ncol)
        colind = [int(p[2 + j]) for j in range(ncol + 1)]
        row = [int(p[3 + ncol + j]) for j in range(colind[-1])]
        return ca.Sparsity(nrow, ncol, colind, row)

    counts = (getattr(dll, symbol + "_n_in")(), getattr(dll, symbol + "_n_out")())
    if counts != (fn.n_in(), fn.n_out()) or any(
            sparsity("in", i) != fn.sparsity_in(i) for i in range(fn.n_in())) or any(
            sparsity("out", k) != fn.sparsity_out(k) for k in range(fn.n_out())):
        raise WorkbenchError(f"{symbol} in the library does not have the signature of "
                             f"{fn.name()}")
    nz_in = [np.asarray(fn.sparsity_in(i).find(), int) for i in range(fn.n_in())]
    nz_out = [np.asarray(fn.sparsity_out(k).find(), int) for k in range(fn.n_out())]
    iw = np.zeros(max(sz_iw, 1), np.int64)
    w = np.zeros(max(sz_w, 1), dt)

    def call(*inputs):
        if len(inputs) != fn.n_in():
            raise ValueError(f"{symbol}: {len(inputs)} inputs, expected {fn.n_in()}")
        ins = [np.ascontiguousarray(np.asarray(v, float).ravel(order="F")[nz], dtype=dt)
               for v, nz in zip(inputs, nz_in, strict=True)]
        outs = [np.zeros(len(nz), dt) for nz in nz_out]
        arg = (ctypes.c_void_p * max(sz_arg, len(ins), 1))(*[a.ctypes.data for a in ins])
        res = (ctypes.c_void_p * max(sz_res, len(outs), 1))(*[o.ctypes.data for o in outs])
        if cfun(arg, res, iw.ctypes.data_as(ctypes.c_void_p),
                w.ctypes.data_as(ctypes.c_void_p), 0) != 0:
            raise WorkbenchError(f"{symbol} returned an error")
        dense = []
        for k, (o, nz) in enumerate(zip(outs, nz_out, strict=True)):
            full = np.zeros(fn.numel_out(k))
            full[nz] = o
            dense.append(full.reshape(fn.size_out(k), order="F"))
        return dense

    return call


def check_c(code: GeneratedCode, model, checks: int = CHECKS, rng=None, *,
            cc: str = "gcc") -> dict:
    """Compile the generated C strictly and compare every function with CasADi.

    The sources are compiled with :func:`build_shared` (the strict flags of
    :func:`compile_flags`, ``-O2``) into a temporary shared library and each function of
    ``code.functions`` (in the order of the manifest) is evaluated beside its CasADi
    function on ``checks`` inputs near the operating envelope
    (:func:`workbench.sampling.operating_inputs`). A double build is called with
    ``casadi.external``; a float build through its own C API with float buffers
    (:func:`c_function`), its inputs rounded to float and CasADi evaluated in double on
    the same rounded inputs. The criterion (:data:`CHECK_BOUNDS`): double, |C − CasADi| ≤
    :data:`DOUBLE_RTOL` × max |CasADi| per output and input; float, per entry within
    :func:`float_bound`; the outputs in :data:`DISCRETE_OUTPUTS` (status, valid) exactly
    equal in both; non-finite entries in the same places.

    Parameters
    ----------
    code : GeneratedCode
        From :func:`write_c` or :func:`generate_c` (its files still on disk).
    model : Model
        The model the code was generated for (restricted here to the gain's outputs).
    checks : int
        Input samples per function.
    rng : numpy.random.Generator, optional
        Default ``numpy.random.default_rng(0)``.
    cc : str
        C compiler.

    Returns
    -------
    dict
        ``ok`` (bool: every output within its bound), ``real``, ``bound`` (the criterion,
        str), ``compile`` (the compiler and strict flags, str), ``checks`` (int),
        ``inputs`` (how they were drawn, str), ``max_rel_error`` (function -> float: the
        largest over outputs and inputs of max |C − CasADi| over the finite entries over
        the largest |CasADi| entry; inf where non-finite entries differ in place),
        ``max_error_to_bound`` (function -> float: the largest |C − CasADi| / bound; ≤ 1
        passes; inf for a discrete output that differs) and ``outputs`` (function ->
        output name -> ``{"max_rel_error", "max_error_to_bound"}``).

    Raises
    ------
    WorkbenchError
        If the strict compile fails.
    ParameterError
        For ``checks`` < 1.
    """
    import ctypes

    if isinstance(checks, bool) or not isinstance(checks, int | np.integer) or checks < 1:
        raise ParameterError(received("checks", checks, "a positive integer"))
    rng = np.random.default_rng(0) if rng is None else rng
    real = code.manifest["real"]
    model = model.select(components=list(code.manifest["gain"]["outputs"]))
    outputs = {}
    with tempfile.TemporaryDirectory(prefix="workbench-check-") as tmp:
        lib = Path(tmp) / f"{code.prefix}check.so"
        try:
            build_shared(code, lib, cc=cc)
        except RuntimeError as exc:
            detail = str(exc).partition("\n")[2].strip() or str(exc)
            raise WorkbenchError(f"strict compile failed: {detail[:400]}") from None
        dll = ctypes.CDLL(str(lib)) if real == "float" else None
        for name in sorted(code.functions):
            fn = code.functions[name]
            samples = [operating_inputs(model, fn, rng) for _ in range(int(checks))]
            if real == "float":
                samples = [[a.astype(np.float32).astype(float) for a in s] for s in samples]
                call = c_function(dll, fn.name(), fn, real)
                got = [call(*s) for s in samples]
                stacked = [np.column_stack([s[i].ravel(order="F") for s in samples])
                           for i in range(fn.n_in())]
                bound = float_bound(fn, stacked)
            else:
                ext = ca.external(fn.name(), str(lib))
                got = [[np.array(v) for v in ext.call(s)] for s in samples]
                bound = None
            want = [[np.array(v) for v in fn.call(s)] for s in samples]
            outputs[name] = {
                fn.name_out(k): _compare(fn.name_out(k), [w[k] for w in want],
                                         [g[k] for g in got],
                                         None if bound is None else bound[k], real)
                for k in range(fn.n_out())}
    worst = {n: max(o["max_rel_error"] for o in outs.values()) for n, outs in outputs.items()}
    ratio = {n: max(o["max_error_to_bound"] for o in outs.values())
             for n, outs in outputs.items()}
    return {"ok": all(r <= 1.0 for r in ratio.values()), "real": real,
            "bound": CHECK_BOUNDS[real],
            "compile": " ".join([cc, *compile_flags(real)]) + " ...",
            "max_rel_error": worst, "max_error_to_bound": ratio, "outputs": outputs,
            "checks": int(checks), "inputs": CHECK_INPUTS}


def _compare(out_name: str, want, got, bound, real: str) -> dict:
    """Largest relative error and error/bound of one output over the samples (one array
    per sample; ``bound`` of a float build shape (numel, n), one column per sample)."""
    rel = ratio = 0.0
    for j, (va, vb) in enumerate(zip(want, got, strict=True)):
        va, vb = np.ravel(va, order="F"), np.ravel(vb, order="F")
        fin = np.isfinite(va)
        if not np.array_equal(fin, np.isfinite(vb)):
            rel = ratio = math.inf
            continue
        if not fin.any():
            continue
        d = np.abs(va[fin] - vb[fin])
        scale = max(float(np.max(np.abs(va[fin]))), 1e-300)
        rel = max(rel, float(np.max(d)) / scale)
        if out_name in DISCRETE_OUTPUTS:
            r = math.inf if np.any(d > 0) else 0.0
        elif real == "float":
            r = float(np.max(d / bound[:, j][fin]))
        else:
            r = float(np.max(d)) / (DOUBLE_RTOL * scale)
        ratio = max(ratio, r)
    return {"max_rel_error": rel, "max_error_to_bound": ratio}


def check_verdict(check: dict) -> str:
    """One line for a :func:`check_c` result: the criterion met, or the output that fails
    and by how much."""
    real, n = check["real"], check["checks"]
    rel = max(check["max_rel_error"].values())
    r, fname, oname = max(((v["max_error_to_bound"], f, o)
                           for f, outs in check["outputs"].items() for o, v in outs.items()),
                          key=lambda t: t[0])
    if check["ok"]:
        tail = f"; error at most {r:.2g} of the float bound" if real == "float" else ""
        return (f"strict {real} build, C == CasADi on {n} inputs in the operating envelope "
                f"(max rel error {rel:.2g}{tail})")
    what = ("differs" if oname in DISCRETE_OUTPUTS else
            "non-finite where CasADi is not (or the reverse)" if math.isinf(r) else
            f"error {r:.3g} x the {real} bound")
    return (f"C differs from CasADi: {fname} {oname} {what} (strict {real} build, {n} inputs "
            f"in the operating envelope, max rel error {rel:.3g})")


def check_record(check: dict | None, why: str = "") -> dict:
    """The ``check`` entry of ``manifest.json``: the verdict, the criterion and each
    output's error to 2 significant digits (what is recorded beside the committed build;
    last-digit differences of another machine's libm do not show), or ``{"status":
    "skipped", "why": ...}`` for ``check=None``."""
    if check is None:
        return {"status": "skipped", "why": why}

    def short(v):
        return None if not math.isfinite(v) else float(f"{v:.2g}")

    return {"status": "ok" if check["ok"] else "failed", "real": check["real"],
            "bound": check["bound"], "checks": check["checks"], "inputs": check["inputs"],
            "compile": check["compile"],
            "outputs": {f: {o: {k: short(x) for k, x in v.items()} for o, v in outs.items()}
                        for f, outs in check["outputs"].items()}}
