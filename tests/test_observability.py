"""Observability stage: O of eq. (17) against independent references.

References: the Kalman observability matrix of a linear system, a textbook nonlinear
system whose rank deficiency is known in closed form, nested central finite differences
of numerically computed Lie derivatives, and a per-point loop over CasADi calls.
"""

import json
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import workbench as wb
from workbench import bulk, fig2, sampling, sensors
from workbench import observability as ob
from workbench.cli import main
from workbench.definition import ModelDefinition, ParameterSpec, Signal
from workbench.model import build_model


# ----------------------------------------------------------------- small generic models
def small_model(name, n_x, n_u, xdot, y, workspace=None, noise=1.0, unit="1"):
    """A Model built from callables xdot(x, u, a), y(x, u, a) (a: one dummy parameter)."""
    n_y = len(y(ca.SX.sym("x", n_x), ca.SX.sym("u", n_u), ca.SX.sym("a")))

    def equations(ops, x, u, th, structure):
        return {"xdot": ca.vertcat(*xdot(x, u, th["a"])), "y": ca.vertcat(*y(x, u, th["a"])),
                "sensor_positions": ca.SX(0, 1)}

    d = ModelDefinition(
        name=name, description="test system",
        states=tuple(Signal(f"x{i}", unit) for i in range(n_x)),
        inputs=tuple(Signal(f"u{i}", "1") for i in range(n_u)),
        parameters=(ParameterSpec("a", "1", "dummy"),), structure=(),
        outputs=lambda s: tuple(Signal(f"y{i}", "1") for i in range(n_y)),
        equations=equations, params_file=Path("none.toml"))
    ws = np.array(workspace if workspace is not None else [[-1.0, 1.0]] * n_x)
    return build_model(d, {"a": 1.0}, {}, ws, noise, np.zeros(n_u))


@pytest.fixture(scope="module")
def roller():
    return wb.load_model("milliroller")


def numeric_O(fn, x, u, th):
    return np.array(fn(x, u, th))


# ----------------------------------------------------------------- linear: Kalman matrix
@pytest.mark.parametrize("backend", bulk.BACKENDS)
def test_linear_system_equals_kalman_observability_matrix(backend):
    rng = np.random.default_rng(0)
    A, B, C = rng.normal(size=(3, 3)), rng.normal(size=(3, 1)), rng.normal(size=(2, 3))
    m = small_model("lin", 3, 1, lambda x, u, a: ca.vertsplit(ca.DM(A) @ x + ca.DM(B) @ u),
                    lambda x, u, a: ca.vertsplit(ca.DM(C) @ x))
    kalman = np.vstack([C, C @ A, C @ A @ A])
    pts = rng.normal(size=(3, 7))
    res = ob.analyse(m, pts, np.array([0.3]), order=None, backend=backend)
    assert res.order == 2 and res.O.shape == (7, 6, 3)
    for O in res.O:
        np.testing.assert_allclose(O, kalman, rtol=1e-12, atol=1e-12)
    sv = np.linalg.svd(kalman, compute_uv=False)
    np.testing.assert_allclose(res.condition_number, sv[0] / sv[-1], rtol=1e-10)
    assert (res.rank == np.linalg.matrix_rank(kalman)).all()


def test_linear_unobservable_pair_has_rank_deficiency():
    # x1' = x2, x2' = 0, x3' = -x3, y = x1: x3 never reaches y.
    m = small_model("lin2", 3, 1, lambda x, u, a: [x[1], 0 * x[0], -x[2]],
                    lambda x, u, a: [x[0]])
    res = ob.analyse(m, np.array([0.1, 0.2, 0.3]))
    assert res.rank[0] == 2
    assert np.isinf(res.condition_number[0])


# ----------------------------------------------------------------- textbook nonlinear
def oscillator(y):
    """Harmonic oscillator x1' = x2, x2' = -x1 with a nonlinear output."""
    return small_model("osc", 2, 1, lambda x, u, a: [x[1], -x[0]], y)


def test_textbook_nonlinear_rank_deficiency_where_known():
    # y = x1^2: O = [[2 x1, 0], [2 x2, 2 x1]], det = 4 x1^2 -> rank deficient on x1 = 0.
    m = oscillator(lambda x, u, a: [x[0] ** 2])
    omap = ob.observability_map(m, grid=(11, 9), inputs=sampling.nominal_inputs(m))
    x1 = omap.grid.x_axis
    expect = np.broadcast_to(np.isclose(x1, 0.0, atol=1e-15)[None, :], omap.grid.shape)
    np.testing.assert_array_equal(omap.unobservable_all, expect)
    np.testing.assert_array_equal(omap.unobservable_any, expect)
    assert omap.summary()["n_unobservable_any_input"] == 9
    # Elsewhere N_c equals the singular-value ratio of the hand-derived matrix.
    X, Y = np.meshgrid(x1, omap.grid.y_axis)
    for i, j in [(0, 0), (3, 7), (8, 2)]:
        a, b = X[i, j], Y[i, j]
        s = np.linalg.svd(np.array([[2 * a, 0], [2 * b, 2 * a]]), compute_uv=False)
        assert omap.condition_mean[i, j] == pytest.approx(s[0] / s[1], rel=1e-12)
    # inf in the arrays, null in JSON, never NaN.
    text = json.dumps(omap.to_json(), allow_nan=False)
    assert '"unobservable"' in text and "null" in text


def test_radial_output_of_oscillator_is_never_observable():
    # y = x1^2 + x2^2 is invariant along the flow: L_f h = 0, rank O <= 1 everywhere.
    m = oscillator(lambda x, u, a: [x[0] ** 2 + x[1] ** 2])
    omap = ob.observability_map(m, grid=6, order=3, inputs=sampling.nominal_inputs(m))
    assert omap.unobservable_all.all()
    s = omap.summary()
    assert s["observable_everywhere"] is False and s["condition_mean_over_workspace"] is None
    json.dumps(omap.to_json(), allow_nan=False)


def test_order_zero_single_output_is_rank_deficient(roller):
    m1 = roller.select(components=["B_s5_z"])
    omap = ob.observability_map(m1, grid=4, order=0, inputs=sampling.nominal_inputs(m1))
    assert omap.unobservable_all.all() and omap.summary()["n_unobservable_all_inputs"] == 16


# ----------------------------------------------------------------- symbolic vs numeric
def fd_lie_O(model, x, u, th, order, dt_len=1e-5, dx=1e-5):
    """O from nested central differences of numerically computed Lie derivatives."""
    h = lambda z: np.array(model.h(z, u, th)).ravel()  # noqa: E731
    f = lambda z: np.array(model.f(z, u, th)).ravel()  # noqa: E731

    def lie(z, k):
        if k == 0:
            return h(z)
        v = f(z)
        eps = dt_len / max(np.linalg.norm(v), 1e-300)
        return (lie(z + eps * v, k - 1) - lie(z - eps * v, k - 1)) / (2 * eps)

    blocks = []
    for k in range(order + 1):
        cols = [(lie(x + dx * e, k) - lie(x - dx * e, k)) / (2 * dx) for e in np.eye(model.n_x)]
        blocks.append(np.stack(cols, axis=1))
    return np.vstack(blocks)


def test_symbolic_O_matches_finite_differences_milliroller(roller):
    rng = np.random.default_rng(3)
    th = roller.theta_nominal
    pts = rng.uniform(-0.025, 0.025, size=(6, 2))
    fn = ob.observability_function(roller, 1)
    for x in pts:
        u = np.array(roller.U(x, [*rng.uniform(0, 2 * np.pi, 2), 4 * np.pi], th)).ravel()
        O = numeric_O(fn, x, u, th)
        ref = fd_lie_O(roller, x, u, th, 1)
        for blk in range(2):
            rows = slice(blk * roller.n_y, (blk + 1) * roller.n_y)
            scale = np.abs(O[rows]).max()
            np.testing.assert_allclose(O[rows], ref[rows], rtol=0, atol=2e-5 * scale)


def test_symbolic_O_matches_finite_differences_order_two():
    # Van der Pol with a nonlinear output and an input entering f.
    m = small_model("vdp", 2, 1,
                    lambda x, u, a: [x[1], a * (1 - x[0] ** 2) * x[1] - x[0] + u[0]],
                    lambda x, u, a: [ca.sin(x[0]) + x[1] ** 2 / 2, x[0] * x[1]])
    rng = np.random.default_rng(4)
    fn = ob.observability_function(m, 2)
    for _ in range(5):
        x, u = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 1)
        O = numeric_O(fn, x, u, m.theta_nominal)
        ref = fd_lie_O(m, x, u, m.theta_nominal, 2, dt_len=1e-3, dx=1e-3)
        np.testing.assert_allclose(O, ref, rtol=0, atol=1e-4 * np.abs(O).max())


def test_u_held_constant_in_lie_derivative():
    # f = u * x: with u frozen L_f h for h = x is u x, so O = [1; u] (u never differentiated).
    m = small_model("ux", 2, 1, lambda x, u, a: [u[0] * x[0], x[0] * 0],
                    lambda x, u, a: [x[0] + x[1]])
    O = numeric_O(ob.observability_function(m, 1), [0.2, 0.1], [3.0], m.theta_nominal)
    np.testing.assert_allclose(O, [[1, 1], [3, 0]], rtol=1e-14)


# ----------------------------------------------------------------- bulk == pointwise
@pytest.mark.parametrize("backend", bulk.BACKENDS)
def test_bulk_map_equals_pointwise_loop(roller, backend):
    m = roller.select(sensors=[5, 10])
    inputs = sampling.scenario_inputs(m, {"heading": 2, "phase": 3})
    omap = ob.observability_map(m, grid=(5, 4), inputs=inputs, backend=backend)
    fn = ob.observability_function(m, 1)
    th = m.theta_nominal
    pts = omap.grid.points()
    nc = np.zeros((inputs.n_samples, pts.shape[1]))
    sm = np.zeros_like(nc)
    for s, r in enumerate(inputs.r):
        for p in range(pts.shape[1]):
            u = np.array(m.U(pts[:, p], r, th)).ravel()
            sv = np.linalg.svd(numeric_O(fn, pts[:, p], u, th), compute_uv=False)
            nc[s, p], sm[s, p] = sv[0] / sv[-1], sv[-1]
    shape = omap.grid.shape
    np.testing.assert_allclose(omap.condition_mean, nc.mean(0).reshape(shape), rtol=1e-10)
    np.testing.assert_allclose(omap.condition_worst, nc.max(0).reshape(shape), rtol=1e-10)
    np.testing.assert_allclose(omap.sigma_min_worst, sm.min(0).reshape(shape), rtol=1e-10)
    np.testing.assert_allclose(omap.sigma_min_mean, sm.mean(0).reshape(shape), rtol=1e-10)


def test_vectorized_function_matches_casadi_on_many_ops():
    a, b = ca.SX.sym("a", 2), ca.SX.sym("b")
    e = ca.vertcat(ca.sin(a[0]) * ca.exp(b), ca.atan2(a[1], a[0]), ca.fmin(a[0], b) ** 3,
                   ca.if_else(a[0] > b, ca.sqrt(ca.fabs(a[1])), ca.log(1 + b**2)),
                   ca.tanh(a[1]) / (1 + a[0] ** 2), ca.fmax(a[1], 0.2), ca.sign(a[0]) * b**2.5)
    fn = ca.Function("g", [a, b], [e])
    kern = bulk.VectorizedFunction(fn, chunk=7)
    rng = np.random.default_rng(5)
    A, Bv = rng.uniform(-2, 2, (2, 50)), 0.4
    got = kern(A, np.array([Bv]))[0]
    ref = np.array(fn.map(50)(A, Bv))
    np.testing.assert_allclose(got, ref, rtol=1e-14, atol=1e-14)


def test_singular_values_match_lapack_across_conditioning():
    # Matrices U diag(s) V^T with N_c from 1 to 1e12 and exact rank-1 ones.
    rng = np.random.default_rng(6)
    mats, expect = [], []
    for nc in np.logspace(0, 12, 25):
        U, _ = np.linalg.qr(rng.normal(size=(6, 2)))
        V, _ = np.linalg.qr(rng.normal(size=(2, 2)))
        s = np.array([3.0, 3.0 / nc])
        mats.append(U @ np.diag(s) @ V.T)
        expect.append(s)
    mats.append(np.outer(rng.normal(size=6), [1.0, 2.0]))
    sv = ob.singular_value_summary(np.array(mats))
    lapack = np.linalg.svd(np.array(mats), compute_uv=False)
    np.testing.assert_allclose(sv.singular_values[:-1, 0], np.array(expect)[:, 0], rtol=1e-12)
    # sigma_min to backward-stable accuracy: absolute error ~ eps * sigma_max.
    np.testing.assert_allclose(sv.singular_values[:-1, 1], np.array(expect)[:, 1], rtol=1e-9,
                               atol=3 * 4e-16)
    np.testing.assert_allclose(sv.singular_values, lapack, rtol=1e-10, atol=1e-13 * 3)
    assert sv.rank[-1] == 1 and np.isinf(sv.condition_number[-1])
    assert (sv.rank[:-1] == 2).all()


# ----------------------------------------------------------------- scaling
def test_noise_scaling_rescales_sigma_and_keeps_uniform_condition(roller):
    m = roller.select(sensors=[5, 6])
    ins = sampling.nominal_inputs(m)
    raw = ob.observability_map(m, grid=4, inputs=ins, scaling="raw")
    noi = ob.observability_map(m, grid=4, inputs=ins, scaling="noise")
    # Every output has the same noise std and both states are in m: O_noise = O_raw * 1e-3 / std.
    k = 1e-3 / float(m.noise_std[0])
    np.testing.assert_allclose(noi.sigma_min_worst, raw.sigma_min_worst * k, rtol=1e-12)
    np.testing.assert_allclose(noi.condition_mean, raw.condition_mean, rtol=1e-10)
    assert noi.to_json()["scaling"] == "noise" and "noise" in noi.to_json()["scaling_description"]


def test_noise_scaling_weights_outputs_by_their_std():
    m0 = small_model("lin3", 2, 1, lambda x, u, a: [x[1], -x[0]],
                     lambda x, u, a: [x[0], x[1]])
    m = replace(m0, noise_std=np.array([1.0, 10.0]))  # unequal noise per output
    res = ob.analyse(m, np.array([0.0, 0.0]), order=0, scaling="noise")
    np.testing.assert_allclose(res.O[0], [[1.0, 0.0], [0.0, 0.1]], rtol=1e-14)
    assert res.condition_number[0] == pytest.approx(10.0)


# ----------------------------------------------------------------- Fig. 2, curve, selection
def test_fit_power_law_recovers_known_trend():
    m = np.arange(3, 49, 3)
    fit = fig2.fit_power_law(m, 7.0 * m**-0.4)
    assert fit["a"] == pytest.approx(7.0, rel=1e-10) and fit["b"] == pytest.approx(-0.4)
    assert fit["r2"] == pytest.approx(1.0)


def test_fig2_panels_and_curve(roller):
    ins = sampling.scenario_inputs(roller, {"heading": 1, "phase": 2})
    res = fig2.fig2(roller, grid=5, inputs=ins)
    assert [p.m for p in res.panels.values()] == [3, 6, 9, 12]
    # Documented choice: central 2x2 block, diagonal first.
    assert fig2.default_panel_sensors(roller) == {3: (5,), 6: (5, 10), 9: (5, 10, 6),
                                                12: (5, 10, 6, 9)}
    assert [p.sensors for p in res.panels.values()] == [(5,), (5, 10), (5, 6, 10),
                                                         (5, 6, 9, 10)]
    assert res.curve.m.tolist() == list(range(3, 49, 3))
    # The 48-output end of the curve is the full-array map (independent call).
    full = ob.observability_map(roller, grid=5, inputs=ins)
    assert res.curve.condition_mean[-1] == pytest.approx(
        full.summary()["condition_mean_over_workspace"], rel=1e-12)
    json.dumps(res.to_json(), allow_nan=False)


def test_sensor_selection_consistent_with_maps(roller):
    ins = sampling.scenario_inputs(roller, {"heading": 2, "phase": 2})
    sel = sensors.select_sensors(roller, grid=5, inputs=ins, compare={"fig2": (5, 10, 6, 9)},
                            relaxation_k=(2,))
    best = np.asarray(sel.best_sigma_min_worst)
    assert np.all(np.diff(best) >= -1e-12 * best.max())      # adding sensors never hurts
    assert np.all(best >= sel.sigma_min_worst - 1e-12)       # improvement never worse
    # Full-array value from an SVD map (independent of the Gram closed form).
    full = ob.observability_map(roller, grid=5, inputs=ins, scaling="noise")
    assert sel.full == pytest.approx(full.sigma_min_worst.min(), rel=1e-8)
    assert best[sel.k95 - 1] >= 0.95 * sel.full and (sel.k95 == 1 or best[sel.k95 - 2]
                                                      < 0.95 * sel.full)
    # k = 2 is exhaustive; best 2 set equals an SVD map of those sensors.
    two = ob.observability_map(roller.select(sensors=list(sel.best_sets[1])), grid=5,
                               inputs=ins, scaling="noise")
    assert best[1] == pytest.approx(two.sigma_min_worst.min(), rel=1e-8)
    r = sel.relaxation["2"]
    assert r["status"] == "optimal"
    assert r["bound_sigma_min"] >= best[1] * (1 - 1e-6)      # a relaxation bounds the optimum
    json.dumps(sel.to_json(), allow_nan=False)


# ----------------------------------------------------------------- bad input
@pytest.mark.parametrize("kwargs, err", [
    ({"grid": 1}, wb.ParameterError), ({"grid": 0}, wb.ParameterError),
    ({"order": -1}, wb.ParameterError), ({"scaling": "mm"}, wb.ParameterError),
    ({"backend": "gpu"}, wb.ParameterError), ({"outputs": []}, wb.SelectionError),
    ({"outputs": [48]}, wb.SelectionError),
])
def test_bad_input_raises_one_clear_error(roller, kwargs, err):
    with pytest.raises(err, match="expected"):
        ob.observability_map(roller, **kwargs)


def test_bad_sensor_selection_errors(roller):
    with pytest.raises(wb.SelectionError, match="sensor"):
        ob.sensor_outputs(roller, [16])
    with pytest.raises(wb.SelectionError, match="at least one"):
        ob.sensor_outputs(roller, [])
    with pytest.raises(wb.SelectionError):
        ob.observability_maps(roller, {"a": ()})
    with pytest.raises(wb.ParameterError, match="order"):
        ob.lie_derivatives(roller, 1.5)


@pytest.mark.parametrize("argv, needle", [
    (["--sensors", "0,99"], "sensor"), (["--sensors", ","], "at least one"),
    (["--grid", "1"], "grid: expected an integer >= 2"), (["--order", "-1"], "order"),
    (["--samples", "phase=x"], "--samples"),
])
def test_cli_bad_input_one_line_exit_2(tmp_path, capsys, argv, needle):
    out = tmp_path / "o"
    assert main(["observability", *argv, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and needle in err and "Traceback" not in err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_cli_map_and_fig2_write_outputs(tmp_path, capsys):
    small = ["--grid", "5", "--samples", "phase=2", "--samples", "heading=1", "--samples",
             "rate=1", "--quiet"]
    assert main(["observability", "--sensors", "0,5,10", "--scaling", "noise", *small,
                 "--out", str(tmp_path / "a")]) == 0
    data = json.loads((tmp_path / "a" / "observability.json").read_text())
    assert data["scaling"] == "noise" and data["model"]["model"] == "milliroller"
    assert len(data["grid"]["x_axis_m"]) == 5 and data["inputs"]["n_samples"] == 2
    assert data["summary"]["m"] == 9 and (tmp_path / "a" / "observability.png").stat().st_size
    assert main(["observability", "fig2", *small, "--out", str(tmp_path / "f")]) == 0
    fig = json.loads((tmp_path / "f" / "fig2.json").read_text())
    assert sorted(fig["panels"], key=int) == ["3", "6", "9", "12"]
    assert fig["curve"]["fit"]["b"] is not None
    assert (tmp_path / "f" / "fig2.png").exists() and (tmp_path / "f" / "fig2_curve.png").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_generic_model_without_input_law_or_sensors():
    m = oscillator(lambda x, u, a: [x[0] ** 2])
    assert sampling.default_inputs(m).kind == "nominal"
    with pytest.raises(wb.ParameterError, match="input law"):
        sampling.scenario_inputs(m, {"phase": 2})
    with pytest.raises(wb.SelectionError, match="sensor"):
        fig2.fig2(m, grid=3)
    with pytest.raises(wb.SelectionError, match="sensor"):
        sensors.select_sensors(m, grid=3)


def test_cli_select_writes_selection(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["observability", "select", "--grid", "4", "--samples", "phase=2",
                 "--samples", "heading=1", "--quiet", "--out", str(out)]) == 0
    sel = json.loads((out / "selection.json").read_text())
    assert sel["k95"] >= 1 and len(sel["best_sets"]) == 16
    assert sel["best_sigma_min_worst"][-1] == pytest.approx(sel["full_array_sigma_min_worst"])
    assert (out / "selection.png").exists()


# ----------------------------------------------------------------- options, run, save
def test_options_are_the_cli_defaults():
    from workbench.cli import build_parser
    from workbench.cli.observability import options_from_args

    for action, cls in (("map", ob.ObservabilityOptions), ("fig2", fig2.Fig2Options),
                        ("select", sensors.SelectionOptions)):
        args = build_parser().parse_args(["observability", action, "--out", "x"])
        assert options_from_args(args, cls) == cls()
    o, s = ob.ObservabilityOptions(), sensors.SelectionOptions()
    assert (o.grid, o.order, o.scaling, o.inputs, o.samples, o.rtol, o.backend) == (
        101, None, "raw", "scenario", (), None, "numpy")
    assert (s.grid, s.scaling, s.relaxation_k, s.max_exhaustive, s.compare) == (
        21, "noise", (), 2000, None)


@pytest.mark.parametrize("cls, kwargs, field", [
    (ob.ObservabilityOptions, {"grid": 1}, "grid"),
    (ob.ObservabilityOptions, {"order": -1}, "order"),
    (ob.ObservabilityOptions, {"scaling": "mm"}, "scaling"),
    (ob.ObservabilityOptions, {"inputs": "random"}, "inputs"),
    (ob.ObservabilityOptions, {"samples": {"phase": 0}}, "samples"),
    (ob.ObservabilityOptions, {"rtol": 2.0}, "rtol"),
    (ob.ObservabilityOptions, {"backend": "gpu"}, "backend"),
    (fig2.Fig2Options, {"panel_sensors": ((),)}, "panel_sensors"),
    (fig2.Fig2Options, {"curve_order": "5,6"}, "curve_order"),
    (sensors.SelectionOptions, {"relaxation_k": (0,)}, "relaxation_k"),
    (sensors.SelectionOptions, {"max_exhaustive": -1}, "max_exhaustive"),
])
def test_bad_options_raise_one_error_naming_the_field(cls, kwargs, field):
    with pytest.raises(wb.ParameterError, match=f"^{field}: expected"):
        cls(**kwargs)


def test_run_equals_the_map_and_save_writes_its_json(roller, tmp_path):
    from workbench.report.observability import save

    m = roller.select(sensors=[5, 10])
    opts = ob.ObservabilityOptions(grid=4, scaling="noise",
                                   samples={"heading": 1, "phase": 2, "rate": 1})
    omap = ob.run(m, opts)
    ref = ob.observability_map(m, grid=4, scaling="noise",
                               inputs=sampling.scenario_inputs(m, {"heading": 1, "phase": 2,
                                                                     "rate": 1}))
    np.testing.assert_array_equal(omap.condition_mean, ref.condition_mean)
    assert save(omap, tmp_path, figures=False) == [tmp_path / "observability.json"]
    assert json.loads((tmp_path / "observability.json").read_text()) == json.loads(
        json.dumps(ref.to_json(), allow_nan=False))
    sel = sensors.run(roller, sensors.SelectionOptions(grid=3, samples={"heading": 1,
                                                                         "phase": 1,
                                                                         "rate": 1}))
    assert sel.identity == roller.identity and sel.inputs.n_samples == 1
    assert [p.name for p in save(sel, tmp_path)] == ["selection.json", "selection.png"]
    with pytest.raises(wb.ParameterError, match="directory"):
        save(omap, tmp_path / "missing")


def test_cli_rerun_replaces_its_own_output_and_refuses_another(tmp_path, capsys):
    small = ["--grid", "3", "--samples", "phase=1", "--samples", "heading=1", "--quiet"]
    out = tmp_path / "o"
    assert main(["observability", *small, "--out", str(out)]) == 0
    assert main(["observability", *small, "--order", "0", "--out", str(out)]) == 0
    assert json.loads((out / "observability.json").read_text())["order"] == 0
    assert main(["observability", "fig2", *small, "--out", str(out)]) == 2
    assert "--out" in capsys.readouterr().err and (out / "observability.json").exists()


def test_cli_map_reads_the_packages_design_toml_and_flags_win(tmp_path):
    # A copy of the coils package whose design.toml asks for grid 4 and noise scaling: the
    # map (no --grid, --scaling) is computed on that grid and scaling, as `workbench design`
    # does; explicit flags override it. The library default (101, raw) is neither.
    import shutil

    src = Path(wb.load_model("coils").definition.params_file).parent
    pkg = tmp_path / "coils_copy"
    shutil.copytree(src, pkg, ignore=shutil.ignore_patterns("__pycache__"))
    (pkg / "design.toml").write_text('[observability]\ngrid = 4\nscaling = "noise"\n')
    assert (ob.ObservabilityOptions().grid, ob.ObservabilityOptions().scaling) == (101, "raw")
    for flags, grid, scaling in (([], 4, "noise"), (["--grid", "3"], 3, "noise"),
                                 (["--scaling", "raw"], 4, "raw")):
        out = tmp_path / f"o{len(flags)}{grid}{scaling}"
        assert main(["observability", "--model", str(pkg), *flags, "--quiet",
                     "--out", str(out)]) == 0
        got = json.loads((out / "observability.json").read_text())
        assert got["scaling"] == scaling
        assert len(got["grid"]["x_axis_m"]) == grid and len(got["grid"]["y_axis_m"]) == grid
