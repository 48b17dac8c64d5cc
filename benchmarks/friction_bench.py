"""Benchmark: the milli-roller's friction (6) on the contact's slip (docs/model.md).

Per actuator frequency, over a 21 x 21 workspace grid x 16 headings x 16 phases of the
feed-forward (``--grid``, ``--headings``, ``--phases``): the largest friction power F_c · σ
on the contact slip σ (W; > 0 would feed energy in), the share of samples where friction
pushes along the centre's velocity (F_c · v > 0: physical once the roller spins, the
energy comes from the magnetic torque), the smallest slip speed, and the share of
position/heading pairs that move backward on average over a turn with the lowest such
mean (the roller follows its heading where it is 0 %).

``--newton`` instead prints the friction solve's relative error in r = √(|σ|² + v_eps²)
after 0-6 Newton steps (``contact_friction``) against bisection, over slips 1e-4 - 1e4
v_mu in every direction, mobility anisotropy 0-1.5 and a few v_eps/v_mu.

    python benchmarks/friction_bench.py [--frequencies 0 0.2 0.5 1 1.3 2 5] [--grid 21]
        [--headings 16] [--phases 16] [--newton] [--samples 200000]
"""

from __future__ import annotations

import argparse
import time

import casadi as ca
import numpy as np
from workbench_models.milliroller import EPS_F_MIN, FRICTION_NEWTON_STEPS, contact_friction

import workbench as wb
from workbench.symbolic import CasadiOps


def audit(frequencies, grid: int, headings: int, phases: int) -> None:
    m = wb.load_model("milliroller")
    th = m.theta_nominal
    g = np.linspace(*m.workspace[0], grid)
    a = np.linspace(0, 2 * np.pi, headings, endpoint=False)
    b = np.linspace(0, 2 * np.pi, phases, endpoint=False)
    X, Y, PSI, PH = (v.ravel() for v in np.meshgrid(g, g, a, b, indexing="ij"))
    xs = np.vstack([X, Y])
    n = xs.shape[1]
    head = np.vstack([np.cos(PSI), np.sin(PSI)])
    fns = {k: fn.map(n) for k, fn in (("f", m.f), ("slip", m.extras["slip"]),
                                      ("F_c", m.extras["F_c"]))}
    print(f"{grid} x {grid} positions x {headings} headings x {phases} phases")
    print("f [Hz]  max F_c.slip [W]  F_c.v > 0  min |slip| [mm/s]  backward pairs  "
          "min mean fwd [mm/s]")
    for f in frequencies:
        rs = np.vstack([PSI, PH, np.full(n, 2 * np.pi * f)])
        us = np.array(m.U.map(n)(xs, rs, th))
        v, sl, F = (np.array(fns[k](xs, us, th)) for k in ("f", "slip", "F_c"))
        power = np.sum(F * sl, axis=0)
        fwd = np.sum(v * head, axis=0).reshape(-1, phases).mean(axis=1)
        print(f"{f:6.2f}  {power.max():16.3g}  {np.mean(np.sum(F * v, axis=0) > 0):9.1%}  "
              f"{np.linalg.norm(sl, axis=0).min() * 1e3:17.3g}  {np.mean(fwd <= 0):14.1%}  "
              f"{fwd.min() * 1e3:+19.3f}", flush=True)


def newton(samples: int) -> None:
    rng = np.random.default_rng(1)
    n = samples
    mag = 10 ** rng.uniform(-4, 4, n)
    ang = rng.uniform(0, 2 * np.pi, n)
    s0 = mag[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    e = np.column_stack([np.ones(n), np.zeros(n)])          # |e| = 1: w_b is the anisotropy
    w_b = rng.uniform(0, 1.5, n)
    sym = [ca.SX.sym(k, d) for k, d in (("s", 2), ("e", 2), ("w_b", 1), ("v_eps", 1))]
    print(f"{n} samples; relative error of r after k Newton steps (the model takes "
          f"{FRICTION_NEWTON_STEPS}; eps_f >= {EPS_F_MIN})")
    print("v_eps/v_mu  " + "  ".join(f"k={k:<6d}" for k in range(7)))
    for ratio in (EPS_F_MIN, 0.02, 0.04, 0.1, 1.0):
        v_eps = np.full(n, ratio)
        root = bisect(s0, w_b, v_eps)
        errs = []
        for k in range(7):
            _, r = contact_friction(CasadiOps, sym[0], sym[1], 1.0, sym[2], 1.0, sym[3], k)
            r = np.array(ca.Function("r", sym, [r]).map(n)(s0.T, e.T, w_b, v_eps)).ravel()
            errs.append(np.abs(r / root - 1).max())
        print(f"{ratio:10.3g}  " + "  ".join(f"{x:8.1e}" for x in errs), flush=True)


def bisect(s0, w_b, v_eps, steps: int = 200):
    """Root of r = √(|r (rI + P)⁻¹ s0|² + v_eps²), P = I + w_b e_x e_xᵀ, by bisection."""
    def excess(r):
        q = np.column_stack([s0[:, 0] / (r + 1 + w_b), s0[:, 1] / (r + 1)])
        return np.sqrt(r**2 * np.sum(q * q, axis=1) + v_eps**2) - r
    lo, hi = np.log(v_eps), np.log(np.sqrt(np.sum(s0**2, axis=1) + v_eps**2))
    for _ in range(steps):
        mid = (lo + hi) / 2
        up = excess(np.exp(mid)) > 0
        lo, hi = np.where(up, mid, lo), np.where(up, hi, mid)
    return np.exp((lo + hi) / 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frequencies", type=float, nargs="+",
                    default=[0.0, 0.2, 0.5, 1.0, 1.3, 2.0, 5.0], help="Hz")
    ap.add_argument("--grid", type=int, default=21)
    ap.add_argument("--headings", type=int, default=16)
    ap.add_argument("--phases", type=int, default=16)
    ap.add_argument("--newton", action="store_true")
    ap.add_argument("--samples", type=int, default=200000)
    args = ap.parse_args()
    t0 = time.perf_counter()
    if args.newton:
        newton(args.samples)
    else:
        audit(args.frequencies, args.grid, args.headings, args.phases)
    print(f"{time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
