"""Code generation: strict compiles, C == CasADi, sanitizers, software-in-the-loop, M4F.

Everything is compiled once per session (module-scoped fixtures). The gain is a
Gauss-Newton reference gain (``gainlaws.least_squares_gain(..., weights="noise")``,
independent of the gains stage), written as a gain directory that follows the stage
contract (``io.write_gain_dir``) and loaded back with ``gainlaws.load_gain``.
"""

from __future__ import annotations

import ctypes
import dataclasses
import json
import shlex
import shutil
import subprocess
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from codegen_harness import (
    EPS_FLOAT,
    HAL,
    M4_TOOLS,
    ROOT,
    SANITIZER_MAIN,
    build_and_run_m4,
    build_gain,
    default_options,
    extreme_inputs,
    float_bound,
    load_c_function,
    random_inputs,
    save_build,
    singular_inputs,
    write_currents_type,
)
from tools import require_tools

import workbench as wb
from workbench import codegen as cg
from workbench import gainlaws
from workbench.cli import main as cli_main
from workbench.codegen.functions import BIG, TINY, clamp_box, observer_step_function
from workbench.estimators import observer_step
from workbench.gainlaws import Gain
from workbench.io import MARKER, OutputDir, write_gain_dir
from workbench.report import codegen as report_codegen

N_RANDOM = 1000
SANITIZE = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer"]
ALPHA = 5.0  # 1/s, injection rate of the reference gain


@pytest.fixture(scope="module")
def model():
    return wb.load_model("milliroller")


@pytest.fixture(scope="module")
def gain_dir(model, tmp_path_factory):
    d = tmp_path_factory.mktemp("gain")
    gain = gainlaws.least_squares_gain(model, ALPHA, weights="noise")
    return write_gain_dir(d, gain.L, {
        "structure": "gauss-newton", "outputs": list(gain.outputs), "alpha": ALPHA,
        "model": dict(model.identity), "verdict": "not certified"})


@pytest.fixture(scope="module")
def builds(model, gain_dir, tmp_path_factory):
    """Generated code and shared libraries: double and float euler (default), double rk4."""
    require_tools("gcc")
    m, gain = gainlaws.load_gain(model, gain_dir)
    codes = {}
    for real, integ in [("double", "euler"), ("float", "euler"), ("double", "rk4")]:
        codes[real, integ] = cg.run(m, gain, default_options(real, integ))
    with ThreadPoolExecutor(max_workers=2) as pool:  # gcc runs in parallel
        # -O1 halves the compile time; the benchmark measures -O2/-O3
        libs = {k: pool.submit(cg.build_shared, c,
                               tmp_path_factory.mktemp(f"lib_{k[0]}_{k[1]}") / "lib.so",
                               opt="-O1")
                for k, c in codes.items()}
        return {k: (codes[k], libs[k].result()) for k in codes}


def _rel_err(c, p, scale):
    return np.abs(c - p) / np.maximum(np.abs(p), scale)


# --------------------------------------------------------------------------- compiles
def test_strict_compile_float_and_double(builds):
    for (real, _), (code, lib) in builds.items():
        assert lib.is_file()
        assert code.manifest["real"] == real
        text = code.text(f"{code.prefix}funcs.c")
        assert f"#define casadi_real {real}" in text
        if real == "float":
            # float maths only: nothing in the float build computes in double
            assert "sqrt(" not in text.replace("sqrtf(", "")
            assert "sqrtf(" in text


def test_compiles_with_clang(builds, tmp_path):
    require_tools("clang")
    for (real, _), (code, _) in builds.items():
        cg.build_shared(code, tmp_path / f"clang_{real}.so", cc="clang")


def test_no_heap_no_mutable_globals(builds):
    for code, _ in builds.values():
        for f in code.c_sources:
            text = code.text(f)
            assert "malloc" not in text and "free(" not in text
            for line in text.splitlines():
                if line.startswith("static ") and "=" in line and "(" not in line.split("=")[0]:
                    assert "const" in line, line


# --------------------------------------------------------------------------- equality
@pytest.mark.parametrize("key", [("double", "rk4"), ("double", "euler")])
def test_external_equals_casadi_double(model, builds, key):
    code, lib = builds[key]
    rng = np.random.default_rng(1)
    m = model.select(components=list(code.manifest["gain"]["outputs"]))
    for name, fn in code.functions.items():
        ext = ca.external(fn.name(), str(lib))
        inputs = random_inputs(m, name, N_RANDOM, rng)
        want = [np.array(v) for v in fn.map(N_RANDOM)(*inputs)]
        got = [np.array(v) for v in ext.map(N_RANDOM)(*inputs)]
        for k, (g, w) in enumerate(zip(got, want, strict=True)):
            # relative to the entry, floored at 1e-6 of the output's largest magnitude
            scale = 1e-6 * np.max(np.abs(w), axis=1, keepdims=True) + 1e-300
            err = _rel_err(g, w, scale)
            assert err.max() <= 1e-12, (name, fn.name_out(k), err.max())
        assert np.all(np.isfinite(got[0]))


def test_float_build_within_derived_bound(model, builds):
    code, lib = builds["float", "euler"]
    dll = ctypes.CDLL(str(lib))
    rng = np.random.default_rng(2)
    for name, fn in code.functions.items():
        call = load_c_function(dll, fn.name(), fn, "float")
        inputs = random_inputs(model, name, N_RANDOM, rng)
        # the C sees float inputs; the CasADi reference sees the same doubles
        want = [np.array(v) for v in fn.map(N_RANDOM)(*inputs)]
        bound = float_bound(fn, inputs)
        got = [np.zeros_like(w) for w in want]
        for j in range(N_RANDOM):
            res = call(*[a[:, j] for a in inputs])
            for k, r in enumerate(res):
                got[k][:, j] = r
        for k, (g, w, b) in enumerate(zip(got, want, bound, strict=True)):
            if fn.name_out(k) == "status":
                assert np.mean(g == w) >= 0.99, name
                continue
            ratio = np.abs(g - w) / b
            assert ratio.max() <= 1.0, (name, fn.name_out(k), ratio.max())
        # the bound is not vacuous: the state error it allows is below 1 um
        if name == "obs_step":
            assert np.max(bound[0]) < 1e-6
            assert np.max(np.abs(got[0] - want[0])) > 0  # float really differs


# --------------------------------------------------------------------------- guards
def test_singular_inputs_give_defined_results_and_flags(model, builds):
    code, lib = builds["double", "euler"]
    bits = cg.STATUS_BITS
    fns = code.functions
    rng = np.random.default_rng(3)
    x, xb, u, y, valid, th, dt = [a[:, 0] for a in random_inputs(model, "obs_step", 1, rng)]
    step = fns["obs_step"]
    # NaN measurement: masked, state finite
    y2 = y.copy()
    y2[3] = np.nan
    xn, _, st = step(x, xb, u, y2, valid, th, dt)
    assert np.all(np.isfinite(np.array(xn))) and int(st) & bits["obs_step"]["MASKED"][0]
    # zero actuator dipole: zero field at the roller, f and h are NaN -> state kept
    xn, yh, st = step(x, xb, np.zeros_like(u), y, valid, th, dt)
    assert np.allclose(np.array(xn).ravel(), x) and int(st) & bits["obs_step"]["NONFINITE"][0]
    assert np.all(np.isfinite(np.array(yh)))
    # roller estimate on top of a sensor (sensor plane moved into the roller plane)
    th_on = th.copy()
    th_on[model.parameter_index("z_s")] = th_on[model.parameter_index("z_r")]
    on = model.sensor_positions_at(th_on)[5, :2]
    xn, yh, st = step(on, xb, u, y, valid, th_on, dt)
    assert np.allclose(np.array(xn).ravel(), on) and int(st) & bits["obs_step"]["NONFINITE"][0]
    assert np.all(np.isfinite(np.array(yh)))
    # non-finite incoming state: reset to the box centre, then one step from there
    xn, _, st = step(np.array([np.nan, 0.0]), xb, u, y, valid, th, dt)
    centre = clamp_box(model, 0.5).mean(axis=1)
    assert np.linalg.norm(np.array(xn).ravel() - centre) < 1e-3
    assert int(st) & bits["obs_step"]["BAD_STATE"][0]
    # bad dt: held
    xn, _, st = step(x, xb, u, y, valid, th, np.nan)
    assert np.allclose(np.array(xn).ravel(), x) and int(st) & bits["obs_step"]["BAD_DT"][0]
    # saturated counts are invalid
    pre = fns["preprocess"]
    counts = np.zeros(model.n_y)
    counts[[0, 5]] = [32767, -31250]
    yy, vv, st = pre(counts, np.zeros(model.n_y), u, th)
    vv = np.array(vv).ravel()
    assert vv[0] == 0 and vv[5] == 0 and vv[1] == 1
    assert int(st) & bits["preprocess"]["SATURATED"][0]
    # singular coil map: zero currents and a flag
    act = fns["actuate"]
    _, cur, st = act(xb, [0.2, 0.3, 0.0], 10.0, np.zeros(9), th)
    assert np.all(np.array(cur) == 0) and int(st) & bits["actuate"]["SINGULAR_COIL_MAP"][0]


def test_actuation_is_feedforward_and_eq19(model, builds):
    code, _ = builds["double", "euler"]
    act = code.functions["actuate"]
    rng = np.random.default_rng(4)
    th = model.theta_nominal
    Ma, Ra = th[model.parameter_index("M_a")], th[model.parameter_index("R_a")]
    for _ in range(20):
        x = rng.uniform(-0.02, 0.02, 2)
        r = [*rng.uniform(0, 2 * np.pi, 2), -1.0]     # the rate entry of r is not read
        rate = rng.uniform(1, 30)
        B = np.eye(3) * 1e-3 + 1e-4 * rng.standard_normal((3, 3))
        u, cur, st = act(x, r, rate, B.ravel(), th)
        u = np.array(u).ravel()
        assert np.allclose(u, np.array(model.U(x, [*r[:2], rate], th)).ravel(), rtol=1e-14,
                           atol=0)
        m_a = u[:3]
        # eq. (19) with B_c = B I: I = B^-1 (2/5 M_a R_a^2 |Omega|^2 / |m_a|) m_a/|m_a|
        want = np.linalg.solve(B, 0.4 * Ma * Ra**2 * rate**2 / np.linalg.norm(m_a)
                               * m_a / np.linalg.norm(m_a))
        np.testing.assert_allclose(np.array(cur).ravel(), want, rtol=1e-10)
        assert int(st) == 0


def _status_bits(code, name):
    return code.manifest["functions"][name]["status_bits"]


def _check_obs_step_bits(model, code, inputs, outputs):
    """Every obs_step status-bit rule (docs/codegen.md) on the C outputs of ``inputs``."""
    bits = _status_bits(code, "obs_step")
    nx, ny = model.n_x, model.n_y
    xh, xb, u, y, valid, th, dt = inputs
    xn, st = outputs[:, :nx].T, outputs[:, nx + ny].astype(np.int64)
    has = {k: (st & v) != 0 for k, v in bits.items()}
    opts = code.manifest["options"]
    box = clamp_box(model, opts["clamp_margin"])
    lo, hi = box[:, :1], box[:, 1:]
    fin = lambda v: np.all(np.abs(v) <= BIG, axis=0)             # noqa: E731
    x_ok, in_ok = fin(xh), fin(np.vstack([xb, u, th]))
    dt_ok = (dt[0] >= TINY) & (dt[0] <= opts["dt_max_s"])
    assert np.array_equal(has["BAD_STATE"], ~x_ok)
    assert np.array_equal(has["BAD_INPUT"], ~in_ok)
    assert np.array_equal(has["BAD_DT"], ~dt_ok)
    assert np.array_equal(has["HELD"], ~dt_ok | ~in_ok | has["NONFINITE"])
    assert not np.any(has["NONFINITE"] & ~in_ok)
    with np.errstate(invalid="ignore"):
        x0 = np.where(x_ok, np.clip(xh, lo, hi), box.mean(axis=1, keepdims=True))
        outside_in = x_ok & np.any((xh < lo) | (xh > hi), axis=0)
    held = has["HELD"]
    # a held step returns the guarded incoming state, exactly
    assert np.array_equal(xn[:, held], x0[:, held])
    # the unclamped update: the same step in a box so wide that nothing is clamped, from
    # the incoming state as the step sees it (clamped into the box)
    m, gain = build_gain(model, code)
    wide = default_options(code.manifest["real"], code.manifest["options"]["integrator"])
    # a reference only (never emitted): past clamp_margin's user range of 100, so that the
    # extreme inputs' steps are not clamped at all
    object.__setattr__(wide, "clamp_margin", 1e6)
    step = observer_step_function(m, gain.L, wide, gainlaws.gain_apply(m, gain))
    n = xh.shape[1]
    x1 = np.array(step.map(n)(np.where(x_ok, x0, xh), xb, u, y, valid, th, dt)[0])
    taken = ~held
    with np.errstate(invalid="ignore"):
        outside_step = taken & np.any((x1 < lo) | (x1 > hi), axis=0)
    # CLAMPED exactly when x_next differs from the unclamped update
    assert np.array_equal(has["CLAMPED"], outside_in | outside_step)
    free = taken & ~has["CLAMPED"]
    np.testing.assert_allclose(xn[:, free], x1[:, free], rtol=1e-9, atol=1e-15)
    assert np.all((xn >= lo) & (xn <= hi))
    return {k: int(v.sum()) for k, v in has.items()}


def _check_actuate_bits(model, code, inputs, outputs):
    """actuate's BAD_MAGNET rule and 'zero currents only with a bit' on the C outputs."""
    bits = _status_bits(code, "actuate")
    x, r, rate, cmap, th = inputs
    nu = model.n_u
    u, cur, st = outputs[:, :nu].T, outputs[:, nu:nu + 3].T, outputs[:, nu + 3].astype(np.int64)
    law = code.manifest["options"]["coil_law"]
    mass = th[model.parameter_index(law["mass"])]
    radius = th[model.parameter_index(law["radius"])]
    dip = np.linalg.norm(u[list(law["dipole_inputs"])], axis=0)
    facts = np.vstack([mass, radius, dip])
    bad = ~np.all((facts >= TINY) & (facts <= BIG), axis=0)
    has_bad = (st & bits["BAD_MAGNET"]) != 0
    assert np.array_equal(has_bad, bad)
    assert np.all(cur[:, has_bad] == 0)
    # zero currents at a non-zero rate only with a bit
    moving = np.abs(rate[0]) >= 1e-3
    assert not np.any((st == 0) & moving & np.all(cur == 0, axis=0))
    return int(bad.sum())


def test_sanitizers_random_extreme_and_singular(model, builds, tmp_path):
    """ASan/UBSan on 10^4 random, extreme and singular samples of each function, and
    every status-bit rule asserted on the sanitized build's outputs."""
    code, _ = builds["double", "euler"]
    P = code.prefix
    rng = np.random.default_rng(5)
    box = clamp_box(model, code.manifest["options"]["clamp_margin"])
    files, outs, samples = [], [], {}
    for name in ("obs_step", "preprocess", "actuate"):
        parts = [random_inputs(model, name, 4000, rng),
                 singular_inputs(model, name, rng, 3000),
                 extreme_inputs(model, name, rng, 3000, box)]
        cols = [np.hstack(c) for c in zip(*parts, strict=True)]
        samples[name] = cols
        data = np.vstack(cols).T.astype(np.float64)  # one sample per row
        path = tmp_path / f"{name}.bin"
        data.tofile(path)
        files.append(path)
        outs.append(tmp_path / f"{name}.out")
    (tmp_path / "san_main.c").write_text(SANITIZER_MAIN.replace("@PU@", P.upper())
                                         .replace("@P@", P))
    exe = tmp_path / "san"
    objs = []
    src_dir = save_build(code, tmp_path / "src")
    for src in [tmp_path / "san_main.c", *[src_dir / f for f in code.c_sources]]:
        obj = tmp_path / (src.stem + ".o")
        objs.append(obj)
        subprocess.run(["gcc", *cg.compile_flags("double"), "-O0", *SANITIZE, "-I",
                        str(src_dir), "-c", str(src), "-o", str(obj)], check=True,
                       capture_output=True)
    subprocess.run(["gcc", *SANITIZE, *map(str, objs), "-o", str(exe), "-lm"], check=True,
                   capture_output=True)
    res = subprocess.run([str(exe), *map(str, files), *map(str, outs)], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "runtime error" not in res.stderr and "AddressSanitizer" not in res.stderr
    assert res.stdout.count("10000 samples, 0 non-finite") == 3, res.stdout
    fns = code.functions
    got = {}
    for name, path in zip(("obs_step", "preprocess", "actuate"), outs, strict=True):
        width = sum(fns[name].numel_out(k) for k in range(fns[name].n_out()))
        got[name] = np.fromfile(path, np.float64).reshape(-1, width)
        assert got[name].shape[0] == 10_000
    counts = _check_obs_step_bits(model, code, samples["obs_step"], got["obs_step"])
    # every rule was exercised, not vacuously true
    for k in ("CLAMPED", "HELD", "BAD_INPUT", "BAD_DT", "BAD_STATE", "NONFINITE"):
        assert counts[k] > 0, (k, counts)
    assert _check_actuate_bits(model, code, samples["actuate"], got["actuate"]) > 0


# --------------------------------------------------------------------------- SIL
class Loop:
    """The compiled hardware loop over ctypes; HAL hooks backed by the model as the plant."""

    def __init__(self, model, code, lib):
        self.model, self.code = model, code
        self.real = code.manifest["real"]
        self.rt = ctypes.c_float if self.real == "float" else ctypes.c_double
        self.dll = ctypes.CDLL(str(lib))
        self.P = code.prefix
        for fn in ("x_hat", "u_bar", "y", "valid", "current", "x_ref", "r", "b_earth"):
            self._fn(f"hw_{fn}").restype = ctypes.POINTER(self.rt)
        self._fn("hw_dt_loc").restype = self.rt
        self._fn("hw_sizeof").restype = ctypes.c_uint32
        for t in ("actuation", "localization"):
            self._fn(f"hw_{t}_tick").restype = ctypes.c_uint32
        self.t_us = 0
        self.counts = np.zeros(model.n_y, np.int16)
        self.currents = []
        self.sensor = None  # callable () -> counts (int16, n_y)

        @HAL._fields_[0][1]
        def read_counts(ctx, out):
            c = self.sensor()
            self.counts = c
            ctypes.memmove(out, c.ctypes.data, c.nbytes)
            return 0

        @HAL._fields_[2][1]
        def time_us(ctx):
            return self.t_us % (1 << 32)

        @write_currents_type(self.real)
        def write_currents(ctx, cur):
            self.currents.append([cur[0], cur[1], cur[2]])
            return 0

        self._keep = (read_counts, time_us, write_currents)
        self.hal = HAL(read_counts, ctypes.cast(write_currents, ctypes.c_void_p), time_us,
                       None, None, None)
        self.state = ctypes.create_string_buffer(self._fn("hw_sizeof")())

    def _fn(self, name):
        return getattr(self.dll, self.P + name)

    def arr(self, v):
        return (self.rt * len(v))(*[float(a) for a in v])

    def get(self, name, n):
        return np.ctypeslib.as_array(self._fn(f"hw_{name}")(self.state), (n,)).astype(float)

    def init(self, x0):
        self._fn("hw_init")(self.state, ctypes.byref(self.hal), self.arr(x0))

    def __getattr__(self, name):  # hw_* calls with the state as first argument
        if name.startswith("hw_"):
            f = self._fn(name)
            return lambda *a: f(self.state, *a)
        raise AttributeError(name)


def run_sil(model, code, lib, L, T=5.0):
    """Circular run: plant = model (RK4 between events), C loop ticks, Python observer.

    Returns the log (t, x_true(2), x_c(2), x_py(2), status) per localization sample and
    the currents written by the actuation ticks.
    """
    th = model.theta_nominal
    opts = code.manifest["options"]
    lsb, full = opts["sensors"]["lsb_T"], opts["sensors"]["full_scale_T"]
    sel = list(model.output_index)
    b_act = model.extras["b_act"]
    b_earth = np.resize([20e-6, -5e-6, 45e-6], model.n_y)
    xs, us, hs = ca.SX.sym("x", model.n_x), ca.SX.sym("u", model.n_u), ca.SX.sym("dt")
    k1 = model.f(xs, us, th)
    k2 = model.f(xs + hs / 2 * k1, us, th)
    k3 = model.f(xs + hs / 2 * k2, us, th)
    k4 = model.f(xs + hs * k3, us, th)
    plant = ca.Function("plant", [xs, us, hs], [xs + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    sense = ca.Function("sense", [xs, us], [model.h(xs, us, th) + b_act(us, th)[sel]])

    loop = Loop(model, code, lib)
    x_true = np.array([-5e-3, 5e-3])  # I.C.2 of the paper
    loop.sensor = lambda: np.clip(np.round(
        (np.array(sense(x_true, loop.get("u_bar", model.n_u))).ravel() + b_earth) / lsb),
        -32768, 32767).astype(np.int16)
    centre, rho = np.array([-5e-3, 0.0]), 5e-3
    w_ref, rate = 2 * np.pi / T, 2 * np.pi  # rad/s: one circle in T, actuator at 1 Hz

    def ref(t):
        phi = w_ref * t + np.pi / 2
        return centre + rho * np.array([np.cos(phi), np.sin(phi)]), phi + np.pi / 2

    x_ref, heading = ref(0.0)
    loop.init(x_ref)
    x_py = np.zeros(model.n_x)  # the observer starts at the centre (paper), the roller at I.C.2
    loop.hw_set_estimate(loop.arr(x_py))
    loop.hw_set_earth_field(loop.arr(b_earth))
    act_us, loc_us = 500, 1064
    t_end = int(T * 1e6)
    events = sorted(set(range(0, t_end, act_us)) | set(range(0, t_end, loc_us)))
    integ = opts["integrator"]
    sim_step = _simulation_stage_observer(model, L, loc_us * 1e-6) if integ == "euler" else None
    x_sim = x_py.copy()
    log = []
    for t in events:
        if t > loop.t_us:
            x_true = np.array(plant(x_true, loop.get("u_bar", model.n_u),
                                    (t - loop.t_us) * 1e-6)).ravel()
        loop.t_us = t
        if t % act_us == 0:
            x_ref, heading = ref(t * 1e-6)
            r = loop.get("r", len(model.scenario))
            r[0] = heading  # the runtime advances the phase r[1] itself
            loop.hw_set_command(loop.arr(x_ref), loop.arr(r), loop.rt(rate))
            loop.hw_actuation_tick()
        if t % loc_us == 0:
            u = loop.get("u_bar", model.n_u)
            xb = loop.get("x_ref", model.n_x)
            st = loop.hw_localization_tick()
            dt = float(loop.hw_dt_loc())
            # the Python observer (13): same counts and inputs, its own arithmetic
            c = loop.counts.astype(float)
            y = c * lsb - b_earth - np.array(b_act(u, th)).ravel()[sel]
            ok = np.abs(c) < full / lsb
            Lv = np.array(L(xb, u, th))

            def g(x, u=u, y=y, ok=ok, Lv=Lv):
                res = np.where(ok, y - np.array(model.h(x, u, th)).ravel(), 0.0)
                return np.array(model.f(x, u, th)).ravel() + Lv @ res

            if integ == "rk4":
                a1 = g(x_py)
                a2 = g(x_py + dt / 2 * a1)
                a3 = g(x_py + dt / 2 * a2)
                a4 = g(x_py + dt * a3)
                x_py = x_py + dt / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
            else:
                x_py = x_py + dt * g(x_py)
            if sim_step is not None:
                x_sim = np.array(sim_step(x_sim, y, u, xb, u, [dt], th)).ravel()
            log.append((t * 1e-6, *x_true, *loop.get("x_hat", model.n_x), *x_py, st, *x_sim))
    return np.array(log, float), np.array(loop.currents, float)


def _simulation_stage_observer(model, L, Ts):
    """The simulation stage's observer (13), one Euler step per sample."""
    gain = Gain(L=L, kind="design", alpha=ALPHA, outputs=tuple(model.output_names),
                source="test")
    return observer_step(model, gain, Ts, 1, integrator="euler", schedule="reference")


@pytest.fixture(scope="module")
def gain_fn(model, gain_dir):
    return gainlaws.load_gain(model, gain_dir)[1].L


def test_sil_double_tracks_circle_and_matches_python(model, builds, gain_fn):
    code, lib = builds["double", "euler"]
    log, currents = run_sil(model, code, lib, gain_fn)
    t, xt, xc, xp, st = log[:, 0], log[:, 1:3], log[:, 3:5], log[:, 5:7], log[:, 7]
    # C loop == Python observer to 1 um (measured: 2e-18 m)
    assert np.max(np.linalg.norm(xc - xp, axis=1)) < 1e-6
    # ... and == the simulation stage's observer step (workbench.simulate), fed the same data
    assert np.max(np.linalg.norm(xc - log[:, 8:10], axis=1)) < 1e-6
    # the estimate converges from the centre to the roller (I.C.2, 7 mm away) and tracks it
    err = np.linalg.norm(xc - xt, axis=1)
    assert err[0] > 5e-3
    assert np.max(err[t > 2.0]) < 20e-6
    # the roller really runs: at least 5 mm of path
    assert np.sum(np.linalg.norm(np.diff(xt, axis=0), axis=1)) > 5e-3
    assert np.all((st.astype(int) & 0xFF) & ~cg.STATUS_BITS["obs_step"]["CLAMPED"][0] == 0)
    assert len(currents) > 0 and np.all(np.isfinite(currents))


def test_sil_float_within_bound(model, builds, gain_fn):
    code, lib = builds["float", "euler"]
    log, _ = run_sil(model, code, lib, gain_fn, T=3.0)
    xc, xp = log[:, 3:5], log[:, 5:7]
    # float bound: each sample rounds the state by eps*|x| (eps = 2^-24, |x| <= 25 mm:
    # 1.5 nm); the error dynamics contract at ~ALPHA, so the rounding accumulates to
    # eps*|x|/(ALPHA*dt) = 0.28 um; a factor 2 covers the rounding of the measurement
    # residual injected by L (same order). Stated bound: 0.56 um.
    bound = 2 * EPS_FLOAT * 0.025 / (ALPHA * 1.064e-3)
    err = np.max(np.linalg.norm(xc - xp, axis=1))
    assert 0 < err < bound


# --------------------------------------------------------------------------- M4F
def test_cortex_m4_qemu_matches_host(model, builds, tmp_path):
    require_tools(*M4_TOOLS)
    code, lib = builds["float", "euler"]
    fn = code.functions["obs_step"]
    rng = np.random.default_rng(6)
    inputs = [a.astype(np.float32).astype(float) for a in
              random_inputs(model, "obs_step", 8, rng)]
    res = build_and_run_m4(code, inputs, tmp_path, n_vec=8, n_time=20)
    want = np.array(fn.map(8)(*inputs)[0]).T
    bound = float_bound(fn, inputs)[0].T
    host = load_c_function(ctypes.CDLL(str(lib)), fn.name(), fn, "float")
    host_out = np.array([host(*[a[:, j] for a in inputs])[0] for j in range(8)])
    assert np.all(np.abs(res["outputs"][:, :2] - want) <= bound)
    assert np.all(np.abs(res["outputs"][:, :2] - host_out) <= bound)
    assert res["insn_per_step"] > 100
    assert res["sizes"][f"{code.prefix}funcs.o"]["bss"] == 0
    assert res["sizes"][f"{code.prefix}funcs.o"]["data"] == 0


# --------------------------------------------------------------------------- CLI, drift
def test_cli_generates_and_reports_errors(gain_dir, tmp_path, capsys):
    out = tmp_path / "cli"
    rc = cli_main(["codegen", "--gain", str(gain_dir), "--out", str(out), "--real", "float",
                   "--integrator", "euler", "--actuator-field", "b_act"])
    assert rc == 0
    man = json.loads((out / "manifest.json").read_text())
    assert man["real"] == "float" and man["options"]["integrator"] == "euler"
    assert "--real float" in man["command"] and str(out) in man["command"]
    # the minimal command: a flag stating the model's own fact or a default is left out
    assert "--actuator-field" not in man["command"] and "--integrator" not in man["command"]
    # no coil-law or phase flag: the model's hardware facts
    assert man["options"]["coil_law"] == {"dipole_inputs": [0, 1, 2], "mass": "M_a",
                                          "radius": "R_a"}
    assert man["options"]["phase"] == "phase" and man["phase_index"] == 1
    for name in ("obs_step", "preprocess", "actuate"):
        f = ca.Function.load(str(out / f"milliroller_{name}.casadi"))
        assert f.name() == f"milliroller_{name}"
    capsys.readouterr()
    assert cli_main(["codegen", "--gain", str(tmp_path / "none"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "gain.casadi" in err
    assert cli_main(["codegen", "--gain", str(gain_dir), "--out", str(tmp_path / "x"),
                     "--dipole-inputs", "0,1,2"]) == 2
    assert not (tmp_path / "x").exists()  # nothing half-written
    assert cli_main(["codegen", "--gain", str(gain_dir), "--out", str(tmp_path / "y"),
                     "--sensors", "0,1"]) == 2


def test_generation_is_deterministic(model, gain_dir):
    m, gain = gainlaws.load_gain(model, gain_dir)
    a = cg.run(m, gain, default_options("float"))
    b = cg.run(m, gain, default_options("float"))
    assert list(a.files) == list(b.files) == sorted(a.files)
    for f, data in a.files.items():
        assert data == b.files[f], f
        assert str(gain_dir).encode() not in data and b"/work/" not in data


GENERATED = sorted(p.parent for p in (ROOT / "generated").glob("*/manifest.json"))


@pytest.mark.parametrize("build", GENERATED, ids=[p.name for p in GENERATED])
def test_committed_build_does_not_drift(build, tmp_path, monkeypatch):
    """The manifest's own command, run where its relative paths lead to a copy of the
    committed gain, gives the committed build byte for byte (the recorded command too:
    it is the minimal canonical form of itself)."""
    man = json.loads((build / "manifest.json").read_text())
    argv = shlex.split(man["command"])[1:]
    gain, out = argv[argv.index("--gain") + 1], argv[argv.index("--out") + 1]
    assert not Path(gain).is_absolute() and not Path(out).is_absolute()
    shutil.copytree(build / "gain", tmp_path / gain)
    monkeypatch.chdir(tmp_path)
    assert cli_main(argv) == 0
    # io's ownership marker is part of every codegen output, committed builds included
    assert json.loads((tmp_path / out / MARKER).read_text()) == {"command": "codegen",
                                                                 "format": 1}
    want = sorted(str(p.relative_to(build)) for p in build.rglob("*") if p.is_file())
    got = sorted(str(p.relative_to(tmp_path / out)) for p in (tmp_path / out).rglob("*")
                 if p.is_file())
    assert got == want
    for f in want:
        assert (tmp_path / out / f).read_bytes() == (build / f).read_bytes(), (
            f"{build.name}/{f} differs from what the model and gain give: regenerate with "
            f"{man['gain']['command'] or '(gain)'} && {man['command']}")


def test_options_come_from_the_model_hardware(model):
    """CodegenOptions.for_model: the model's hardware facts, overridable; options checked."""
    assert cg.CodegenOptions.for_model(model) == default_options().resolve(model)
    assert cg.CodegenOptions.for_model(model, real="float") == \
        default_options("float").resolve(model)
    # model facts: None until resolved from the model's SensorFacts, whatever the model
    plain = cg.CodegenOptions()
    assert (plain.loc_rate_hz, plain.act_rate_hz, plain.sensors.lsb_T) == (None, None, None)
    coils = wb.load_model(ROOT / "models" / "coils")
    facts = coils.sensor
    got = plain.resolve(coils)
    assert (got.loc_rate_hz, got.act_rate_hz) == (facts.sensing_rate_hz,
                                                  facts.actuation_rate_hz)
    assert (got.sensors.lsb_T, got.sensors.full_scale_T) == (facts.quantum_T, facts.range_T)
    assert cg.CodegenOptions(loc_rate_hz=400.0).resolve(coils).loc_rate_hz == 400.0
    off = cg.CodegenOptions.for_model(model, phase=None, coil_law=None, actuator_field=None)
    assert (off.phase, off.coil_law, off.actuator_field) == (None, None, None)
    helical = cg.CodegenOptions.for_model(wb.load_model(ROOT / "models" / "helical"))
    assert (helical.actuator_field, helical.coil_law, helical.phase) == ("b_act", None, "phase")
    with pytest.raises(dataclasses.FrozenInstanceError):
        helical.real = "float"
    for bad in ({"phaze": "phase"}, {"loc_rate_hz": -1.0}, {"real": "half"},
                {"coil_map": (1.0,) * 8}, {"coil_law": ((0, 1, 2), "M_a", "R_a")},
                {"avoid_stack": 1}, {"clamp_margin": float("nan")}):
        with pytest.raises(wb.ParameterError, match=next(iter(bad))):
            cg.CodegenOptions.for_model(model, **bad)
    with pytest.raises(wb.ParameterError, match="dipole_inputs"):
        cg.CoilLaw((0, 1), "M_a", "R_a")


def test_committed_default_build_exists():
    assert (ROOT / "generated" / "milliroller" / "manifest.json").is_file()


def test_generic_second_model_compiles_and_matches(tmp_path):
    """workbench.codegen names no milli-roller quantity: any model package works."""
    m = wb.load_model(ROOT / "models" / "helical")
    gain = gainlaws.least_squares_gain(m, 2.0, weights="noise")
    code = cg.run(m, gain, cg.CodegenOptions())
    lib = cg.build_shared(code, tmp_path / "lib.so", opt="-O1")
    fn = code.functions["obs_step"]
    rng = np.random.default_rng(7)
    ws = m.workspace
    n = 50
    x = ws[:, :1] + (ws[:, 1:] - ws[:, :1]) * rng.uniform(0, 1, (m.n_x, n))
    u = np.array(m.U.map(n)(x, rng.uniform(0, 2 * np.pi, (m.U.size1_in(1), n)),
                            m.theta_nominal))
    y = np.array(m.h.map(n)(x, u, m.theta_nominal))
    args = [x + 1e-3 * rng.standard_normal(x.shape), x, u, y, np.ones((m.n_y, n)),
            np.tile(m.theta_nominal[:, None], n), np.full((1, n), 1e-3)]
    want = np.array(fn.map(n)(*args)[0])
    got = np.array(ca.external(fn.name(), str(lib)).map(n)(*args)[0])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
    assert code.manifest["functions"]["actuate"]["status_bits"]["NO_COIL_LAW"] == 4
    # the pipeline's check: strict build through build_shared, C == CasADi near the envelope
    chk = cg.check_c(code, m, checks=20)
    assert set(chk) == {"ok", "real", "bound", "compile", "max_rel_error",
                        "max_error_to_bound", "outputs", "checks", "inputs"}
    assert set(chk["max_rel_error"]) == {"actuate", "obs_step", "preprocess"}
    assert max(chk["max_rel_error"].values()) < 1e-9 and chk["checks"] == 20
    assert chk["ok"] and chk["real"] == "double"
    assert chk["compile"].startswith("gcc -std=c99 -Wall")
    with pytest.raises(wb.WorkbenchError, match="strict compile failed"):
        cg.check_c(code, m, checks=1, cc="false")


def test_run_writes_nothing_and_save_writes_the_build(tmp_path, monkeypatch):
    """codegen.run: every check before anything is built, the build in memory, no file
    left anywhere (its private temporary directories removed); report.codegen.save writes
    exactly its files, inside an output directory of io's (ownership marker)."""
    m = wb.load_model(ROOT / "models" / "helical")
    gain = gainlaws.least_squares_gain(m, 2.0, weights="noise")
    (tmp_path / "tmp").mkdir()
    (tmp_path / "cwd").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    monkeypatch.chdir(tmp_path / "cwd")
    with pytest.raises(wb.ParameterError, match="phase"):
        cg.run(m, gain, cg.CodegenOptions(phase="spin"))
    other = wb.load_model(ROOT / "models" / "helical", overrides={"eta": 2.0})
    with pytest.raises(wb.ModelError, match="parameter_hash"):
        cg.run(other, gainlaws.Gain(gain.L, "pinv", None, gain.outputs, "test",
                                    model_identity=m.identity))
    code = cg.run(m, gain, checks=3)  # default: the model's hardware facts; checked
    assert code.check["ok"] and code.manifest["check"]["status"] == "ok"
    assert not any((tmp_path / "tmp").iterdir()) and not any((tmp_path / "cwd").iterdir())
    assert code.manifest["phase_index"] == 2
    assert code.manifest["options"]["actuator_field"] == "b_act"
    assert json.loads(code.files["gain/gains.json"])["structure"] == "gauss-newton"
    assert json.loads(code.files["manifest.json"]) == code.manifest
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("mine")
    with pytest.raises(wb.ParameterError, match="did not write"):
        OutputDir(tmp_path / "full", "codegen")
    assert (tmp_path / "full" / "notes.txt").read_text() == "mine"
    with OutputDir(tmp_path / "gen", "codegen") as tmp:
        written = report_codegen.save(code, tmp)
    assert [p.relative_to(tmp).as_posix() for p in written] == list(code.files)
    assert MARKER not in code.files
    assert json.loads((tmp_path / "gen" / MARKER).read_text())["command"] == "codegen"
    on_disk = sorted(p.relative_to(tmp_path / "gen").as_posix()
                     for p in (tmp_path / "gen").rglob("*") if p.is_file())
    assert on_disk == sorted([*code.files, MARKER])
    for f, data in code.files.items():
        assert (tmp_path / "gen" / f).read_bytes() == data, f


def test_runtime_earth_field_calibration(model, builds):
    """calibration_tick/finish: with the roller away, b_earth = mean(counts*lsb - b_act)."""
    code, lib = builds["double", "euler"]
    th = model.theta_nominal
    lsb = code.manifest["options"]["sensors"]["lsb_T"]
    b_act = model.extras["b_act"]
    rng = np.random.default_rng(8)
    earth = rng.uniform(-50e-6, 50e-6, model.n_y)
    loop = Loop(model, code, lib)
    loop.sensor = lambda: np.round(
        (np.array(b_act(loop.get("u_bar", model.n_u), th)).ravel() + earth) / lsb
    ).astype(np.int16)
    loop.init([0.0, 0.0])
    loop.hw_set_command(None, loop.arr([0.3, 0.0, 0.0]), loop.rt(2 * np.pi * 3))
    for k in range(200):
        loop.t_us = 500 * k
        loop.hw_actuation_tick()
        if k % 2 == 0:
            loop.hw_calibration_tick()
    loop._fn("hw_calibration_finish").restype = ctypes.c_uint32
    assert loop.hw_calibration_finish() == 100
    # each sample is off by at most half a count; so is their mean
    got = loop.get("b_earth", model.n_y)
    assert np.max(np.abs(got - earth)) <= 0.5 * lsb + 1e-15
    # the phase really advanced: the actuator field changed over the calibration
    assert loop.get("r", 2)[1] > 0


# --------------------------------------------------------------------------- degraded outputs
def test_every_degraded_actuation_sets_a_status_bit(model, builds):
    """actuate (compiled C, ca.external: double) zeroes the currents only with a documented
    bit: a NaN, infinite or overflowing rate (BAD_RATE), a non-finite magnet mass
    (BAD_MAGNET); a sound command keeps status 0 (#11)."""
    code, lib = builds["double", "euler"]
    bits = code.manifest["functions"]["actuate"]["status_bits"]
    act = ca.external(code.prefix + "actuate", str(lib))
    th = model.theta_nominal.copy()
    x, r, cmap = [0.0, 0.0], [0.3, 0.0, 0.0], list(code.manifest["options"]["coil_map"])
    _, cur, st = act(x, r, 2 * np.pi * 3, cmap, th)
    assert int(st) == 0 and np.all(np.isfinite(np.array(cur))) and np.any(np.array(cur) != 0)
    rate_max = code.manifest["options"]["rate_max_rad_s"]
    for rate in (np.nan, np.inf, -np.inf, 1e200, 1e25, rate_max * 1.01):
        _, cur, st = act(x, r, rate, cmap, th)
        assert int(st) & bits["BAD_RATE"], rate
        assert np.all(np.array(cur) == 0), rate
    mass = model.parameter_index(model.hardware.magnet_mass)
    for bad in (np.nan, np.inf):
        th_bad = th.copy()
        th_bad[mass] = bad
        _, cur, st = act(x, r, 2 * np.pi * 3, cmap, th_bad)
        assert int(st) & bits["BAD_MAGNET"] and np.all(np.array(cur) == 0), bad


def test_actuate_refuses_non_physical_magnet_facts(model, builds):
    """A negative, zero, denormal or beyond-1e30 magnet mass or radius, and a zero or
    denormal dipole, give BAD_MAGNET and zero currents; the nominal facts give status 0."""
    code, lib = builds["double", "euler"]
    bits = code.manifest["functions"]["actuate"]["status_bits"]
    act = ca.external(code.prefix + "actuate", str(lib))
    th = model.theta_nominal.copy()
    x, r, cmap = [0.0, 0.0], [0.3, 0.0, 0.0], list(code.manifest["options"]["coil_map"])
    law = code.manifest["options"]["coil_law"]
    for key in (law["mass"], law["radius"]):
        for bad in (-th[model.parameter_index(key)], 0.0, 5e-324, 1e-310, 2e30):
            th_bad = th.copy()
            th_bad[model.parameter_index(key)] = bad
            _, cur, st = act(x, r, 2 * np.pi * 3, cmap, th_bad)
            assert int(st) & bits["BAD_MAGNET"] and np.all(np.array(cur) == 0), (key, bad)
    # the dipole: the inputs U gives; scale every theta entry the dipole is made of down
    # to a denormal (found as the entries that change u[dipole_inputs])
    u0 = np.array(model.U(x, [0.3, 0.0, 2 * np.pi * 3], th)).ravel()[law["dipole_inputs"]]
    for k in range(model.n_theta):
        th_k = th.copy()
        th_k[k] = 1e-310
        u_k = np.array(model.U(x, [0.3, 0.0, 2 * np.pi * 3], th_k)).ravel()
        if np.linalg.norm(u_k[law["dipole_inputs"]]) < 1e-300 < np.linalg.norm(u0):
            _, cur, st = act(x, r, 2 * np.pi * 3, cmap, th_k)
            assert int(st) & bits["BAD_MAGNET"] and np.all(np.array(cur) == 0), k


def test_set_estimate_refuses_a_state_outside_the_box(model, builds):
    """hw_set_estimate returns EST_NONFINITE (NaN, beyond 1e30) or EST_OUTSIDE (outside
    obs_step's clamp box) and keeps the estimate; a state in the box (edges included) is
    taken with 0."""
    code, lib = builds["double", "euler"]
    loop = Loop(model, code, lib)
    loop._fn("hw_set_estimate").restype = ctypes.c_uint32
    loop.init(np.zeros(model.n_x))
    box = clamp_box(model, code.manifest["options"]["clamp_margin"])
    x_in = box.mean(axis=1) + 0.25 * (box[:, 1] - box[:, 0])
    assert loop.hw_set_estimate(loop.arr(x_in)) == 0
    assert np.array_equal(loop.get("x_hat", model.n_x), x_in)
    assert loop.hw_set_estimate(loop.arr(box[:, 1])) == 0             # on the edge
    assert loop.hw_set_estimate(loop.arr(x_in)) == 0
    for bad, want in ((np.nan, 1), (1e31, 1), (-np.inf, 1)):
        assert loop.hw_set_estimate(loop.arr([bad, *x_in[1:]])) == want
    for k in range(model.n_x):
        for side, sign in ((1, 1), (0, -1)):
            x = x_in.copy()
            x[k] = box[k, side] + sign * 1e-9
            assert loop.hw_set_estimate(loop.arr(x)) == 2, (k, side)
    assert np.array_equal(loop.get("x_hat", model.n_x), x_in)          # kept


def test_set_command_rejects_out_of_range_rates(model, builds):
    """hw_set_command refuses a NaN, infinite or too large rate (CMD_BAD_RATE), keeps the
    previous one, and the next actuation tick still drives the coils (#11)."""
    code, lib = builds["double", "euler"]
    loop = Loop(model, code, lib)
    loop.sensor = lambda: np.zeros(model.n_y, np.int16)
    loop._fn("hw_set_command").restype = ctypes.c_uint32
    loop.init([0.0, 0.0])
    good = 2 * np.pi * 3
    assert loop.hw_set_command(None, loop.arr([0.3, 0.0, 0.0]), loop.rt(good)) == 0
    loop.t_us = 500
    assert loop.hw_actuation_tick() & 0xFF == 0   # actuate's own bits (first tick: DT_NOMINAL)
    before = loop.get("current", 3)
    rate_max = code.manifest["options"]["rate_max_rad_s"]
    for rate in (np.nan, np.inf, -np.inf, 1e200, 2 * rate_max):
        assert loop.hw_set_command(None, None, loop.rt(rate)) == 4, rate   # CMD_BAD_RATE
        loop.t_us += 500
        st = loop.hw_actuation_tick()
        assert st & 0xFF == 0, (rate, st)     # the kept rate: a sound actuation
        assert np.all(np.isfinite(loop.get("current", 3)))
        assert np.linalg.norm(loop.get("current", 3)) == pytest.approx(np.linalg.norm(before))
    assert loop.hw_set_command(loop.arr([np.nan, 0.0]), loop.arr([np.inf, 0.0, 0.0]),
                               loop.rt(good)) == 1 | 2


# --------------------------------------------------------------------------- hand-written
def _codegen_bench():
    """benchmarks/codegen_bench.py as a module (the references and their check live there)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("codegen_bench",
                                                  ROOT / "benchmarks" / "codegen_bench.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def committed_double(model):
    """The committed gain (generated/milliroller/gain, whitened-jt) and its double build
    regenerated with the default options, for the hand-written references."""
    require_tools("gcc")
    m, gain = gainlaws.load_gain(model, ROOT / "generated" / "milliroller" / "gain")
    return m, gain, cg.run(m, gain, default_options("double", "euler"))


def test_handwritten_references_equal_generated(committed_double, tmp_path):
    """benchmarks/ref_{obs_step,preprocess,actuate}.c, written from the model's equations,
    give the generated functions' outputs (double, relative to each output's magnitude
    within codegen_bench.REF_TOL, and the update x_next - x0 too) and the same status on
    in-envelope inputs, and the same status on singular ones (NaN/inf, zero field, roller
    on a sensor, masked sensors, bad dt, saturated counts, singular coil maps)."""
    cb = _codegen_bench()
    m, gain, code = committed_double
    lam, w = cb.reference_constants(m, gain)
    res = cb.verify_references(m, code, lam, w, tmp_path, n_random=2000, n_singular=6000,
                               opt="-O1")
    assert set(res) == {"obs_step", "preprocess", "actuate"}
    for name, r in res.items():
        assert r["status_random"] == 0 and r["status_singular"] == 0, (name, r)
        assert max(r["rel_err"].values()) <= cb.REF_TOL, (name, r)
    assert "x_next - x0" in res["obs_step"]["rel_err"]


def test_handwritten_check_detects_a_wrong_reference(committed_double, tmp_path):
    """The check can fail: a reference whose field per count is off by 1e-9 relative
    (1.6000000016e-7 T instead of the committed 1.6e-7) is caught on the outputs."""
    cb = _codegen_bench()
    m, gain, code = committed_double
    lam, w = cb.reference_constants(m, gain)
    res = cb.verify_references(m, code, lam, w, tmp_path, n_random=200, n_singular=600,
                               opt="-O1", ref_flags=["-DLSB_T=1.6000000016e-07"])
    assert res["preprocess"]["rel_err"]["y"] > 100 * cb.REF_TOL
    assert not res["preprocess"]["equal"]
    assert res["obs_step"]["equal"] and res["actuate"]["equal"]
