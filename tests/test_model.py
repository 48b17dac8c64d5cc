"""Foundation: the milli-roller model against independent references and physics pins.

References: Magpylib (field of a dipole and of a uniformly magnetised sphere), sympy
(symbolic differentiation of the same equations), central finite differences, and an
independent numpy implementation of the closed-form velocity of docs/model.md.
"""

import math

import casadi as ca
import magpylib as mp
import numpy as np
import pytest
import scipy.optimize
from hypothesis import given, settings
from hypothesis import strategies as st
from workbench_models.milliroller import (
    EPS_F_MIN,
    FRICTION_NEWTON_STEPS,
    contact_friction,
)

import workbench as wb
from workbench.symbolic import CasadiOps

MU0 = 1.25663706127e-6


@pytest.fixture(scope="module")
def model():
    return wb.load_model("milliroller")


def ev(fn, *args):
    return np.array(fn(*args)).ravel()


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def random_input(rng, m_a=28.6):
    """A random actuator dipole, unit axis and rotation rate (0.2-5 Hz, rad/s)."""
    return np.concatenate([m_a * unit(rng.normal(size=3)), unit(rng.normal(size=3)),
                           [2 * np.pi * rng.uniform(0.2, 5.0)]])


RATE = 2 * np.pi * 2.0   # rad/s, the simulation's default 2 Hz


def r_(heading, phase, rate=RATE):
    """Scenario coordinates (heading, phase, rate) of the milli-roller's U."""
    return [heading, phase, rate]


# ----------------------------------------------------------------- Magpylib oracle, eqs (1), (16)
@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_actuator_field_matches_magpylib_dipole_and_sphere(model, seed):
    rng = np.random.default_rng(seed)
    # Random sensor geometry (moves every sensor) and a random actuator dipole.
    th = model.theta_vector(z_s=rng.uniform(0.05, 0.13), pitch_x=rng.uniform(2e-3, 0.03),
                            pitch_y=rng.uniform(2e-3, 0.03))
    u = random_input(rng)
    ps = model.sensor_positions_at(th)
    ours = ev(model.extras["b_act"], u, th).reshape(-1, 3)
    dip = mp.misc.Dipole(position=(0, 0, 0), moment=u[:3]).getB(ps)
    R_a = th[model.parameter_index("R_a")]
    volume = 4 / 3 * math.pi * R_a**3
    sphere = mp.magnet.Sphere(position=(0, 0, 0), diameter=2 * R_a,
                              polarization=MU0 * u[:3] / volume).getB(ps)
    np.testing.assert_allclose(ours, dip, rtol=1e-9, atol=0)
    np.testing.assert_allclose(ours, sphere, rtol=1e-9, atol=0)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_roller_field_matches_magpylib(model, seed):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.025, 0.025, size=2)
    u = random_input(rng)
    th = model.theta_nominal
    p = np.array([x[0], x[1], th[model.parameter_index("z_r")]])
    B = mp.misc.Dipole(position=(0, 0, 0), moment=u[:3]).getB(p)
    m_r = th[model.parameter_index("m_r")]
    roller = mp.misc.Dipole(position=p, moment=m_r * B / np.linalg.norm(B))
    ref = roller.getB(model.sensor_positions).ravel()
    np.testing.assert_allclose(ev(model.h, x, u, th), ref, rtol=1e-9, atol=0)
    # and the same roller as a uniformly magnetised 5 mm sphere
    R = th[model.parameter_index("R")]
    pol = MU0 * m_r * B / np.linalg.norm(B) / (4 / 3 * math.pi * R**3)
    sphere = mp.magnet.Sphere(position=p, diameter=2 * R, polarization=pol)
    np.testing.assert_allclose(ev(model.h, x, u, th), sphere.getB(model.sensor_positions).ravel(),
                               rtol=1e-9, atol=0)


# ----------------------------------------------------------------- the paper's own figures
def test_actuator_field_about_1p5_mT_at_15_cm_over_a_rotation(model):
    """Sec. IV-A: 'an average field of 1.5 mT at distance of 15 cm'."""
    th = model.theta_nominal
    x = np.zeros(2)  # roller centre plane z_r = 15 cm, on the axis
    phases = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    # Roll along +x at the centre: the dipole turns in the x-z plane.
    u = [ev(model.U, x, r_(0.0, ph), th) for ph in phases]
    B = np.array([mp.misc.Dipole(position=(0, 0, 0), moment=ui[:3]).getB([0, 0, 0.15])
                  for ui in u])
    mean = np.linalg.norm(B, axis=1).mean()
    # The dipole model gives 1.31 mT (|B| between 0.85 and 1.70 mT): "about 1.5 mT".
    assert 1.2e-3 < mean < 1.8e-3


def test_field_magnitudes_at_the_sensors(model):
    th = model.theta_nominal
    rng = np.random.default_rng(1)
    act, rol = [], []
    for _ in range(200):
        x = rng.uniform(-0.025, 0.025, 2)
        u = ev(model.U, x, r_(*rng.uniform(0, 2 * np.pi, 2)), th)
        act.append(np.abs(ev(model.extras["b_act"], u, th)).max())
        rol.append(np.linalg.norm(ev(model.h, x, u, th).reshape(-1, 3), axis=1).max())
    # Sec. IV-B: "the maximum actuating field measured by the sensors is 2 mT"; the
    # dipole model at 12 cm spans 1.7 (equator) to 3.3 mT (axis): order 2 mT, within the
    # sensors' +-5 mT range.
    assert 1e-3 < np.median(act) < 5e-3 and max(act) < 5e-3
    # The roller, 30 mm above the sensors: a few hundred uT.
    assert 100e-6 < np.median(rol) < 600e-6


# ----------------------------------------------------------------- physics pins
def speed(model, x, u, th=None):
    return ev(model.f, x, u, model.theta_nominal if th is None else th)


def test_rolling_about_plus_y_moves_along_plus_x(model):
    th = model.theta_nominal
    for ph in np.linspace(0, 2 * np.pi, 12, endpoint=False):
        u = ev(model.U, [0, 0], r_(0.0, ph), th)
        # at the centre the feed-forward rolls the roller about +y
        np.testing.assert_allclose(u[3:6], [0, -1, 0], atol=1e-12)
        assert u[6] == RATE
        v = speed(model, [0, 0], u)
        assert v[0] > 0 and abs(v[1]) < 1e-9 * abs(v[0])


def test_field_at_rest_and_no_friction_move_the_roller_along_the_force(model):
    """With the field at rest (|Ω| = 0) and no friction only F_m drives the roller: v is
    parallel to it, up to the small drag coupling of the free spin about B̂ (< 0.5°)."""
    th = model.theta_vector(mu_f=0.0)
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = rng.uniform(-0.025, 0.025, 2)
        u = random_input(rng)
        u[6] = 0.0
        p = np.array([*x, 0.15])
        # independent force: |m| grad |B| by central differences of Magpylib's field
        dip = mp.misc.Dipole(position=(0, 0, 0), moment=u[:3])
        def Bn(q, dip=dip):
            return np.linalg.norm(dip.getB(q))
        h = 1e-6
        grad = np.array([(Bn(p + h * e) - Bn(p - h * e)) / (2 * h) for e in np.eye(3)])
        F = 0.07 * grad[:2]
        v = speed(model, x, u, th)
        cosang = v @ F / np.linalg.norm(v) / np.linalg.norm(F)
        assert cosang > math.cos(math.radians(0.5))


@settings(max_examples=25, deadline=None)
@given(phi=st.floats(0, 2 * np.pi), seed=st.integers(0, 2**32 - 1))
def test_velocity_field_equivariant_under_rotation_about_z(model, phi, seed):
    rng = np.random.default_rng(seed)
    c, s = math.cos(phi), math.sin(phi)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    x = rng.uniform(-0.02, 0.02, 2)
    u = random_input(rng)
    v = speed(model, x, u)
    xr = (Rz @ [*x, 0])[:2]
    ur = np.concatenate([Rz @ u[:3], Rz @ u[3:6], u[6:]])
    np.testing.assert_allclose(speed(model, xr, ur), (Rz @ [*v, 0])[:2],
                               rtol=1e-9, atol=1e-9 * np.linalg.norm(v))


def test_viscosity_scales_the_drift_and_the_torque_not_the_rolling(model):
    """Below step-out the spin is the field's, so the rolling velocity (v - v at |Ω| = 0)
    does not depend on η, while the drift the forces cause (v at |Ω| = 0) scales as 1/η
    and the torque the rolling needs (k) as η. Without friction: its regularised law has a
    speed of its own (v_eps), so the velocity it causes does not scale exactly as 1/η."""
    rng = np.random.default_rng(4)
    th1, th3 = model.theta_vector(eta=1.0, mu_f=0.0), model.theta_vector(eta=3.0, mu_f=0.0)
    for _ in range(10):
        x, u = rng.uniform(-0.025, 0.025, 2), random_input(rng)
        u[6] = 2 * np.pi * rng.uniform(0.2, 1.5)        # step-out > 5 Hz at eta = 1 ...
        u0 = u.copy()
        u0[6] = 0.0
        drift1, drift3 = speed(model, x, u0, th1), speed(model, x, u0, th3)
        np.testing.assert_allclose(drift3, drift1 / 3, rtol=0,
                                   atol=1e-10 * np.linalg.norm(drift1))
        roll1, roll3 = speed(model, x, u, th1) - drift1, speed(model, x, u, th3) - drift3
        # equal up to the slip factor's smoothing (1 - s ~ eps_so k / 2: 0.1 % at k < 0.4)
        np.testing.assert_allclose(roll3, roll1, rtol=0, atol=2e-3 * np.linalg.norm(roll1))
        # the drag torque scales with η, the force's moment does not
        k1 = ev(model.extras["k"], x, u, th1)[0]     # ... so < 1.7 Hz at eta = 3
        k3 = ev(model.extras["k"], x, u, th3)[0]
        assert k1 < 0.4 and 2 < k3 / k1 < 4


def test_output_equivariant_under_half_turn_with_sensor_permutation(model):
    """The 4x4 grid maps onto itself under a half turn about z: sensor i -> 15 - i."""
    Rz = np.diag([-1.0, -1.0, 1.0])
    rng = np.random.default_rng(5)
    th = model.theta_nominal
    for _ in range(10):
        x, u = rng.uniform(-0.025, 0.025, 2), random_input(rng)
        y = ev(model.h, x, u, th).reshape(16, 3)
        yr = ev(model.h, -x, np.concatenate([Rz @ u[:3], Rz @ u[3:6], u[6:]]), th).reshape(16, 3)
        np.testing.assert_allclose(yr[::-1], y @ Rz.T, rtol=1e-9, atol=1e-18)


def test_near_wall_reciprocity(model):
    """6 f_r = 8 T_t (symmetric resistance matrix) to the printed 3 digits, eqs. (5), (10)."""
    for dr in [1e-3, 1e-2, 0.05, 0.1]:
        L = math.log(dr)
        f_r = -2 / 15 * L - 0.2526
        T_t = -1 / 10 * L - 0.189
        assert abs(6 * f_r - 8 * T_t) < 5e-3


def test_printed_eq11_denominator_is_negative_with_paper_values(model):
    """Eq. (11) as printed: C = 24 pi eta R^2 (f_r T_t - f_t T_r) < 0 (a slip of sign)."""
    th = model.theta_dict()
    L = math.log(th["delta"] / th["R"])
    f_t, f_r = 8 / 15 * L - 0.9588, -2 / 15 * L - 0.2526
    T_t, T_r = -1 / 10 * L - 0.189, 2 / 5 * L - 0.3817
    assert f_r * T_t - f_t * T_r < 0
    assert f_t * T_r - f_r * T_t > 0


def reference_rolling(th, x, u, full=False):
    """Independent numpy solution of the balances (2), (7) with the friction law (6).

    Unknowns (v_x, v_y, c, t_1, t_2): ω = s ω_B + c B̂, T_m = t_1 e_1 + t_2 e_2 with
    (e_1, e_2) an orthonormal basis of the plane normal to B̂; for a given contact force
    F_c the 5 x 5 system is solved with numpy, and F_c itself is the root (scipy's hybrid
    Powell method, to 1e-14) of F_c + μ_f W σ/√(|σ|² + v_eps²) with σ = v − R ω × N the slip
    of that solve: no mobility matrix, no scalar reduction, no Newton steps of the model.
    ω_B = B × Ḃ / |B|² from Magpylib's field of m_a and of Ω × m_a, and the slip factor s from
    the locked/slipping law of docs/model.md written directly (1 - sqrt(1 - 1/k²) past
    step-out) with its smoothing, k_sync from the balances at s = 1 without friction.
    Returns v (2), ω (3), k and k_sync (and, with ``full``, the slip σ (2), F_c (2) and
    k_sync with the friction solved at s = 1 too).
    """
    R, eta = th["R"], th["eta"]
    N = np.array([0.0, 0.0, 1.0])
    p = np.array([x[0], x[1], th["z_r"]])
    dip = mp.misc.Dipole(position=(0, 0, 0), moment=u[:3])
    B = dip.getB(p)
    Bn = np.linalg.norm(B)
    Bh = B / Bn
    B_dot = mp.misc.Dipole(position=(0, 0, 0), moment=np.cross(u[6] * u[3:6], u[:3])).getB(p)
    w_B = np.cross(B, B_dot) / Bn**2
    m = th["m_r"] * Bh
    # (m . grad) B: the textbook force between two dipoles (∇(m · B), curl B = 0)
    rn, ma = np.linalg.norm(p), u[:3]
    F_m = 3 * MU0 / (4 * math.pi * rn**5) * ((ma @ p) * m + (m @ p) * ma + (ma @ m) * p
                                             - 5 * (ma @ p) * (m @ p) * p / rn**2)
    L = math.log(th["delta"] / R)
    f_t, f_r = 8 / 15 * L - 0.9588, -2 / 15 * L - 0.2526
    T_t, T_r = -1 / 10 * L - 0.189, 2 / 5 * L - 0.3817
    muW = th["mu_f"] * (th["rho_r"] - th["rho_f"]) * 4 / 3 * math.pi * R**3 * th["g"]
    cf, ct = 6 * math.pi * eta * R, 8 * math.pi * eta * R**2
    v_eps = th["eps_f"] * muW / (cf * abs(f_t)) + 1e-15   # eps_f v_mu, floor for μ_f = 0
    e1 = unit(np.cross(Bh, [0.3, -0.7, 0.2]))          # any basis normal to B̂
    e2 = np.cross(Bh, e1)

    def rows(v, om, T):
        # force x, y (drag F_d = cf (f_t v + f_r R ω × N)); torque x, y, z
        # (T_d = ct (T_t N × v + T_r R ω))
        Fd = cf * (f_t * np.array([v[0], v[1], 0]) + f_r * R * np.cross(om, N))
        Td = ct * (T_t * np.cross(N, [v[0], v[1], 0]) + T_r * R * om)
        return np.concatenate([Fd[:2], Td + T])

    A = np.column_stack([rows([1, 0], np.zeros(3), 0), rows([0, 1], np.zeros(3), 0),
                         rows([0, 0], Bh, 0), rows([0, 0], np.zeros(3), e1),
                         rows([0, 0], np.zeros(3), e2)])

    def solve(spin, F_c):
        F_c = np.array([F_c[0], F_c[1], 0.0])
        F = np.array([F_m[0], F_m[1], 0.0]) + F_c
        b = -np.concatenate([F[:2], np.cross(-R * N, F_c)]) - rows([0, 0], spin * w_B, 0)
        q = np.linalg.solve(A, b)
        om = spin * w_B + q[2] * Bh
        return q[:2], om, q[3] * e1 + q[4] * e2, q[:2] - R * np.cross(om, N)[:2]

    def friction(spin):
        def residual(F_c):
            sig = solve(spin, F_c)[3]
            return (F_c + muW * sig / math.sqrt(sig @ sig + v_eps**2)) / max(muW, 1e-300)
        sig0 = solve(spin, [0.0, 0.0])[3]
        guess = -muW * sig0 / math.sqrt(sig0 @ sig0 + v_eps**2)
        sol = scipy.optimize.root(residual, guess, method="hybr", tol=1e-14)
        assert np.abs(residual(sol.x)).max() < 1e-10, sol.message
        return sol.x

    T1 = solve(1.0, [0.0, 0.0])[2]
    k1 = math.sqrt(T1 @ T1 + (1e-6 * th["m_r"] * Bn) ** 2) / (th["m_r"] * Bn)
    d = 1 - 1 / k1**2                                   # < 0 locked, > 0 slipping
    eps = th["eps_so"]
    root = math.sqrt(d * d + eps**2)                    # smooth max(d, 0), both signs exact
    d_pos = (d + root) / 2 if d >= 0 else eps**2 / (2 * (root - d))
    spin = 1 - math.sqrt(d_pos)
    F_c = friction(spin)
    v, om, T, sig = solve(spin, F_c)
    out = v, om, np.linalg.norm(T) / (th["m_r"] * Bn), k1
    if not full:
        return out
    T1f = solve(1.0, friction(1.0))[2]                # k_sync with the friction at s = 1
    return (*out, sig, F_c, math.sqrt(T1f @ T1f + (1e-6 * th["m_r"] * Bn) ** 2)
            / (th["m_r"] * Bn))


def friction_speed(d) -> float:
    """v_mu = μ_f W / (6πηR |f_t|), m/s, from the parameter dict ``d``."""
    R = d["R"]
    W = (d["rho_r"] - d["rho_f"]) * 4 / 3 * np.pi * R**3 * d["g"]
    f_t = 8 / 15 * np.log(d["delta"] / R) - 0.9588
    return d["mu_f"] * W / (6 * np.pi * d["eta"] * R * abs(f_t))


def _strong_friction(model, mu_f=0.3, eps_f=0.04):
    """θ with friction coefficient ``mu_f`` and regularisation ``eps_f``."""
    return model.theta_vector(mu_f=mu_f, eps_f=eps_f)


def test_balances_solved_in_closed_form_equal_a_numerical_solve(model):
    """f, the spin, k, k_sync, the slip and the friction of the model (closed form per
    contact force, Newton steps for the friction's scalar) against the independent solve
    (5 x 5 systems inside scipy's root of the friction law): 0.2-5 Hz, past step-out,
    creeping (0.002-0.05 Hz), at rest, and with a friction strong enough to hold the roller."""
    rng = np.random.default_rng(6)
    cases = [(model.theta_nominal, s) for s in (1.0, 10.0, 0.01, 0.0)]
    cases.append((_strong_friction(model), 0.05))
    for th, scale in cases:
        thd = dict(zip(model.parameter_names, th, strict=True))
        for _ in range(8):
            x, u = rng.uniform(-0.025, 0.025, 2), random_input(rng)
            u[6] *= scale
            v, om, k, k_sync, sig, F_c, k_sync_f = reference_rolling(thd, x, u, full=True)
            if th is model.theta_nominal:                  # k_sync leaves the friction out
                assert abs(k_sync_f - k_sync) < 2e-3
            tol = dict(rtol=1e-8, atol=1e-14 * np.abs(v).max())
            np.testing.assert_allclose(speed(model, x, u, th), v, **tol)
            np.testing.assert_allclose(ev(model.extras["slip"], x, u, th), sig, rtol=1e-8,
                                       atol=1e-12 * np.abs(v).max())
            np.testing.assert_allclose(ev(model.extras["F_c"], x, u, th), F_c, rtol=1e-8,
                                       atol=1e-12 * max(np.abs(F_c).max(), 1e-300))
            assert ev(model.extras["k_sync"], x, u, th)[0] == pytest.approx(k_sync, rel=1e-8)
            np.testing.assert_allclose(ev(model.extras["omega"], x, u, th), om,
                                       rtol=1e-8, atol=1e-9 * np.linalg.norm(om))
            assert ev(model.extras["k"], x, u, th)[0] == pytest.approx(k, rel=1e-8)


def _bisect_root(sigma0, e, v_mu, w_b, v_eps, n=200):
    """Root r of r = √(|r (rI + P)⁻¹ σ0|² + v_eps²), P = v_mu I + w_b e eᵀ, by bisection in
    log r on [v_eps, √(|σ0|² + v_eps²)] (numpy, rows of samples; the law's own fixed
    point, no Newton step)."""
    def excess(r):
        P = (v_mu * np.eye(2)[None] + w_b[:, None, None] * np.einsum("ni,nj->nij", e, e))
        q = np.linalg.solve(r[:, None, None] * np.eye(2)[None] + P, sigma0[..., None])[..., 0]
        return np.sqrt(r**2 * np.sum(q * q, axis=1) + v_eps**2) - r   # > 0 below the root
    lo, hi = np.log(v_eps), np.log(np.sqrt(np.sum(sigma0**2, axis=1) + v_eps**2))
    for _ in range(n):
        mid = (lo + hi) / 2
        up = excess(np.exp(mid)) > 0
        lo, hi = np.where(up, mid, lo), np.where(up, hi, mid)
    return np.exp((lo + hi) / 2)


def test_friction_newton_converges_in_its_steps():
    """The friction solve (contact_friction, CasADi) in units of v_mu and μ_f W over its
    whole domain: slips 1e-4-1e4 v_mu in every direction (and none), mobility anisotropy
    w_b|e|²/v_mu up to 1.5 (the model's is < 1.3 for 0 < δ < 0.15 R), v_eps from the
    smallest the model accepts (EPS_F_MIN v_mu) to 10 v_mu. Against the root by
    bisection: the iterates climb monotonically (each step at most the root) and after
    FRICTION_NEWTON_STEPS steps r, and so |F_c| = |μW (rI + P)⁻¹σ0|, is within 1e-12."""
    rng = np.random.default_rng(12)
    n = 20000
    mag = np.concatenate([[0.0], 10 ** rng.uniform(-4, 4, n - 1)])
    ang = rng.uniform(0, 2 * np.pi, n)
    sigma0 = mag[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    e_len = rng.uniform(0.05, 1.0, n)
    e_ang = rng.uniform(0, 2 * np.pi, n)
    e = e_len[:, None] * np.column_stack([np.cos(e_ang), np.sin(e_ang)])
    w_b = rng.uniform(0, 1.5, n) / e_len**2
    v_eps = np.exp(rng.uniform(np.log(EPS_F_MIN), np.log(10.0), n))
    sym = [ca.SX.sym(k, m) for k, m in (("s", 2), ("e", 2), ("w_b", 1), ("v_eps", 1))]
    root = _bisect_root(sigma0, e, 1.0, w_b, v_eps)
    prev = np.zeros(n)
    for steps in range(FRICTION_NEWTON_STEPS + 1):
        F, r = contact_friction(CasadiOps, sym[0], sym[1], 1.0, sym[2], 1.0, sym[3], steps)
        fn = ca.Function("fric", sym, [F, r]).map(n)
        F, r = (np.array(a) for a in fn(sigma0.T, e.T, w_b, v_eps))
        r = r.ravel()
        assert np.all(r <= root * (1 + 1e-12)) and np.all(r >= prev * (1 - 1e-12))
        prev = r
    assert np.abs(r / root - 1).max() < 1e-12
    # the force of the root (independent: a linear solve) and the law on its own slip
    P = np.eye(2)[None] + w_b[:, None, None] * np.einsum("ni,nj->nij", e, e)
    F_root = -np.linalg.solve(root[:, None, None] * np.eye(2)[None] + P, sigma0[..., None])[..., 0]
    np.testing.assert_allclose(F.T, F_root, rtol=0, atol=1e-12)
    slip = sigma0 + np.einsum("nij,nj->ni", P, F.T)                  # σ = σ0 + M F, μW = 1
    law = -slip / np.sqrt(np.sum(slip**2, axis=1) + v_eps**2)[:, None]
    np.testing.assert_allclose(F.T, law, rtol=0, atol=1e-12)


def _grid(model, th, rates_hz, n=11, headings=8, phases=8):
    """x (2, N), headings (N,), u (7, N) over a workspace grid x headings x phases x rates."""
    g = np.linspace(-0.025, 0.025, n)
    a = np.linspace(0, 2 * np.pi, headings, endpoint=False)
    b = np.linspace(0, 2 * np.pi, phases, endpoint=False)
    X, Y, PSI, PH, W = (v.ravel() for v in np.meshgrid(
        g, g, a, b, 2 * np.pi * np.asarray(rates_hz, float), indexing="ij"))
    xs = np.vstack([X, Y])
    return xs, PSI, np.array(model.U.map(xs.shape[1])(xs, np.vstack([PSI, PH, W]), th))


def _extra(model, name, xs, us, th):
    return np.array(model.extras[name].map(xs.shape[1])(xs, us, th))


def test_friction_dissipates_on_the_contact_slip(model):
    """Friction (6) on the slip σ of the contact point: F_c · σ ≤ 0 at every sample
    (workspace x 8 headings x 8 phases x at rest, creeping 0.01-0.05 Hz, 0.2-1 Hz of the
    audit, 2-30 Hz; nominal and a friction that holds the roller), |F_c| ≤ μ_f W, and F_c
    is the law of its own slip. Friction never increases the slip (|σ| ≤ |σ0|, σ0 the slip
    without friction: the same spin, k_sync is friction-free) nor turns it over (σ·σ0 ≥ 0)."""
    rates = (0.0, 0.01, 0.05, 0.2, 0.5, 1.0, 2.0, 5.0, 30.0)
    for th in (model.theta_nominal, _strong_friction(model)):
        d = dict(zip(model.parameter_names, th, strict=True))
        muW = d["mu_f"] * (d["rho_r"] - d["rho_f"]) * 4 / 3 * np.pi * d["R"] ** 3 * d["g"]
        xs, _, us = _grid(model, th, rates)
        F = _extra(model, "F_c", xs, us, th)
        sig = _extra(model, "slip", xs, us, th)
        sig0 = _extra(model, "slip", xs, us, model.theta_vector(
            **{**dict(zip(model.parameter_names, th, strict=True)), "mu_f": 0.0}))
        power = np.sum(F * sig, axis=0)
        assert power.max() <= 0 and np.mean(power < 0) > 0.99
        assert np.linalg.norm(F, axis=0).max() <= muW
        v_eps = d["eps_f"] * friction_speed(d) + 1e-15      # the model's floor (μ_f = 0)
        law = -muW * sig / np.sqrt(np.sum(sig * sig, axis=0) + v_eps**2)
        np.testing.assert_allclose(F, law, rtol=0, atol=1e-12 * muW)
        n0 = np.linalg.norm(sig0, axis=0)
        assert np.all(np.linalg.norm(sig, axis=0) <= n0 * (1 + 1e-12) + 1e-18)
        assert np.all(np.sum(sig * sig0, axis=0) >= -1e-12 * n0**2)


def test_no_drive_no_motion_and_held_rolling_and_no_overtaking(model):
    """Limits. No drive, no motion: a field at rest pulling only along N (actuator dipole
    along z, roller on the axis) leaves the roller at rest. Friction that holds: with
    μ_f = 1 and eps_f = 0.015 at 0.05 Hz the contact barely slips (|σ| ≤ 2 eps_f |σ0|) and
    the roller rolls with its field, mean speed R|Ω| within 3 %. No overtaking: at the
    centre the mean speed over a turn grows with μ_f (0 ... 1) from the frictionless
    rolling toward R|Ω| and never passes it (0.05-5 Hz)."""
    th = model.theta_nominal
    u = np.array([0, 0, 28.6, 0, 1, 0, 0.0])                  # dipole along z, at rest
    assert np.abs(speed(model, [0, 0], u, th)).max() == 0
    assert np.abs(ev(model.extras["F_c"], [0, 0], u, th)).max() == 0
    R = model.theta_dict()["R"]
    ph = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    n = ph.size
    for f in (0.05, 0.2, 1.0, 5.0):
        rs = np.vstack([np.zeros(n), ph, np.full(n, 2 * np.pi * f)])
        X = np.zeros((2, n))
        means = []
        for mu in (0.0, 0.01, 0.03, 0.1, 0.3, 1.0):
            t = model.theta_vector(mu_f=0.0) if mu == 0 else _strong_friction(model, mu, 0.015)
            us = np.array(model.U.map(n)(X, rs, t))
            means.append(np.array(model.f.map(n)(X, us, t))[0].mean())
            if mu == 1.0 and f == 0.05:
                sig = _extra(model, "slip", X, us, t)
                sig0 = _extra(model, "slip", X, us, model.theta_vector(mu_f=0.0))
                assert np.all(np.linalg.norm(sig, axis=0)
                              <= 2 * 0.015 * np.linalg.norm(sig0, axis=0))
                assert means[-1] == pytest.approx(R * 2 * np.pi * f, rel=0.03)
        assert np.all(np.diff(means) > 0)
        assert means[-1] <= R * 2 * np.pi * f


def test_roller_follows_its_heading_over_the_rate_range(model):
    """Over the rate range of the scenario coordinates (the design's) the roller moves
    forward along its commanded heading on average over a turn at every position (11 x 11,
    corners included: the magnetic force pulls hardest against an outward heading there)
    and heading (16); 0.1 Hz below the range's start some pair moves backward, so the range
    starts where following does (docs/model.md)."""
    th = model.theta_nominal
    lo, hi = next(s.range for s in model.scenario if s.role == "rate")
    f_lo, f_hi = lo / (2 * np.pi), hi / (2 * np.pi)
    for f, follows in ((f_lo - 0.1, False), (f_lo, True), (2.0, True), (f_hi, True)):
        xs, psi, us = _grid(model, th, [f], n=11, headings=16, phases=16)
        v = np.array(model.f.map(xs.shape[1])(xs, us, th))
        fwd = (v[0] * np.cos(psi) + v[1] * np.sin(psi)).reshape(-1, 16).mean(axis=1)
        assert (fwd.min() > 0) == follows, (f, fwd.min())


def _sweep(model, th, n=9, headings=8, phases=8, hz=(0.2, 0.5, 1.0, 2.0, 3.0, 5.0)):
    """x (2, N), r (3, N), u (7, N) over a workspace grid x headings x phases x rates."""
    g = np.linspace(-0.025, 0.025, n)
    a = np.linspace(0, 2 * np.pi, headings, endpoint=False)
    b = np.linspace(0, 2 * np.pi, phases, endpoint=False)
    X, Y, PSI, PH, W = (v.ravel() for v in np.meshgrid(g, g, a, b, 2 * np.pi * np.array(hz),
                                                       indexing="ij"))
    xs, rs = np.vstack([X, Y]), np.vstack([PSI, PH, W])
    return xs, rs, np.array(model.U.map(xs.shape[1])(xs, rs, th))


def _dipole_np(r, m):
    """Textbook point-dipole field, row by row: μ0/(4π) (3 r̂ (r̂·m) − m) / |r|³ (Magpylib
    agrees with it, test_actuator_field_matches_magpylib_dipole_and_sphere)."""
    d = np.linalg.norm(r, axis=1)[:, None]
    rh = r / d
    return MU0 / (4 * np.pi) * (3 * rh * np.sum(rh * m, axis=1)[:, None] - m) / d**3


def test_roller_never_spins_faster_than_its_field(model):
    """Physics limit: a magnet dragged by a field below step-out turns with the field
    direction, never faster. Over the workspace, 8 headings, 8 phases and 0.2-5 Hz: the
    rotation of the roller's axis (ω normal to B̂) equals ω_B (independent: the numpy dipole
    field of m_a and of Ω × m_a) up to the slip factor, the whole spin (with the free spin about
    B̂, which the drag and the friction's moment drive) exceeds |ω_B| by < 0.5 % (0.33 %
    measured, the free spin up to 0.10 rad/s at 0.2 Hz), and over a turn the mean spin is at
    most |Ω| (1 + 2e-3)."""
    th = model.theta_nominal
    xs, rs, us = _sweep(model, th)
    n = xs.shape[1]
    om = np.array(model.extras["omega"].map(n)(xs, us, th)).T
    p = np.column_stack([xs.T, np.full(n, 0.15)])
    B = _dipole_np(p, us[:3].T)
    B_dot = _dipole_np(p, np.cross(us[6][:, None] * us[3:6].T, us[:3].T))
    w_B = np.cross(B, B_dot) / np.sum(B * B, axis=1)[:, None]
    Bh = B / np.linalg.norm(B, axis=1)[:, None]
    om_perp = om - np.sum(om * Bh, axis=1)[:, None] * Bh
    ratio = np.linalg.norm(om_perp, axis=1) / np.linalg.norm(w_B, axis=1)
    # locked below step-out, up to the smoothing of the slip factor (1 - s ≈ eps_so k /
    # (2 sqrt(1 - k²)): 1.2 % at the k = 0.91 of the weakest phase at 5 Hz)
    assert ratio.max() <= 1.0 and ratio.min() > 0.985
    assert np.linalg.norm(om, axis=1).max() / np.linalg.norm(w_B, axis=1).min() > 0  # finite
    assert np.all(np.linalg.norm(om, axis=1) <= 1.005 * np.linalg.norm(w_B, axis=1))
    # over a turn (8 phases): the mean spin is at most the mean rate of the field
    # direction (which is |Ω| over a full turn, test_field_direction_turns_once_per_turn)
    def mean_over_phases(a):
        return np.linalg.norm(a, axis=1).reshape(-1, 8, 6).mean(axis=1)
    assert np.all(mean_over_phases(om_perp) <= mean_over_phases(w_B))
    assert np.all(mean_over_phases(om) <= (1 + 2e-3) * mean_over_phases(w_B))
    k = np.array(model.extras["k"].map(n)(xs, us, th)).ravel()
    assert 0 < k.min() and k.max() < 1                     # below step-out over 0.2-5 Hz


def test_rolling_velocity_is_proportional_to_the_frequency(model):
    """Below step-out and without friction the velocity is the frequency-independent drift
    of the magnetic force (v at |Ω| = 0) plus a rolling part proportional to |Ω|: doubling
    the frequency doubles the rolling part within 10 % everywhere (0.2 -> 0.4 ... 2.5 ->
    5 Hz), and the mean speed at the centre doubles within 1 %. (Friction on the slip is
    not a drift: it pushes a rolling roller forward, test_friction_dissipates_...)"""
    th = model.theta_vector(mu_f=0.0)
    xs, rs, us = _sweep(model, th, n=7, headings=4, phases=8, hz=(0.2, 0.5, 1.0, 2.5))
    n = xs.shape[1]

    def v_at(scale, t=th):
        u = us.copy()
        u[6] *= scale
        return np.array(model.f.map(n)(xs, u, t))

    v0, v1, v2 = v_at(0.0), v_at(1.0), v_at(2.0)
    roll1, roll2 = v1 - v0, v2 - v0
    err = np.linalg.norm(roll2 - 2 * roll1, axis=0) / np.linalg.norm(2 * roll1, axis=0)
    assert err.max() < 0.10
    free = model.theta_vector(mu_f=0.0)
    centre = np.all(xs == 0, axis=0)
    heading = np.vstack([np.cos(rs[0]), np.sin(rs[0])])
    for f in (0.2, 1.0, 2.5):
        sel = centre & np.isclose(us[6], 2 * np.pi * f)
        s1 = np.sum(v_at(1.0, free) * heading, axis=0)[sel].mean()
        s2 = np.sum(v_at(2.0, free) * heading, axis=0)[sel].mean()
        assert s2 / s1 == pytest.approx(2.0, rel=0.01)


def test_past_step_out_the_roller_slips(model):
    """Above step-out the torque saturates (k -> 1) and the roller turns slower than the
    field: at the centre, the mean spin over a turn falls behind |Ω| beyond ~6 Hz, never
    exceeds it, and k stays <= 1 + eps_so."""
    th = model.theta_nominal
    ph = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    eps = model.theta_dict()["eps_so"]
    lag = []
    for f in (2.0, 5.0, 8.0, 15.0, 30.0, 60.0):
        us = np.array([ev(model.U, [0, 0], r_(0.0, p, 2 * np.pi * f), th) for p in ph])
        spins = [np.linalg.norm(ev(model.extras["omega"], [0, 0], u, th)) for u in us]
        ks = [ev(model.extras["k"], [0, 0], u, th)[0] for u in us]
        assert max(ks) <= 1 + eps
        lag.append(np.mean(spins) / (2 * np.pi * f))
    assert lag[0] > 0.99 and lag[1] > 0.99          # locked at 2 and 5 Hz
    assert all(a > b for a, b in zip(lag[1:-1], lag[2:], strict=True))  # slipping more
    assert lag[-1] < 0.3


def test_lagging_dipole_gives_the_torque(model):
    """The plant-side output y_lag: the roller's dipole lags B so that m × B = T_m
    (|m| = m_r), against Magpylib's dipole field of that moment."""
    rng = np.random.default_rng(11)
    th = model.theta_nominal
    thd = model.theta_dict()
    for _ in range(10):
        x, u = rng.uniform(-0.025, 0.025, 2), random_input(rng)
        v, om, k, _ = reference_rolling(thd, x, u)
        y_lag = ev(model.extras["y_lag"], x, u, th).reshape(-1, 3)
        p = np.array([*x, thd["z_r"]])
        B = mp.misc.Dipole(position=(0, 0, 0), moment=u[:3]).getB(p)
        # invert: the moment whose field the sensors see, by least squares on 48 outputs
        G = np.column_stack([mp.misc.Dipole(position=p, moment=e).getB(model.sensor_positions)
                             .ravel() for e in np.eye(3)])
        m = np.linalg.lstsq(G, y_lag.ravel(), rcond=None)[0]
        assert np.linalg.norm(m) == pytest.approx(thd["m_r"], rel=1e-9)
        assert np.linalg.norm(np.cross(m, B)) / (thd["m_r"] * np.linalg.norm(B)) == \
            pytest.approx(k, rel=1e-6)


# ----------------------------------------------------------------- derivatives three ways
def test_jacobians_agree_with_sympy_and_finite_differences(model):
    """∂h/∂x three ways: CasADi AD, sympy's exact differentiation of the same equations,
    central differences. ∂f/∂x: AD against central differences of the model and of the
    independent numpy solve (:func:`reference_rolling`): sympy's diff of the closed-form
    rolling did not finish in 25 minutes (the nested norms expand without sharing), so an
    independent implementation stands in for it (docs/model.md, "Verification")."""
    sm = model.sympy_model()
    Jh_sym = sm["y"][:6, :].jacobian(sm["x"])  # two sensors keep sympy fast
    import sympy as sp

    h_sym = sp.lambdify([*sm["x"], *sm["u"], *sm["theta"]], Jh_sym, "mpmath")
    Jf = ca.Function("Jf", [model.x, model.u, model.theta], [ca.jacobian(model.xdot, model.x)])
    Jh = ca.Function("Jh", [model.x, model.u, model.theta], [ca.jacobian(model.y, model.x)])
    rng = np.random.default_rng(7)
    th = model.theta_nominal
    thd = model.theta_dict()
    for _ in range(5):
        x = rng.uniform(-0.025, 0.025, 2)
        u = ev(model.U, x, r_(*rng.uniform(0, 2 * np.pi, 2), 2 * np.pi * rng.uniform(0.2, 5)),
               th)
        ad_f, ad_h = np.array(Jf(x, u, th)), np.array(Jh(x, u, th))[:6]
        sy_h = np.array(h_sym(*x, *u, *th).tolist(), dtype=float)
        hstep = 1e-6
        fd_f = np.column_stack([(speed(model, x + hstep * e, u) - speed(model, x - hstep * e, u))
                                / (2 * hstep) for e in np.eye(2)])
        ref_f = np.column_stack([(reference_rolling(thd, x + 1e-5 * e, u)[0]
                                  - reference_rolling(thd, x - 1e-5 * e, u)[0]) / 2e-5
                                 for e in np.eye(2)])
        fd_h = np.column_stack([(ev(model.h, x + hstep * e, u, th) - ev(model.h, x - hstep * e,
                                 u, th))[:6] / (2 * hstep) for e in np.eye(2)])
        np.testing.assert_allclose(ad_h, sy_h, rtol=1e-9, atol=1e-12 * np.abs(sy_h).max())
        np.testing.assert_allclose(ad_f, fd_f, rtol=1e-5, atol=1e-6 * np.abs(ad_f).max())
        np.testing.assert_allclose(ad_f, ref_f, rtol=1e-3, atol=1e-4 * np.abs(ad_f).max())
        np.testing.assert_allclose(ad_h, fd_h, rtol=1e-5, atol=1e-6 * np.abs(ad_h).max())


# ----------------------------------------------------------------- API
def test_function_signatures(model):
    assert model.f.name_in() == ["x", "u", "theta"] and model.f.name_out() == ["xdot"]
    assert model.h.name_in() == ["x", "u", "theta"] and model.h.name_out() == ["y"]
    assert model.n_y == 48 and model.output_names[:4] == ["B_s0_x", "B_s0_y", "B_s0_z", "B_s1_x"]
    # sensor index = row*4 + col, col along +x, row along +y; grid centred on the z axis
    ps = model.sensor_positions
    np.testing.assert_allclose(ps[1] - ps[0], [0.007, 0, 0], atol=1e-15)
    np.testing.assert_allclose(ps[4] - ps[0], [0, 0.014, 0], atol=1e-15)
    np.testing.assert_allclose(ps.mean(axis=0), [0, 0, 0.12], atol=1e-15)


def test_select_sensors_and_components(model):
    th, u = model.theta_nominal, model.u_nominal
    x = np.array([0.004, -0.003])
    y = ev(model.h, x, u, th)
    sub = model.select(sensors=[5, 0])
    assert sub.output_names == ["B_s5_x", "B_s5_y", "B_s5_z", "B_s0_x", "B_s0_y", "B_s0_z"]
    np.testing.assert_array_equal(ev(sub.h, x, u, th), y[[15, 16, 17, 0, 1, 2]])
    sub2 = sub.select(components=["B_s0_z", 1])
    assert sub2.output_names == ["B_s0_z", "B_s5_y"] and sub2.selected_sensors == (0, 5)
    with pytest.raises(wb.SelectionError, match="sensor"):
        model.select(sensors=[16])
    with pytest.raises(wb.SelectionError, match="component"):
        model.select(components=["B_s0_w"])
    with pytest.raises(wb.SelectionError, match="at least one"):
        model.select(sensors=[])


def test_overrides_and_theta_is_symbolic(model):
    """A parameter change needs no rebuild: the same Function, another theta."""
    th = model.theta_vector(m_r=0.14)
    x, u = np.array([0.01, 0.0]), model.u_nominal
    np.testing.assert_allclose(ev(model.h, x, u, th), 2 * ev(model.h, x, u, model.theta_nominal),
                               rtol=1e-12)
    m2 = wb.load_model("milliroller", overrides={"m_r": 0.14})
    np.testing.assert_array_equal(m2.theta_nominal, th)


def test_equations_display(model):
    eqs = model.equations()
    numbers = {e.eq for e in eqs}
    for n in ["(1)", "(3)", "(5)", "(6)", "(7)", "(8)", "(10)", "(16)"]:
        assert n in numbers
    assert all(e.latex() for e in eqs)


# --------------------------------------------------------------------------- field rotation rate
def _rotating_dipole(model, x, heading, phase, rate):
    """Roller position p, actuator dipole m_a and angular velocity Ω = rate·Ω̂ from U."""
    th = model.theta_nominal
    u = ev(model.U, np.array(x, float), r_(heading, phase, rate), th)
    p = np.array([x[0], x[1], model.theta_dict()["z_r"]])
    return p, u[:3], rate * u[3:6]


def _rotate(m, W, t):
    """m rotated by |W| t about W (Rodrigues)."""
    w = np.linalg.norm(W)
    k = W / w
    c, s = math.cos(w * t), math.sin(w * t)
    return m * c + np.cross(k, m) * s + k * (k @ m) * (1 - c)


@pytest.mark.parametrize("x, heading, phase", [((0.0, 0.0), 0.0, 0.3),
                                               ((12e-3, -7e-3), 2.0, 4.0),
                                               ((-20e-3, 18e-3), -1.0, 1.2)])
def test_field_rotation_rate_three_ways(model, x, heading, phase):
    """dB̂/dt = ω_B × B̂ with ω_B = B × Ḃ/|B|² (magnetics.field_rotation_rate), against
    CasADi AD in t, sympy's diff in t and central differences in t of the rotating dipole."""
    import sympy as sp

    from workbench.magnetics import dipole_field, field_rotation_rate
    from workbench.symbolic import CasadiOps, SympyOps

    mu0 = model.theta_dict()["mu0"]
    p, m0, W = _rotating_dipole(model, x, heading, phase, 2 * math.pi * 1.7)
    fn = ca.Function("wB", [], [field_rotation_rate(CasadiOps(), ca.DM(p), ca.DM(m0),
                                                    ca.DM(W), mu0)])
    w_B = np.array(fn()["o0"]).ravel()
    B = np.array(ca.evalf(dipole_field(CasadiOps(), ca.DM(p), ca.DM(m0), mu0))).ravel()
    expected = np.cross(w_B, B / np.linalg.norm(B))               # dB̂/dt at t = 0
    # AD: B̂(t) of m(t) = exp(t S(Ω)) m0 in CasADi, differentiated in t
    t = ca.SX.sym("t")
    k = W / np.linalg.norm(W)
    wn = float(np.linalg.norm(W))
    m_t = m0 * ca.cos(wn * t) + np.cross(k, m0) * ca.sin(wn * t) \
        + k * (k @ m0) * (1 - ca.cos(wn * t))
    Bt = dipole_field(CasadiOps(), ca.DM(p), m_t, mu0)
    ad = np.array(ca.Function("d", [t], [ca.jacobian(Bt / ca.norm_2(Bt), t)])(0.0)).ravel()
    # sympy: the same in exact arithmetic
    ts = sp.Symbol("t")
    ms = sp.Matrix(m0) * sp.cos(wn * ts) + sp.Matrix(np.cross(k, m0)) * sp.sin(wn * ts) \
        + sp.Matrix(k) * float(k @ m0) * (1 - sp.cos(wn * ts))
    Bs = dipole_field(SympyOps(), sp.Matrix(p), ms, mu0)
    sym = np.array(sp.diff(Bs / sp.sqrt((Bs.T * Bs)[0]), ts).subs(ts, 0).evalf(), float).ravel()
    # central differences in t
    h = 1e-6

    def b_hat(tt):
        b = np.array(ca.evalf(dipole_field(CasadiOps(), ca.DM(p), ca.DM(_rotate(m0, W, tt)),
                                           mu0))).ravel()
        return b / np.linalg.norm(b)

    fd = (b_hat(h) - b_hat(-h)) / (2 * h)
    scale = np.linalg.norm(expected)
    np.testing.assert_allclose(ad, expected, atol=1e-9 * scale)
    np.testing.assert_allclose(sym, expected, atol=1e-9 * scale)
    np.testing.assert_allclose(fd, expected, atol=1e-6 * scale)
    # the sympy backend of the same function agrees too
    w_sym = np.array(field_rotation_rate(SympyOps(), sp.Matrix(p), sp.Matrix(m0), sp.Matrix(W),
                                         mu0).evalf(), float).ravel()
    np.testing.assert_allclose(w_sym, w_B, atol=1e-9 * np.linalg.norm(w_B))


def test_field_direction_turns_once_per_turn_about_the_rolling_axis(model):
    """Physics pin: B̂ at the roller rotates about ω̂ = H⁻¹Ω̂/|H⁻¹Ω̂| (the axis of eq. (8)),
    and the mean of |ω_B| over one actuator turn is |Ω| although it is not uniform."""
    from workbench.magnetics import field_map, field_rotation_rate
    from workbench.symbolic import CasadiOps

    mu0 = model.theta_dict()["mu0"]
    ops = CasadiOps()
    rate = 2 * math.pi * 1.0
    for x, heading in (((0.0, 0.0), 0.0), ((15e-3, 10e-3), 0.7), ((-20e-3, -20e-3), 2.5)):
        n = 720
        phases = np.linspace(0, 2 * math.pi, n, endpoint=False)
        mags = []
        for ph in phases:
            p, m_a, W = _rotating_dipole(model, x, heading, ph, rate)
            w = np.array(ca.evalf(field_rotation_rate(ops, ca.DM(p), ca.DM(m_a), ca.DM(W),
                                                      mu0))).ravel()
            H = np.array(ca.evalf(field_map(ops, ca.DM(p))))
            axis = unit((H - np.eye(3)) / 2 @ (W / rate))
            assert np.linalg.norm(np.cross(w, axis)) < 1e-9 * np.linalg.norm(w)
            assert w @ axis > 0                            # same sense as the rolling axis
            mags.append(np.linalg.norm(w))
        mags = np.array(mags)
        assert mags.mean() == pytest.approx(rate, rel=1e-3)
        assert mags.max() / mags.min() > 1.2               # not uniform over a turn
