"""Parameters as states (workbench.augment): the transform, its errors, and every stage on it.

The milli-roller's roller dipole m_r scales the measured field (eq. (16)) and the magnetic
torque (eq. (8)); with m_r as a state the observer estimates it, and removes the bias a
+20 % error on m_r leaves in the position estimate (issue #13 item 4).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from tools import require_tools

import workbench as wb
from workbench import augment as ag
from workbench import codegen as cg
from workbench import gains as gn
from workbench import observability as ob
from workbench import plant as pl
from workbench import simulation as sm
from workbench.cli import main as cli_main
from workbench.errors import ParameterError
from workbench.gainlaws import check_gain
from workbench.pipeline import parse_config
from workbench.sampling import workspace_grid

ROOT = Path(__file__).resolve().parent.parent
DELTA = 0.2            # the issue's Δ = +20 % on m_r
#: A small certified design (seconds): 27 positions x 16 scenario coordinates, nominal θ.
# inside the model's operating envelope (design.toml: k_sync <= 0.95): with the dissipative
# friction of eq. (6) the augmented state's m_r = 0.5 x nominal corner steps out at 5 Hz at
# the workspace corners (eq. (15) fails at 1 of 2864 scenarios without the envelope)
GAINS = gn.GainOptions(grid=3, r_points=(4, 4, 2), delta=0.2, vary=(), validation_factor=2,
                       validation_samples=2000, envelope={"k_sync": 0.95})
RUN = sm.SimulationOptions(duration_s=6.0, seeds=1, delta=DELTA, delta_params=("m_r",),
                           estimators=("observer",))


@pytest.fixture(scope="module")
def model():
    return wb.load_model("milliroller")


@pytest.fixture(scope="module")
def aug(model):
    return ag.augment(model, "m_r")


@pytest.fixture(scope="module")
def designs(model, aug):
    return {"base": gn.run(model, GAINS), "augmented": gn.run(aug, GAINS)}


# --------------------------------------------------------------------------- the transform
def test_augmented_model_is_the_base_model_with_the_parameter_in_the_state(model, aug):
    i = model.parameter_index("m_r")
    assert aug.state_names == [*model.state_names, "m_r"]
    assert aug.state_units == [*model.state_units, "A*m^2"]
    assert "m_r" not in aug.parameter_names and aug.n_theta == model.n_theta - 1
    assert "m_r" not in aug.definition.uncertain
    nominal = model.theta_nominal[i]
    np.testing.assert_allclose(aug.workspace[-1], nominal * np.array([0.5, 1.5]), rtol=1e-15)
    np.testing.assert_array_equal(aug.workspace[:2], model.workspace)
    assert aug.output_names == model.output_names
    np.testing.assert_array_equal(aug.noise_std, model.noise_std)
    rng = np.random.default_rng(3)
    for _ in range(5):
        p = model.workspace[:, 0] + rng.uniform(0, 1, 2) * np.diff(model.workspace, axis=1)[:, 0]
        m_r = rng.uniform(*aug.workspace[-1])
        r = rng.uniform(0, 2 * np.pi, len(model.scenario))
        th = model.theta_nominal.copy()
        th[i] = m_r
        x = np.r_[p, m_r]
        u_a = np.array(aug.U(x, r, aug.theta_nominal)).ravel()
        u_b = np.array(model.U(p, r, th)).ravel()
        np.testing.assert_allclose(u_a, u_b, rtol=1e-14, atol=0)
        f_a = np.array(aug.f(x, u_a, aug.theta_nominal)).ravel()
        np.testing.assert_allclose(f_a[:2], np.array(model.f(p, u_b, th)).ravel(), rtol=1e-13)
        assert f_a[2] == 0.0                       # θ̇ = 0
        y_a = np.array(aug.h(x, u_a, aug.theta_nominal)).ravel()
        np.testing.assert_allclose(y_a, np.array(model.h(p, u_b, th)).ravel(), rtol=1e-13)
        # physics: the roller's field is linear in its dipole moment (eqs. (3), (16))
        y_2 = np.array(aug.h(np.r_[p, 2 * m_r], u_a, aug.theta_nominal)).ravel()
        np.testing.assert_allclose(y_2, 2 * y_a, rtol=1e-12)
    # the sympy reference and the display see the same state
    sym = aug.sympy_model()
    assert sym["xdot"].shape == (3, 1) and sym["xdot"][2] == 0
    assert any(str(s) == "x2" for s in sym["y"].free_symbols)
    assert aug.describe()["workspace"]["m_r"] == aug.workspace[-1].tolist()


def test_selection_and_a_second_augmentation_keep_the_base(model):
    sel = model.select(sensors=[5, 6])
    a = ag.augment(sel, ["m_r"], spread=0.3)
    assert a.output_names == sel.output_names
    assert ag.plant_model(a).output_names == a.output_names
    nominal = model.theta_nominal[model.parameter_index("m_r")]
    np.testing.assert_allclose(a.workspace[-1], nominal * np.array([0.7, 1.3]), rtol=1e-15)
    b = ag.augment(a, "eta")       # adds to the augmented states, the m_r range kept
    assert b.augmented == ("m_r", "eta") and b.base is sel
    np.testing.assert_allclose(b.workspace[2], a.workspace[2])
    c = b.select(components=[0, 1])
    assert ag.plant_model(c).output_names == c.output_names == sel.output_names[:2]


def test_bad_augment_inputs_name_the_key_and_the_choices(model):
    with pytest.raises(ParameterError, match=r"augment mr: unknown parameter \(did you mean "
                                             r"'m_r'\?\); expected one of M_a, R, .*z_s"):
        ag.augment(model, "mr")
    with pytest.raises(ParameterError, match="each parameter named once"):
        ag.augment(model, "m_r,m_r")
    # the sensor positions and the actuator map are functions of θ alone
    with pytest.raises(ParameterError, match="augment z_s.*the sensor positions"):
        ag.augment(model, "z_s")
    with pytest.raises(ParameterError, match="augment M_a.*hardware.magnet_mass"):
        ag.augment(model, "M_a")
    with pytest.raises(ParameterError, match="augment_spread.*0 < spread < 1"):
        ag.augment(model, "m_r", spread=1.0)
    # mu_f <= 1: a range up to 2 is outside its bounds
    with pytest.raises(ParameterError, match="augment range mu_f.*<= 1"):
        ag.augment(model, "mu_f", ranges={"mu_f": [0.005, 2.0]})
    with pytest.raises(ParameterError, match="already is"):
        ag.augment(ag.augment(model, "m_r"), "m_r")


def test_cli_and_config_refuse_bad_names_with_exit_2(tmp_path, capsys):
    out = tmp_path / "g"
    assert cli_main(["gains", "--augment", "mr", "--grid", "3", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "augment mr: unknown parameter" in err and "m_r" in err and err.count("\n") == 1
    assert not out.exists()
    cfg = tmp_path / "design.toml"
    cfg.write_text('augment = ["m_r", "etaa"]\n[gains]\ngrid = 3\n')
    assert cli_main(["design", "--config", str(cfg), "--out", str(tmp_path / "d")]) == 2
    assert "augment etaa: unknown parameter (did you mean 'eta'?)" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_design_config_augment(model):
    c = parse_config({"augment": ["m_r"], "augment_spread": 0.4}, model)
    assert c.augment == ("m_r",) and c.augment_spread == 0.4
    assert c.to_json()["augment"] == ["m_r"]
    with pytest.raises(ParameterError, match="augment_spread"):
        parse_config({"augment_spread": 2.0}, model)
    # the command line's --augment and the config may both name m_r
    c2 = parse_config({"augment": ["m_r"]}, ag.augment(model, "m_r"))
    assert c2.augment == ("m_r",)


def test_a_model_without_a_rotating_magnet(tmp_path):
    """Generic: the coil-driven magnet's dipole m_m as a state, nothing milli-roller."""
    m = wb.load_model(ROOT / "models" / "coils")
    a = ag.augment(m, "m_m")
    assert a.n_x == m.n_x + 1 and a.state_units[-1] == "A*m^2"
    s = ob.run(a, ob.ObservabilityOptions(grid=7, scaling="noise")).summary()
    assert s["observable_everywhere"]
    o = sm.SimulationOptions(duration_s=4.0, seeds=1, delta=DELTA, delta_params=("m_m",),
                             estimators=("observer",))
    res = sm.run(a, None, o)
    est = res.config["augmented"]["estimators"]["observer"]
    assert res.config["augmented"]["true"] == pytest.approx([m.theta_vector()[
        m.parameter_index("m_m")] * (1 + DELTA)])
    assert abs(est["relative_error"][0]) < 0.01


# --------------------------------------------------------------------------- the stages
def test_augmented_m_r_is_observable_over_the_workspace(model, aug):
    """Full rank of O, eq. (17), at every position and input sample, at both ends and the
    middle of the m_r range (the map's third state is fixed at each in turn)."""
    g = workspace_grid(aug, 11)
    # the base model's O to the augmented model's order (n_x - 1 = 2): with θ̇ = 0 the
    # Lie derivatives of h are the same, so it is the augmented O without its last column
    base = ob.observability_map(model, grid=workspace_grid(model, 11), scaling="noise",
                                order=2)
    for m_r in (*aug.workspace[2], aug.workspace[2].mean()):
        omap = ob.observability_map(aug, grid=replace(g, fixed=np.r_[g.fixed[:2], m_r]),
                                    scaling="noise")
        assert (omap.deficient == 0).all()
        assert np.isfinite(omap.condition_worst).all() and (omap.sigma_min_worst > 0).all()
        if m_r == model.theta_vector()[model.parameter_index("m_r")]:
            # one more unknown can only lower the smallest singular value (interlacing)
            assert (omap.sigma_min_worst <= base.sigma_min_worst * (1 + 1e-9)).all()
            assert (omap.sigma_min_worst < 0.99 * base.sigma_min_worst).any()


def test_plant_is_the_true_model_and_the_parameter_error_is_reported(model, aug):
    res = sm.run(aug, None, RUN)
    i = model.parameter_index("m_r")
    true = model.theta_nominal[i] * (1 + DELTA)
    assert res.plant.theta_plant.size == model.n_theta
    assert res.plant.theta_plant[i] == pytest.approx(true, rel=1e-15)
    np.testing.assert_allclose(res.plant.x[:, 2], true, rtol=1e-15)
    # the plant's motion is the base model's with the perturbed θ
    ref = sm.build_reference(aug, RUN.for_model(aug))
    base = pl.simulate_plant(model, ref.__class__(ref.name, ref.t, ref.xbar[:, :2], ref.r),
                             ref.xbar[0, :2], theta_plant=res.plant.theta_plant,
                             sensing_rate=res.plant.sensing_rate)
    np.testing.assert_allclose(res.plant.x[:, :2], base.x, rtol=0, atol=1e-15)
    block = res.config["augmented"]
    assert block["names"] == ["m_r"] and block["true"] == pytest.approx([true])
    assert block["nominal"] == pytest.approx([model.theta_nominal[i]])
    # the metrics are positions (m), not the parameter
    assert len(res.metrics["observer"][0].mae_xy) == 2


def test_augmented_design_removes_the_m_r_bias(model, aug, designs):
    """Done when (issue #13): with --augment m_r at Δ = +20 % on m_r the observer's
    steady-state MAE is >= 3x below the non-augmented design's on the same runs."""
    assert all(d.feasible for d in designs.values())
    assert designs["augmented"].verdict == "feasible"
    ss = {}
    for key, m in (("base", model), ("augmented", aug)):
        res = sm.run(m, designs[key].to_gain(), RUN)
        # steady state: ss_mae, the second half of the run (both have converged by then:
        # 1/α of the position modes is < 0.1 s; the bias is what stays)
        ss[key] = res.metrics["observer"][0].ss_mae
        if key == "augmented":
            rel = res.config["augmented"]["estimators"]["observer"]["relative_error"][0]
            assert abs(rel) < 0.005
    assert ss["base"] > 0.2e-3         # the bias the modelling error leaves (measured 0.61 mm)
    assert ss["base"] >= 3 * ss["augmented"], ss


def test_codegen_on_the_augmented_model_compiles_and_matches(aug, designs, tmp_path):
    require_tools("gcc")
    gain = designs["augmented"].to_gain()
    sel = check_gain(aug, gain)
    code = cg.run(sel, gain, cg.CodegenOptions.for_model(sel))
    assert code.manifest["sizes"]["n_x"] == 3 and code.manifest["sizes"]["n_theta"] == 17
    chk = cg.check_c(code, sel, checks=50, rng=np.random.default_rng(0))  # strict build
    assert max(chk["max_rel_error"].values()) < 1e-9
    # SIL: the compiled observer step over a simulated run at Δ = +20 % on m_r equals the
    # CasADi step, and estimates m_r
    lib = cg.build_shared(code, tmp_path / "lib.so", opt="-O1")
    fn = code.functions["obs_step"]
    ext = ca.external(fn.name(), str(lib))
    res = sm.run(sel, gain, RUN)
    p = res.plant
    z = pl.measure(p, RUN.for_model(sel).sensors, RUN.seed0)
    th, dt, valid = sel.theta_nominal, p.Ts, np.ones(sel.n_y)
    x_c = x_p = np.array(res.config["xhat0_mm"]) * 1e-3   # the start the run used
    worst = 0.0
    for k in range(len(p.t)):
        args = (p.xbar[k], p.u_obs[k], z[k], valid, th, dt)
        x_c = np.array(ext(x_c, *args)[0]).ravel()
        x_p = np.array(fn(x_p, *args)[0]).ravel()
        worst = max(worst, float(np.max(np.abs(x_c - x_p) / np.maximum(np.abs(x_p), 1e-3))))
    assert worst < 1e-9
    assert abs(x_c[2] / p.x[-1, 2] - 1) < 0.01
    assert np.linalg.norm(x_c[:2] - p.x[-1, :2]) < 0.5e-3
