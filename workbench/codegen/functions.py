"""The guarded CasADi functions of the embedded loop: observer step, preprocess, actuate."""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..errors import ModelError, ParameterError, received
from .options import CodegenOptions

__all__ = [
    "BIG", "STATUS_BITS", "TINY", "actuation_function", "actuator_commands", "all_of",
    "any_of", "clamp", "clamp_box", "finite", "observer_step_function",
    "preprocess_function", "renamed",
]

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


# --------------------------------------------------------------------------- functions
def finite(v):
    """1 where |v| <= BIG (false for NaN and inf), elementwise."""
    return ca.fabs(v) <= BIG


def all_of(c):
    """Logical AND of the entries of the CasADi column ``c`` (one SX expression)."""
    out = c[0]
    for i in range(1, c.numel()):
        out = ca.logic_and(out, c[i])
    return out


def any_of(c):
    """Logical OR of the entries of the CasADi column ``c`` (one SX expression)."""
    out = c[0]
    for i in range(1, c.numel()):
        out = ca.logic_or(out, c[i])
    return out


def clamp(v, lo, hi):
    """``v`` clamped to [lo, hi] elementwise."""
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
    x_ok = all_of(finite(xh))
    x0 = ca.if_else(x_ok, clamp(xh, lo, hi), centre)
    in_clamped = ca.logic_and(x_ok, any_of(ca.logic_or(xh < lo, xh > hi)))
    in_ok = all_of(finite(ca.vertcat(xb, u, th)))

    mask = ca.logic_and(valid > 0.5, finite(y))
    y0 = ca.if_else(mask, y, 0)
    dt_ok = ca.logic_and(dt >= TINY, dt <= options.dt_max_s)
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
    step_ok = all_of(finite(x1))
    taken = ca.logic_and(ca.logic_and(step_ok, in_ok), dt_ok)
    x2 = ca.if_else(taken, x1, x0)
    x_next = clamp(x2, lo, hi)
    clamped = ca.logic_or(in_clamped, any_of(ca.logic_or(x2 < lo, x2 > hi)))
    yh = model.h(x0, u, th)
    y_hat = ca.if_else(finite(yh), yh, 0)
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
    field_ = counts * options.sensors.lsb_T - b_earth - b_act
    in_range = ca.logic_and(ca.fabs(counts) < sat, finite(counts))
    fin = ca.logic_and(finite(field_), ca.logic_and(finite(b_act), finite(b_earth)))
    ok = ca.logic_and(in_range, fin)
    y = ca.if_else(ok, field_, 0)
    valid = ca.if_else(ok, 1, 0)
    status = (bits["SATURATED"] * any_of(ca.logic_not(in_range))
              + bits["NONFINITE"] * any_of(ca.logic_not(fin)))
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
    u_ok = all_of(finite(u_raw))
    u = ca.if_else(u_ok, u_raw, 0)
    law = options.coil_law
    if law is None and model.actuation is not None:
        c_raw = model.actuation(u, th)
        c_fin = all_of(finite(c_raw))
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
        mag_ok = all_of(ca.logic_and(ca.vertcat(Ma, Ra, m_norm) >= TINY,
                                   ca.vertcat(Ma, Ra, m_norm) <= BIG))
        rate_ok = ca.fabs(rate) <= options.rate_max_rad_s     # false for NaN and +-inf
        m_ok = m_norm > 0
        m_safe = ca.if_else(m_ok, m_norm, 1)
        # eq. (19): I = B^-1 (2 M_a R_a^2 |Omega|^2 / (5 |m_a|)) m_hat_d, m_hat_d = m_a/|m_a|
        b_c = 2 * Ma * Ra**2 * rate**2 / (5 * m_safe) * (m_a / m_safe)
        det = ca.det(B)
        B_ok = ca.logic_and(all_of(finite(ca.vec(B))), ca.fabs(det) > 1e-12 * ca.fmax(
            ca.mmax(ca.fabs(ca.vec(B))) ** 3, 1e-30))
        det_safe = ca.if_else(B_ok, det, 1)
        adj = _adjugate3(B)
        I_raw = adj @ b_c / det_safe
        inputs_ok = ca.logic_and(ca.logic_and(u_ok, m_ok), ca.logic_and(rate_ok, mag_ok))
        I_fin = all_of(finite(I_raw))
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


def renamed(fn: ca.Function, name: str) -> ca.Function:
    """``fn`` under its C name, with common subexpressions merged (~25 % fewer operations
    for the observer step: the gain and the model share subexpressions of ū and θ)."""
    args = fn.sx_in() if fn.is_a("SXFunction") else fn.mx_in()
    return ca.Function(name, args, fn.call(args), fn.name_in(), fn.name_out(), {"cse": True})
