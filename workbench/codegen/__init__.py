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

from .emit import *  # noqa: F401,F403  (the move; the next commit names the public API)
from .functions import *  # noqa: F401,F403
from .options import *  # noqa: F401,F403
from .rolled import *  # noqa: F401,F403
from .verify import *  # noqa: F401,F403
