"""Benchmark: one 60 s circular run at 0.94 kHz with the observer, the EKF and the LM.

Prints the wall time of each stage and the observer's time beside a plain-Python
reference loop (one call of the same CasADi observer step per sample) measured in
the same run, and checks that both give the same estimates. Target: the observer
alone under 2 s.

    python benchmarks/simulate_bench.py [--duration 60] [--gain DIR]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import workbench as wb
from workbench import estimators as es
from workbench import gainlaws as gl
from workbench import metrics as mt
from workbench import plant as pl
from workbench import references as refs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=60.0, help="s (default: 60)")
    ap.add_argument("--gain", default=None, help="gain directory (default: 5 * pinv(dh/dx))")
    args = ap.parse_args()

    model = wb.load_model("milliroller")
    if args.gain:
        model, gain = gl.load_gain(model, args.gain)
    else:
        gain = gl.pinv_gain(model, 5.0)
    sensors = pl.SensorModel(noise_std_T=10e-6, quantum_T=0.16e-6, saturation_T=5e-3,
                              earth_field_T=(0.0, 20e-6, -44e-6))
    ic = (-5e-3, 5e-3)
    t = {}
    t0 = time.perf_counter()
    ref = refs.make_reference(model, "circle", ic, duration=args.duration)
    t["reference (nominal model steered along the circle, 2 kHz)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    plant = pl.simulate_plant(model, ref, ic, sensors=sensors)
    t["plant + sensors (2 kHz / 0.94 kHz)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    est = es.build_estimators(model, gain, plant.Ts, plant.seg_dt.shape[1])
    z = pl.measure(plant, sensors, seed=0)
    t["build estimators + noise"] = time.perf_counter() - t0
    var = pl.measurement_variance(sensors)
    xh0 = np.zeros(model.n_x)
    res = {}
    for name in ("observer", "ekf", "lm"):
        t0 = time.perf_counter()
        res[name] = es.run_estimator(est, name, plant, z, xh0, var)
        t[f"{name} (mapaccum, {len(plant.t)} samples)"] = time.perf_counter() - t0

    # plain-Python reference: the same observer step, one call per sample
    K = len(plant.t)
    t0 = time.perf_counter()
    x = xh0.copy()
    loop = np.empty((K, model.n_x))
    step = est.observer
    for k in range(K):
        loop[k] = x
        x = np.array(step(x, z[k], plant.u_obs[k], plant.xbar[k], plant.seg_u[k].T,
                          plant.seg_dt[k], plant.theta_obs)).ravel()
    t["observer, plain-Python loop"] = time.perf_counter() - t0
    diff = np.abs(loop - res["observer"]).max()

    width = max(map(len, t))
    print(f"60 s circle benchmark (duration {args.duration:g} s, {K} samples, "
          f"{model.n_y} outputs, gain {gain.kind})")
    for k, v in t.items():
        print(f"  {k:<{width}}  {v:7.3f} s")
    obs = t[f"observer (mapaccum, {K} samples)"]
    ratio = t["observer, plain-Python loop"] / obs
    print(f"  observer speed-up over the Python loop: {ratio:.1f}x "
          f"(max |difference| {diff:.2e} m)")
    print(f"  observer alone {'meets' if obs < 2.0 else 'MISSES'} the 2 s target ({obs:.2f} s)")
    for name, X in res.items():
        m = mt.error_metrics(plant.x, X, plant.sensing_rate)
        print(f"  {name:8s} MAE {m.mae * 1e3:.3f} mm, SS-MAE {m.ss_mae * 1e3:.3f} mm, "
              f"converged in {m.convergence_s:.2f} s")


if __name__ == "__main__":
    main()
