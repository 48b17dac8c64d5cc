"""The trade-off sweep (issue #13 item 2), its report and config hooks, and the noise
synthesis on a 3-state model."""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import workbench as wb
from workbench import gains as g
from workbench import pipeline, tradeoff
from workbench.cli import main
from workbench.errors import ParameterError
from workbench.estimators import mean_norm
from workbench.report import tradeoff as rtd
from workbench.report.gains import save

COARSE = dict(grid=5, r_points=(4, 4, 2), validation_samples=5000, initial=64, max_add=64)


def _model_with_noise(tmp_path: Path, sigma: float):
    src = Path(wb.load_model("milliroller").definition.params_file).read_text()
    p = tmp_path / f"params_{sigma:g}.toml"
    text, n = re.subn(r"(?m)^std = .*$", f"std = {sigma!r}", src)
    assert n == 1
    p.write_text(text)
    return wb.load_model("milliroller", params=p)


def test_mean_norm_matches_sampled_gaussians():
    rng = np.random.default_rng(7)
    covs = np.array([np.diag([4.0, 1.0]), np.eye(2), [[2.0, 0.5], [0.5, 1.0]],
                     np.diag([1e-6, 0.0])])
    z = rng.standard_normal((200_000, 2))
    for C, m in zip(covs, mean_norm(covs), strict=True):
        w, V = np.linalg.eigh(C)
        e = z @ (V * np.sqrt(np.clip(w, 0, None))).T
        assert m == pytest.approx(np.linalg.norm(e, axis=1).mean(), rel=1e-2)
    C3 = np.diag([3.0, 1.0, 0.5])[None]
    e3 = rng.standard_normal((200_000, 3)) * np.sqrt([3.0, 1.0, 0.5])
    assert mean_norm(C3)[0] == pytest.approx(np.linalg.norm(e3, axis=1).mean(), rel=1e-2)


def test_noise_design_gain_does_not_depend_on_a_uniform_noise_scale(tmp_path):
    # the reason one sweep design serves every noise level: Λ scales with σ², L does not
    a, b = (g.run(_model_with_noise(tmp_path, s), g.GainOptions(
        objective="noise", min_alpha_per_s=0.3, validation_factor=1, **{
            k: v for k, v in COARSE.items() if k != "validation_samples"}))
        for s in (10e-6, 40e-6))
    assert a.feasible and b.feasible
    np.testing.assert_allclose(b.gain, 16 * a.gain, rtol=2e-3)
    assert b.alpha == pytest.approx(a.alpha, rel=2e-3)
    assert b.noise_bound_rms == pytest.approx(4 * a.noise_bound_rms, rel=5e-3)
    assert tradeoff.scaled_bound(a, 40e-6) == pytest.approx(b.noise_bound_rms, rel=5e-3)


def test_tradeoff_sweep_orders_designs_and_stays_under_its_bounds(tmp_path):
    m = wb.load_model("milliroller")
    go = g.GainOptions(**COARSE)
    chosen = g.run(m, replace(go, objective="noise", min_alpha_per_s=0.3))
    to = tradeoff.TradeoffOptions(alphas_per_s=(0.1, 0.3), velocity_stds_m_s=(),
                                  sigmas_T=(10e-6, 80e-6), scenarios=("circle",),
                                  duration_s=8.0, seeds=1)
    t = tradeoff.run(m, go, to, chosen=chosen)
    assert [p["A"] for p in t.points] == [0.1, 0.3]
    assert t.chosen is t.points[1] and t.points[1]["alpha"] == chosen.alpha
    lo, hi = t.points
    for s in to.sigmas_T:
        # a faster certified rate costs noise: a larger bound (and at 80 µT, where noise
        # dominates an 8-s run, twice the simulated error; at 10 µT the slower design's
        # transient is still in the window)
        assert hi["bound_m"][s] > lo["bound_m"][s]
        for p in t.points:
            r = p["runs"][s]["circle"]
            # the certified RMS bound holds for the simulated mean error (nominal plant;
            # at 10 µT the A = 0.1 design is still converging in an 8-s run: 30-s runs in
            # docs/gains.md)
            if s == 80e-6:
                assert r["ss_mae_m"] < p["bound_m"][s]
            # the gain's noise floor on the same run is a lower bound (one seed: up to its
            # scatter), and tight at 80 µT where the noise dominates
            assert 0 < r["floor_m"] < 1.3 * r["ss_mae_m"]
            if s == 80e-6:
                assert r["ss_mae_m"] < 1.5 * r["floor_m"]
        ekf = t.reference[s]["circle"]["ekf"]
        assert 0 < ekf["rate_per_s"] < 1 / t.sensing_period_s
    big = [p["runs"][80e-6]["circle"]["ss_mae_m"] for p in t.points]
    assert big[1] > 1.5 * big[0]
    # the floor grows with σ in proportion (σ_v = 0: the same gain at both σ)
    for p in t.points:
        assert p["runs"][80e-6]["circle"]["floor_m"] == pytest.approx(
            8 * p["runs"][10e-6]["circle"]["floor_m"], rel=0.02)
    # saved and reported with the design
    written = save(chosen, tmp_path / "out", tradeoff=t)
    assert [p.name for p in rtd.save(t, tmp_path / "out", fmt="svg")] == ["tradeoff.svg",
                                                                         rtd.FILE]
    assert written[-1] == tmp_path / "out" / "gains.json" and all(p.is_file() for p in written)
    html = (tmp_path / "out" / "report.html").read_text()
    assert "Trade-off: accuracy against certified rate" in html
    data = (tmp_path / "out" / rtd.FILE).read_text()
    assert '"chosen": true' in data and '"noise A = 0.1"' in data


def test_tradeoff_options_and_config_errors():
    m = wb.load_model("milliroller")
    for bad, key in ((dict(alphas_per_s=()), "alphas_per_s"),
                     (dict(alphas_per_s=(0.1, -1.0)), "alphas_per_s"),
                     (dict(scenarios=("spiral",)), "scenarios"),
                     (dict(seeds=0), "seeds"), (dict(duration_s=0.0), "duration_s"),
                     (dict(velocity_stds_m_s=(-1e-3,)), "velocity_stds_m_s"),
                     (dict(steady_from=1.0), "steady_from")):
        with pytest.raises(ParameterError, match=key):
            tradeoff.TradeoffOptions(**bad)
    cfg = pipeline.parse_config({"gains": {"objective": "noise", "min_alpha_per_s": 0.1,
                                           "tradeoff": {"alphas_per_s": [0.05, 0.1]}}}, m)
    assert cfg.tradeoff.alphas_per_s == (0.05, 0.1) and cfg.gains.objective == "noise"
    assert cfg.to_json()["gains"]["tradeoff"]["alphas_per_s"] == [0.05, 0.1]
    assert pipeline.parse_config({}, m).tradeoff is None
    with pytest.raises(ParameterError, match="gains.tradeoff.alpha"):
        pipeline.parse_config({"gains": {"tradeoff": {"alpha": [0.1]}}}, m)


def test_cli_tradeoff_bad_rates_exit_2(tmp_path, capsys):
    assert main(["gains", "--tradeoff", "x,1", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "--tradeoff" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_noise_synthesis_finishes_on_the_helical_swimmer():
    # 3 states: one PSD constraint per scenario; before row scaling Clarabel stopped the
    # second solve with "insufficient progress" and SCS ran for minutes
    m = wb.load_model("helical")
    d = g.run(m, g.GainOptions(objective="noise", min_alpha_per_s=0.1, grid=3,
                               r_points=(4, 3, 4), delta=0.1, validation_factor=1))
    assert d.solver["converged"]
    assert all(s["solver"] == "CLARABEL" for s in d.solver["solves"])
    assert d.design.alpha_local.min() >= 0.1
    assert d.timings["lmi"] < 60


def test_whitened_gain_is_diag_lambda_times_the_cholesky_factor():
    # L J_h = diag(Λ) R̄ and L Σ Lᵀ = diag(Λ²) with R̄ᵀR̄ = J_hᵀ Σ⁻¹ J_h, checked with a
    # central-difference Jacobian and numpy's Cholesky (independent of the CasADi graph)
    from workbench.gainlaws import gain_function
    m = wb.load_model("milliroller")
    lam = np.array([1.0e-3, 1.3e-3])
    L = gain_function(m, "whitened-jt", lam)
    sig = np.asarray(m.noise_std, float)
    rng = np.random.default_rng(3)
    ws = np.asarray(m.workspace, float)
    for _ in range(5):
        x = ws[:, 0] + rng.random(2) * (ws[:, 1] - ws[:, 0])
        u = np.asarray(m.u_nominal, float)
        th = np.asarray(m.theta_nominal, float)
        step = 1e-7
        J = np.stack([(np.array(m.h(x + step * e, u, th)).ravel()
                       - np.array(m.h(x - step * e, u, th)).ravel()) / (2 * step)
                      for e in np.eye(2)], axis=1)
        R = np.linalg.cholesky(J.T @ (J / sig[:, None] ** 2)).T   # upper, RᵀR = Γ
        Lx = np.array(L(x, u, th))
        np.testing.assert_allclose(Lx @ J, np.diag(lam) @ R, rtol=1e-5,
                                   atol=1e-6 * np.abs(np.diag(lam) @ R).max())
        np.testing.assert_allclose(Lx @ np.diag(sig ** 2) @ Lx.T, np.diag(lam ** 2),
                                   rtol=1e-9, atol=1e-12 * lam.max() ** 2)


def test_unmodelled_motion_sets_the_bandwidth_and_its_bound_holds_exactly(tmp_path):
    # With σ_v > 0 the noise bound has an optimum: for the whitened gain the scalar
    # Kalman argument gives Λ* = σ_v whatever σ (docs/gains.md N10), so the gain L ∝ Λ/σ
    # slows down as the sensor noise rises; with σ_v = 0 the slowest gain allowed wins.
    from scipy.linalg import solve_discrete_lyapunov

    from workbench.bulk import evaluate_scenarios
    from workbench.gaincheck import check_function
    sv = 1e-3
    opts = g.GainOptions(structure="whitened-jt", objective="noise", min_alpha_per_s=0.02,
                         velocity_std_m_s=sv, delta=0.0, validation_factor=1, **{
                             k: v for k, v in COARSE.items() if k != "validation_samples"})
    a, b = (g.run(_model_with_noise(tmp_path, s), opts) for s in (10e-6, 40e-6))
    assert a.feasible and b.feasible and a.velocity_std == sv
    assert np.all((0.3 * sv < a.gain) & (a.gain < 4 * sv)), a.gain
    np.testing.assert_allclose(b.gain, a.gain, rtol=0.6)   # Λ ≈ σ_v at both noise levels
    assert b.alpha < 0.6 * a.alpha                        # slower at 4× the noise
    # the certified covariance bounds the exact stationary covariance of the sampled
    # recursion e⁺ = (I + T_s A_cl) e − T_s (L n + w) frozen at each design scenario
    # (scipy's discrete Lyapunov solver, not the check's own formula (N7))
    m = _model_with_noise(tmp_path, 10e-6)
    Acl, _, _, Q = evaluate_scenarios(check_function(m, a.gain_function), a.design.scenarios,
                                      index=np.arange(0, a.design.scenarios.n, 97))
    Ts = a.sensing_period_s
    for A_k, Q_k in zip(Acl, Q, strict=True):
        F = np.eye(2) + Ts * A_k
        X = solve_discrete_lyapunov(F, Ts ** 2 * (Q_k + sv ** 2 * np.eye(2)))
        assert np.linalg.eigvalsh(a.noise_cov - X)[0] > -1e-9 * np.trace(a.noise_cov)
    assert a.sensor_noise_bound_rms < a.noise_bound_rms
    # without the unmodelled motion the bound only rewards a slower gain
    c = g.run(m, replace(opts, velocity_std_m_s=0.0))
    assert c.feasible and c.alpha < 0.5 * a.alpha and np.all(c.gain < 0.5 * a.gain)


def test_failed_validation_scenarios_join_the_design_and_a_fresh_sample_checks_it(tmp_path):
    # at 80 µT the whitened noise design is slow, and between the coarse grid's points the
    # perturbed open loop diverges at the workspace edge: the validation finds it, run()
    # adds those scenarios to the design set and validates again on a fresh sample
    # (two headings and two phases: with the dissipative friction of eq. (6) the grid of
    # COARSE, 4 x 4 x 2, validates at once; 2 x 2 x 2 leaves 212 failing scenarios between
    # the design points, measured 2026-12-18)
    m = _model_with_noise(tmp_path, 80e-6)
    d = g.run(m, g.GainOptions(structure="whitened-jt", objective="noise", min_alpha_per_s=0.15,
                               velocity_std_m_s=1e-3, **{**COARSE, "r_points": (2, 2, 2)}))
    assert d.feasible and d.alpha >= 0.15
    assert d.added is not None and d.added.scenarios.n >= 1
    assert "added to the design set" in d.note and "fresh sample" in d.note
    assert d.added.alpha_local.min() >= 0.15                        # the added ones now hold
    # the final validation never contains a scenario the solver was given
    assert not np.intersect1d(d.validation.scenarios.subset, d.added.scenarios.subset).size
    assert d.validation.scenarios.definition["seed"] != 0           # a fresh sample
    assert d.to_json()["added_check"]["n_scenarios"] == d.added.scenarios.n


def test_default_design_at_80_uT_is_within_1p6x_of_the_ekf_on_the_square():
    """Issue #13's 80 µT criterion on its harder path: the model's default design
    (design.toml: whitened-jt, noise objective, the synchronous operating envelope) made
    for 80 µT, on the square from I.C.2 (nominal plant, second-half steady state), against
    the EKF on the same runs. Without the envelope the certified gain must also make the
    plants that step out at the Δ vertices decay, and this ratio is 3.7 (docs/gains.md)."""
    from workbench import simulation as sm

    base = wb.load_model("milliroller")
    m = base.with_noise(80e-6)
    go = pipeline.load_config(None, base).gains
    assert go.envelope == {"k_sync": 0.95}
    d = g.run(m, go)
    assert d.feasible and d.alpha >= go.min_alpha_per_s
    assert d.design.scenarios.definition["n_outside_envelope"] > 0
    to = tradeoff.TradeoffOptions(alphas_per_s=(go.min_alpha_per_s,), sigmas_T=(80e-6,),
                                  scenarios=("square",))
    ref: dict = {}
    runs = tradeoff.scenario_runs(m, d.to_gain(), 80e-6, to, sm.SimulationOptions(),
                                  reference=ref)
    obs, ekf = runs["square"]["ss_mae_m"], ref["square"]["ekf"]["ss_mae_m"]
    assert obs <= 1.6 * ekf, (obs, ekf)
