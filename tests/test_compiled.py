"""workbench.compiled: bulk CasADi functions through gcc, bit-identical, cached, with fallback."""

from __future__ import annotations

import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

import workbench as wb
from workbench import bulk, sensors
from workbench import compiled as cm
from workbench import estimators as es
from workbench import gaincheck as gc
from workbench import gainlaws as gl
from workbench import gains as g

needs_cc = pytest.mark.skipif(cm.compiler() is None, reason="no C compiler")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    cm.reset()
    cm.set_enabled(None)
    monkeypatch.delenv("WORKBENCH_COMPILE", raising=False)
    yield tmp_path / "workbench" / "compiled"
    cm.set_enabled(None)
    cm.reset()


@pytest.fixture(scope="module")
def model():
    return wb.load_model("milliroller")


def _inputs(fn, N, rng, model):
    args = []
    for i in range(fn.n_in()):
        n = fn.size1_in(i)
        if fn.name_in(i).startswith("theta") or n == model.n_theta:
            args.append(np.tile(model.theta_nominal[:, None], (1, N)))
        else:
            args.append(rng.uniform(-5e-3, 5e-3, (n, N)))
    return args


@needs_cc
def test_design_function_bit_identical_and_cached(cache, model):
    fn = gc.design_function(model, "diagonal-jt")
    fc = cm.compiled(fn)
    assert fc.class_name() != fn.class_name()          # really the external library
    assert [p.name for p in cache.glob("*.so")] and len(list(cache.glob("*.so"))) == 1
    args = _inputs(fn, 300, np.random.default_rng(1), model)
    for a, b in zip(fn.map(300)(*args), fc.map(300)(*args), strict=True):
        assert np.array_equal(np.array(a), np.array(b))  # bit-identical, not just close
    lib = next(cache.glob("*.so"))
    mtime = lib.stat().st_mtime_ns
    cm.reset()
    cm.compiled(fn)                                    # a second process: the cache hit
    assert lib.stat().st_mtime_ns == mtime and len(list(cache.glob("*.so"))) == 1


@needs_cc
def test_estimator_steps_bit_identical_over_a_horizon(cache, model):
    gain = gl.pinv_gain(model, 5.0)
    Ts = 1 / 940
    obs = es.observer_step(model, gain, Ts, 3)
    lm = es.lm_step(model, 3)
    rng = np.random.default_rng(2)
    for step in (obs, lm):
        M = 50
        seq = _inputs(step, M, rng, model)
        s0, rest = seq[0][:, :1], seq[1:]
        if step is lm:
            s0[-1] = 1e-3
        const = [a[:, 0] for a, i in zip(rest, range(1, step.n_in()), strict=True)
                 if step.size1_in(i) == model.n_theta]
        per = [a for a, i in zip(rest, range(1, step.n_in()), strict=True)
               if step.size1_in(i) != model.n_theta]
        a = step.mapaccum(M)(s0, *per, *const)
        b = cm.compiled(step).mapaccum(M)(s0, *per, *const)
        assert np.array_equal(np.array(a), np.array(b))


def test_interpreter_selectable(cache, model, monkeypatch):
    fn = gc.design_function(model, "diagonal-jt")
    monkeypatch.setenv("WORKBENCH_COMPILE", "0")
    assert cm.compiled(fn) is fn and not cache.exists()
    monkeypatch.delenv("WORKBENCH_COMPILE")
    cm.set_enabled(False)
    assert cm.compiled(fn) is fn and not cache.exists()


def test_no_compiler_falls_back_with_one_notice(cache, model, monkeypatch, capsys):
    monkeypatch.setattr(cm, "compiler", lambda: None)
    fn = gc.design_function(model, "diagonal-jt")
    assert cm.compiled(fn) is fn
    assert cm.compiled(fn) is fn
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no C compiler" in err[0] and "interpreter" in err[0]
    assert not cache.exists()


@needs_cc
def test_failing_compile_falls_back(cache, model, monkeypatch, capsys):
    monkeypatch.setattr(cm, "CFLAGS", ("--no-such-flag-for-gcc",))
    x = ca.SX.sym("x", 2)
    fn = ca.Function("sq", [x], [x * x])
    assert cm.compiled(fn) is fn
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "compiling sq failed" in err[0]
    assert not list(cache.glob("*.so"))


def test_import_workbench_loads_no_sympy_cvxpy_matplotlib():
    code = ("import sys, workbench; "
            "print(sorted(m for m in ('sympy', 'cvxpy', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"


@pytest.mark.parametrize("structure", ["diagonal-jt", "diagonal"])
def test_design_check_reuses_the_design_jacobians(model, structure):
    """The design set's check comes from the design's own evaluations (A, G, Γ, CᵀΣ⁻¹C):
    equal to the check with the gain function itself to rounding (1e-13 relative)."""
    from workbench import sampling

    S = sampling.scenario_grid(model, 4, [4, 4, 2], 0.1, ["eta", "R"])
    m = model
    if structure == "diagonal":
        m = model.select(components=sensors.default_diagonal_outputs(model, S))
    d = g.synthesize_gains(m, S, structure)
    A, G, Gam, Gram = bulk.evaluate_scenarios(gc.design_function(m, structure), S)
    reused = gc.reused_check_data(structure, d.gain, A, G, Gam, Gram,
                                  np.asarray(m.noise_std, float))
    direct = bulk.evaluate_scenarios(gc.check_function(m, d.gain_function), S)
    for name, a, b in zip(("A_cl", "Gram", "diag(LC)", "L Sigma L^T"), direct, reused,
                          strict=True):
        scale = np.abs(a).max(axis=(1, 2), keepdims=True)
        assert np.all(np.abs(a - b) <= 1e-13 * scale), name
    c = gc.check_design(m, d.gain_function, d.P, S, sampling=(d.sensing_period_s, d.integrator))
    for f in ("max_re", "alpha_local", "alpha_sampled", "sigma_min", "injection"):
        a, b = getattr(c, f), getattr(d.design, f)
        assert np.allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(a).max()), f


@needs_cc
def test_batch_is_map_bit_for_bit_with_sparse_outputs_and_constants(cache, model):
    """Batch (ctypes on numpy buffers) == Function.map, outputs scattered from their
    nonzeros (structural zeros, a matrix output), per-sample and constant arguments."""
    x = ca.SX.sym("x", 3)
    p = ca.SX.sym("p", 2)
    M = ca.SX(3, 3)
    M[0, 0], M[2, 1], M[1, 2] = x[0] * p[0], ca.sin(x[1]) / p[1], x[2] ** 2
    fn = ca.Function("sparse_out", [x, p], [M, ca.vertcat(x[0] + p[1], 0)])
    rng = np.random.default_rng(3)
    X, P = rng.standard_normal((3, 257)), rng.standard_normal(2)
    fast = cm.batch(fn)
    got = fast(257, X, P)
    want = fn.map(257)(X, P)
    for a, w in zip(got, want, strict=True):
        r, c = a.shape[1:]
        assert np.array_equal(a, np.array(w).reshape(r, 257, c).transpose(1, 0, 2))
    # the scenario evaluation and the column map, compiled vs interpreted
    from workbench import sampling

    S = sampling.scenario_grid(model, 3, [2, 2, 2], 0.1, ["eta"])
    design = gc.design_function(model, "diagonal-jt")
    a = bulk.evaluate_scenarios(design, S)
    cm.set_enabled(False)
    b = bulk.evaluate_scenarios(design, S)
    Xc = rng.uniform(-5e-3, 5e-3, (model.n_x, 300))
    Uc = np.tile(model.u_nominal[:, None], (1, 300))
    mi = bulk.map_columns(model.h, 300, Xc, Uc, model.theta_nominal)
    cm.set_enabled(True)
    mc = bulk.map_columns(model.h, 300, Xc, Uc, model.theta_nominal)
    assert all(np.array_equal(u, v) for u, v in zip(a, b, strict=True))
    assert mc.shape == mi.shape == (model.n_y, 300) and np.array_equal(mc, mi)
