"""The sampled-time certificate (S1) and its LMI (S2): verdicts that hold for the update
that runs (docs/gains.md, "The update that runs").

The coils model senses at 200 Hz; its diagonal-jt gain is fast enough near the axis that a
continuous-time certificate (the design before (S1)) left the one-step error map with
spectral radius up to 1.30. These tests check the sampled design with quantities computed
here, independently of ``gaincheck.check_design``: Jacobians by central differences of the
model's own f and h, the one-step map I + T_s A_cl formed here, and the observer run in
the simulation.
"""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest

import workbench as wb
from workbench import gaincheck, gains, lmi, sampling, simulation

FAST = dict(grid=5, r_points=(4,), delta=0.1, validation_factor=1)


@pytest.fixture(scope="module")
def coils():
    return wb.load_model("coils")


@pytest.fixture(scope="module")
def design(coils):
    d = gains.run(coils, gains.GainOptions(**FAST))
    assert d.feasible, d.reason
    return d


def _closed_loop_fd(model, gain, x, r, theta, h=1e-7):
    """A_cl = df/dx − L(x, ū, θ̄) dh/dx by central differences at the plant (u held)."""
    th0 = np.asarray(model.theta_nominal, float)
    uk = np.array(model.U(x, r, theta)).ravel()
    ub = np.array(model.U(x, r, th0)).ravel()
    n = model.n_x
    A = np.zeros((n, n))
    C = np.zeros((model.n_y, n))
    for i in range(n):
        dx = np.zeros(n)
        dx[i] = h
        A[:, i] = (np.array(model.f(x + dx, uk, theta)).ravel()
                   - np.array(model.f(x - dx, uk, theta)).ravel()) / (2 * h)
        C[:, i] = (np.array(model.h(x + dx, uk, theta)).ravel()
                   - np.array(model.h(x - dx, uk, theta)).ravel()) / (2 * h)
    L = np.array(gain(x, ub, th0))
    return A - L @ C


def test_the_lmi_s2_is_the_one_step_contraction():
    """(S2) at a (P, Y, t) is PSD exactly when (I + T A_cl)ᵀ P (I + T A_cl) ⪯ c P − T t I
    (the Schur complement), on random data, both signs."""
    import cvxpy as cp

    rng = np.random.default_rng(3)
    n, K, Ts = 2, 40, 0.01
    A = rng.normal(scale=30.0, size=(K, n, n))
    G = rng.normal(scale=30.0, size=(K, n, n))
    EP, EY = lmi.basis("diagonal-jt", n, n)
    z = cp.Variable(2 * n + 1)
    P = sum(z[a] * EP[a] for a in range(n))
    c = 0.97
    cons = lmi.sampled_constraints(A, G, EP, EY, z, P, c, Ts, with_t=True)
    agree = 0
    for _ in range(20):
        p = rng.uniform(0.2, 2.0, n)
        y = rng.normal(scale=0.5, size=n) * p
        t = rng.uniform(-0.5, 0.5)
        z.value = np.concatenate([p, y, [t]])
        Pn, lam = np.diag(p), y / p
        for k in range(K):
            F = np.eye(n) + Ts * (A[k] - lam[:, None] * G[k])
            direct = np.linalg.eigvalsh(c * Pn - Ts * t * np.eye(n) - F.T @ Pn @ F)[0]
            M = cons[k].args[0].value
            block = np.linalg.eigvalsh((M + M.T) / 2)[0]
            if abs(direct) > 1e-9:
                assert (block >= -1e-12) == (direct >= 0), (k, block, direct)
                agree += 1
    assert agree > 100


def test_sampled_map_and_rate_match_their_definitions():
    """RK4's map is the 4th-order Taylor polynomial of exp(T A); the sampled rate of a
    normal map is −ln|λ|max / T."""
    A = np.array([[[-40.0, 10.0], [-10.0, -40.0]]])
    Ts = 0.01
    F = gaincheck.sampled_map(A, Ts, "rk4")
    w, V = np.linalg.eig(Ts * A[0])
    R = lambda z: 1 + z + z ** 2 / 2 + z ** 3 / 6 + z ** 4 / 24  # noqa: E731
    np.testing.assert_allclose(F[0], (V @ np.diag(R(w)) @ np.linalg.inv(V)).real, atol=1e-14)
    Fe = gaincheck.sampled_map(A, Ts, "euler")
    rate = gaincheck.sampled_alpha(Fe, np.eye(2), Ts)[0]
    assert rate == pytest.approx(-math.log(abs(1 + Ts * (-40 + 10j))) / Ts, rel=1e-12)


def test_coils_design_contracts_for_the_update_that_runs(coils, design):
    """At held-out scenarios (a fresh random refinement of the grid, Jacobians by finite
    differences) the Euler map at 200 Hz contracts in P's norm by at least e^(−α T_s)."""
    Ts = 1 / coils.sensor.sensing_rate_hz
    assert design.sensing_period_s == pytest.approx(Ts)
    assert design.to_json()["sampled_update"]["integrator"] == "euler"
    assert design.design.summary(design.min_alpha)["max_spectral_radius"] < 1
    held = sampling.refined_scenarios(design.design.scenarios, 3, 150, seed=11)
    Lc = np.linalg.cholesky(design.P)
    rho, norm = [], []
    X, R, TH = held.arrays(np.arange(held.n))
    for k in range(held.n):
        Acl = _closed_loop_fd(coils, design.gain_function, X[:, k], R[:, k], TH[:, k])
        F = np.eye(2) + Ts * Acl
        rho.append(np.abs(np.linalg.eigvals(F)).max())
        norm.append(np.linalg.norm(Lc.T @ F @ np.linalg.inv(Lc.T), 2))
    assert max(rho) < 1
    # the validation set is off here: allow the drop between grid points the certified
    # α of a validated design would include (a few per cent of the rate)
    assert max(norm) <= math.exp(-0.9 * design.alpha * Ts)


def test_a_continuous_only_design_diverges_sampled_and_the_sampled_one_does_not(coils, design):
    """The simulated observer (exact plant, no noise, 200 Hz) from 0.07 mm next to the
    axis: the sampled design's error stays below its start and decays; a design certified
    for a near-continuous update (T_s = 1 µs) grows with alternating sign."""
    cont = gains.synthesize_gains(
        coils.select(components=list(design.outputs)) if design.outputs != tuple(
            coils.output_names) else coils,
        design.design.scenarios, "diagonal-jt", sensing_period=1e-6)
    assert cont.feasible
    assert cont.alpha > design.alpha * 1.2        # faster, on paper
    x0 = (0.0005, 0.0)
    opts = simulation.SimulationOptions(
        scenario="circle", size_m=0.004, ic_m=x0, xhat0_m=(x0[0] + 7e-5, x0[1]), duration_s=0.3,
        seeds=1, noise_std_T=0.0, quantum_T=0.0, estimators=("observer",))
    errs = {}
    for name, d in (("sampled", design), ("continuous", cont)):
        res = simulation.run(coils, d.to_gain(), opts)
        e = np.linalg.norm(res.estimates["observer"][0] - res.plant.x, axis=1)
        errs[name] = e
    e = errs["sampled"]
    assert e.max() <= 7e-5 * math.sqrt(np.linalg.cond(design.P)) * 1.01
    assert e[-1] < 1e-6
    assert errs["continuous"].max() > 3 * 7e-5


def test_a_model_sensed_at_100_hz_is_certified_for_100_hz_or_refused(tmp_path, coils):
    """The same machinery on a model package whose hardware senses at 100 Hz: the design
    either certifies the 100 Hz update (ρ < 1 everywhere it checked) or is infeasible
    naming the sensing rate; asking 2/T_s of it is refused naming the knob."""
    pkg = tmp_path / "coils100"
    shutil.copytree(coils.definition.params_file.parent, pkg)
    init = pkg / "__init__.py"
    text = init.read_text()
    assert "sensing_rate_hz=200.0" in text
    init.write_text(text.replace("sensing_rate_hz=200.0", "sensing_rate_hz=100.0"))
    m = wb.load_model(str(pkg))
    assert m.sensor.sensing_rate_hz == 100.0
    d = gains.run(m, gains.GainOptions(**FAST))
    s = d.design.summary(d.min_alpha)
    assert s["sensing_period_s"] == pytest.approx(0.01)
    if d.feasible:
        assert s["max_spectral_radius"] < 1 and s["n_sampled_unstable"] == 0
        assert d.alpha < 2 / 0.01
    else:
        assert "sensing rate" in d.reason
    bad = gains.run(m, gains.GainOptions(**FAST, objective="noise", min_alpha_per_s=150.0,
                                         max_rounds=2, solvers=("CLARABEL",)))
    assert bad.verdict == "infeasible"
    assert "a higher sensing rate" in bad.reason and "100 Hz" in bad.reason
    assert "gain_bound_m_s" not in bad.reason           # the noise objective does not use it


def test_the_milliroller_certificate_is_unchanged_by_sampling():
    """At 940 Hz the milli-roller's local rates are slow (T_s‖A_cl‖ < 0.003): the sampled
    rate is not below the continuous one, and (S2) is never added."""
    m = wb.load_model("milliroller")
    d = gains.run(m, gains.GainOptions(grid=5, r_points=(4, 4, 2), validation_factor=1,
                                       structure="diagonal-jt"))
    s = d.design.summary(d.min_alpha)
    assert s["min_alpha_sampled"] >= s["min_alpha_continuous"]
    assert all(r.get("n_sampled", 0) == 0 for r in d.solver["rounds"])
    assert s["max_spectral_radius"] < 1


def test_codegen_refuses_a_loop_slower_than_the_certified_rate(coils, design, tmp_path):
    """The generated loop at 100 Hz for a gain certified at 200 Hz: one line naming
    loc_rate and the certified rate; at 200 Hz it builds."""
    from workbench import codegen as cg
    from workbench.errors import ParameterError

    gain = design.to_gain()
    with pytest.raises(ParameterError, match=r"loc_rate_hz: expected at least 200 Hz"):
        cg.run(coils, gain, cg.CodegenOptions.for_model(coils, loc_rate_hz=100.0))
    code = cg.run(coils, gain, cg.CodegenOptions.for_model(coils))
    assert code.files
