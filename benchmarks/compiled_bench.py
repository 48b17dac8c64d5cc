"""Benchmark: the bulk stages compiled (workbench.compiled) against CasADi's interpreter.

In one run, on the milli-roller with the stage defaults:

* the gains stage (``gains.run``: design Jacobians over the design set, LMI, checks over
  the validation set),
* the 60 s simulation (``simulation.run``: reference, plant, sensors, observer + EKF + LM
  over the seeds),
* ``import workbench`` against ``import casadi`` (fresh interpreters, min of several).

The compiled libraries are built once first (the per-machine cache, timed as
"compile"), then interpreted and compiled runs alternate ``--repeats`` times; the
table gives the min of each. The results of both paths must be identical (printed).
Targets (issue #14): gains >= 2.5x, simulation >= 1.8x, import <= 1.5x ``import casadi``.

    python benchmarks/compiled_bench.py [--repeats 2] [--skip-gains] [--skip-sim]
    python benchmarks/compiled_bench.py --import-only
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import numpy as np


def import_time(stmt: str, n: int = 7) -> float:
    """min wall time of ``python -c stmt`` minus ``python -c pass``, s."""
    def once(s: str) -> float:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", s], check=True)
        return time.perf_counter() - t0
    base = min(once("pass") for _ in range(n))
    return min(once(stmt) for _ in range(n)) - base


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=2, help="alternating runs (default: 2)")
    ap.add_argument("--skip-gains", action="store_true")
    ap.add_argument("--skip-sim", action="store_true")
    ap.add_argument("--import-only", action="store_true")
    args = ap.parse_args()

    t_ca = import_time("import casadi")
    t_wb = import_time("import workbench")
    print(f"import casadi {t_ca * 1e3:.0f} ms, import workbench {t_wb * 1e3:.0f} ms: "
          f"{t_wb / t_ca:.2f}x (target <= 1.5x -> {'met' if t_wb <= 1.5 * t_ca else 'MISSED'})")
    if args.import_only:
        return

    import workbench as wb
    from workbench import compiled as cm
    from workbench import gains as g
    from workbench import simulation as sim

    model = wb.load_model("milliroller")
    stages = {}
    if not args.skip_gains:
        stages["gains stage (defaults)"] = (
            lambda: g.run(model, g.GainOptions()),
            lambda d: np.concatenate([np.ravel(d.gain), np.ravel(d.P), [d.alpha],
                                      d.validation.alpha_local.ravel()]))
    if not args.skip_sim:
        stages["60 s simulation (defaults)"] = (
            lambda: sim.run(model, None, sim.SimulationOptions()),
            lambda r: np.concatenate([np.ravel(v) for v in r.estimates.values()]))
    for name, (fn, key) in stages.items():
        cm.set_enabled(True)
        t0 = time.perf_counter()
        fn()
        first = time.perf_counter() - t0
        times = {False: [], True: []}
        outs = {}
        for _ in range(args.repeats):
            for on in (False, True):
                cm.set_enabled(on)
                t0 = time.perf_counter()
                res = fn()
                times[on].append(time.perf_counter() - t0)
                outs[on] = key(res)
        cm.set_enabled(None)
        ti, tc = min(times[False]), min(times[True])
        same = bool(np.array_equal(outs[False], outs[True]))
        print(f"{name}: interpreter {ti:6.2f} s, compiled {tc:6.2f} s -> {ti / tc:.2f}x "
              f"(first compiled run incl. cache check/compile {first:.2f} s; "
              f"results identical: {same})")


if __name__ == "__main__":
    main()
