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
``"phase"``) through :meth:`CodegenOptions.for_model`, the model facts (loop rates, count
quantum and range) from its :class:`~workbench.model.SensorFacts` through
:meth:`CodegenOptions.resolve` inside :func:`run`; nothing here names a model.

Every function guards its results: a non-finite or out-of-range value never reaches an
output; a status bit mask (a real holding an integer, bits in :data:`STATUS_BITS`) says
what was replaced. Beside them a hand-written runtime (``templates/hw.c``) holds the loop
state, an actuation tick and a localization tick at the model's loop rates with user HAL
hooks.

The stage: :class:`CodegenOptions` -> :func:`run` -> :class:`GeneratedCode` (every file in
memory: sources, ``.casadi`` twins, the gain copy, ``manifest.json``; nothing written)
-> :func:`workbench.report.codegen.save` (into a directory). Generation is
deterministic: the same model, gain and options give byte-identical files (no time
stamps, no absolute paths), so ``generated/`` is checked for drift by a test.

Modules (collect, then emit):

``options``    :class:`CodegenOptions`, :class:`SensorInterface`, :class:`CoilLaw`
``functions``  the guarded CasADi functions (observer step, preprocess, actuate), status bits
``rolled``     the observer step with its per-sensor work in a loop (``roll``)
``emit``       the functions of a gain, the C text, the runtime, the manifest -> GeneratedCode
``verify``     strict compile (in a private temporary directory), C vs CasADi
               (:func:`~workbench.codegen.verify.check_c`), the float bound, sizes
"""

from __future__ import annotations

import shutil
import sys

import numpy as np

from ..errors import ParameterError, received
from ..gainlaws import Gain
from .emit import GeneratedCode, generate, record_check
from .functions import STATUS_BITS
from .options import CodegenOptions, CoilLaw, SensorInterface
from .verify import CHECKS, DOUBLE_RTOL, build_shared, check_c, check_verdict, compile_flags

__all__ = [
    "CHECKS", "DOUBLE_RTOL", "STATUS_BITS", "CodegenOptions", "CoilLaw", "GeneratedCode",
    "SensorInterface", "build_shared", "check_c", "check_verdict", "compile_flags", "run",
]


def run(model, gain: Gain, options: CodegenOptions | None = None, *, checks: int = 0,
        cc: str = "gcc", command: str = "", gain_command: str = "",
        progress: bool = False) -> GeneratedCode:
    """Generate the embedded observer and hardware loop for ``gain``, in memory.

    The options' model facts are filled from ``model`` first
    (:meth:`CodegenOptions.resolve`), whatever the entry point; then the sources and the
    manifest are built (:func:`~workbench.codegen.emit.generate`) and, with ``checks``, the
    build is compiled strictly and compared with CasADi
    (:func:`~workbench.codegen.verify.check_c`, in a private temporary directory it
    removes) and the verdict recorded in the manifest. Nothing is written: save the
    result with :func:`workbench.report.codegen.save`.

    Parameters
    ----------
    model : Model
        The model the gain was made for (restricted to the gain's outputs).
    gain : Gain
        ``L(x̄, u, θ)``.
    options : CodegenOptions, optional
        Default :meth:`CodegenOptions.for_model` (the model's hardware facts).
    checks : int
        Inputs per function of the C-vs-CasADi check (:data:`CHECKS` in ``workbench
        codegen``); 0 skips it (recorded as skipped, "not requested").
    cc : str
        C compiler of the check; when it is not on ``PATH`` the check is recorded as
        skipped.
    command, gain_command : str
        The commands that produced the build and the gain, recorded in the manifest.
    progress : bool
        Print a line to stderr before the check.

    Returns
    -------
    GeneratedCode
        ``check`` the check's result (None when skipped); a failed check is returned too,
        for inspection: ``code.check["ok"]`` says which.

    Raises
    ------
    ParameterError, ModelError, SelectionError
        A bad input, before anything is built.
    """
    options = CodegenOptions.for_model(model) if options is None else options
    if not isinstance(options, CodegenOptions):
        raise ParameterError(received("options", options, "a CodegenOptions"))
    options = options.resolve(model)
    code = generate(model, gain, options, command=command, gain_command=gain_command)
    if isinstance(checks, bool) or not isinstance(checks, int | np.integer) or checks < 0:
        raise ParameterError(received("checks", checks, "an integer >= 0 (0: no check)"))
    if checks == 0:
        return record_check(code, None, "not requested")
    if shutil.which(cc) is None:
        return record_check(code, None, f"no C compiler ({cc})")
    if progress:
        print(f"codegen: strict {options.real} build, {int(checks)} inputs per function ...",
              file=sys.stderr, flush=True)
    return record_check(code, check_c(code, model, checks=int(checks), cc=cc))
