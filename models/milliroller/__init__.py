"""The magnetic milli-roller of Micheal et al., RA-L 2022, stated once for every backend.

Frame: origin at the actuator magnet's centre, z toward the roller; the roller's
centre moves in the plane z = z_r on a surface with unit normal N = +z (pointing
from the surface into the fluid). State x = (p_x, p_y) in m. Inputs u = (m_a, Ω̂, |Ω|):
the actuator dipole (A·m²), the unit rotation axis of the actuator magnet and its
rotation rate (rad/s).
Output y: the roller's field at each Hall sensor, eq. (16), sensor-major
(B_s0_x, B_s0_y, B_s0_z, B_s1_x, ...), sensor index = row·cols + col, col along +x,
row along +y. Every deviation from the printed equations is in ``docs/model.md``.
"""

from pathlib import Path

import numpy as np

from workbench.definition import (
    ExtraSpec,
    Hardware,
    ModelDefinition,
    ParameterSpec,
    SensorFacts,
    Signal,
)
from workbench.errors import ParameterError, received
from workbench.magnetics import (
    ACTUATOR_INPUTS,
    SENSOR_ARRAY,
    check_actuator_inputs,
    check_sensors_outside_magnet,
    dipole_field,
    field_rotation_rate,
    rotating_actuator_input,
    sensor_array_outputs,
    sensor_grid,
)

HERE = Path(__file__).parent

STATES = (
    Signal("p_x", "m", "roller centre, x"),
    Signal("p_y", "m", "roller centre, y"),
)

INPUTS = (*ACTUATOR_INPUTS,
          Signal("Omega", "rad/s", "actuator rotation rate |Omega| (eq. (19); drives the rolling)"))

#: Operating range of the rotation rate, rad/s: the paper's "frequency range of 0-5 Hz"
#: from 1.3 Hz, where the roller follows its heading everywhere (on average over a turn, at
#: every position and heading: below ~1.25 Hz the magnetic force's pull toward the axis
#: turns it back near the corners; docs/model.md).
RATE_RANGE = (2 * float(np.pi) * 1.3, 2 * float(np.pi) * 5.0)

#: Newton steps of the friction solve (:func:`contact_friction`): from its lower bound the
#: iteration climbs monotonically to the root; 6 steps leave a relative error < 1e-12 in
#: the friction's magnitude wherever v_eps >= EPS_F_MIN v_mu, i.e. for every accepted
#: eps_f (docs/model.md, eq. (6); tests/test_model.py::test_friction_newton_converges_...).
FRICTION_NEWTON_STEPS = 6
EPS_F_MIN = 0.015

# Upper bounds: generous physical limits (densities below osmium's 22.6 t/m^3, lengths
# within 10 m, viscosities within 1e4 Pa*s), so that a typo such as --set eta=1e300 is
# refused naming the key before any stage runs.
PARAMETERS = (
    ParameterSpec("R", "m", "roller radius", gt=0, le=0.05, source="paper: 5 mm diameter"),
    ParameterSpec("m_r", "A*m^2", "roller dipole magnitude |m|", gt=0, le=1e3,
                  source="paper: 0.07"),
    ParameterSpec("m_a", "A*m^2", "actuator dipole magnitude |m_a| (feed-forward, eq. (19))",
                  gt=0, le=1e5, source="paper: 28.6"),
    ParameterSpec("R_a", "m", "actuator magnet radius", gt=0, le=1, source="paper: 38 mm diameter"),
    ParameterSpec("M_a", "kg", "actuator magnet mass (eq. (19))", gt=0, le=1e4,
                  source="chosen: N40 density 7500 kg/m^3 x sphere volume"),
    ParameterSpec("eta", "Pa*s", "fluid viscosity", gt=0, le=1e4,
                  source="paper: 1 Pa.s silicone oil"),
    ParameterSpec("delta", "m", "liquid film height between roller and surface", gt=0, le=0.01,
                  source="chosen: 25 um = 0.01 R, see docs/model.md"),
    ParameterSpec("mu_f", "1", "dynamic friction coefficient", ge=0, le=1,
                  source="chosen: 0.01, a lubricated contact; at most 1 (a sliding contact "
                         "of a magnet on a polymer or glass floor)"),
    ParameterSpec("rho_r", "kg/m^3", "roller density", gt=0, le=25e3,
                  source="chosen: sintered NdFeB"),
    ParameterSpec("rho_f", "kg/m^3", "fluid density", ge=0, le=25e3,
                  source="chosen: PDMS oil of 1 Pa.s (~1000 cSt)"),
    ParameterSpec("g", "m/s^2", "gravitational acceleration", gt=0, le=100, source="standard"),
    ParameterSpec("eps_so", "1", "smoothing width of the step-out transition (slip factor)",
                  gt=0, le=0.1, source="chosen: 0.01, see docs/model.md"),
    ParameterSpec("z_r", "m", "height of the roller centre above the magnet centre", gt=0, le=10,
                  source="paper: sensors 120 mm above magnet, 30 mm below roller"),
    ParameterSpec("z_s", "m", "height of the sensor plane above the magnet centre", gt=0, le=10,
                  source="paper: 12 cm"),
    ParameterSpec("pitch_x", "m", "sensor centre-to-centre distance along x", gt=0, le=1,
                  source="paper: 7 mm"),
    ParameterSpec("pitch_y", "m", "sensor centre-to-centre distance along y", gt=0, le=1,
                  source="paper: 14 mm"),
    ParameterSpec("eps_f", "1", "slip speed of the regularised Coulomb friction (6), v_eps, as "
                  "a fraction of v_mu = mu_f W/(6 pi eta R |f_t|)", ge=EPS_F_MIN, le=1,
                  source="chosen: 0.04 (v_eps = 10 um/s), see docs/model.md; >= 0.015 for the "
                         "friction solve's Newton steps"),
    ParameterSpec("mu0", "T*m/A", "vacuum permeability", gt=0, le=1e-5, source="CODATA 2022"),
)

STRUCTURE = SENSOR_ARRAY

# Largest film height at which the near-wall couplings (5), (10) keep their physical
# sign: f_r > 0 and T_t > 0 need ln(δ/R) < -1.894, i.e. δ/R < 0.150.
DELTA_OVER_R_MAX = 0.15


def contact_friction(ops, sigma0, e, v_mu, w_b, mu_W, v_eps, steps=FRICTION_NEWTON_STEPS):
    """Regularised Coulomb friction (6) on a contact whose slip responds linearly to it.

    The contact's slip is σ = σ0 + M F_c with M = (v_mu I + w_b e eᵀ)/(μW), symmetric
    positive definite (the balances (2), (7) solved for a contact force, docs/model.md),
    and the law is F_c = −μW σ/√(|σ|² + v_eps²). With r = √(|σ|² + v_eps²) that is
    F_c = −μW (r I + P)⁻¹ σ0, P = v_mu I + w_b e eᵀ, and r the root of
    g(r) = r/√(|r (rI + P)⁻¹ σ0|² + v_eps²) − 1, concave and increasing in r; Newton's
    method from a lower bound of the root climbs to it monotonically.

    Parameters
    ----------
    sigma0 : column of 2, m/s
        Slip without friction.
    e : column of 2
        The rank-one direction of the mobility (not unit).
    v_mu, w_b : scalars, m/s
        μW times the isotropic and the rank-one mobility.
    mu_W : scalar, N
        Coulomb force μ_f W.
    v_eps : scalar, m/s
        Regularisation speed (> 0).

    Returns
    -------
    F_c : column of 2, N
        The friction force; F_c · σ ≤ 0 for every r > 0.
    r : scalar, m/s
        √(|σ|² + v_eps²) at the last step.
    """
    ee, es, ss = ops.dot(e, e), ops.dot(e, sigma0), ops.dot(sigma0, sigma0)

    def inverse(r, x, ex):
        """(r I + P)⁻¹ x by Sherman-Morrison, ex = e · x."""
        d1 = r + v_mu
        return (x - (w_b * ex / (d1 + w_b * ee)) * e) / d1, d1 + w_b * ee

    # Start: P's Rayleigh quotient w_e at σ0 (Jensen: |(rI + P)⁻¹σ0| >= |σ0|/(r + w_e)) and
    # a + b <= √2 √(a² + b²) make r0, the root of |σ0|/(w_e + r) + v_eps/r = √2, a lower
    # bound of the root. tau keeps |σ0| differentiable at σ0 = 0 (it may lift r0 by
    # < 1e-3 v_eps; from just above the root a step of the concave g lands below it).
    tau = (1e-3 * v_eps) ** 2
    w_e = v_mu + w_b * (es * es + tau * ee) / (ss + tau)
    s2 = float(np.sqrt(2.0))
    bq = s2 * w_e - ops.sqrt(ss + tau) - v_eps
    d = ops.define            # names every iterate: the display backend prints no sharing
    r = d("r_0", (ops.sqrt(bq * bq + 4 * s2 * v_eps * w_e) - bq) / (2 * s2), "(6)",
          "friction solve: lower bound of the regularised slip speed")
    for i in range(steps):
        q, d2 = inverse(r, sigma0, es)
        eq, qq = ops.dot(e, q), ops.dot(q, q)
        t = (qq - w_b * eq * eq / d2) / (r + v_mu)          # qᵀ (rI + P)⁻¹ q
        S2 = r * r * qq + v_eps**2                          # |σ|² + v_eps², σ = r q
        S = ops.sqrt(S2)
        r = d(f"r_{i + 1}", r + S2 * (S - r) / (v_eps**2 + r * r * r * t), "(6)",
              f"friction solve: Newton step {i + 1} on g(r) = r/S(r) - 1")
    q, _ = inverse(r, sigma0, es)
    return -mu_W * q, r


def outputs(structure):
    return sensor_array_outputs(structure, "roller field")


def equations(ops, x, u, th, structure):
    """State eqs. (1)-(10) and (16) against ``ops``; solve (2), (7) for the velocity."""
    d = ops.define
    pi = ops.pi
    N = ops.vec(0, 0, 1)
    R = th["R"]

    def dipole(r, m):
        return dipole_field(ops, r, m, th["mu0"])

    m_a = ops.rows(u, 0, 3)
    Omega_hat = ops.rows(u, 3, 6)
    p = d("p", ops.vec(x[0], x[1], th["z_r"]), "", "roller centre in the actuator frame")

    # Field and magnetic force, eqs. (1), (3) with the roller dipole aligned with B.
    B = d("B", dipole(p, m_a), "(1)", "actuator field at the roller")
    B_norm = d("|B|", ops.norm(B), "(1)", "field magnitude")
    m = d("m", th["m_r"] * B / B_norm, "(3)", "roller dipole, aligned with B")
    F_m = d("F_m", ops.jacobian(B, p) @ m, "(3)", "magnetic force (m.grad)B")
    F_m_plane = F_m - N * ops.dot(N, F_m)

    # Near-wall coefficients, eqs. (5) and (10).
    ln_dr = ops.log(th["delta"] / R)
    f_t = d("f_t", 8 / 15 * ln_dr - 0.9588, "(5)", "near-wall translational force")
    f_r = d("f_r", -2 / 15 * ln_dr - 0.2526, "(5)", "near-wall rotational force")
    T_t = d("T_t", -1 / 10 * ln_dr - 0.189, "(10)", "near-wall translational torque")
    T_r = d("T_r", 2 / 5 * ln_dr - 0.3817, "(10)", "near-wall rotational torque")

    # Synchronous rolling (deviation from (8), docs/model.md "Rolling that obeys its field"):
    # the roller's dipole follows B, so below step-out the roller turns with the field
    # direction, ω = s ω_B + c B̂, where ω_B = B × Ḃ / |B|² is the rotation rate of B̂ at p
    # (Ḃ = B(p, |Ω| Ω̂ × m_a)), c the free spin about B̂ and s ≤ 1 the slip factor. The
    # magnetic torque m × B ⊥ B is what the balances (2), (7) require:
    #   force (2):  c_f f_t v + c_f f_r R (ω × N)_xy = -F_xy
    #   torque (7): c_t T_t N × v + c_t T_r R ω + T_m = -T_c,   T_m · B̂ = 0,
    # solved in closed form: v is affine in c, and the B̂ row fixes c.
    cf = 6 * pi * th["eta"] * R
    ct = 8 * pi * th["eta"] * R**2
    B_hat = B / B_norm
    omega_B = d("omega_B", field_rotation_rate(ops, p, m_a, u[6] * Omega_hat, th["mu0"]),
                "(1)", "rotation rate of the field direction at the roller")

    def planar(a):
        return ops.vec(a[0], a[1], 0)

    e3 = planar(ops.cross(B_hat, N))           # (B̂ × N): where the free spin c rolls
    c_den = ct * R * (T_r - T_t * f_r * ops.dot(e3, e3) / f_t)   # < 0 for δ < 0.15 R

    def rolling(spin, F_c):
        """(v, ω, T_m, slip) for ω = spin·ω_B + c B̂ and an in-plane contact force F_c
        (column of 3) from the balances (2), (7); the slip v + ω × (−R N) is the velocity
        of the roller's contact point over the surface."""
        T_c = ops.cross(-R * N, F_c)
        F = F_m_plane + F_c
        v0 = -(F + cf * f_r * R * planar(ops.cross(spin * omega_B, N))) / (cf * f_t)
        v_c = -(f_r * R / f_t) * e3
        c = -(ops.dot(T_c, B_hat) + ct * T_t * ops.dot(ops.cross(N, v0), B_hat)) / c_den
        v = v0 + c * v_c
        omega = spin * omega_B + c * B_hat
        T_m = -T_c - ct * T_t * ops.cross(N, v) - ct * T_r * R * omega
        return v, omega, T_m, v - R * planar(ops.cross(omega, N))

    # Step-out: the torque of full synchronism against the largest, m_r |B| (k = 1). The
    # lag ψ of the overdamped roller obeys ψ' = ω_s - ω_c sin ψ: locked (sin ψ = k) for
    # k ≤ 1, else a mean spin ω_s (1 - sqrt(1 - 1/k²)) (slip). s is that law smoothed
    # over a width eps_so of d = 1 - 1/k² (stable form, s < 1 everywhere, C^∞):
    #   s = 1 - sqrt(d⁺),  d⁺ = ε² a / (2 (sqrt((a - b)² + ε² a²) + b - a)),
    #   a = |T_m(s=1)|², b = (m_r |B|)².
    # T_m(s=1) without the friction: its moment and drag change k_sync by < 0.002 (measured,
    # docs/model.md), inside the smoothing, and a second friction solve would double its cost.
    zero = ops.vec(0, 0, 0)
    T_sync = rolling(1, zero)[2]
    a = ops.dot(T_sync, T_sync) + (1e-6 * th["m_r"] * B_norm) ** 2
    b = (th["m_r"] * B_norm) ** 2
    k_sync = d("k_sync", ops.sqrt(a / b), "(8)",
               "torque factor of full synchronism, > 1 past step-out")
    eps = th["eps_so"]
    d_pos = eps**2 * a / (2 * (ops.sqrt((a - b) ** 2 + eps**2 * a**2) + b - a))
    slip = d("s", 1 - ops.sqrt(d_pos), "(8)", "slip factor: 1 synchronous, < 1 past step-out")

    # Contact force (6) as a regularised Coulomb law on the contact's slip σ (deviation,
    # docs/model.md "Friction on the contact's slip"): F_c = -μ_f W σ/√(|σ|² + v_eps²), so
    # F_c · σ ≤ 0. For a given spin the slip is affine in F_c, σ = σ0 + M F_c with
    # M = a I + b e eᵀ (a = -1/(c_f f_t), b = -R² g_1 g_2/c_den, g_1 = 1 + f_r/f_t,
    # g_2 = 1 + 4 T_t/(3 f_t); e = (B̂ × N)_xy), and the law reduces to one scalar
    # equation, solved by a fixed number of monotone Newton steps (contact_friction).
    V = 4 / 3 * pi * R**3
    W = d("W", (th["rho_r"] - th["rho_f"]) * V * th["g"], "(6)", "weight minus buoyancy")
    mu_W = th["mu_f"] * W
    e2 = ops.rows(e3, 0, 2)
    mob_a = -1 / (cf * f_t)
    mob_b = -(R * R) * (1 + f_r / f_t) * (1 + 4 * T_t / (3 * f_t)) / c_den
    slip0 = d("sigma_0", ops.rows(rolling(slip, zero)[3], 0, 2), "(6)",
              "slip of the contact point without friction")
    v_mu = d("v_mu", mu_W * mob_a, "(6)", "mu_f W times the isotropic slip mobility")
    w_b = d("w_b", mu_W * mob_b, "(6)", "mu_f W times the slip mobility along (B x N)_xy")
    # v_eps = eps_f v_mu (+ 1e-15 m/s: the solve stays finite at mu_f = 0, where F_c = 0)
    v_eps = d("v_eps", th["eps_f"] * v_mu + 1e-15, "(6)", "slip speed of the regularisation")
    F_c2, _ = contact_friction(ops, slip0, e2, v_mu, w_b, mu_W, v_eps)
    v, omega, T_m, sigma = rolling(slip, ops.vec(F_c2[0], F_c2[1], 0))
    F_c = d("F_c", F_c2, "(6)", "contact friction, regularised Coulomb on the slip")
    sigma = d("sigma", sigma, "(6)", "slip of the contact point over the surface")
    omega = d("omega", omega, "(7)", "roller angular velocity")
    T_m = d("T_m", T_m, "(8)", "magnetic torque the balances require")
    k = d("k", ops.norm(T_m) / (th["m_r"] * B_norm), "(8)", "torque factor |T_m|/(m_r|B|)")
    xdot = d("xdot", ops.rows(v, 0, 2), "(12)", "roller velocity")

    # The lag of m behind B that the torque implies (sin ψ = k, m × B = T_m): a plant-side
    # modelling error (simulate --plant-output y_lag); the observer keeps m ∥ B, eq. (16).
    # cos ψ = sqrt((1 - k²)⁺), the positive part smoothed over 1e-9 (k may pass 1 by ~eps_so
    # past step-out; no max(): sympy would try to decide the sign of the whole expression)
    one_k2 = 1 - k * k
    m_lag = th["m_r"] * (ops.sqrt((one_k2 + ops.sqrt(one_k2 * one_k2 + 1e-18)) / 2) * B_hat
                         - ops.cross(T_m, B_hat) / (th["m_r"] * B_norm))

    rows, cols = structure["sensor_rows"], structure["sensor_cols"]
    grid = sensor_grid(th["pitch_x"], th["pitch_y"], th["z_s"], rows, cols)
    y, y_lag, b_act, p_s = [], [], [], []
    for i, (sx, sy, sz) in enumerate(grid):
        ps = ops.vec(sx, sy, sz)
        # Only sensor 0 is recorded for display; it stands for every sensor.
        di = d if i == 0 else (lambda name, e, *a, **k: e)
        y.append(di("B_r_s0", dipole(p - ps, m), "(16)", "roller field at sensor 0 (output)"))
        y_lag.append(dipole(p - ps, m_lag))
        b_act.append(di("B_a_s0", dipole(ps, m_a), "(1)", "actuator field at sensor 0"))
        p_s.append(ps)
    return {
        "xdot": xdot,
        "y": ops.stack(y),
        "y_lag": ops.stack(y_lag),
        "omega": omega,
        "k": k,
        "k_sync": k_sync,
        "slip": ops.rows(sigma, 0, 2),
        "F_c": F_c,
        "b_act": ops.stack(b_act),
        "sensor_positions": ops.stack(p_s),
    }


def feedforward(ops, x, r, th):
    """Open-loop input u = U(x̄, r) of eq. (13) and Sec. II-E, r = (heading ψ, phase φ,
    rate |Ω|): the actuator dipole and axis below, and the rotation rate as commanded.

    To roll along the in-plane heading d̂ = (cos ψ, sin ψ, 0) the roller must rotate
    about ω̂ = N × d̂ (then v ∥ ω̂ × N = d̂); the actuator rotates about
    Ω̂ = H ω̂ / |H ω̂| and its dipole is m_a = |m_a| exp(φ S(Ω̂)) m̂_o, with
    m̂_o the unit projection of N on the plane normal to Ω̂ (never degenerate: for an
    in-plane ω̂, H ω̂ always has an in-plane part).
    """
    N = ops.vec(0, 0, 1)
    p = ops.vec(x[0], x[1], th["z_r"])
    omega_hat = ops.cross(N, ops.vec(ops.cos(r[0]), ops.sin(r[0]), 0))
    return ops.vec(rotating_actuator_input(ops, p, omega_hat, r[1], th["m_a"], N), r[2])


def check(v, structure):
    """Constraints across several parameters (one clear error per violation)."""
    if not v["delta"] < DELTA_OVER_R_MAX * v["R"]:
        raise ParameterError(received(
            "parameters.delta", v["delta"],
            f"0 < delta < {DELTA_OVER_R_MAX} R = {DELTA_OVER_R_MAX * v['R']:.3g} m: the "
            "near-wall coefficients (5), (10) hold only for a thin film (delta << R)"))
    if not v["rho_f"] < v["rho_r"]:
        raise ParameterError(received(
            "parameters.rho_f", v["rho_f"],
            f"a fluid density below the roller's (rho_r = {v['rho_r']:g} kg/m^3), "
            "so that the roller rests on the surface"))
    if not v["z_r"] > v["R_a"] + v["R"]:
        raise ParameterError(received(
            "parameters.z_r", v["z_r"], f"> R_a + R = {v['R_a'] + v['R']:.4g} m "
            "(the roller above the actuator magnet)"))
    if not abs(v["z_s"] - v["z_r"]) > v["R"]:
        raise ParameterError(received(
            "parameters.z_s", v["z_s"],
            f"a sensor plane at least R = {v['R']:g} m away from the roller's plane "
            f"z_r = {v['z_r']:g} m (else the roller runs into the sensors)"))
    grid = np.array(sensor_grid(v["pitch_x"], v["pitch_y"], v["z_s"],
                                structure["sensor_rows"], structure["sensor_cols"]))
    check_sensors_outside_magnet(grid, v["R_a"], value=v["z_s"])


def definition() -> ModelDefinition:
    return ModelDefinition(
        name="milliroller",
        description="5 mm magnetic milli-roller on a surface in silicone oil, driven by a "
                    "rotating 38 mm permanent magnet, sensed by a 4x4 array of 3-axis Hall "
                    "sensors (Micheal et al., RA-L 2022)",
        states=STATES,
        inputs=INPUTS,
        parameters=PARAMETERS,
        structure=STRUCTURE,
        outputs=outputs,
        equations=equations,
        params_file=HERE / "params.toml",
        check=check,
        check_inputs=check_actuator_inputs,
        sensor=SensorFacts(quantum_T=0.16e-6, range_T=5e-3, sensing_rate_hz=940.0,
                           actuation_rate_hz=2000.0),  # the paper's MLX90393 array and loop
        hardware=Hardware(actuator_field="b_act", dipole_inputs=(0, 1, 2), magnet_mass="M_a",
                          magnet_radius="R_a"),
        extras=(ExtraSpec("b_act", "b_act", "T",
                          "actuator field at every sensor (the pre-calculated map, eq. (1))"),
                ExtraSpec("omega", "omega", "rad/s", "roller angular velocity", state=True),
                ExtraSpec("k", "k", "1", "torque factor |T_m|/(m_r|B|), 1 at step-out",
                          state=True),
                ExtraSpec("k_sync", "k_sync", "1", "torque factor of full synchronism "
                          "|T_m(s = 1)|/(m_r|B|): the roller steps out where it exceeds 1",
                          state=True),
                ExtraSpec("slip", "slip", "m/s", "velocity of the roller's contact point "
                          "over the surface (in plane)", state=True),
                ExtraSpec("F_c", "F_c", "N", "contact friction force (6), regularised "
                          "Coulomb on the slip (in plane)", state=True),
                ExtraSpec("y_lag", "y", "T", "the outputs with the roller's dipole lagging "
                          "B by the angle its torque implies (sin psi = k): a plant-side "
                          "modelling error", state=True)),
        feedforward=feedforward,
        scenario=(Signal("heading", "rad", "rolling direction, from +x toward +y",
                         role="heading"),
                  Signal("phase", "rad", "actuator rotation angle exp(phase S(Omega_hat))",
                         role="phase"),
                  Signal("rate", "rad/s", "actuator rotation rate |Omega| = 2 pi f",
                         role="rate", range=RATE_RANGE)),
        uncertain=("eta", "R", "m_r", "m_a"),
        deviations="docs/model.md",
    )
