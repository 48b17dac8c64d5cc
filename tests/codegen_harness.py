"""Helpers shared by tests/test_codegen.py and benchmarks/codegen_bench.py.

Random and singular inputs for the generated functions, a ctypes caller for any
generated function in float or double, the ctypes view of the runtime's HAL struct,
C harness sources (sanitizer run, Cortex-M4 run); the ctypes caller and the float error
bound are workbench.codegen's (c_function, float_bound), which its check uses.
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from workbench import codegen as cg
from workbench import gainlaws
from workbench.codegen import verify
from workbench.codegen.emit import TEMPLATES
from workbench.report import codegen as report_codegen

ROOT = Path(__file__).resolve().parent.parent
EPS_FLOAT = verify.FLOAT_EPS  # unit roundoff of IEEE binary32


def default_options(real="double", integrator="euler") -> cg.CodegenOptions:
    """The milli-roller hardware options of the default build (docs/codegen.md)."""
    return cg.CodegenOptions(real=real, integrator=integrator, actuator_field="b_act",
                             coil_law=cg.CoilLaw((0, 1, 2), "M_a", "R_a"), phase="phase")


def save_build(code: cg.GeneratedCode, directory) -> Path:
    """``code``'s files written into ``directory`` (created;
    :func:`workbench.report.codegen.save`), for a test that compiles or reads them."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    report_codegen.save(code, d)
    return d


def build_gain(model, code: cg.GeneratedCode):
    """``(model restricted to the gain's outputs, Gain)`` of the gain copy in ``code``
    (``gain/``), loaded the way ``workbench codegen --gain`` loads a gain directory."""
    with tempfile.TemporaryDirectory() as tmp:
        return gainlaws.load_gain(model, save_build(code, Path(tmp) / "b") / "gain")


# --------------------------------------------------------------------------- inputs
def random_inputs(model, fn_name: str, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Physically plausible random inputs of one generated function, one column per sample.

    Returns a list (one array per function input) of shape (size, n).
    """
    th0 = model.theta_nominal
    ws = model.workspace
    nx = model.n_x
    theta = th0[:, None] * (1 + 0.05 * rng.uniform(-1, 1, (len(th0), n)))
    xu = lambda: ws[:, :1] + (ws[:, 1:] - ws[:, :1]) * rng.uniform(0, 1, (nx, n))  # noqa: E731
    r = rng.uniform(0, 2 * np.pi, (model.U.size1_in(1), n))
    Umap = model.U.map(n)
    if fn_name == "obs_step":
        xbar = xu()
        u = np.array(Umap(xbar, r, theta))
        x_true = xbar + 2e-3 * rng.standard_normal((nx, n))
        y = np.array(model.h.map(n)(x_true, u, theta)) + 10e-6 * rng.standard_normal(
            (model.n_y, n))
        valid = (rng.uniform(0, 1, (model.n_y, n)) < 0.9).astype(float)
        x_hat = xbar + 3e-3 * rng.standard_normal((nx, n))
        dt = rng.uniform(0.5e-3, 2e-3, (1, n))
        return [x_hat, xbar, u, y, valid, theta, dt]
    if fn_name == "preprocess":
        u = np.array(Umap(xu(), r, theta))
        counts = rng.integers(-32768, 32768, (model.n_y, n)).astype(float)
        b_earth = 50e-6 * rng.uniform(-1, 1, (model.n_y, n))
        return [counts, b_earth, u, theta]
    if fn_name == "actuate":
        rate = rng.uniform(0, 30, (1, n))
        B = np.eye(3).reshape(9, 1) * 1e-3 + 2e-4 * rng.standard_normal((9, n))
        return [xu(), r, rate, B, theta]
    raise KeyError(fn_name)


def singular_inputs(model, fn_name: str, rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """Inputs that break the model: NaN/inf anywhere, zero field, roller on a sensor,
    saturated counts, zero or singular coil maps, bad sample times; shape (size, n)."""
    cols = random_inputs(model, fn_name, n, rng)
    bad = np.array([np.nan, np.inf, -np.inf, 0.0, 1e300, -1e300, 5e-324])
    names = [m for m in range(len(cols))]
    for j in range(n):
        kind = j % 6
        if kind == 0:  # one non-finite or extreme entry somewhere
            k = names[rng.integers(len(names))]
            cols[k][rng.integers(cols[k].shape[0]), j] = bad[rng.integers(len(bad))]
        elif kind == 1:  # many entries broken
            for k in names:
                mask = rng.uniform(0, 1, cols[k].shape[0]) < 0.2
                cols[k][mask, j] = bad[rng.integers(len(bad), size=mask.sum())]
    if fn_name in ("obs_step", "preprocess"):
        iu = 2
        cols[iu][:, 2::6] = 0.0  # zero actuator dipole: zero field at the roller
    if fn_name == "obs_step":
        # roller estimate on top of a sensor: put the sensor plane into the roller plane
        ps = model.sensor_positions
        iz_r, iz_s = model.parameter_index("z_r"), model.parameter_index("z_s")
        for j in range(3, n, 6):
            s = rng.integers(len(ps))
            cols[0][:, j] = ps[s, :2]
            cols[5][iz_r, j] = cols[5][iz_s, j]
        cols[6][0, 4::6] = rng.choice([0.0, -1e-3, 10.0, np.nan], size=len(range(4, n, 6)))
        cols[4][:, 5::12] = 0.0  # no valid output
    if fn_name == "preprocess":
        cols[0][:, 3::6] = rng.choice([-32768.0, 32767.0, 31250.0, -31250.0],
                                      size=cols[0][:, 3::6].shape)
    if fn_name == "actuate":
        cols[3][:, 2::6] = 0.0  # zero coil map
        cols[3][:, 3::6] = np.array([1, 2, 3, 2, 4, 6, 0, 0, 1.0])[:, None] * 1e-3  # singular
        cols[2][0, 4::6] = 0.0  # zero rate
    return cols


def extreme_inputs(model, fn_name: str, rng: np.random.Generator, n: int,
                   box: np.ndarray) -> list[np.ndarray]:
    """Inputs at the edges of what the generated code accepts: finite values beyond the
    1e30 finiteness bound, tiny and denormal values, negative magnet facts, states outside
    the clamp box ``box`` (n_x, 2) or exactly on its edge, dt at and beyond its bounds;
    shape (size, n)."""
    cols = random_inputs(model, fn_name, n, rng)
    edge = np.array([1.0000001e30, -1.0000001e30, 1e31, -1e31, 1e30, 1e-30, 9.9e-31, 1e-310,
                     -1e-310, -0.0, -1.0])
    for j in range(n):
        if j % 4 == 0:  # one entry at an edge
            k = rng.integers(len(cols))
            cols[k][rng.integers(cols[k].shape[0]), j] = edge[rng.integers(len(edge))]
        elif j % 4 == 1 and fn_name != "preprocess":  # a physical parameter scaled or flipped
            k = rng.integers(model.n_theta)
            it = len(cols) - 1 if fn_name == "actuate" else 5
            cols[it][k, j] *= rng.choice([-1.0, 0.0, 1e-310, 1e-29, 1e29])
    if fn_name == "obs_step":
        lo, hi = box[:, :1], box[:, 1:]
        w = hi - lo
        out = lo + w * rng.uniform(-1.0, 2.0, (model.n_x, n))      # inside and outside
        cols[0][:, 2::4] = out[:, 2::4]
        on = np.where(rng.uniform(0, 1, (model.n_x, n)) < 0.5, lo, hi)  # on the edge
        cols[0][:, 3::8] = on[:, 3::8]
        cols[6][0, 3::4] = rng.choice([5e-324, 1e-31, 1e-30, 0.1, 0.1000001, -0.0],
                                      size=len(range(3, n, 4)))
    return cols


# --------------------------------------------------------------------------- ctypes
def load_c_function(lib: ctypes.CDLL, symbol: str, fn: ca.Function, real: str):
    """``call(*inputs) -> list of outputs`` for a generated function in ``lib``, float or
    double buffers (casadi.external needs double): :func:`workbench.codegen.c_function`,
    each output flattened (column-major)."""
    call = verify.c_function(lib, symbol, fn, real)
    return lambda *inputs: [o.ravel(order="F") for o in call(*inputs)]


#: The float bound of the check (one home: workbench.codegen.float_bound).
float_bound = verify.float_bound


class HAL(ctypes.Structure):
    """ctypes view of ``<prefix>hal_t``."""

    _fields_ = [
        ("read_counts", ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p,
                                         ctypes.POINTER(ctypes.c_int16))),
        ("write_currents", ctypes.c_void_p),
        ("time_us", ctypes.CFUNCTYPE(ctypes.c_uint32, ctypes.c_void_p)),
        ("critical_enter", ctypes.c_void_p),
        ("critical_exit", ctypes.c_void_p),
        ("ctx", ctypes.c_void_p),
    ]


def write_currents_type(real: str):
    r = ctypes.c_float if real == "float" else ctypes.c_double
    return ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.POINTER(r))


# --------------------------------------------------------------------------- C harnesses
SANITIZER_MAIN = r"""
/* Sanitizer harness: reads samples of the three functions' inputs (doubles, one sample
 * after the other) from argv[1..3], runs every function with heap work arrays of exactly
 * the size it reports, checks every output is finite (and, given argv[4..6], writes every
 * output there as doubles, one sample after the other, for the status-bit rules), then
 * drives the runtime ticks with a HAL that returns random counts including the int16
 * extremes. */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include "@P@hw.h"

typedef int (*fn_t)(const casadi_real**, casadi_real**, casadi_int*, casadi_real*, int);
typedef int (*work_t)(casadi_int*, casadi_int*, casadi_int*, casadi_int*);
typedef const casadi_int* (*sp_t)(casadi_int);
typedef casadi_int (*n_t)(void);

static long run(const char* path, const char* out_path, fn_t f, work_t work, sp_t sp_in,
                sp_t sp_out, n_t n_in, n_t n_out) {
  casadi_int sz_arg, sz_res, sz_iw, sz_w, i, k;
  casadi_int nin = n_in(), nout = n_out(), width = 0;
  long bad = 0, samples = 0;
  FILE* fp = fopen(path, "rb");
  FILE* fo = out_path ? fopen(out_path, "wb") : NULL;
  double* buf;
  casadi_real** in;
  casadi_real** out;
  const casadi_real** arg;
  casadi_real** res;
  casadi_int* iw;
  casadi_real* w;
  if (!fp) return -1;
  work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  in = malloc(sizeof(*in) * (size_t)nin);
  out = malloc(sizeof(*out) * (size_t)nout);
  arg = malloc(sizeof(*arg) * (size_t)sz_arg);
  res = malloc(sizeof(*res) * (size_t)sz_res);
  iw = malloc(sizeof(*iw) * (size_t)(sz_iw > 0 ? sz_iw : 1));
  w = malloc(sizeof(*w) * (size_t)sz_w);
  for (i = 0; i < nin; ++i) {
    casadi_int nnz = sp_in(i)[0] * sp_in(i)[1];
    in[i] = malloc(sizeof(casadi_real) * (size_t)nnz);
    arg[i] = in[i];
    width += nnz;
  }
  for (i = 0; i < nout; ++i) {
    casadi_int nnz = sp_out(i)[0] * sp_out(i)[1];
    out[i] = malloc(sizeof(casadi_real) * (size_t)nnz);
    res[i] = out[i];
  }
  buf = malloc(sizeof(double) * (size_t)width);
  while (fread(buf, sizeof(double), (size_t)width, fp) == (size_t)width) {
    casadi_int off = 0;
    for (i = 0; i < nin; ++i) {
      casadi_int nnz = sp_in(i)[0] * sp_in(i)[1];
      for (k = 0; k < nnz; ++k) in[i][k] = (casadi_real)buf[off + k];
      off += nnz;
    }
    if (f(arg, res, iw, w, 0) != 0) bad++;
    for (i = 0; i < nout; ++i) {
      casadi_int nnz = sp_out(i)[0] * sp_out(i)[1];
      for (k = 0; k < nnz; ++k) if (!isfinite(out[i][k])) { bad++; break; }
      for (k = 0; k < nnz && fo; ++k) {
        double v = (double)out[i][k];
        fwrite(&v, sizeof(double), 1, fo);
      }
    }
    samples++;
  }
  fclose(fp);
  if (fo) fclose(fo);
  for (i = 0; i < nin; ++i) free(in[i]);
  for (i = 0; i < nout; ++i) free(out[i]);
  free(in); free(out); free(arg); free(res); free(iw); free(w); free(buf);
  printf("%s: %ld samples, %ld non-finite or failed\n", path, samples, bad);
  return bad;
}

static uint32_t rng_state = 12345u;
static uint32_t rnd(void) { rng_state = rng_state * 1664525u + 1013904223u; return rng_state; }
static uint32_t now_us = 0;
static int read_counts(void* ctx, int16_t* c) {
  int i; (void)ctx;
  for (i = 0; i < @PU@NY; ++i) {
    uint32_t r = rnd();
    c[i] = (r % 7u == 0u) ? (int16_t)((r & 8u) ? 32767 : -32768) : (int16_t)(r % 2000u) - 1000;
  }
  return (rnd() % 50u == 0u) ? 1 : 0;
}
static int write_currents(void* ctx, const casadi_real* I) {
  (void)ctx;
  return (isfinite(I[0]) && isfinite(I[1]) && isfinite(I[2])) ? 0 : 1;
}
static uint32_t time_us(void* ctx) { (void)ctx; now_us += 1 + rnd() % 1500u; return now_us; }

int main(int argc, char** argv) {
  long bad = 0;
  int k;
  @P@hw_t* s;
  @P@hal_t hal;
  casadi_real r[@PU@NR > 0 ? @PU@NR : 1] = {0};
  if (argc < 4) return 2;
  bad += run(argv[1], argc > 6 ? argv[4] : 0, @P@obs_step, @P@obs_step_work,
             @P@obs_step_sparsity_in, @P@obs_step_sparsity_out, @P@obs_step_n_in,
             @P@obs_step_n_out);
  bad += run(argv[2], argc > 6 ? argv[5] : 0, @P@preprocess, @P@preprocess_work,
             @P@preprocess_sparsity_in, @P@preprocess_sparsity_out, @P@preprocess_n_in,
             @P@preprocess_n_out);
  bad += run(argv[3], argc > 6 ? argv[6] : 0, @P@actuate, @P@actuate_work,
             @P@actuate_sparsity_in, @P@actuate_sparsity_out, @P@actuate_n_in,
             @P@actuate_n_out);
  s = malloc(sizeof(*s));
  hal.read_counts = read_counts; hal.write_currents = write_currents; hal.time_us = time_us;
  hal.critical_enter = 0; hal.critical_exit = 0; hal.ctx = 0;
  @P@hw_init(s, &hal, 0);
  for (k = 0; k < 2000; ++k) {
    if (k % 500 == 250) {
      r[0] = (casadi_real)(rnd() % 628u) / 100;
      @P@hw_set_command(s, 0, r, (casadi_real)(rnd() % 40u));
    }
    @P@hw_actuation_tick(s);
    if (k % 2 == 0) @P@hw_localization_tick(s);
    if (!isfinite(s->x_hat[0]) || !isfinite(s->u_bar[0]) || !isfinite(s->current[0])) bad++;
  }
  free(s);
  printf("runtime: %ld bad\n", bad);
  return bad == 0 ? 0 : 1;
}
"""


M4_MAIN = r"""
/* Cortex-M4F run of the generated observer step: evaluates the embedded test vectors,
 * prints every output as the hex bits of its float, then the SysTick ticks of
 * @N_TIME@ steps and of a calibration loop of 20000 instructions. */
#include <stdint.h>
#include <stdio.h>
#include <string.h>
#include "@P@hw.h"
#include "m4_vectors.h"

static casadi_real w[@SZ_W@];
static casadi_int iw[@SZ_IW@];
static const casadi_real* arg[@SZ_ARG@];
static casadi_real* res[@SZ_RES@];
static casadi_real out0[@NX@], out1[@NY@], out2[1];

static void step(int k) {
  int i, off = 0;
  for (i = 0; i < @N_IN@; ++i) { arg[i] = &vec_in[k][off]; off += vec_in_sizes[i]; }
  res[0] = out0; res[1] = out1; res[2] = out2;
  @P@obs_step(arg, res, iw, w, 0);
}

static uint32_t bits(casadi_real v) { uint32_t b; memcpy(&b, &v, 4); return b; }

int main(void) {
  volatile uint32_t* syst = (volatile uint32_t*)0xE000E010u;
  uint32_t t0, t1, t2, t3;
  int k, i;
  for (k = 0; k < N_VEC; ++k) {
    step(k);
    printf("vec %d", k);
    for (i = 0; i < @NX@; ++i) printf(" %08lx", (unsigned long)bits(out0[i]));
    printf(" %08lx\n", (unsigned long)bits(out2[0]));
  }
  syst[1] = 0xFFFFFFu; syst[2] = 0u; syst[0] = 5u;
  t0 = syst[2];
  for (k = 0; k < @N_TIME@; ++k) step(k % N_VEC);
  t1 = syst[2];
  t2 = syst[2];
  __asm volatile("mov r0, #10000\n1: subs r0, r0, #1\n bne 1b" ::: "r0", "cc");
  t3 = syst[2];
  printf("hwsize %lu\n", (unsigned long)sizeof(@P@hw_t));
  printf("ticks %lu steps %d calib %lu\n", (unsigned long)((t0 - t1) & 0xFFFFFFu), @N_TIME@,
         (unsigned long)((t2 - t3) & 0xFFFFFFu));
@EXTRA_TIMING@
  return 0;
}
"""

M4_FLAGS = ["-mcpu=cortex-m4", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard", "-mthumb"]


#: Programs the Cortex-M4 build and QEMU run need (tests/tools.py names their packages).
M4_TOOLS = ("arm-none-eabi-gcc", "arm-none-eabi-size", "qemu-system-arm")


def m4_tools() -> str | None:
    """Reason the Cortex-M4 run cannot happen here, or None (for the benchmark)."""
    missing = [t for t in M4_TOOLS if shutil.which(t) is None]
    return f"{', '.join(missing)} not installed (.ci/run installs them)" if missing else None


def m4_vectors_header(inputs: list[np.ndarray], n_vec: int) -> str:
    """C header with ``n_vec`` float input samples of obs_step."""
    sizes = [a.shape[0] for a in inputs]
    width = sum(sizes)
    rows = []
    for k in range(n_vec):
        vals = np.concatenate([a[:, k] for a in inputs]).astype(np.float32)
        rows.append("{" + ", ".join(f"{float(v):.9e}f" for v in vals) + "}")
    return (f"#define N_VEC {n_vec}\n"
            f"static const int vec_in_sizes[{len(sizes)}] = {{{', '.join(map(str, sizes))}}};\n"
            f"static const float vec_in[{n_vec}][{width}] = {{\n  " + ",\n  ".join(rows)
            + "\n};\n")


def _extra_timing(P: str, others: dict, n_time: int) -> tuple[str, str]:
    """C declarations and timing loops of further generated functions (one sample each)."""
    decl, body = [], []
    for name, cols in others.items():
        vals = [np.asarray(c, float).ravel(order="F").astype(np.float32) for c in cols]
        for i, v in enumerate(vals):
            decl.append(f"static const float x_{name}_{i}[{len(v)}] = {{"
                        + ", ".join(f"{float(a):.9e}f" for a in v) + "};")
        decl.append(f"static float y_{name}[3][256];")
        body.append("  {")
        body.append(f"    const float* a[{len(vals)}];")
        body.append("    float* r[3];")
        for i in range(len(vals)):
            body.append(f"    a[{i}] = x_{name}_{i};")
        body.append(f"    r[0] = y_{name}[0]; r[1] = y_{name}[1]; r[2] = y_{name}[2];")
        body.append("    t0 = syst[2];")
        body.append(f"    for (k = 0; k < {n_time}; ++k) {P}{name}(a, r, iw, w, 0);")
        body.append("    t1 = syst[2];")
        body.append(f'    printf("time {name} %lu\\n", (unsigned long)((t0 - t1) & 0xFFFFFFu));')
        body.append("  }")
    return "\n".join(decl), "\n".join(body)


def build_and_run_m4(code, inputs: list[np.ndarray], work: Path, n_vec: int = 8,
                     n_time: int = 50, opt: str = "-O2", timeout: float = 120.0,
                     others: dict | None = None) -> dict:
    """Cross-compile the float build for the Cortex-M4F, run it on QEMU mps2-an386.

    Returns a dict with ``outputs`` (n_vec, n_x + 1) float results, ``insn_per_step``,
    ``sizes`` of the generated objects (text/data/bss bytes), ``stack`` (max bytes of
    any generated function, from -fstack-usage), ``hw_struct_bytes`` (sizeof the loop
    state struct on the target) and ``insn_per_call`` of the functions in ``others``
    (name -> one input sample, list of arrays).
    """
    man = code.manifest
    P = code.prefix
    sz = man["sizes"]
    work.mkdir(parents=True, exist_ok=True)
    (work / "m4_vectors.h").write_text(m4_vectors_header(inputs, n_vec))
    main = (M4_MAIN.replace("@P@", P).replace("@N_TIME@", str(n_time))
            .replace("@SZ_W@", str(max(sz["sz_w"], 1))).replace("@SZ_IW@", str(max(sz["sz_iw"], 1)))
            .replace("@SZ_ARG@", str(sz["sz_arg"])).replace("@SZ_RES@", str(sz["sz_res"]))
            .replace("@NX@", str(sz["n_x"])).replace("@NY@", str(sz["n_y"]))
            .replace("@N_IN@", str(len(inputs))))
    decl, body = _extra_timing(P, others or {}, n_time)
    main = main.replace("@EXTRA_TIMING@", body).replace(
        '#include "m4_vectors.h"', '#include "m4_vectors.h"\n' + decl)
    (work / "m4_main.c").write_text(main)
    tpl = TEMPLATES
    src_dir = save_build(code, work / "src")
    objs = []
    for src in [src_dir / f"{P}funcs.c", src_dir / f"{P}hw.c"]:
        obj = work / (src.stem + ".o")
        _run(["arm-none-eabi-gcc", *M4_FLAGS, *cg.compile_flags("float"), opt,
              "-ffunction-sections", "-fdata-sections", "-fstack-usage",
              "-I", str(src_dir), "-c", str(src), "-o", str(obj)], cwd=work)
        objs.append(obj)
    elf = work / "m4.elf"
    _run(["arm-none-eabi-gcc", *M4_FLAGS, opt, "-std=c99", "--specs=rdimon.specs",
          "-nostartfiles", "-Wl,--gc-sections", "-T", str(tpl / "mps2_an386.ld"),
          "-I", str(src_dir), "-I", str(work), str(tpl / "m4_startup.c"),
          str(work / "m4_main.c"), *map(str, objs), "-lm", "-o", str(elf)], cwd=work)
    size = _run(["arm-none-eabi-size", *map(str, objs)], cwd=work).stdout.splitlines()[1:]
    sizes = {}
    for line in size:
        t, d, b, *_rest, name = line.split()
        sizes[Path(name).name] = {"text": int(t), "data": int(d), "bss": int(b)}
    stack = 0
    for su in work.glob("*.su"):
        for line in su.read_text().splitlines():
            stack = max(stack, int(line.split("\t")[1]))
    qemu = _run(["qemu-system-arm", "-M", "mps2-an386", "-nographic", "-monitor", "none",
                 "-serial", "none", "-semihosting-config", "enable=on,target=native",
                 "-icount", "shift=0", "-kernel", str(elf)], cwd=work, timeout=timeout)
    outs, ticks, hw_size, extra = [], None, None, {}
    for line in qemu.stdout.splitlines():
        parts = line.split()
        if parts and parts[0] == "vec":
            outs.append(np.frombuffer(bytes.fromhex("".join(
                p[6:8] + p[4:6] + p[2:4] + p[0:2] for p in parts[2:])), np.float32))
        elif parts and parts[0] == "time":
            extra[parts[1]] = int(parts[2])
        elif parts and parts[0] == "hwsize":
            hw_size = int(parts[1])
        elif parts and parts[0] == "ticks":
            ticks = (int(parts[1]), int(parts[3]), int(parts[5]))
    if ticks is None or len(outs) != n_vec:
        raise RuntimeError(f"unexpected QEMU output:\n{qemu.stdout}\n{qemu.stderr}")
    insn_per_tick = 20000.0 / ticks[2]
    return {"outputs": np.array(outs, float), "insn_per_step": ticks[0] * insn_per_tick / n_time,
            "insn_per_tick": insn_per_tick, "sizes": sizes, "stack": stack,
            "hw_struct_bytes": hw_size,
            "insn_per_call": {k: v * insn_per_tick / n_time for k, v in extra.items()}}


def _run(cmd, cwd, timeout=300.0):
    res = subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True,
                         timeout=timeout)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))}\n{res.stdout}\n{res.stderr}")
    return res
