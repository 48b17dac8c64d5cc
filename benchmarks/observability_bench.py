"""Benchmark: a 101 x 101 observability map (17) with all 48 outputs, bulk vs per-point loop.

Run:  python benchmarks/observability_bench.py [--grid 101] [--repeat 5] [--loop-repeat 2]

Both are timed in the same run on the same points and input:

* bulk: :func:`workbench.observability.observability_map` (numpy-vectorised SX kernel or
  ``casadi.Function.map``, then batched SVD), with the symbolic O already built (warm) and
  including the build (cold);
* baseline: a Python loop over the grid points calling the CasADi function of O once per
  point and ``numpy.linalg.svd`` on the result.

Two input sets: the nominal input u everywhere, and one sample (heading, phase) of the
input law U(x, r, theta) (the loop then also calls U per point). The script checks that
bulk and loop agree and prints both times and their ratio.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import workbench as wb
from workbench import bulk, sampling
from workbench import observability as ob


def best_of(fn, repeat):
    """Best wall time and best process CPU time (less sensitive to other load) of ``fn``."""
    wall, cpu, out = [], [], None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return (min(wall), min(cpu)), out


def loop_map(model, pts, th, u=None, r=None):
    fn = ob.observability_function(model, None)
    nc, smin = np.empty(pts.shape[1]), np.empty(pts.shape[1])
    for p in range(pts.shape[1]):
        x = pts[:, p]
        up = u if r is None else np.array(model.U(x, r, th)).ravel()
        s = np.linalg.svd(np.array(fn(x, up, th)), compute_uv=False)
        nc[p], smin[p] = s[0] / s[-1], s[-1]
    return nc, smin


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=int, default=101)
    ap.add_argument("--repeat", type=int, default=5, help="repeats of the bulk map")
    ap.add_argument("--loop-repeat", type=int, default=2, help="repeats of the loop")
    args = ap.parse_args()
    model = wb.load_model("milliroller")
    th = model.theta_nominal
    grid = sampling.workspace_grid(model, args.grid)
    pts = grid.points()
    r0 = np.array([0.3, 1.1])
    cases = {
        "nominal u": sampling.nominal_inputs(model),
        "input law U(x, r), one r": sampling.InputSet("scenario", r=r0[None, :],
                                                description="one (heading, phase) sample"),
    }
    print(f"{model.name}: {model.n_y} outputs, grid {args.grid} x {args.grid} "
          f"= {pts.shape[1]} points, Lie order {model.n_x - 1}; best of {args.repeat} (bulk) "
          f"and {args.loop_repeat} (loop)")
    for label, ins in cases.items():
        (t_cold, _), _ = best_of(
            lambda ins=ins: ob.observability_map(model, grid=grid, inputs=ins), 1)
        for backend in bulk.BACKENDS:
            (t_bulk, c_bulk), omap = best_of(lambda ins=ins, b=backend: ob.observability_map(
                model, grid=grid, inputs=ins, backend=b), args.repeat)
            if backend == "numpy":
                t_np, c_np, map_np = t_bulk, c_bulk, omap
            print(f"  [{label}] bulk ({backend:5s}): wall {t_bulk * 1e3:8.1f} ms, "
                  f"cpu {c_bulk * 1e3:8.1f} ms")
        (t_loop, c_loop), (nc, smin) = best_of(lambda ins=ins: loop_map(
            model, pts, th, u=ins.u, r=None if ins.r is None else ins.r[0]), args.loop_repeat)
        err = max(np.max(np.abs(map_np.condition_mean.ravel() - nc) / nc),
                  np.max(np.abs(map_np.sigma_min_mean.ravel() - smin) / smin))
        print(f"  [{label}] bulk cold (numpy, incl. symbolic build): wall {t_cold * 1e3:8.1f} ms")
        print(f"  [{label}] per-point Python loop: wall {t_loop * 1e3:8.1f} ms, "
              f"cpu {c_loop * 1e3:8.1f} ms")
        print(f"  [{label}] ratio loop / bulk (numpy, warm): wall {t_loop / t_np:5.1f}x, "
              f"cpu {c_loop / c_np:5.1f}x   (max rel. difference {err:.1e})")

if __name__ == "__main__":
    main()
