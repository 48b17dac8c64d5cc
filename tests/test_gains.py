"""Gain synthesis: closed-form recoveries, numpy re-check of the certificate, contract files."""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import workbench as wb
from workbench import bulk, gaincheck, gainlaws, sampling
from workbench import certificate as cf
from workbench import gains as g
from workbench.cli import gains as gains_cli
from workbench.cli import main
from workbench.errors import ParameterError, SelectionError
from workbench.io import MARKER, read_gain_dir
from workbench.report import gains as gains_report

LINEAR = Path(__file__).parent / "gains_linear"
# parameters of tests/gains_linear/params.toml
A1, A2, C1, C2, K, SIGMA = 0.5, -0.2, 1.0, 2.0, 2.0, 0.1
DELTA = 0.1
BOUND = 0.1  # state unit / s


def worst_a(a):
    """Largest a over the vertices a (1 ± Δ) (the least stable plant)."""
    return max(a * (1 - DELTA), a * (1 + DELTA))


# --------------------------------------------------------------------------- closed forms
def test_diagonal_recovers_closed_form_gain_interval():
    # A_cl = diag(a_i - l_i c_i (k + cos r)); with |l_i| σ <= b and k > 1 the best decay
    # rate is min_i (c_i (k - 1) b / σ - max a_i), reached with l_1 = b / σ; l_2 only
    # has to lie in [(max a_2 + α) / (c_2 (k - 1)), b / σ].
    m = wb.load_model(LINEAR)
    S = sampling.scenario_grid(m, 3, [8], DELTA, ["a1", "a2"])
    d = g.synthesize_gains(m, S, "diagonal", gain_bound_m_s=BOUND)
    alphas = [c * (K - 1) * BOUND / SIGMA - worst_a(a) for a, c in ((A1, C1), (A2, C2))]
    expected = min(alphas)
    assert d.verdict == "feasible"
    assert d.alpha == pytest.approx(expected, rel=1e-6)
    assert d.alpha_solver == pytest.approx(expected, rel=5e-3)
    assert d.gain[0] == pytest.approx(BOUND / SIGMA, rel=1e-6)
    lo2 = (worst_a(A2) + expected) / (C2 * (K - 1))
    assert lo2 - 1e-9 <= d.gain[1] <= BOUND / SIGMA + 1e-9
    # eq. (15) at every scenario is the eigenvalue a_i - l_i c_i (k + cos r) < -α
    assert d.design.max_re.max() == pytest.approx(-expected, rel=1e-6)
    assert d.solver["final_status"].endswith(": optimal")


def test_full_structure_matches_diagonal_optimum_on_decoupled_system():
    # Off-diagonal entries only couple the states; the spectral bound ‖L Σ^½‖ <= b admits
    # the diagonal optimum (P = I), so the certified rate is the same closed form.
    m = wb.load_model(LINEAR)
    S = sampling.scenario_grid(m, 3, [8], DELTA, ["a1", "a2"])
    d = g.synthesize_gains(m, S, "full", gain_bound_m_s=BOUND)
    expected = min(C1 * (K - 1) * BOUND / SIGMA - worst_a(A1),
                   C2 * (K - 1) * BOUND / SIGMA - worst_a(A2))
    assert d.verdict == "feasible"
    assert d.alpha == pytest.approx(expected, rel=5e-3)
    assert np.linalg.norm(d.gain * SIGMA, 2) <= BOUND * (1 + 1e-6)


def test_sign_change_defeats_constant_gain_but_not_jt_gain():
    # k = 0: y_i = c_i cos(r) x_i changes sign over the turn. A constant gain must
    # stabilise a_i ∓ l_i c_i |cos r| at once: the best is l = 0, α = -max a_1.
    # L = Λ J_hᵀ Σ⁻¹ sees c_i² cos² r >= 0; on r = π/4 + jπ/2 (|cos r| = 1/√2) with
    # |λ_i| max|J_i| / σ <= b the best rate is min_i (b c_i / (σ √2) - max a_i).
    m = wb.load_model(LINEAR, overrides={"k": 0.0})
    S = sampling.scenario_grid(m, 3, [4], DELTA, ["a1", "a2"], offset=0.5)
    diag = g.synthesize_gains(m, S, "diagonal", gain_bound_m_s=BOUND)
    assert diag.verdict == "infeasible"
    assert diag.alpha_solver == pytest.approx(-worst_a(A1), rel=5e-3)
    assert np.all(np.abs(diag.gain) < 1e-6)
    assert "sign" in diag.reason or "(15) fails" in diag.reason
    jt = g.synthesize_gains(m, S, "diagonal-jt", gain_bound_m_s=BOUND)
    expected = min(BOUND * c / (SIGMA * math.sqrt(2)) - worst_a(a) for a, c in ((A1, C1), (A2, C2)))
    assert jt.verdict == "feasible"
    assert jt.alpha == pytest.approx(expected, rel=1e-6)
    assert jt.injected_noise_std.max() <= BOUND * (1 + 1e-6)


def test_infeasible_design_exits_nonzero_and_report_says_so(tmp_path, capsys):
    out = tmp_path / "gd"
    rc = main(["gains", "--model", str(LINEAR), "--set", "k=0", "--structure", "diagonal",
               "--grid", "3", "--r-points", "8", "--delta", "0.1", "--vary", "a1,a2",
               "--gain-bound", "100", "--quiet", "--out", str(out)])
    assert rc == 1
    assert "infeasible" in capsys.readouterr().err
    meta = json.loads((out / "gains.json").read_text())
    assert meta["verdict"] == "infeasible"
    assert meta["design_check"]["n_violations"] > 0
    assert not (out / "gain.casadi").exists()
    html = (out / "report.html").read_text()
    assert "Verdict: INFEASIBLE" in html and "Violating scenarios" in html
    assert "data:image/png;base64," in html


def test_refined_validation_set_excludes_design_pairs():
    m = wb.load_model(LINEAR)
    S = sampling.scenario_grid(m, 3, [4], 0.1, ["a1"], offset=0.5)
    V = sampling.refined_scenarios(S, 2)
    xs, rs, _ = S.arrays(np.arange(S.n))
    xv, rv, _ = V.arrays(np.arange(V.n))
    design_pairs = {tuple(np.round(np.r_[a, b], 12)) for a, b in zip(xs.T, rs.T, strict=True)}
    valid_pairs = {tuple(np.round(np.r_[a, b], 12)) for a, b in zip(xv.T, rv.T, strict=True)}
    assert not design_pairs & valid_pairs
    # 5 x 5 positions x 8 r values, minus the 3 x 3 x 4 design pairs, times 3 vertices
    assert V.n == (25 * 8 - 9 * 4) * 3
    assert len(V.positions) == 25 and np.allclose(np.diff(np.unique(rv)), np.pi / 4)
    W = sampling.refined_scenarios(S, 2, samples=50, seed=0)
    assert W.n == 50 and set(W.subset) <= set(V.subset)


def test_usage_errors():
    m = wb.load_model(LINEAR)
    S = sampling.scenario_grid(m, 2, [2], 0.0, [])
    with pytest.raises(ParameterError, match="structure"):
        g.synthesize_gains(m, S, "triangular")
    with pytest.raises(ParameterError, match="gain_bound"):
        g.synthesize_gains(m, S, "diagonal", gain_bound_m_s=-1.0)
    with pytest.raises(ParameterError, match="delta"):
        sampling.scenario_grid(m, 3, [4], 1.5, ["a1"])
    with pytest.raises(ParameterError, match="unknown"):
        sampling.scenario_grid(m, 3, [4], 0.1, ["nope"])
    m1 = m.select(components=["y1"])
    with pytest.raises(SelectionError, match="diagonal"):
        g.synthesize_gains(m1, S, "diagonal")
    assert main(["gains", "--model", str(LINEAR), "--grid", "1", "--out", "/nonexistent/x"]) == 2


def test_envelope_keeps_exactly_the_scenarios_whose_plants_roll_synchronously():
    """within_envelope drops the scenarios where the plant's k_sync (the torque factor of
    full synchronism, checked against an independent solve in test_model) exceeds the
    bound, evaluated here one scenario at a time rather than by the bulk evaluator; the
    nominal plant lies inside everywhere; a refined (subset) set is restricted the same."""
    m = wb.load_model("milliroller")
    S = sampling.scenario_grid(m, 3, [2, 4, 2], 0.2, ["eta", "R", "m_r", "m_a"])
    V = sampling.refined_scenarios(S, 2, samples=300, seed=1)

    def k_sync(sset):
        out = []
        for k in range(sset.n):
            x, r, th = (a[:, 0] for a in sset.arrays([k]))
            out.append(float(m.extras["k_sync"](x, m.U(x, r, th), th)))
        return np.array(out)

    for sset in (S, V):
        ks = k_sync(sset)
        E = sampling.within_envelope(m, sset, {"k_sync": 0.95})
        full = np.arange(sset.n) if sset.subset is None else sset.subset
        np.testing.assert_array_equal(E.subset, full[ks <= 0.95])
        assert 0 < E.definition["n_outside_envelope"] == sset.n - E.n
        assert E.definition["envelope"] == {"k_sync": 0.95}
        assert np.all(ks[sset.unravel(np.arange(sset.n))[2] == 0] <= 0.92)
    assert sampling.within_envelope(m, S, {}) is S


def test_envelope_errors_name_the_key_and_the_expectation(tmp_path, capsys):
    m = wb.load_model("milliroller")
    S = sampling.scenario_grid(m, 2, [2, 2, 2], 0.0, [])
    with pytest.raises(ParameterError, match="envelope key.*k_sync.*'nope'"):
        sampling.within_envelope(m, S, {"nope": 1.0})
    with pytest.raises(ParameterError, match="envelope.k_sync"):
        sampling.within_envelope(m, S, {"k_sync": float("nan")})
    with pytest.raises(ParameterError, match="keep some"):
        sampling.within_envelope(m, S, {"k_sync": 0.0})
    with pytest.raises(ParameterError, match="envelope"):
        g.GainOptions(envelope={"k_sync": "high"})
    lin = wb.load_model(LINEAR)  # a model without state extras
    with pytest.raises(ParameterError, match="it has none"):
        g.run(lin, g.GainOptions(envelope={"k_sync": 1.0}, grid=3, r_points=(4,)))
    for flag in ("nope=1", "k_sync", "k_sync=inf"):
        out = tmp_path / flag.replace("=", "_")
        assert main(["gains", "--envelope", flag, "--grid", "2", "--out", str(out)]) == 2
        assert "envelope" in capsys.readouterr().err
        assert not out.exists()


# --------------------------------------------------------------------------- the stage API
def _gains_parser():
    parser = argparse.ArgumentParser()
    gains_cli.add_command(parser.add_subparsers())
    return parser


def gains_cli_help(flag: str) -> str:
    """The help text of one flag of ``workbench gains``."""
    sub = next(a for a in _gains_parser()._actions if a.choices and "gains" in a.choices)
    return next(a.help for a in sub.choices["gains"]._actions if flag in a.option_strings)


def test_options_hold_the_cli_defaults():
    o = g.GainOptions()
    assert (o.structure, o.grid, o.r_points, o.delta, o.vary) == ("diagonal-jt", None, None, 0.2,
                                                                  None)
    assert (o.gain_bound_m_s, o.min_alpha_per_s) == (0.02, 0.01)
    assert (o.validation_factor, o.validation_samples, o.seed) == (2, 400_000, 0)
    assert sampling.default_grid(2) == 11 and sampling.default_grid(3) == 5
    # a flag left out is None (it keeps the options' or design.toml's value); --help shows
    # the options' default (the gain bound in mm/s at the edge)
    args = _gains_parser().parse_args(["gains", "--out", "x"])
    assert args.gain_bound is None
    assert "[mm/s]" in gains_cli_help("--gain-bound") and "(default: 20)" in gains_cli_help(
        "--gain-bound")
    assert gains_cli.options_from_args(args) == o
    args = _gains_parser().parse_args(["gains", "--out", "x", "--gain-bound", "100", "--vary",
                                       "", "--r-points", "4,2", "--validation-samples", "0"])
    o2 = gains_cli.options_from_args(args)
    assert (o2.gain_bound_m_s, o2.vary, o2.r_points, o2.validation_samples) == (0.1, (), (4, 2),
                                                                                None)
    for key, value in (("structure", "triangular"), ("grid", 1), ("r_points", (0,)),
                       ("delta", 1.0), ("vary", "eta"), ("gain_bound_m_s", 0.0),
                       ("min_alpha_per_s", -1.0), ("validation_factor", 0),
                       ("validation_samples", 0), ("seed", -1), ("initial", 0), ("solvers", ())):
        with pytest.raises(ParameterError, match=key):
            g.GainOptions(**{key: value})


def test_run_designs_what_synthesize_gains_does_and_hands_its_gain_on(tmp_path):
    m = wb.load_model(LINEAR)
    opts = g.GainOptions(structure="diagonal", grid=3, r_points=(8,), delta=DELTA,
                         vary=("a1", "a2"), gain_bound_m_s=BOUND, validation_factor=1)
    d = g.run(m, opts)
    ref = g.synthesize_gains(m, sampling.scenario_grid(m, 3, [8], DELTA, ["a1", "a2"]),
                             "diagonal", gain_bound_m_s=BOUND)
    assert d.verdict == "feasible" and d.validation is None and d.note is None
    assert d.alpha == ref.alpha
    np.testing.assert_array_equal(d.gain, ref.gain)
    gain = d.to_gain()
    assert (gain.kind, gain.alpha, gain.outputs, gain.source) == ("design", d.alpha, d.outputs,
                                                                  "synthesized")
    assert gain.info["verdict"] == "feasible" and gain.model_identity == m.identity
    assert gainlaws.check_gain(m, gain).output_names == list(d.outputs)
    # saved and loaded through the gain-directory contract: the same gain
    gains_report.save(d, tmp_path)
    sel, loaded = gainlaws.load_gain(m, tmp_path)
    assert (loaded.alpha, loaded.outputs, loaded.structure) == (gain.alpha, gain.outputs,
                                                                "diagonal")
    np.testing.assert_array_equal(loaded.P, gain.P)
    x, u = np.array([0.3, -0.2]), np.array([0.5])
    np.testing.assert_array_equal(np.array(loaded.L(x, u, m.theta_nominal)),
                                  np.array(gain.L(x, u, m.theta_nominal)))
    assert "Verdict: FEASIBLE" in (tmp_path / gains_report.REPORT_FILE).read_text()
    # an infeasible design is not handed on (its directory has no gain.casadi either)
    bad = g.run(wb.load_model(LINEAR, overrides={"k": 0.0}), opts)
    assert bad.verdict == "infeasible"
    with pytest.raises(ParameterError, match="feasible"):
        bad.to_gain()


def test_run_chooses_the_diagonal_outputs_and_says_so():
    m = wb.load_model("milliroller").select(sensors=[5, 6])
    d = g.run(m, g.GainOptions(structure="diagonal", grid=3, r_points=(2, 2, 1), delta=0.0,
                               validation_factor=1))
    assert len(d.outputs) == m.n_x and set(d.outputs) <= set(m.output_names)
    assert d.note is not None and all(o in d.note for o in d.outputs)
    assert d.note in gains_report.gain_report(d)


def test_cli_replaces_only_its_own_output(tmp_path):
    cmd = ["gains", "--model", str(LINEAR), "--structure", "diagonal", "--grid", "3",
           "--r-points", "8", "--delta", "0.1", "--vary", "a1,a2", "--gain-bound", "100",
           "--validation-factor", "1", "--quiet", "--no-report", "--out"]
    out = tmp_path / "g"
    assert main([*cmd, str(out)]) == 0
    assert main([*cmd, str(out)]) == 0  # a rerun replaces what it wrote
    assert (out / "gain.casadi").is_file() and (out / MARKER).is_file()
    assert not (out / gains_report.REPORT_FILE).exists()
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep")
    assert main([*cmd, str(foreign)]) == 2
    assert [p.name for p in foreign.iterdir()] == ["notes.txt"]


# --------------------------------------------------------------------------- milli-roller
@pytest.fixture(scope="module")
def roller():
    m = wb.load_model("milliroller")
    S = sampling.scenario_grid(m, 5, [4, 4, 2], 0.2, ["eta", "R", "m_r", "m_a"])
    V = sampling.refined_scenarios(S, 2, samples=20000, seed=3)
    d = g.synthesize_gains(m, S, "diagonal-jt", gain_bound_m_s=0.02, validation=V, initial=64,
                           max_add=64)
    return m, S, d


def _fd_jacobian(fn, x, u, th, h=1e-7):
    cols = []
    for j in range(len(x)):
        e = np.zeros(len(x))
        e[j] = h
        cols.append((np.array(fn(x + e, u, th)) - np.array(fn(x - e, u, th))).ravel() / (2 * h))
    return np.array(cols).T


def test_milliroller_certificate_rechecked_with_numpy(roller, tmp_path):
    m, S, d = roller
    assert d.verdict == "feasible", d.reason
    assert d.validation is not None and d.validation.scenarios.n > S.n
    gains_report.save(d, tmp_path, figures=False)
    L, meta = read_gain_dir(tmp_path)
    assert meta["verdict"] == "feasible" and meta["outputs"] == m.output_names
    assert meta["alpha"] == pytest.approx(d.alpha)
    P = np.array(meta["P"])
    assert np.all(np.linalg.eigvalsh(P) > 0)
    # Jacobians by central differences of f and h (not CasADi's AD), gain from the file
    rng = np.random.default_rng(1)
    alpha = 0.99 * meta["alpha"]
    for k in rng.choice(S.n, 60, replace=False):
        x, r, th = (a[:, 0] for a in S.arrays([k]))
        u = np.array(m.U(x, r, th)).ravel()
        ubar = np.array(m.U(x, r, m.theta_nominal)).ravel()
        A = _fd_jacobian(m.f, x, u, th)
        C = _fd_jacobian(m.h, x, u, th)
        Acl = A - np.array(L(x, ubar, m.theta_nominal)) @ C
        assert np.linalg.eigvals(Acl).real.max() < -alpha
        Q = Acl.T @ P + P @ Acl + 2 * alpha * P
        assert np.linalg.eigvalsh(Q).max() < 0


def test_lyapunov_matrix_negative_definite_at_every_scenario(roller, tmp_path):
    # rebuilt here from the model's f, h, U and the saved gain only (no gains internals)
    m, S, d = roller
    gains_report.save(d, tmp_path, figures=False)
    L = ca.Function.load(str(tmp_path / "gain.casadi"))
    P = np.array(json.loads((tmp_path / "gains.json").read_text())["P"])
    x, u, th = m.x, m.u, m.theta
    r, tk = ca.SX.sym("r", len(m.scenario)), ca.SX.sym("tk", m.n_theta)
    fx = ca.Function("fx", [x, u, th], [ca.jacobian(m.f(x, u, th), x)])
    hx = ca.Function("hx", [x, u, th], [ca.jacobian(m.h(x, u, th), x)])
    uk, ub = m.U(x, r, tk), m.U(x, r, th)
    acl = ca.Function("acl", [x, r, tk, th], [fx(x, uk, tk) - L(x, ub, th) @ hx(x, uk, tk)])
    ks = np.arange(S.n)
    xs, rs, ths = S.arrays(ks)
    out = np.array(acl.map(S.n)(xs, rs, ths, m.theta_nominal))
    Acl = out.reshape(2, S.n, 2).transpose(1, 0, 2)
    alpha = d.alpha * (1 - 1e-6)
    Q = np.transpose(Acl, (0, 2, 1)) @ P + P @ Acl + 2 * alpha * P
    assert np.all(np.linalg.eigvalsh(P) > 0)
    assert np.linalg.eigvalsh(Q).max() < 0
    assert np.linalg.eigvals(Acl).real.max() < 0  # eq. (15)


def test_serialised_gain_equals_in_memory_gain(roller, tmp_path):
    m, S, d = roller
    path = tmp_path / "gain.casadi"
    d.gain_function.save(str(path))
    L = ca.Function.load(str(path))
    assert L.name() == "L" and L.name_in() == ["x", "u", "theta"] and L.name_out() == ["L"]
    assert L.size_out(0) == (m.n_x, m.n_y)
    rng = np.random.default_rng(2)
    for _ in range(20):
        x = rng.uniform(*m.workspace.T)
        u = np.array(m.U(x, [*rng.uniform(0, 2 * np.pi, 2), 4 * np.pi], m.theta_nominal)).ravel()
        np.testing.assert_array_equal(np.array(L(x, u, m.theta_nominal)),
                                      np.array(d.gain_function(x, u, m.theta_nominal)))
    # and it is the documented map diag(Λ) J_hᵀ Σ⁻¹
    x, u = np.array([0.01, -0.005]), m.u_nominal
    J = np.array(gainlaws.output_jacobian(m)(x, u, m.theta_nominal))
    np.testing.assert_allclose(np.array(L(x, u, m.theta_nominal)),
                               np.diag(d.gain) @ J.T / m.noise_std[None, :] ** 2, rtol=1e-12)


def test_cutting_plane_matches_one_problem_over_all_scenarios(roller):
    m, S, d = roller
    full = g.synthesize_gains(m, S, "diagonal-jt", gain_bound_m_s=0.02, initial=S.n)
    assert full.solver["rounds"][0]["n_active"] == S.n
    assert d.solver["rounds"][0]["n_active"] < S.n
    assert d.alpha_solver == pytest.approx(full.alpha_solver, rel=1e-2)


def test_constant_gain_infeasible_over_full_actuator_turn(roller):
    # the roller's dipole follows the actuator field, so ∂h/∂x flips sign over a turn
    m, S, _ = roller
    m2 = m.select(components=["B_s5_z", "B_s6_z"])
    d = g.synthesize_gains(m2, S, "diagonal", gain_bound_m_s=0.02)
    assert d.verdict == "infeasible"
    assert d.design.summary(d.min_alpha)["n_wrong_sign_injection"] > 0 or \
        np.all(np.abs(d.gain) < 1e-3 * 0.02 / 1e-5)


def test_cli_writes_contract(tmp_path):
    out = tmp_path / "g"
    # the rate objective explicitly: the milli-roller's design.toml chooses the noise design
    # at 0.15 1/s, which a 2 x 2 x 1 (heading, phase, rate) grid cannot certify between its
    # points
    rc = main(["gains", "--grid", "3", "--r-points", "2,2,1", "--delta", "0.1",
               "--validation-factor", "2", "--objective", "rate", "--quiet", "--out", str(out)])
    assert rc == 0
    meta = json.loads((out / "gains.json").read_text())
    for key in ("structure", "outputs", "alpha", "model", "verdict"):
        assert key in meta
    # design.toml's structure (a flag left out takes it)
    assert meta["structure"] == "whitened-jt" and meta["verdict"] == "feasible"
    L = ca.Function.load(str(out / "gain.casadi"))
    m = wb.load_model("milliroller").select(components=meta["outputs"])
    assert L.size_out(0) == (m.n_x, m.n_y)
    assert "Verdict: FEASIBLE" in (out / "report.html").read_text()


# --------------------------------------------------------------------------- noise objective
TS = 1e-3  # sensing period of the noise tests, s


def _noise_closed_form(a, c, alpha):
    """Scalar state ė = (a − l c) e − T_s l n, n ~ N(0, σ²) per sample, worst a, c: the
    bound T_s σ² l² / (2 (l c − a)) is smallest at l = 2a/c (a > 0) and must keep
    l c − a >= α, hence l* = max(2a/c, (α + a)/c)."""
    lv = max(2 * a / c if a > 0 else 0.0, (alpha + a) / c)
    return lv, TS * SIGMA ** 2 * lv ** 2 / (2 * (lv * c - a))


def test_noise_objective_recovers_closed_form_gain_and_bound():
    # decoupled states, worst scenario c_i (k − 1) at r = π and the largest a_i vertex
    m = wb.load_model(LINEAR)
    S = sampling.scenario_grid(m, 3, [8], DELTA, ["a1", "a2"])
    alpha = 1.0
    d = g.synthesize_gains(m, S, "diagonal", min_alpha=alpha, objective="noise",
                           alpha_margin=0, sensing_period=TS)
    assert d.verdict == "feasible" and d.objective == "noise"
    assert d.alpha >= alpha * (1 - 1e-6)
    for i, (a, c) in enumerate(((A1, C1), (A2, C2))):
        lv, bound = _noise_closed_form(worst_a(a), c * (K - 1), alpha)
        assert d.gain[i] == pytest.approx(lv, rel=1e-4)
        # the certified bound is the discrete recursion's: above the continuous closed
        # form by the factor 1 + O(T_s (l c − a)), here < 0.1 %
        assert bound <= d.noise_cov[i, i] <= bound * 1.001
    assert d.noise_cov[0, 1] == pytest.approx(0.0, abs=1e-15)
    # the rate design has a larger certified noise bound than the noise design at its α
    r = g.synthesize_gains(m, S, "diagonal", gain_bound_m_s=BOUND, sensing_period=TS)
    n = g.synthesize_gains(m, S, "diagonal", min_alpha=r.alpha * (1 - 1e-4), alpha_margin=0,
                           objective="noise", sensing_period=TS)
    assert n.alpha >= r.alpha * (1 - 2e-4) and np.trace(r.noise_cov) > np.trace(n.noise_cov)


def test_noise_bound_is_the_worst_exact_discrete_covariance():
    # Independent of the LMI: at every scenario of this time-invariant linear model the
    # exact steady-state covariance of e⁺ = (I + T_s A_cl) e − T_s L n solves a discrete
    # Lyapunov equation (scipy); the certified bound must dominate all of them and be
    # reached at the worst one.
    from scipy.linalg import solve_discrete_lyapunov

    m = wb.load_model(LINEAR)
    S = sampling.scenario_grid(m, 3, [8], DELTA, ["a1", "a2"])
    d = g.synthesize_gains(m, S, "diagonal-jt", min_alpha=0.8, objective="noise",
                           sensing_period=TS)
    assert d.verdict == "feasible"
    Acl, _, _, Q = bulk.evaluate_scenarios(gaincheck.check_function(m, d.gain_function), S)
    exact = np.array([solve_discrete_lyapunov(np.eye(2) + TS * A, TS ** 2 * q)
                      for A, q in zip(Acl, Q, strict=True)])
    gap = np.linalg.eigvalsh(d.noise_cov[None] - exact)[:, 0]
    assert gap.min() >= -1e-12 * np.trace(d.noise_cov)
    # reached (one scalar scales the solver's X: tight in the binding direction)
    worst = np.linalg.eigvalsh(np.linalg.solve(d.noise_cov, exact.max(axis=0)))
    ratio = max(exact[:, i, i].max() / d.noise_cov[i, i] for i in range(2))
    assert ratio == pytest.approx(1.0, rel=1e-6), worst


def test_noise_objective_options_and_cli():
    assert g.GainOptions().objective == "rate"
    for key, value in (("objective", "fast"), ("sensing_rate_hz", 0.0)):
        with pytest.raises(ParameterError, match=key):
            g.GainOptions(**{key: value})
    args = _gains_parser().parse_args(["gains", "--out", "x", "--objective", "noise",
                                       "--min-alpha", "0.5"])
    o = gains_cli.options_from_args(args)
    assert (o.objective, o.min_alpha_per_s) == ("noise", 0.5)
    with pytest.raises(SystemExit) as exc:
        _gains_parser().parse_args(["gains", "--out", "x", "--objective", "fast"])
    assert exc.value.code == 2
    m = wb.load_model(LINEAR)
    S = sampling.scenario_grid(m, 2, [2], 0.0, [])
    with pytest.raises(ParameterError, match="objective"):
        g.synthesize_gains(m, S, "diagonal", objective="fast")
    with pytest.raises(ParameterError, match="sensing_period"):
        g.synthesize_gains(m, S, "diagonal", objective="noise", sensing_period=-1.0)


def test_milliroller_noise_design_is_validated_beats_rate_bound_and_predicts(roller):
    # coarse sets (grid 5, r 4 x 4, 17 vertices; 20 000 refined validation scenarios)
    from workbench import simulation as sim

    m, S, rate = roller
    # run() redesigns with a larger margin when the validation set certifies less than A
    # (on this coarse r grid the default 20 % margin is not enough)
    d = g.run(m, g.GainOptions(objective="noise", min_alpha_per_s=0.1, grid=5, r_points=(4, 4, 2),
                               validation_samples=20000, seed=3, initial=64, max_add=64))
    assert d.verdict == "feasible", d.reason
    assert (d.note is None or "redesigned" in d.note) and d.validation.scenarios.n == 20000
    assert d.alpha >= 0.1
    assert np.all(np.isfinite(d.noise_cov))
    # the rate design (gain at its bound) certifies a larger noise error
    assert d.noise_bound_rms < 0.5 * rate.noise_bound_rms
    # simulated from I.C.2 (nominal plant, 10 µT): the steady-state error stays below the
    # certified RMS bound, and the phase-averaged local rate predicts the time to 0.5 mm
    ic = (-5e-3, 5e-3)
    res = sim.run(m, d.to_gain(), sim.SimulationOptions(
        scenario="circle", ic_m=ic, duration_s=8.0, seeds=1, threshold_m=0.5e-3,
        window_s=0.02, estimators=("observer",)))
    met = res.metrics["observer"][0]
    err = np.linalg.norm(res.estimates["observer"][0] - res.plant.x, axis=1)
    assert met.converged and err[res.plant.t > 5.0].mean() < d.noise_bound_rms
    t_pred = cf.predicted_time(d, ic, math.hypot(*ic), average=m.scenario_index("phase"))
    assert met.convergence_s / 3 <= t_pred <= 3 * met.convergence_s
    # the worst-over-phase rate is a (much) more conservative guarantee
    assert cf.predicted_time(d, ic, math.hypot(*ic)) > t_pred


# --------------------------------------------------------------------------- what it predicts
def _vdot_over_v(m, d, x, r, theta_k, e, Ts=None):
    """V̇/V of the nonlinear error at one sample, straight from f, h and the gain function
    (not the certificate's kernel): ė = f(x+e) − f(x) − L(x, ū, θ̄)(h(x+e) − h(x)) at the
    plant's u_k, θ_k; with ``Ts`` the sampled (V(e + Ts ė) − V(e)) / (Ts V(e))."""
    x, e = np.asarray(x, float), np.asarray(e, float)
    uk = np.array(m.U(x, r, theta_k)).ravel()
    ub = np.array(m.U(x, r, m.theta_nominal)).ravel()
    L = np.array(d.gain_function(x, ub, m.theta_nominal))
    f = lambda z: np.array(m.f(z, uk, theta_k)).ravel()  # noqa: E731
    h = lambda z: np.array(m.h(z, uk, theta_k)).ravel()  # noqa: E731
    ed = f(x + e) - f(x) - L @ (h(x + e) - h(x))
    if Ts is not None:
        en = e + Ts * ed
        return (en @ d.P @ en - e @ d.P @ e) / (Ts * (e @ d.P @ e))
    return 2 * e @ d.P @ ed / (e @ d.P @ e)


def test_rate_map_is_the_worst_local_rate_near_each_position(roller):
    from workbench import certificate as cf

    m, S, d = roller
    rm = cf.rate_map(d, m)
    ph = m.scenario_index("phase")
    assert rm["worst"].shape == (5, 5) and rm["phase_index"] == ph is not None
    # every checked scenario is near a grid position: the map's minimum is the certified α
    assert np.nanmin(rm["worst"]) == pytest.approx(d.alpha, rel=1e-12)
    step = np.array([np.diff(a).min() for a in S.axes])
    for i, j in ((0, 0), (2, 2), (1, 3)):
        p = np.array([S.axes[0][i], S.axes[1][j]])
        worst, per_phase = np.inf, {}
        for c in (d.design, d.validation):   # brute force over the scenarios near p
            s = c.scenarios
            ip, ir, _ = s.unravel(np.arange(s.n))
            close = np.all(np.abs(s.positions[ip] - p) <= step * (1 + 1e-9), axis=1)
            worst = min(worst, c.alpha_local[close].min())
            for phase in np.unique(np.round(s.r[ir[close], ph], 9)):
                sel = close & (np.round(s.r[ir, ph], 9) == phase)
                per_phase[phase] = min(per_phase.get(phase, np.inf), c.alpha_local[sel].min())
        assert rm["worst"][i, j] == pytest.approx(worst, rel=1e-12)
        assert rm["phase_mean"][i, j] == pytest.approx(np.mean(list(per_phase.values())),
                                                       rel=1e-12)


def test_certificate_predicts_the_time_and_its_region_attracts(roller, tmp_path):
    from workbench import certificate as cf
    from workbench import roa as ro
    from workbench import simulation as sim
    from workbench.report import simulation as rsim

    m, S, d = roller
    cert = cf.run(m, d, cf.CertificateOptions(scenario_samples=2000, duration_s=3.0,
                                                  boundary_points=6))
    # (1) the phase-averaged local rate predicts the simulated time to 0.5 mm from I.C.2
    # = (-5, 5) mm with the estimate at (0, 0) within 3x (issue #13; the worst-case α: ~10x)
    assert cert.initial_error_m == pytest.approx(math.hypot(5e-3, 5e-3), rel=1e-9)
    assert cert.simulated_s is not None and math.isfinite(cert.simulated_s)
    assert 1 / 3 <= cert.prediction_ratio <= 3, (cert.predicted_s, cert.simulated_s)
    assert cert.predicted_worst_s > cert.predicted_s
    # (2) the region is bounded by the dynamics, not by the sampling, and the sample that
    # bounds it fails V̇ <= -m V when recomputed from f, h and the gain function
    reg = cert.region
    assert reg.margin_per_s == d.alpha
    assert 1e-3 < reg.radius_min_m <= reg.radius_max_m < reg.sampled_max_m
    assert not reg.limited_by_sampling
    ff = reg.first_failure
    th = S.thetas[S.vertex_labels.index(ff["vertex"])]
    assert reg.sensing_period_s == pytest.approx(1 / m.sensor.sensing_rate_hz)
    again = _vdot_over_v(m, d, ff["x_m"], ff["r"], th, ff["error_m"], reg.sensing_period_s)
    assert again == pytest.approx(ff["vdot_over_v_per_s"], rel=1e-9)
    assert again > -reg.margin_per_s
    # off the samples (uniform positions, r and directions, on the certified boundary),
    # V still decreases
    rng = np.random.default_rng(7)
    w, Vp = np.linalg.eigh(d.P)
    ws = np.asarray(m.workspace)
    for _ in range(40):
        x = rng.uniform(ws[:, 0], ws[:, 1])
        r = rng.uniform(S.r.min(axis=0), S.r.max(axis=0))   # each coordinate's range
        thk = S.thetas[rng.integers(len(S.thetas))]
        ang = rng.uniform(0, 2 * np.pi)
        e = Vp @ np.diag(w ** -0.5) @ Vp.T @ np.array([np.cos(ang), np.sin(ang)])
        assert _vdot_over_v(m, d, x, r, thk, e * math.sqrt(reg.level),
                            reg.sensing_period_s) < 0
    # (3) observers started on the region's boundary (real simulation) converge, and their
    # error never leaves the region
    assert len(cert.boundary_converged) == 6 and cert.boundary_converged.all()
    assert np.all(cert.boundary_max_level <= 1 + 1e-3)
    # (4) the region travels with the gain (gains.json) and is drawn over the simulated
    # region of attraction, whose starts inside it all converge
    gain = cf.certified_gain(d, cert)
    ref = sim.build_reference(m, sim.SimulationOptions(duration_s=2.0).for_model(m))
    roa = ro.region_of_attraction(m, ref, gain, x0=ref.xbar[0], n=2,
                                   extent=0.65 * reg.radius_min_m, estimators=("observer",))
    assert roa.fraction["observer"] == 1.0
    assert roa.config["gain"]["certified_region"]["level"] == pytest.approx(reg.level)
    fig = rsim.plot_roa(roa, "roa")
    assert any(line.get_label().startswith("certified region") for line in fig.axes[0].lines)


def test_certificate_saved_as_its_own_stage_into_the_gain_directory(roller, tmp_path):
    # report.certificate.save adds the certificate (from its own run, not from the design)
    # to the gains.json report.gains.save wrote, after the design's entries, and writes
    # its vector figures; the gains report draws it when given
    from workbench import certificate as cf
    from workbench.report import certificate as rcf

    m, _, d = roller
    cert = cf.run(m, d, cf.CertificateOptions(scenario_samples=500, simulate=False,
                                              directions=8, shells=4))
    assert cert.design is d
    out = tmp_path / "g"
    written = gains_report.save(d, out, fmt="svg", certificate=cert)
    assert written[-1] == out / "gains.json" and all(p.is_file() for p in written)
    assert "certificate" not in json.loads((out / "gains.json").read_text())
    assert not (out / "certificate_rates.svg").exists()   # the certificate's own files
    assert "What the certificate predicts" in (out / "report.html").read_text()
    cwritten = rcf.save(cert, out, fmt="svg")
    assert cwritten[-1] == out / "gains.json"
    assert {p.name for p in cwritten[:-1]} == {"certificate_rates.svg",
                                               "certificate_region.svg"}
    data = json.loads((out / "gains.json").read_text())
    assert list(data) == [*d.to_json(), "certificate"]
    assert data["certificate"] == json.loads(json.dumps(cert.to_json()))
    with pytest.raises(ParameterError, match="gains.json"):
        rcf.save(cert, tmp_path)            # no gain directory there
    with pytest.raises(ParameterError, match="Certificate"):
        rcf.save(d, out)


def test_linear_error_dynamics_certify_every_shell_unless_the_margin_is_too_large():
    # y = c (k + cos r) x is linear in x: V̇/V = eᵀ He(P A_cl) e / eᵀPe <= -2 α_k < -α, so
    # every sampled shell passes; with a margin above every scenario's 2 α_k none does,
    # and the bounding sample's V̇/V is the closed-form linear one
    from workbench import certificate as cf

    m = wb.load_model(LINEAR)
    S = sampling.scenario_grid(m, 3, [8], DELTA, ["a1", "a2"])
    d = g.synthesize_gains(m, S, "diagonal", gain_bound_m_s=BOUND)
    reg = cf.certified_region(m, d, cf.CertificateOptions(directions=8, shells=4))
    assert reg.limited_by_sampling and reg.first_failure is None
    assert reg.radius_min_m == pytest.approx(2.0)  # the smallest workspace span
    big = 2 * d.design.alpha_local.max() + 1.0
    reg = cf.certified_region(m, d, cf.CertificateOptions(directions=8, shells=4,
                                                          margin_per_s=big))
    assert reg.level == 0 and reg.radius_min_m == 0
    ff = reg.first_failure
    thk = S.thetas[S.vertex_labels.index(ff["vertex"])]
    th = {n: thk[m.parameter_index(n)] for n in ("a1", "a2", "c1", "c2", "k")}
    gain_y = np.array([th["c1"], th["c2"]]) * (th["k"] + math.cos(ff["r"][0]))
    Acl = np.diag([th["a1"], th["a2"]] - d.gain * gain_y)
    e, Ts = np.asarray(ff["error_m"]), reg.sensing_period_s
    ed = Acl @ e   # the sampled condition: (V(e + Ts ė) − V(e)) / (Ts V(e))
    linear = (2 * e @ d.P @ ed + Ts * ed @ d.P @ ed) / (e @ d.P @ e)
    assert ff["vdot_over_v_per_s"] == pytest.approx(linear, rel=1e-9)
    assert ff["vdot_over_v_per_s"] > -big
    # sampled at 1 Hz the update e + T_s A_cl e overshoots where 1 + T_s λ(A_cl) < -1
    # (λ_1 = a_1 - l_1 c_1 (k + cos r) down to -2.45 1/s): the continuous-time region is
    # not the sampled observer's
    ts1 = cf.CertificateOptions(directions=8, shells=4, margin_per_s=0.01, sensing_rate_hz=1.0)
    assert cf.certified_region(m, d, ts1).level == 0
    assert cf.certified_region(m, d, replace(ts1, discrete=False)).limited_by_sampling
    # a model without planar references is certified and predicted, not simulated
    cert = cf.run(m, d, cf.CertificateOptions(directions=8, shells=4))
    assert cert.simulated_s is None and "heading" in cert.note
    assert cert.predicted_s > 0 and not len(cert.boundary_converged)


@pytest.mark.slow
def test_gains_cli_certificate_writes_it_into_gains_json_and_the_report(tmp_path):
    from tools import SMALL_GAINS

    out = tmp_path / "g"
    assert main(["gains", *SMALL_GAINS, "--certificate", "--out", str(out)]) == 0
    cert = json.loads((out / "gains.json").read_text())["certificate"]
    reg, pred = cert["region"], cert["prediction"]
    assert reg["radius_min_mm"] > 1 and reg["sensing_period_s"] > 0
    assert pred["initial_error_mm"] == pytest.approx(math.hypot(5, 5))
    assert 1 / 3 <= pred["ratio_predicted_over_simulated"] <= 3
    html = (out / "report.html").read_text()
    assert "What the certificate predicts" in html and "certified region" in html


@pytest.mark.parametrize("key,value", [("directions", 1), ("margin_per_s", -1.0),
                                       ("schedule", "x_hat"), ("scenario", "nowhere"),
                                       ("scenario_samples", 0), ("simulate", "yes")])
def test_certificate_options_name_the_bad_key(key, value):
    from workbench import certificate as cf

    with pytest.raises(ParameterError, match=key):
        cf.CertificateOptions(**{key: value})
    m = wb.load_model(LINEAR)
    from workbench.pipeline import parse_config

    with pytest.raises(ParameterError, match="certificate.directons"):
        parse_config({"certificate": {"directons": 4}}, m)
