"""The third model (a magnet pulled by four coils, no phase) and the model contracts it needs.

Physics pinned: force direction, the 4-fold rotation symmetry of the coil layout, the coil's
far field = a dipole (against magpylib's exact current loop), Stokes scaling, the trap on the
axis; then the contracts of model.py (check with the workspace, parameter vertices, notes),
and the whole pipeline from the package's own design.toml without a phase coordinate.
"""

import math
from pathlib import Path

import magpylib as mp
import numpy as np
import pytest

import workbench as wb
from workbench import pipeline
from workbench.definition import ModelDefinition
from workbench.errors import ModelError, ParameterError
from workbench.io import read_toml
from workbench.magnetics import dipole_field
from workbench.params import validate_config
from workbench.sampling import parameter_vertices
from workbench.symbolic import CasadiOps


@pytest.fixture(scope="module")
def model():
    return wb.load_model("coils")


def _f(model, x, u, th=None):
    th = model.theta_nominal if th is None else th
    return np.array(model.f(x, u, th)).ravel()


def test_shapes_roles_and_facts(model):
    assert (model.n_x, model.n_u, model.n_y) == (2, 4, 27)
    assert [s.role for s in model.scenario] == ["heading"]
    assert model.scenario_index("phase") is None
    assert model.hardware.actuator_field == "b_act" and model.hardware.dipole_inputs == ()
    assert model.definition.deviations == "docs/model-coils.md"
    assert (Path(__file__).parents[1] / model.definition.deviations).is_file()


def test_a_single_coil_pulls_the_magnet_toward_it(model):
    """Coil k alone: the force at the centre points at coil k's azimuth, in the plane."""
    for k in range(4):
        u = np.zeros(4)
        u[k] = 1.0
        v = _f(model, [0.0, 0.0], u)
        direction = np.array([math.cos(k * math.pi / 2), math.sin(k * math.pi / 2)])
        assert v @ direction > 1e-4                                  # > 0.1 mm/s toward it
        np.testing.assert_allclose(v, (v @ direction) * direction, atol=1e-12)


def test_feedforward_pulls_along_the_heading(model):
    """At the centre the feed-forward U(x, heading) moves the magnet along the heading."""
    for psi in (0.0, math.pi / 4, 2.0, -2.7):
        u = np.array(model.U([0.0, 0.0], [psi], model.theta_nominal)).ravel()
        v = _f(model, [0.0, 0.0], u)
        angle = math.atan2(v[1], v[0]) - psi
        assert abs(math.remainder(angle, 2 * math.pi)) < 1e-9
        assert np.linalg.norm(v) > 1e-3                              # above 1 mm/s


def test_symmetric_under_the_four_fold_rotation_of_the_coil_layout(model):
    """Rotating the state by 90 deg and shifting the currents by one coil rotates xdot and
    maps the field of sensor i onto the rotated sensor (rtol 1e-9: rounding only)."""
    rng = np.random.default_rng(3)
    Rz = np.array([[0.0, -1.0], [1.0, 0.0]])
    R3 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    ps = model.sensor_positions
    rot = (R3 @ ps.T).T
    perm = [int(np.argmin(np.linalg.norm(ps - q, axis=1))) for q in rot]   # i -> sensor of R p_i
    np.testing.assert_allclose(ps[perm], rot, atol=1e-15)
    th = model.theta_nominal
    for _ in range(5):
        x = rng.uniform(-0.012, 0.012, 2)
        u = rng.uniform(0.2, 1.5, 4)
        v, y = _f(model, x, u), np.array(model.h(x, u, th)).reshape(-1, 3)
        u_rot = np.roll(u, 1)                      # coil k's current now drives coil k + 1
        v2 = _f(model, Rz @ x, u_rot)
        y2 = np.array(model.h(Rz @ x, u_rot, th)).reshape(-1, 3)
        np.testing.assert_allclose(v2, Rz @ v, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(y2[perm], (R3 @ y.T).T, rtol=1e-9, atol=1e-16)


def test_coil_field_is_a_dipole_far_away(model):
    """The model's coil (a point dipole n I π a²) against magpylib's exact circular loop.

    A loop's field differs from its dipole's by the next multipole, relative order
    (a/r)²: on the axis 1 - (1 + a²/r²)^(-3/2) ≈ 1.5 (a/r)². Tolerance: 2 (a/r)² at
    r = 5a, 10a, 20a, and at the model's own sensors (r ≈ 4.6a..5.7a).
    """
    th = model.theta_dict()
    a, n, mu0 = th["a_c"], th["n_c"], th["mu0"]
    loop = mp.current.Circle(current=n * 1.0, diameter=2 * a, position=(th["d_c"], 0, 0))
    rng = np.random.default_rng(1)
    for k in (5, 10, 20):
        dirs = rng.normal(size=(20, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        pts = np.array([th["d_c"], 0, 0]) + k * a * dirs
        exact = loop.getB(pts)
        approx = np.array([np.array(dipole_field(
            CasadiOps, np.array(p) - np.array([th["d_c"], 0, 0]),
            np.array([0, 0, n * math.pi * a**2]), mu0)).ravel() for p in pts])
        err = np.linalg.norm(approx - exact, axis=1) / np.linalg.norm(exact, axis=1)
        assert err.max() < 2 / k**2, (k, err.max())
    # the model's b_act with coil 0 alone, at its sensors
    b = np.array(model.extras["b_act"]([1.0, 0, 0, 0], model.theta_nominal)).reshape(-1, 3)
    exact = loop.getB(model.sensor_positions)
    r = np.linalg.norm(model.sensor_positions - [th["d_c"], 0, 0], axis=1)
    err = np.linalg.norm(b - exact, axis=1) / np.linalg.norm(exact, axis=1)
    assert np.all(err < 2 * (a / r) ** 2), err


def test_magnet_field_at_the_sensors_matches_magpylib(model):
    th = model.theta_nominal
    x = np.array([0.004, -0.007])
    u = np.array([1.3, 0.4, 0.9, 1.1])
    p = np.array([*x, model.theta_dict()["z_m"]])
    coils = [mp.misc.Dipole(position=(0.03 * math.cos(k * math.pi / 2),
                                      0.03 * math.sin(k * math.pi / 2), 0),
                            moment=(0, 0, 400 * math.pi * 0.012**2 * u[k])) for k in range(4)]
    B = sum(c.getB(p) for c in coils)
    m = 0.0142 * B / np.linalg.norm(B)
    ref = mp.misc.Dipole(position=p, moment=m).getB(model.sensor_positions).ravel()
    np.testing.assert_allclose(np.array(model.h(x, u, th)).ravel(), ref, rtol=1e-9)


def test_drag_scales_with_viscosity_and_radius(model):
    x, u = [0.003, 0.002], [1.5, 1.0, 0.5, 1.0]
    v = _f(model, x, u)
    np.testing.assert_allclose(_f(model, x, u, model.theta_vector(eta=2.0)), v / 2, rtol=1e-12)
    np.testing.assert_allclose(_f(model, x, u, model.theta_vector(R_m=3e-3)), v / 2, rtol=1e-12)


def test_equal_currents_trap_the_magnet_on_the_axis(model):
    """Equal currents: the axis is an equilibrium and ∂f/∂x has eigenvalues < 0 (a trap)."""
    import casadi as ca
    u = np.ones(4)
    np.testing.assert_allclose(_f(model, [0.0, 0.0], u), 0.0, atol=1e-15)
    J = ca.Function("J", [model.x, model.u, model.theta],
                    [ca.jacobian(model.xdot, model.x)])([0, 0], u, model.theta_nominal)
    assert np.all(np.linalg.eigvals(np.array(J)).real < 0)


def test_sympy_reference_agrees(model):
    import sympy as sp
    s = model.sympy_model()
    x, u = [0.004, -0.006], [1.2, 0.7, 0.9, 1.0]
    sub = dict(zip(list(s["x"]) + list(s["u"]) + list(s["theta"]),
                   [*x, *u, *model.theta_nominal], strict=True))
    xd = np.array(s["xdot"].subs(sub).evalf(), float).ravel()
    np.testing.assert_allclose(xd, _f(model, x, u), rtol=1e-10)
    J = np.array(s["xdot"].jacobian(s["x"]).subs(sub).evalf(), float)
    import casadi as ca
    Jc = ca.Function("J", [model.x, model.u, model.theta],
                     [ca.jacobian(model.xdot, model.x)])(x, u, model.theta_nominal)
    np.testing.assert_allclose(J, np.array(Jc), rtol=1e-8)
    assert sp is not None


# --------------------------------------------------------------------------- model contracts
def _raw():
    return read_toml(Path(wb.load_model("coils").params_source), "params")


def test_check_receives_the_workspace():
    """Coils inside the workspace are refused (check(values, structure, workspace))."""
    d = wb.load_model("coils").definition
    raw = _raw()
    raw["workspace"]["p_x"] = [-0.035, 0.015]
    with pytest.raises(ParameterError, match=r"workspace: expected a workspace inside the "
                                             r"coil ring.*instead received 'up to 0\.035 m"):
        validate_config(d, raw)
    raw = _raw()
    with pytest.raises(ParameterError, match=r"parameters\.z_m.*1\.9 d_c"):
        validate_config(d, raw, {"z_m": 0.055})


def test_zero_currents_refused():
    raw = _raw()
    raw["inputs"] = {f"I_{k}": 0.0 for k in range(4)}
    with pytest.raises(ParameterError, match=r"inputs\.I: expected at least one non-zero"):
        validate_config(wb.load_model("coils").definition, raw)


def test_a_vertex_outside_the_bounds_says_which_vertex(model):
    """steer <= 1: the +20 % vertex of steer = 0.9 is 1.08, and the message says so."""
    m = wb.load_model("coils", overrides={"steer": 0.9})
    with pytest.raises(ParameterError, match=r"parameter vertex 'steer\+' \(Δ = 0\.2\): "
                                             r"parameters\.steer: expected .*<= 1.*1\.08.*"
                                             r"nominal 0\.9 x 1\.2"):
        parameter_vertices(m, ["steer"], 0.2)
    # the model's own check runs on every vertex: d_c +20 % puts z_m below 1.9 d_c
    with pytest.raises(ParameterError, match=r"vertex 'd_c\+'.*parameters\.z_m"):
        parameter_vertices(model, ["d_c"], 0.3)
    thetas, labels = parameter_vertices(model, ["eta", "m_m"], 0.2)
    assert labels == ("nominal", "eta- m_m-", "eta- m_m+", "eta+ m_m-", "eta+ m_m+")


def test_empty_notes_path_and_unknown_uncertain_are_model_errors(model):
    d = model.definition
    fields = {k: getattr(d, k) for k in d.__dataclass_fields__}
    with pytest.raises(ModelError, match=r"model coils deviations: expected the path of "
                                         r"the model's notes.*instead received ''"):
        ModelDefinition(**{**fields, "deviations": ""})
    with pytest.raises(ModelError, match=r"uncertain etta: unknown parameter \(did you mean "
                                         r"'eta'\?\)"):
        ModelDefinition(**{**fields, "uncertain": ("etta",)})


# --------------------------------------------------------------------------- the pipeline
def test_design_runs_end_to_end_from_the_package_defaults(model):
    """No phase coordinate, four coil currents, the package's own design.toml, no flags."""
    cfg = pipeline.load_config(None, model)
    assert cfg.source.endswith("coils/design.toml")
    assert cfg.gains.r_points == (8,)
    result = pipeline.run_design(model, cfg, progress=False)
    assert [s.status for s in result.stages] == ["ok"] * 5, [s.verdict for s in result.stages]
    assert result.stage("gains").result.alpha > 1.0
    assert result.stage("simulation").summary["observer"]["mae_mm"] < cfg.simulation_gate.max_mae_mm
    omap = result.stage("observability").result
    assert omap.summary()["observable_everywhere"]


def test_an_infeasible_gain_design_names_the_binding_scenarios_and_a_knob(model):
    """Item 4: a gain bound too tight for any rate says where it binds and what would help."""
    from workbench import gains
    d = gains.run(model, gains.GainOptions(grid=3, gain_bound_m_s=1e-7, validation_factor=1))
    assert d.verdict == "infeasible"
    assert "binding: x = (" in d.reason and "rate" in d.reason
    assert "Would help: a larger gain_bound_m_s (now 1e-07" in d.reason
    d = gains.run(model, gains.GainOptions(grid=3, delta=0.9, vary=("m_m",), validation_factor=1,
                                           min_alpha_per_s=50.0))
    assert d.verdict == "infeasible"
    assert "a smaller delta or fewer parameters in vary" in d.reason


def test_workbench_gains_takes_its_defaults_from_the_package_design_toml(tmp_path):
    """Item 4: `workbench gains --model coils` uses [gains] of models/coils/design.toml (grid 9,
    r_points [8], delta 0.1: 81 x 8 x 9 vertices = 5832 scenarios); a given flag wins."""
    import json
    import subprocess
    import sys

    def gains(*flags):
        out = tmp_path / f"g{len(list(tmp_path.iterdir()))}"
        r = subprocess.run([sys.executable, "-m", "workbench.cli", "gains", "--model", "coils",
                            "--quiet", "--no-report", "--validation-factor", "1", *flags,
                            "--out", str(out)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        return json.loads((out / "gains.json").read_text())

    d = gains()
    assert (d["scenarios"]["grid"], d["scenarios"]["r_points"], d["scenarios"]["delta"]) == \
        ([9, 9], [8], 0.1)
    assert d["design_check"]["n_scenarios"] == 5832
    d = gains("--grid", "3", "--delta", "0.2")
    assert (d["scenarios"]["grid"], d["scenarios"]["delta"]) == ([3, 3], 0.2)
    assert d["design_check"]["n_scenarios"] == 3 * 3 * 8 * 9


def test_generated_runtime_compiles_strictly_and_runs_in_sil(model, tmp_path):
    """The coils' C: strict build, the hardware loop in SIL (plant = the model, Python
    observer beside it) on the codegen tests' circular run; no phase to advance; the
    actuation ticks write the model's four coil currents (its ActuationLaw), here u."""
    from test_codegen import run_sil
    from tools import require_tools

    from workbench import codegen as cg
    from workbench import gainlaws

    require_tools("gcc")
    gain = gainlaws.least_squares_gain(model, 5.0, weights="noise")
    options = cg.CodegenOptions.for_model(model)
    assert (options.phase, options.actuator_field) == (None, "b_act")
    code = cg.run(model, gain, options)
    lib = cg.build_shared(code, tmp_path / "lib.so", opt="-O1")
    log, currents = run_sil(model, code, lib, gain.L, T=5.0)
    assert code.manifest["sizes"]["n_u"] == 4 and len(code.manifest["commands"]) == 4
    assert np.all(np.isfinite(currents)) and np.all(np.abs(currents) > 0.1)  # not zeros
    t, xt, xc, xp = log[:, 0], log[:, 1:3], log[:, 3:5], log[:, 5:7]
    assert np.max(np.linalg.norm(xc - xp, axis=1)) < 1e-6          # C loop == Python observer
    err = np.linalg.norm(xc - xt, axis=1)
    assert err[0] > 5e-3 and np.max(err[t > 2.0]) < 20e-6           # 7 mm -> measured 3 um
    assert np.sum(np.linalg.norm(np.diff(xt, axis=0), axis=1)) > 1e-3   # the magnet moves
