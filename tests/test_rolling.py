"""Loop rolling (workbench.rolling) and the rolled observer step (CodegenOptions.roll).

The rolled form is checked against the model's own h bit for bit at random points; the
rolled obs_step is compiled strictly and compared with its CasADi function (C == CasADi),
with the unrolled step (within 1e-12: the sensors' shares are summed in another order),
and run under ASan + UBSan with an exact-size heap work array (the size its C states).
"""

from __future__ import annotations

import ctypes
import dataclasses
import subprocess

import casadi as ca
import numpy as np
import pytest
from codegen_harness import (
    M4_TOOLS,
    SANITIZER_MAIN,
    build_and_run_m4,
    default_options,
    float_bound,
    load_c_function,
    random_inputs,
    save_build,
    singular_inputs,
)
from tools import require_tools

import workbench as wb
from workbench import codegen as cg
from workbench import gainlaws
from workbench.codegen.emit import build_functions, c_work_size
from workbench.codegen.rolled import output_groups, rolled_output
from workbench.gainlaws import Gain
from workbench.rolling import roll

SANITIZE = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer"]


@pytest.fixture(scope="module")
def model():
    return wb.load_model("milliroller")


def _jt_gain(model, alpha=5.0) -> Gain:
    """A diagonal-jt gain L = diag(Λ) J_hᵀ Σ⁻¹ with Λ_i = α / (Jᵀ Σ⁻¹ J)_ii at the centre
    (made here, independent of the gains stage)."""
    x0 = np.asarray(model.workspace, float).mean(axis=1)
    J = np.array(gainlaws.output_jacobian(model)(x0, model.u_nominal, model.theta_nominal))
    w = 1.0 / np.asarray(model.noise_std, float) ** 2
    lam = alpha / np.einsum("ij,i,ij->j", J, w, J)
    L = gainlaws.gain_function(model, "diagonal-jt", lam)
    return Gain(L, "design", None, tuple(model.output_names), "test",
                {"structure": "diagonal-jt", "Lambda": lam.tolist(),
                 "outputs": list(model.output_names)})


def _whitened_gain(model, lam=(1.0e-3, 1.3e-3)) -> Gain:
    """A whitened-jt gain L = diag(Λ) W̄ J_hᵀ Σ⁻¹ (W̄ = R̄⁻ᵀ, Γ̄ = R̄ᵀR̄), Λ in m/s."""
    lam = np.asarray(lam, float)
    L = gainlaws.gain_function(model, "whitened-jt", lam)
    return Gain(L, "design", None, tuple(model.output_names), "test",
                {"structure": "whitened-jt", "Lambda": lam.tolist(),
                 "outputs": list(model.output_names)})


_GAINS = {"diagonal-jt": _jt_gain, "whitened-jt": _whitened_gain}


def test_rolled_h_equals_the_models_h_bit_for_bit(model):
    rolled = rolled_output(model)
    assert rolled is not None
    assert len(rolled.groups) == len(model.selected_sensors) == 16
    assert rolled.table.shape[1] == 16
    rng = np.random.default_rng(3)
    ws = np.asarray(model.workspace, float)
    for _ in range(50):
        x = ws[:, 0] + rng.random(model.n_x) * (ws[:, 1] - ws[:, 0])
        th = model.theta_nominal * (1 + 0.05 * rng.uniform(-1, 1, model.n_theta))
        u = np.array(model.U(x, np.zeros(model.U.size1_in(1)), th)).ravel()
        want = np.array(model.h(x, u, th)).ravel()
        s = rolled.shared(x, u, th)
        for g, idx in enumerate(rolled.groups):
            got = np.array(rolled.per_group(x, u, th, s, rolled.table[:, g])).ravel()
            assert np.array_equal(got, want[list(idx)])
    # the per-sensor function is written once: far fewer operations than h
    assert rolled.per_group.n_instructions() * 4 < model.h.n_instructions()


def test_roll_refuses_groups_that_are_not_one_computation():
    x = ca.SX.sym("x", 2)
    like = ca.vertcat(ca.sqrt(x[0] * x[1]) * 3.5, ca.sqrt(x[0] * x[1]) * 4.5)
    r = roll(ca.Function("f", [x], [like]), [[0], [1]], [np.array([1.0, 2.0])])
    assert r is not None and r.table.tolist() == [[3.5, 4.5]]
    unlike = ca.vertcat(ca.sqrt(x[0]) * 3.5, ca.exp(x[0]) * 4.5)
    assert roll(ca.Function("f", [x], [unlike]), [[0], [1]], [np.array([1.0, 2.0])]) is None
    assert roll(ca.Function("f", [x], [like]), [[0, 1]], [np.array([1.0, 2.0])]) is None


def test_models_without_a_rollable_grid_keep_the_unrolled_step():
    # the 3 x 3 grids of coils / helical: CasADi simplifies the centre row's and column's
    # zero offsets away, so the sensors are not one sequence of operations
    for name in ("coils", "helical"):
        m = wb.load_model(name)
        assert output_groups(m) is not None
        assert rolled_output(m) is None
        fns = build_functions(m, _jt_gain(m), cg.CodegenOptions.for_model(m, roll=1))
        assert fns["obs_step"].is_a("SXFunction")


@pytest.fixture(scope="module",
                params=[(s, r) for s in _GAINS for r in (1, cg.CodegenOptions().roll)],
                ids=lambda p: f"{p[0]}-roll{p[1]}")
def rolled_build(request, model, tmp_path_factory):
    """Double builds of each jt gain with one sensor per call and with the default block of
    sensors."""
    require_tools("gcc")
    structure, per_call = request.param
    gain = _GAINS[structure](model)
    d = tmp_path_factory.mktemp("rolled")
    code = cg.run(model, gain, dataclasses.replace(default_options("double", "euler"),
                                                   roll=per_call))
    lib = cg.build_shared(code, d / "lib.so", opt="-O1")
    return code, lib, gain


def test_rolled_step_c_equals_casadi_and_the_unrolled_step(model, rolled_build):
    code, lib, gain = rolled_build
    fn = code.functions["obs_step"]
    assert fn.is_a("MXFunction")
    unrolled = build_functions(model, gain, dataclasses.replace(
        default_options("double", "euler"), roll=0))["obs_step"]
    assert unrolled.is_a("SXFunction")
    rng = np.random.default_rng(11)
    ins = [np.hstack([a, b]) for a, b in zip(random_inputs(model, "obs_step", 500, rng),
                                             singular_inputs(model, "obs_step", rng, 500),
                                             strict=True)]
    n = ins[0].shape[1]
    ext = ca.external(fn.name(), str(lib))
    want = [np.array(v) for v in fn.map(n)(*ins)]
    got = [np.array(v) for v in ext.map(n)(*ins)]
    ref = [np.array(v) for v in unrolled.map(n)(*ins)]
    for k in range(3):
        assert np.array_equal(got[k], want[k], equal_nan=True), fn.name_out(k)
    # status: identical on the in-envelope inputs; on the singular ones (entries of
    # +-1e300 in u, theta) a held step (BAD_DT) may overflow in one summation order and
    # not the other, so NONFINITE (1) may differ there -- the state is held either way
    assert np.array_equal(want[2][:, :500], ref[2][:, :500])
    assert np.array_equal(want[2].astype(int) & ~1, ref[2].astype(int) & ~1)
    for k in range(2):
        fin = np.isfinite(ref[k])
        assert np.array_equal(fin, np.isfinite(want[k])), fn.name_out(k)
        scale = np.max(np.abs(np.where(fin, ref[k], 0)), axis=0) + 1e-300
        err = np.max(np.abs(np.where(fin, want[k] - ref[k], 0)), axis=0) / scale
        assert err.max() <= 1e-12, (fn.name_out(k), err.max())
    # the work array the runtime allocates is the one the C states (w[] of the wrapper)
    text = code.text(f"{code.prefix}funcs.c")
    assert code.manifest["sizes"]["sz_w"] == c_work_size(text, code.prefix + "obs_step")
    assert code.manifest["sizes"]["sz_w"] < fn.sz_w()


def test_rolled_step_under_sanitizers(model, rolled_build, tmp_path):
    code, _, _ = rolled_build
    P = code.prefix
    rng = np.random.default_rng(5)
    files = []
    for name in ("obs_step", "preprocess", "actuate"):
        cols = [np.hstack([a, b]) for a, b in zip(random_inputs(model, name, 2000, rng),
                                                   singular_inputs(model, name, rng, 2000),
                                                   strict=True)]
        path = tmp_path / f"{name}.bin"
        np.vstack(cols).T.astype(np.float64).tofile(path)
        files.append(path)
    (tmp_path / "san_main.c").write_text(SANITIZER_MAIN.replace("@PU@", P.upper())
                                         .replace("@P@", P))
    exe = tmp_path / "san"
    src = save_build(code, tmp_path / "src")
    subprocess.run(["gcc", *cg.compile_flags("double"), "-O0", *SANITIZE, "-I", str(src),
                    str(tmp_path / "san_main.c"), *[str(src / f) for f in code.c_sources],
                    "-o", str(exe), "-lm"], check=True, capture_output=True)
    res = subprocess.run([str(exe), *map(str, files)], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "runtime error" not in res.stderr and "AddressSanitizer" not in res.stderr
    assert res.stdout.count("4000 samples, 0 non-finite") == 3, res.stdout


@pytest.mark.parametrize("structure", list(_GAINS))
def test_rolled_float_step_on_cortex_m4_matches_host(model, structure, tmp_path):
    require_tools("gcc", *M4_TOOLS)
    code = cg.run(model, _GAINS[structure](model), default_options("float", "euler"))
    fn = code.functions["obs_step"]
    assert fn.is_a("MXFunction")                         # the default rolls
    lib = cg.build_shared(code, tmp_path / "lib.so", opt="-O1")
    rng = np.random.default_rng(6)
    inputs = [a.astype(np.float32).astype(float) for a in
              random_inputs(model, "obs_step", 8, rng)]
    res = build_and_run_m4(code, inputs, tmp_path / "m4", n_vec=8, n_time=20)
    want = np.array(fn.map(8)(*inputs)[0]).T
    bound = float_bound(fn, inputs)[0].T
    host = load_c_function(ctypes.CDLL(str(lib)), fn.name(), fn, "float")
    host_out = np.array([host(*[a[:, j] for a in inputs])[0] for j in range(8)])
    assert np.all(np.abs(res["outputs"][:, :2] - want) <= bound)
    assert np.all(np.abs(res["outputs"][:, :2] - host_out) <= bound)
    assert res["sizes"][f"{code.prefix}funcs.o"]["bss"] == 0
    assert res["sizes"][f"{code.prefix}funcs.o"]["data"] == 0
