"""Benchmark of the generated observer step: host nanoseconds per step, M4 instructions.

Prints, from one run on this machine:
- ns per observer step (all selected outputs; 16 sensors = 48 for the default gain) of the
  compiled C (-O2, timed inside C over 2e5 steps, and through ctypes), next to the CasADi
  Python call of the same function (the baseline), and their ratio;
- instructions per step on the Cortex-M4F (float build, QEMU mps2-an386 with
  ``-icount shift=0``: one instruction per virtual ns, read with SysTick at 25 MHz and
  calibrated in the same run against a loop of 20000 instructions), flash/RAM of the
  generated objects and the deepest stack frame (-fstack-usage);
- with ``--sanitize-full``, the sanitizer run of the tests (ASan + every UBSan check on all
  files, 3 x 10^4 random and singular inputs) standalone;
- with ``--handwritten`` instead: ``obs_step``, ``preprocess`` and ``actuate`` against their
  hand-written references ``benchmarks/ref_<name>.c`` (committed whitened-jt gain): equal
  on 5000 random inputs and in status on 60000 singular ones, then host -O2 (thread CPU
  time, interleaved blocks, min) and M4F (QEMU instructions) ratios generated / hand-written.

Run:  python benchmarks/codegen_bench.py [--gain DIR] [--integrator euler|rk4] [--sanitize-full]
      python benchmarks/codegen_bench.py --handwritten [--roll N] [--avoid-stack true|false]
Targets (issue): <= 1 us per step on this machine; <= 20 000 instructions per step on the M4.
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

import workbench as wb
from workbench import codegen as cg
from workbench import gainlaws
from workbench.codegen.emit import TEMPLATES, c_work_size, compact_work, polish
from workbench.codegen.functions import clamp_box

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("codegen_harness",
                                               ROOT / "tests" / "codegen_harness.py")
H = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(H)

TIMING_MAIN = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "@P@funcs.h"
#include "vectors.h"
static casadi_real w[@SZ_W@];
static casadi_int iw[@SZ_IW@];
int main(void) {
  const casadi_real* arg[@SZ_ARG@];
  casadi_real* res[@SZ_RES@];
  casadi_real x[@NX@], yh[@NY@], st;
  struct timespec t0, t1, c0, c1;
  long k, n = @N@;
  int i, off;
  volatile casadi_real sink = 0;
  res[0] = x; res[1] = yh; res[2] = &st;
  clock_gettime(CLOCK_MONOTONIC, &t0);
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &c0);
  for (k = 0; k < n; ++k) {
    off = 0;
    for (i = 0; i < @N_IN@; ++i) { arg[i] = &vec_in[k % N_VEC][off]; off += vec_in_sizes[i]; }
    @P@obs_step(arg, res, iw, w, 0);
    sink += x[0];
  }
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &c1);
  clock_gettime(CLOCK_MONOTONIC, &t1);
  printf("%.3f %.3f\n", ((t1.tv_sec - t0.tv_sec) * 1e9 + (t1.tv_nsec - t0.tv_nsec)) / (double)n,
         ((c1.tv_sec - c0.tv_sec) * 1e9 + (c1.tv_nsec - c0.tv_nsec)) / (double)n);
  return sink == 12345.0;
}
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gain", type=Path, default=ROOT / "generated" / "milliroller" / "gain")
    ap.add_argument("--integrator", choices=["euler", "rk4"], default="euler")
    ap.add_argument("--sanitize-full", action="store_true")
    ap.add_argument("--handwritten", action="store_true",
                    help="generated obs_step, preprocess, actuate against their hand-written "
                         "references: equality, host -O2 (interleaved) and M4F ratios")
    ap.add_argument("--avoid-stack", choices=["true", "false"], default=None,
                    help="override CodegenOptions.avoid_stack (default: the option's default)")
    ap.add_argument("--roll", type=int, default=None, metavar="N",
                    help="override CodegenOptions.roll, sensors per call (0: unrolled)")
    args = ap.parse_args(argv)
    opts = {} if args.avoid_stack is None else {"avoid_stack": args.avoid_stack == "true"}
    if args.roll is not None:
        opts["roll"] = args.roll

    model = wb.load_model("milliroller")
    if (args.gain / "gain.casadi").is_file():
        m, gain = gainlaws.load_gain(model, args.gain)
        src = str(args.gain)
    else:
        m, gain = model, gainlaws.least_squares_gain(model, 5.0, weights="noise")
        src = "Gauss-Newton reference gain"
    if args.handwritten:
        return handwritten(m, gain, opts)
    print(f"gain: {src}; outputs: {m.n_y} ({len(m.selected_sensors)} sensors); "
          f"integrator: {args.integrator}")
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        code = cg.run(m, gain, dataclasses.replace(
            H.default_options("double", args.integrator), **opts))
        code_dir = H.save_build(code, tmp / "double")
        print(f"avoid_stack {code.manifest['options']['avoid_stack']}; obs_step "
              f"{code.functions['obs_step'].n_instructions()} operations, work array "
              f"sz_w {code.manifest['sizes']['sz_w']} reals")
        fn = code.functions["obs_step"]
        lib = cg.build_shared(code, tmp / "lib.so")
        n_vec = 16
        inputs = H.random_inputs(m, "obs_step", n_vec, rng)

        # CasADi Python call (baseline): numeric evaluation of the same Function
        cols = [[a[:, j] for a in inputs] for j in range(n_vec)]
        reps = 2000
        t0 = time.perf_counter()
        for k in range(reps):
            fn(*cols[k % n_vec])
        t_py = (time.perf_counter() - t0) / reps * 1e9

        # compiled C through ctypes (includes the ctypes marshalling)
        call = H.load_c_function(ctypes.CDLL(str(lib)), fn.name(), fn, "double")
        t0 = time.perf_counter()
        for k in range(reps):
            call(*cols[k % n_vec])
        t_ct = (time.perf_counter() - t0) / reps * 1e9

        # compiled C timed in C
        sz = code.manifest["sizes"]
        hdr = H.m4_vectors_header(inputs, n_vec).replace("float", "double").replace("f,", ",")
        hdr = hdr.replace("f}", "}")
        (tmp / "vectors.h").write_text(hdr)
        n_c = 100000
        main_c = (TIMING_MAIN.replace("@P@", code.prefix).replace("@N@", str(n_c))
                  .replace("@SZ_W@", str(max(sz["sz_w"], 1)))
                  .replace("@SZ_IW@", str(max(sz["sz_iw"], 1)))
                  .replace("@SZ_ARG@", str(sz["sz_arg"])).replace("@SZ_RES@", str(sz["sz_res"]))
                  .replace("@NX@", str(sz["n_x"])).replace("@NY@", str(sz["n_y"]))
                  .replace("@N_IN@", str(len(inputs))))
        (tmp / "timing.c").write_text(main_c)
        exe = tmp / "timing"
        t_c = {}
        for opt in ("-O2", "-O3"):
            subprocess.run(["gcc", "-std=c99", opt, "-I", str(code_dir), str(tmp / "timing.c"),
                            str(code_dir / f"{code.prefix}funcs.c"), "-o", str(exe), "-lm"],
                           check=True)
            runs = np.array([[float(v) for v in subprocess.run(
                [str(exe)], capture_output=True, text=True, check=True).stdout.split()]
                for _ in range(7)])
            t_c[opt] = (runs[:, 0].min(), float(np.median(runs[:, 0])), runs[:, 1].min())
        best = min(v[2] for v in t_c.values())
        print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
        print("host, double: C " + ", ".join(
            f"{o} {a:.0f} ns/step wall (min of 7 x {n_c} steps; median {b:.0f}), "
            f"{c:.0f} ns/step CPU time" for o, (a, b, c) in t_c.items())
              + f"; via ctypes {t_ct:.0f} ns/step (numpy marshalling); CasADi Python call "
              f"{t_py:.0f} ns/step; ratio Python / C (best CPU time) = {t_py / best:.0f}x; "
              f"target <= 1000 ns: {'met' if best <= 1000 else 'NOT met'}")

        reason = H.m4_tools()
        if reason:
            print(f"Cortex-M4F: skipped ({reason})")
        else:
            fcode = cg.run(m, gain, dataclasses.replace(
                H.default_options("float", args.integrator), **opts))
            finputs = [a.astype(np.float32).astype(float) for a in inputs[:]]
            for opt in ("-O2", "-Os"):
                others = {name: [a[:, 0] for a in H.random_inputs(m, name, 1, rng)]
                          for name in ("preprocess", "actuate")}
                r = H.build_and_run_m4(fcode, finputs, tmp / f"m4{opt}", n_vec=8, n_time=100,
                                       opt=opt, others=others)
                s = r["sizes"]
                flash = sum(v["text"] + v["data"] for v in s.values())
                ram = sum(v["data"] + v["bss"] for v in s.values())
                print(f"Cortex-M4F {opt}: {r['insn_per_step']:.0f} instructions/step "
                      f"({r['insn_per_tick']:.2f} insn per SysTick tick); generated objects "
                      f"flash {flash} B, static RAM {ram} B, state struct "
                      f"{r['hw_struct_bytes']} B, deepest stack frame {r['stack']} B; "
                      f"target <= 20000: {'met' if r['insn_per_step'] <= 20000 else 'NOT met'}; "
                      + ", ".join(f"{k} {v:.0f} instructions/call"
                                  for k, v in r["insn_per_call"].items()))

        if args.sanitize_full:
            sanitize_full(m, code, code_dir, tmp)
    return 0


#: The hand-written references, ``benchmarks/ref_<name>.c`` (from the model's equations, not
#: from the generated code): each one's C prototype and its call with the generated
#: function's inputs ``a`` and outputs ``r`` (the status returned, stored as a real in r[2]).
REFERENCES = {
    "obs_step": ("int ref_obs_step(const R*, const R*, const R*, const R*, const R*, const R*, "
                 "R, const R*, const R*, R*, R*);",
                 "r[2][0] = (R)ref_obs_step(a[0], a[1], a[2], a[3], a[4], a[5], a[6][0], K_LAM, "
                 "K_W, r[0], r[1]);"),
    "preprocess": ("int ref_preprocess(const R*, const R*, const R*, const R*, R*, R*);",
                   "r[2][0] = (R)ref_preprocess(a[0], a[1], a[2], a[3], r[0], r[1]);"),
    "actuate": ("int ref_actuate(const R*, const R*, R, const R*, const R*, R*, R*);",
                "r[2][0] = (R)ref_actuate(a[0], a[1], a[2][0], a[3], a[4], r[0], r[1]);"),
}
NAMES = tuple(REFERENCES)
#: Largest difference, relative to the output's largest magnitude in the sample, between a
#: hand-written reference and the generated function (double) on in-envelope inputs: both
#: evaluate the same formulas in another order (a few roundings of 1.1e-16 each).
REF_TOL = 1e-12

HOST_MAIN = r"""
/* Generated function and hand-written reference, called alike on rows of input vectors.
   check K in.bin gen.bin ref.bin: both on every row, outputs written;
   time BLOCKS in0.bin steps0 in1.bin steps1 in2.bin steps2: interleaved blocks, one line per
   block: generated and hand-written ns per call (thread CPU time) of each function. */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
@COMMON@
static double now(void) {
  struct timespec t;
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t);
  return t.tv_sec * 1e9 + t.tv_nsec;
}
static R* load(const char* path, int width, long* n) {
  FILE* f = fopen(path, "rb");
  R* v;
  if (!f) exit(3);
  fseek(f, 0, SEEK_END); *n = ftell(f) / (width * (long)sizeof(R)); fseek(f, 0, SEEK_SET);
  v = malloc(*n * width * sizeof(R) + 1);
  if (fread(v, sizeof(R), *n * width, f) != (size_t)(*n * width)) exit(4);
  fclose(f);
  return v;
}
int main(int argc, char** argv) {
  static R out[512];
  double sink = 0;
  if (argc == 6 && !strcmp(argv[1], "check")) {
    int k = atoi(argv[2]);
    long n, j;
    R* in = load(argv[3], NIN[k], &n);
    FILE *fg = fopen(argv[4], "wb"), *fr = fopen(argv[5], "wb");
    for (j = 0; j < n; ++j) {
      memset(out, 0, sizeof out);
      GEN[k](in + j * NIN[k], out);
      fwrite(out, sizeof(R), NOUT[k], fg);
      memset(out, 0, sizeof out);
      REF[k](in + j * NIN[k], out);
      fwrite(out, sizeof(R), NOUT[k], fr);
    }
    fclose(fg); fclose(fr);
    return 0;
  }
  if (argc == 3 + 2 * NFN && !strcmp(argv[1], "time")) {
    long nb = atol(argv[2]), b, s, n[NFN], steps[NFN];
    R* in[NFN];
    int k;
    for (k = 0; k < NFN; ++k) { in[k] = load(argv[3 + 2 * k], NIN[k], &n[k]);
                                steps[k] = atol(argv[4 + 2 * k]); }
    for (b = 0; b < nb; ++b) {
      for (k = 0; k < NFN; ++k) {
        double t0 = now(), tg, tr;
        for (s = 0; s < steps[k]; ++s) { GEN[k](in[k] + (s % n[k]) * NIN[k], out); sink += out[0]; }
        tg = (now() - t0) / steps[k];
        t0 = now();
        for (s = 0; s < steps[k]; ++s) { REF[k](in[k] + (s % n[k]) * NIN[k], out); sink += out[0]; }
        tr = (now() - t0) / steps[k];
        printf("%.2f %.2f%s", tg, tr, k + 1 < NFN ? " " : "\n");
      }
    }
    return sink == 12345.0;
  }
  return 2;
}
"""

M4_MAIN = r"""
/* Cortex-M4F: SysTick ticks of @N@ calls of each generated function and of its hand-written
   reference on the same vectors, and of a loop of 20000 instructions (the calibration). */
#include <stdint.h>
#include <stdio.h>
@COMMON@
@VECTORS@
int main(void) {
  volatile uint32_t* syst = (volatile uint32_t*)0xE000E010u;
  static R out[512];
  uint32_t t0, t1;
  int k, s;
  float d = 0;
  syst[1] = 0xFFFFFFu; syst[2] = 0u; syst[0] = 5u;
  for (k = 0; k < NFN; ++k) {
    unsigned long tg, tr;
    t0 = syst[2];
    for (s = 0; s < @N@; ++s) { GEN[k](VEC[k] + (s % NV) * NIN[k], out); d += out[0]; }
    t1 = syst[2];
    tg = (t0 - t1) & 0xFFFFFFu;
    t0 = syst[2];
    for (s = 0; s < @N@; ++s) { REF[k](VEC[k] + (s % NV) * NIN[k], out); d += out[0]; }
    t1 = syst[2];
    tr = (t0 - t1) & 0xFFFFFFu;
    printf("m4 %d %lu %lu\n", k, tg, tr);
  }
  t0 = syst[2];
  __asm volatile("mov r0, #10000\n1: subs r0, r0, #1\n bne 1b" ::: "r0", "cc");
  t1 = syst[2];
  printf("cal %lu %d\n", (unsigned long)((t0 - t1) & 0xFFFFFFu), (int)d);
  return 0;
}
"""


def _c_list(values, real: str) -> str:
    """A C initialiser of ``values`` (full precision of ``real``)."""
    fmt = "{:.9e}f" if real == "float" else "{:.17e}"
    return "{" + ", ".join(fmt.format(float(v)) for v in np.ravel(values)) + "}"


def bench_common(code, lam, w) -> str:
    """The C shared by the host and M4 mains: each generated function and its hand-written
    reference behind one signature ``void (const R* in, R* out)`` (inputs and outputs
    concatenated), tables GEN, REF, NIN, NOUT over :data:`NAMES`."""
    P, sz, real = code.prefix, code.manifest["sizes"], code.manifest["real"]
    lines = [f'#include "{P}funcs.h"', "#define R casadi_real", f"#define NFN {len(NAMES)}",
             f"static const R K_LAM[{len(lam)}] = {_c_list(lam, real)};",
             f"static const R K_W[{len(w)}] = {_c_list(w, real)};",
             f"static casadi_real wk[{max(sz['sz_w'], 1)}];",
             f"static casadi_int iw[{max(sz['sz_iw'], 1)}];",
             f"static const casadi_real* arg[{sz['sz_arg']}];",
             f"static casadi_real* res[{sz['sz_res']}];"]
    nin, nout = [], []
    for name in NAMES:
        fn = code.functions[name]
        si = [fn.numel_in(i) for i in range(fn.n_in())]
        so = [fn.numel_out(i) for i in range(fn.n_out())]
        oi, oo = np.cumsum([0] + si[:-1]), np.cumsum([0] + so[:-1])
        proto, call = REFERENCES[name]
        lines.append(proto)
        lines.append(f"static void gen_{name}(const R* in, R* out) {{")
        lines += [f"  arg[{i}] = in + {o};" for i, o in enumerate(oi)]
        lines += [f"  res[{i}] = out + {o};" for i, o in enumerate(oo)]
        lines.append(f"  {P}{name}(arg, res, iw, wk, 0);\n}}")
        lines.append(f"static void ref_{name}_(const R* in, R* out) {{")
        lines.append(f"  const R* a[{len(si)}];\n  R* r[{len(so)}];")
        lines += [f"  a[{i}] = in + {o};" for i, o in enumerate(oi)]
        lines += [f"  r[{i}] = out + {o};" for i, o in enumerate(oo)]
        lines.append(f"  {call}\n}}")
        nin.append(sum(si))
        nout.append(sum(so))
    lines.append("typedef void (*fn_t)(const R*, R*);")
    lines.append("static const fn_t GEN[NFN] = {" + ", ".join(f"gen_{n}" for n in NAMES) + "};")
    lines.append("static const fn_t REF[NFN] = {" + ", ".join(f"ref_{n}_" for n in NAMES)
                 + "};")
    lines.append(f"static const int NIN[NFN] = {{{', '.join(map(str, nin))}}};")
    lines.append(f"static const int NOUT[NFN] = {{{', '.join(map(str, nout))}}};")
    return "\n".join(lines)


def reference_sources() -> list[str]:
    """Paths of the hand-written references, in :data:`NAMES` order."""
    return [str(ROOT / "benchmarks" / f"ref_{name}.c") for name in NAMES]


def reference_constants(m, gain) -> tuple[np.ndarray, np.ndarray]:
    """(Λ, w) of the committed ``whitened-jt`` gain L = diag(Λ) R̄⁻ᵀ J_hᵀ diag(w), w = 1/σ²
    per output (1/T²), that ``ref_obs_step`` is passed."""
    if gain.structure != "whitened-jt":
        raise ValueError(f"hand-written obs_step: whitened-jt gains only (got {gain.structure})")
    return (np.asarray(gain.info["Lambda"], float),
            1.0 / np.asarray(m.noise_std, float) ** 2)


def build_host(code, lam, w, work: Path, opt: str = "-O2", ref_flags=()) -> Path:
    """The host program of :data:`HOST_MAIN` (double): generated functions + references
    (``ref_flags``: extra compiler flags, e.g. ``-DSAT=...`` to override a reference's
    constant)."""
    work.mkdir(parents=True, exist_ok=True)
    code_dir = H.save_build(code, work / "g")
    (work / "main.c").write_text(HOST_MAIN.replace("@COMMON@", bench_common(code, lam, w)))
    exe = work / f"bench{opt}"
    subprocess.run(["gcc", "-std=c99", opt, "-I", str(code_dir), str(work / "main.c"),
                    str(code_dir / f"{code.prefix}funcs.c"), *ref_flags,
                    *reference_sources(), "-o", str(exe), "-lm"], check=True)
    return exe


def _rows(inputs) -> np.ndarray:
    """Input columns (one array per input, (size, n)) as rows of the concatenated inputs."""
    return np.ascontiguousarray(np.vstack(inputs).T)


def verify_references(m, code, lam, w, work: Path, n_random: int = 5000,
                      n_singular: int = 60000, seed: int = 7, opt: str = "-O2",
                      ref_flags=()) -> dict:
    """Each hand-written reference against the generated function (double build ``code``,
    compiled C): on ``n_random`` in-envelope inputs (:func:`codegen_harness.random_inputs`)
    the largest difference of each output relative to its largest magnitude in the sample
    (status exact), and on ``n_singular`` singular inputs (NaN/inf, zero field, masked
    sensors, bad dt, saturated counts, singular coil maps: ``singular_inputs``) the number
    of samples whose status differs. ``opt``, ``ref_flags``: as :func:`build_host`.

    Returns
    -------
    dict
        name -> {"n_random", "n_singular", "rel_err" (output name -> float),
        "status_random", "status_singular" (counts of differing statuses), "equal"}.
    """
    rng = np.random.default_rng(seed)
    exe = build_host(code, lam, w, work / "check", opt, ref_flags)
    out = {}
    for k, name in enumerate(NAMES):
        fn = code.functions[name]
        so = [fn.numel_out(i) for i in range(fn.n_out())]
        res = {"n_random": n_random, "n_singular": n_singular}
        for kind, n in (("random", n_random), ("singular", n_singular)):
            cols = (H.random_inputs(m, name, n, rng) if kind == "random"
                    else H.singular_inputs(m, name, rng, n))
            path = work / f"{name}_{kind}.bin"
            _rows(cols).tofile(path)
            subprocess.run([str(exe), "check", str(k), str(path), str(path) + ".gen",
                            str(path) + ".ref"], check=True)
            g = np.fromfile(str(path) + ".gen").reshape(n, -1)
            r = np.fromfile(str(path) + ".ref").reshape(n, -1)
            res[f"status_{kind}"] = int(np.sum(g[:, -1] != r[:, -1]))
            if kind == "random":
                errs, off = {}, 0
                for i, s in enumerate(so[:-1]):
                    a, b = g[:, off:off + s], r[:, off:off + s]
                    scale = np.maximum(np.abs(a).max(axis=1), 1e-300)
                    errs[fn.name_out(i)] = float((np.abs(a - b).max(axis=1) / scale).max())
                    off += s
                if name == "obs_step":
                    # the update itself, x_next - x0 (x0: x_hat clamped to the box), a
                    # stricter measure of f + L e than x_next (dt (f + L e) << |x0|): the
                    # difference beyond one unit in the last place of x_next (its own
                    # rounding, which no evaluation order avoids) relative to |x_next - x0|
                    box = clamp_box(m, code.manifest["options"]["clamp_margin"])
                    x0 = np.clip(cols[0].T, box[:, 0], box[:, 1])
                    nx = x0.shape[1]
                    a, b = g[:, :nx] - x0, r[:, :nx] - x0
                    over = np.maximum(np.abs(a - b) - np.spacing(np.abs(g[:, :nx])), 0)
                    scale = np.maximum(np.abs(a).max(axis=1), 1e-300)
                    errs["x_next - x0"] = float((over.max(axis=1) / scale).max())
                res["rel_err"] = errs
        res["equal"] = (max(res["rel_err"].values()) <= REF_TOL and res["status_random"] == 0
                        and res["status_singular"] == 0)
        out[name] = res
    return out


def time_host(m, code, lam, w, work: Path, blocks: int = 41, seed: int = 11) -> dict:
    """Host -O2, thread CPU time: ``blocks`` interleaved blocks (each: every function, its
    generated then its hand-written call on 64 cached input vectors, ~20 ms each); the
    first block is a warm-up. Returns name -> (generated, hand-written) ns per call, min and
    median over the blocks."""
    rng = np.random.default_rng(seed)
    exe = build_host(code, lam, w, work / "time")
    args = [str(exe), "time", str(blocks)]
    steps = {"obs_step": 20000, "preprocess": 50000, "actuate": 100000}
    for name in NAMES:
        path = work / f"time_{name}.bin"
        _rows(H.random_inputs(m, name, 64, rng)).tofile(path)
        args += [str(path), str(steps[name])]
    txt = subprocess.run(args, capture_output=True, text=True, check=True).stdout
    t = np.array([[float(v) for v in ln.split()] for ln in txt.splitlines() if ln.strip()])[1:]
    return {name: {"min": t[:, 2 * k:2 * k + 2].min(axis=0),
                   "median": np.median(t[:, 2 * k:2 * k + 2], axis=0)}
            for k, name in enumerate(NAMES)}


def time_m4(m, fcode, lam, w, work: Path, n: int = 100, n_vec: int = 8, seed: int = 13) -> dict:
    """Cortex-M4F, float build -O2 on QEMU mps2-an386 (``-icount shift=0``, SysTick, the
    calibration loop of 20 000 instructions in the same run, as the test harness counts):
    instructions per call of each generated function and of its reference, ``n`` calls on
    ``n_vec`` vectors. Returns name -> (generated, hand-written) instructions per call and
    ``insn_per_tick``."""
    rng = np.random.default_rng(seed)
    work.mkdir(parents=True, exist_ok=True)
    code_dir = H.save_build(fcode, work / "f")
    vec, decl = [], []
    for name in NAMES:
        rows = _rows([a.astype(np.float32).astype(float)
                      for a in H.random_inputs(m, name, n_vec, rng)])
        decl.append(f"static const R VEC_{name}[{rows.size}] = {_c_list(rows, 'float')};")
        vec.append(f"VEC_{name}")
    decl.append(f"#define NV {n_vec}")
    decl.append("static const R* const VEC[NFN] = {" + ", ".join(vec) + "};")
    main = (M4_MAIN.replace("@COMMON@", bench_common(fcode, lam, w))
            .replace("@VECTORS@", "\n".join(decl)).replace("@N@", str(n)))
    (work / "m4ref.c").write_text(main)
    elf = work / "m4ref.elf"
    subprocess.run(["arm-none-eabi-gcc", *H.M4_FLAGS, "-O2", "-std=c99", "--specs=rdimon.specs",
                    "-nostartfiles", "-DREAL=float", "-DREF_FLOAT", "-T",
                    str(TEMPLATES / "mps2_an386.ld"), "-I", str(code_dir),
                    str(TEMPLATES / "m4_startup.c"), str(work / "m4ref.c"),
                    str(code_dir / f"{fcode.prefix}funcs.c"), *reference_sources(), "-lm",
                    "-o", str(elf)], check=True)
    txt = subprocess.run(["qemu-system-arm", "-M", "mps2-an386", "-nographic", "-monitor",
                          "none", "-serial", "none", "-semihosting-config",
                          "enable=on,target=native", "-icount", "shift=0", "-kernel", str(elf)],
                         capture_output=True, text=True, timeout=300).stdout
    lines = [ln.split() for ln in txt.splitlines()]
    cal = next(float(ln[1]) for ln in lines if ln and ln[0] == "cal")
    per_tick = 20000 / cal
    out = {"insn_per_tick": per_tick}
    for ln in lines:
        if ln and ln[0] == "m4":
            out[NAMES[int(ln[1])]] = (float(ln[2]) * per_tick / n, float(ln[3]) * per_tick / n)
    if len(out) != len(NAMES) + 1:
        raise RuntimeError(f"unexpected QEMU output:\n{txt}")
    return out


def _c_work(code, name: str) -> int:
    """Reals of work array the generated ``name`` needs (its ``_work`` function in the C)."""
    return c_work_size(code.text(f"{code.prefix}funcs.c"), code.prefix + name)


def m4_object_footprint(src: Path, work: Path, entry: str, flags=()) -> tuple[int, int]:
    """(.text bytes, entry frame + deepest other frame) of ``src`` compiled alone for the
    M4F at -O2 with -ffunction-sections (-fstack-usage frames; the generated wrapper calls
    its functions one level deep, the hand-written step its field helper)."""
    work.mkdir(parents=True, exist_ok=True)
    obj = work / (src.stem + ".o")
    subprocess.run(["arm-none-eabi-gcc", *H.M4_FLAGS, "-O2", "-std=c99", "-ffunction-sections",
                    "-fstack-usage", *flags, "-I", str(src.parent), "-c", str(src), "-o",
                    str(obj)], check=True, cwd=work)
    out = subprocess.run(["arm-none-eabi-size", "-A", str(obj)], capture_output=True,
                         text=True, check=True).stdout
    text = sum(int(ln.split()[1]) for ln in out.splitlines() if ln.startswith(".text"))
    frames = {}
    for ln in (work / (src.stem + ".su")).read_text().splitlines():
        name = ln.split("\t")[0].rsplit(":", 1)[-1].split(".")[0]
        frames[name] = max(frames.get(name, 0), int(ln.split("\t")[1]))
    top = frames.pop(entry)
    return text, top + max(frames.values(), default=0)


def m4_step_footprint(code, tmp: Path) -> tuple[int, int]:
    """Footprint of ``obs_step`` alone: its C generated as in the build (same options),
    without the other functions."""
    fn = code.functions["obs_step"]
    o = code.manifest["options"]
    gen = ca.CodeGenerator("step.c", {"with_header": True, "casadi_real": code.manifest["real"],
                                       "avoid_stack": o["avoid_stack"], "prefix": code.prefix,
                                       "with_export": False, "verbose": False, "indent": 2})
    gen.add(fn)
    d = tmp / "step"
    d.mkdir(parents=True, exist_ok=True)
    gen.generate(str(d) + "/")
    for ext in (".c", ".h"):
        f = d / f"step{ext}"
        text = polish(f.read_text(), code.manifest["real"])
        f.write_text(compact_work(text) if ext == ".c" else text)
    return m4_object_footprint(d / "step.c", d, code.prefix + "obs_step")


def handwritten(m, gain, opts=None, blocks: int = 41) -> int:
    """``--handwritten``: the generated ``obs_step``, ``preprocess`` and ``actuate`` (the
    committed build's options, regenerated) against their hand-written references
    (:data:`REFERENCES`), in one run: equality (:func:`verify_references`), host -O2
    interleaved timing (:func:`time_host`) and M4F instructions (:func:`time_m4`), as
    ratios generated / hand-written."""
    lam, w = reference_constants(m, gain)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        code = cg.run(m, gain, dataclasses.replace(H.default_options("double", "euler"),
                                                   **(opts or {})))
        chk = verify_references(m, code, lam, w, tmp)
        for name, r in chk.items():
            errs = ", ".join(f"{k} {v:.1e}" for k, v in r["rel_err"].items())
            print(f"{name}: hand-written vs generated (double) on {r['n_random']} inputs: "
                  f"{errs} relative (tolerance {REF_TOL:g}), status differs in "
                  f"{r['status_random']}; on {r['n_singular']} singular inputs status differs "
                  f"in {r['status_singular']} ({'equal' if r['equal'] else 'NOT equal'})")
        print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
        t = time_host(m, code, lam, w, tmp, blocks)
        targets = {"obs_step": 1.3}
        for name in NAMES:
            (g, r), (gm, rm) = t[name]["min"], t[name]["median"]
            goal = (f" (target <= {targets[name]})" if name in targets else "")
            print(f"host double -O2 {name}: generated {g:.0f} ns/call (median {gm:.0f}), "
                  f"hand-written {r:.0f} (median {rm:.0f}); ratio min {g / r:.2f}{goal}, "
                  f"median {gm / rm:.2f}; {blocks - 1} interleaved blocks, thread CPU time")
        ok = all(r["equal"] for r in chk.values())
        reason = H.m4_tools()
        if reason:
            print(f"Cortex-M4F: skipped ({reason})")
            return 0 if ok else 1
        fcode = cg.run(m, gain, dataclasses.replace(H.default_options("float", "euler"),
                                                    **(opts or {})))
        q = time_m4(m, fcode, lam, w, tmp / "m4")
        targets = {"obs_step": 1.3, "preprocess": 1.5, "actuate": 1.5}
        for name in NAMES:
            g, r = q[name]
            print(f"Cortex-M4F float -O2 {name} (QEMU icount, {q['insn_per_tick']:.2f} insn "
                  f"per tick): generated {g:.0f} instructions/call, hand-written {r:.0f}; "
                  f"ratio {g / r:.2f} (target <= {targets[name]})")
        gt, gs = m4_step_footprint(fcode, tmp)
        work = _c_work(fcode, "obs_step") * 4
        ht, hs = m4_object_footprint(ROOT / "benchmarks" / "ref_obs_step.c", tmp / "ref",
                                     "ref_obs_step", ["-DREAL=float", "-DREF_FLOAT"])
        print(f"Cortex-M4F float -O2 obs_step alone: .text generated {gt} B, hand-written "
              f"{ht} B; stack (entry frame + deepest callee frame, -fstack-usage) generated "
              f"{gs} B + work array {work} B = {gs + work} B, hand-written {hs} B, no work "
              f"array")
    return 0 if ok else 1


def sanitize_full(model, code, code_dir: Path, tmp: Path) -> None:
    rng = np.random.default_rng(5)
    files = []
    for name in ("obs_step", "preprocess", "actuate"):
        cols = [np.hstack([a, b]) for a, b in zip(H.random_inputs(model, name, 5000, rng),
                                                   H.singular_inputs(model, name, rng, 5000),
                                                   strict=True)]
        path = tmp / f"{name}.bin"
        np.vstack(cols).T.astype(np.float64).tofile(path)
        files.append(path)
    P = code.prefix
    (tmp / "san_main.c").write_text(H.SANITIZER_MAIN.replace("@PU@", P.upper())
                                    .replace("@P@", P))
    t0 = time.perf_counter()
    subprocess.run(["gcc", *cg.compile_flags("double"), "-O0", "-fsanitize=address,undefined",
                    "-fno-sanitize-recover=all", "-I", str(code_dir), str(tmp / "san_main.c"),
                    *[str(code_dir / f) for f in code.c_sources], "-o", str(tmp / "san"), "-lm"],
                   check=True)
    t_build = time.perf_counter() - t0
    res = subprocess.run([str(tmp / "san"), *map(str, files)], capture_output=True, text=True)
    print(f"full ASan+UBSan (built in {t_build:.0f} s): exit {res.returncode}; "
          + "; ".join(res.stdout.strip().splitlines())
          + ("" if "runtime error" not in res.stderr else "; UBSan findings:\n" + res.stderr))


if __name__ == "__main__":
    sys.exit(main())
