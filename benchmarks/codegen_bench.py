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
  files, 3 x 10^4 random and singular inputs) standalone.

Run:  python benchmarks/codegen_bench.py [--gain DIR] [--integrator euler|rk4] [--sanitize-full]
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
                    help="only the generated / hand-written ratio on the host (interleaved)")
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


M4_REF_MAIN = r"""
/* Cortex-M4F: SysTick ticks of @N@ generated and @N@ hand-written steps (same vectors). */
#include <stdint.h>
#include <stdio.h>
#include "@P@funcs.h"
#include "m4_vectors.h"
int ref_obs_step(const float* xh, const float* xb, const float* u, const float* y,
                 const float* valid, const float* th, float dt, const float* lam,
                 const float* w, float* x_next, float* y_hat);
static const float c[@NC@] = {@C@};
static const int off[7] = @OFF@;
static casadi_real w[@SZ_W@];
static const casadi_real* arg[@SZ_ARG@];
static casadi_real* res[@SZ_RES@];
static casadi_real x[@NX@], yh[@NY@], st;
int main(void) {
  volatile uint32_t* syst = (volatile uint32_t*)0xE000E010u;
  uint32_t t0, t1, t2, t3, t4, t5;
  int k, i;
  float d = 0;
  syst[1] = 0xFFFFFFu; syst[2] = 0u; syst[0] = 5u;
  res[0] = x; res[1] = yh; res[2] = &st;
  t0 = syst[2];
  for (k = 0; k < @N@; ++k) {
    int off = 0;
    for (i = 0; i < 7; ++i) { arg[i] = &vec_in[k % N_VEC][off]; off += vec_in_sizes[i]; }
    @P@obs_step(arg, res, 0, w, 0);
  }
  t1 = syst[2];
  t2 = syst[2];
  for (k = 0; k < @N@; ++k) {
    const float* v = vec_in[k % N_VEC];
    d += (float)ref_obs_step(v + off[0], v + off[1], v + off[2], v + off[3], v + off[4],
                             v + off[5], v[off[6]], c, c + @NX@, x, yh);
  }
  t3 = syst[2];
  t4 = syst[2];
  __asm volatile("mov r0, #10000\n1: subs r0, r0, #1\n bne 1b" ::: "r0", "cc");
  t5 = syst[2];
  printf("m4 %lu %lu %lu %d\n", (unsigned long)((t0 - t1) & 0xFFFFFFu),
         (unsigned long)((t2 - t3) & 0xFFFFFFu), (unsigned long)((t4 - t5) & 0xFFFFFFu),
         (int)d);
  return 0;
}
"""


def handwritten_m4(m, gain, inputs, lam, w, tmp: Path, opts=None, n: int = 100) -> None:
    """Instructions per step of both steps on QEMU (float, -O2), as the test harness
    counts them (SysTick under ``-icount shift=0``, calibrated on 20 000 instructions)."""
    code = cg.run(m, gain, dataclasses.replace(H.default_options("float", "euler"),
                                               **(opts or {})))
    code_dir = H.save_build(code, tmp / "f")
    sz = code.manifest["sizes"]
    (tmp / "m4_vectors.h").write_text(H.m4_vectors_header(inputs, 8))
    main = (M4_REF_MAIN.replace("@P@", code.prefix).replace("@N@", str(n))
            .replace("@SZ_W@", str(max(sz["sz_w"], 1))).replace("@SZ_ARG@", str(sz["sz_arg"]))
            .replace("@SZ_RES@", str(sz["sz_res"]))
            .replace("@C@", ", ".join(f"{v:.9e}f" for v in np.concatenate([lam, w])))
            .replace("@NC@", str(len(lam) + len(w))).replace("@OFF@", _offsets(inputs))
            .replace("@NX@", str(m.n_x)).replace("@NY@", str(m.n_y)))
    (tmp / "m4ref.c").write_text(main)
    tpl = TEMPLATES
    elf = tmp / "m4ref.elf"
    subprocess.run(["arm-none-eabi-gcc", *H.M4_FLAGS, "-O2", "-std=c99", "--specs=rdimon.specs",
                    "-nostartfiles", "-DREAL=float", "-DREF_FLOAT", "-T",
                    str(tpl / "mps2_an386.ld"), "-I", str(code_dir), "-I", str(tmp),
                    str(tpl / "m4_startup.c"), str(tmp / "m4ref.c"),
                    str(code_dir / f"{code.prefix}funcs.c"),
                    str(ROOT / "benchmarks" / "ref_obs_step.c"), "-lm", "-o", str(elf)],
                   check=True)
    out = subprocess.run(["qemu-system-arm", "-M", "mps2-an386", "-nographic", "-monitor",
                          "none", "-serial", "none", "-semihosting-config",
                          "enable=on,target=native", "-icount", "shift=0", "-kernel", str(elf)],
                         capture_output=True, text=True, timeout=300).stdout
    line = next(ln for ln in out.splitlines() if ln.startswith("m4 "))
    tg, tr, cal = (float(v) for v in line.split()[1:4])
    per_tick = 20000 / cal
    g, r = tg * per_tick / n, tr * per_tick / n
    print(f"Cortex-M4F float -O2 (QEMU icount, {per_tick:.2f} insn per tick): generated "
          f"{g:.0f} instructions/step, hand-written {r:.0f}; ratio {g / r:.2f} "
          f"(target <= 1.3)")
    gt, gs = m4_step_footprint(code, tmp)
    sz_w = code.manifest["sizes"]["sz_w"]
    work = _c_work(code, "obs_step") * 4
    ht, hs = m4_object_footprint(ROOT / "benchmarks" / "ref_obs_step.c", tmp / "ref",
                                 "ref_obs_step", ["-DREAL=float", "-DREF_FLOAT"])
    print(f"Cortex-M4F float -O2 obs_step alone: .text generated {gt} B, hand-written {ht} B "
          f"(target <= 16384: {'met' if gt <= 16384 else 'NOT met'}); stack (entry frame + "
          f"deepest callee frame, -fstack-usage) generated {gs} B + work array {work} B "
          f"= {gs + work} B, hand-written {hs} B, no work array (target <= 1024: "
          f"{'met' if gs + work <= 1024 else 'NOT met'}); runtime sz_w {sz_w}")


def _offsets(inputs) -> str:
    """The offsets of the step's inputs in one flattened input row, as a C initialiser."""
    return "{" + ", ".join(str(int(v)) for v in np.cumsum([0] + [a.shape[0] for a in
                                                                 inputs[:-1]])) + "}"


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


def handwritten(m, gain, opts=None, n_check: int = 5000, blocks: int = 41,
                steps: int = 20000) -> int:
    """Generated ``obs_step`` (committed build's code regenerated with the default options)
    against ``benchmarks/ref_obs_step.c``: equal on ``n_check`` in-envelope inputs
    (relative 1e-11 of the output's magnitude, status bits equal), then ``blocks``
    interleaved blocks of ``steps`` steps each, host double, -O2 and -O3 (CPU time)."""
    if gain.structure != "diagonal-jt":
        print("hand-written reference: diagonal-jt gains only")
        return 1
    rng = np.random.default_rng(7)
    lam = np.asarray(gain.info["Lambda"], float)
    w = 1.0 / np.asarray(m.noise_std, float) ** 2
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        code = cg.run(m, gain, dataclasses.replace(H.default_options("double", "euler"),
                                                   **(opts or {})))
        code_dir = H.save_build(code, tmp / "g")
        fn = code.functions["obs_step"]
        ins = H.random_inputs(m, "obs_step", n_check, rng)
        want = [np.array(v) for v in fn.map(n_check)(*ins)]
        flat = np.vstack(ins).T.copy()                        # (N, inputs per step)
        flat[:64].tofile(tmp / "in.bin")      # timing: 64 vectors (64 kB, in cache)
        np.concatenate([lam, w]).tofile(tmp / "c.bin")
        src = [str(code_dir / f"{code.prefix}funcs.c"), str(ROOT / "benchmarks" / "ref_obs_step.c")]
        lib = tmp / "ref.so"
        subprocess.run(["gcc", *cg.compile_flags("double"), "-O2", "-fPIC", "-shared", src[1],
                        "-o", str(lib), "-lm"], check=True)
        f = ctypes.CDLL(str(lib)).ref_obs_step
        D = ctypes.POINTER(ctypes.c_double)
        err_x = err_y = 0.0
        bad = 0
        for k in range(n_check):
            a = [np.ascontiguousarray(v[:, k]) for v in ins]
            xn, yh = np.zeros(m.n_x), np.zeros(m.n_y)
            st = f(*[v.ctypes.data_as(D) for v in a[:6]], ctypes.c_double(a[6][0]),
                   lam.ctypes.data_as(D), w.ctypes.data_as(D), xn.ctypes.data_as(D),
                   yh.ctypes.data_as(D))
            err_x = max(err_x, np.abs(xn - want[0][:, k]).max()
                        / max(np.abs(want[0][:, k]).max(), 1e-6))
            err_y = max(err_y, np.abs(yh - want[1][:, k]).max()
                        / max(np.abs(want[1][:, k]).max(), 1e-30))
            bad += st != int(want[2][0, k])
        print(f"hand-written vs generated on {n_check} inputs: x_next {err_x:.1e}, y_hat "
              f"{err_y:.1e} relative, status bits differ in {bad} "
              f"({'equal' if max(err_x, err_y) <= 1e-11 and bad == 0 else 'NOT equal'})")
        print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
        for opt in ("-O2", "-O3"):
            exe = tmp / f"t{opt}"
            sizes = [f"-DNX={m.n_x}", f"-DNY={m.n_y}", f"-DNIN={flat.shape[1]}",
                     f"-DOFFSETS={_offsets(ins)}"]
            subprocess.run(["gcc", "-std=c99", opt, *sizes, "-I", str(code_dir),
                            str(ROOT / "benchmarks" / "ref_timing_main.c"), *src, "-o", str(exe),
                            "-lm"], check=True)
            out = subprocess.run([str(exe), str(tmp / "in.bin"), str(tmp / "c.bin"), str(steps),
                                  str(blocks)], capture_output=True, text=True, check=True)
            t = np.array([[float(v) for v in line.split()] for line in out.stdout.split("\n")
                          if line.strip()])[1:]                  # first block: warm-up
            g_min, r_min = t.min(axis=0)
            g_med, r_med = np.median(t, axis=0)
            print(f"host double {opt}: generated {g_min:.0f} ns/step (median {g_med:.0f}), "
                  f"hand-written {r_min:.0f} (median {r_med:.0f}); ratio min {g_min / r_min:.2f}, "
                  f"median {g_med / r_med:.2f} (target <= 1.3); {blocks - 1} interleaved blocks "
                  f"x {steps} steps, CPU time")
        reason = H.m4_tools()
        if reason:
            print(f"Cortex-M4F: skipped ({reason})")
        else:
            handwritten_m4(m, gain, [a.astype(np.float32).astype(float) for a in ins],
                           lam, w, tmp, opts)
    return 0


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
