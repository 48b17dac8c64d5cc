"""Benchmark: the milli-roller with m_r as a state (``--augment m_r``) against the plain design.

Designs both certified gains with the library defaults (``GainOptions()``: rate objective,
``--structure`` (diagonal-jt), Δ = 20 % on the model's uncertain parameters, default grid
per state count),
then runs both observers on the same runs (same reference, plant, noise seeds) with the
plant's m_r off by Δ ∈ {0, +10 %, +20 %}, and prints the steady-state MAE (mean position
error over the second half of each run, mm) and its ratio non-augmented / augmented, the
estimated m_r (bias and scatter), the convergence time (trailing 0.5 s mean of |e| below
1 mm), and the ratio at Δ = 0 (at 10 and 80 µT). It also
re-solves the augmented design with the m_r state left unscaled (1 A·m² per solver unit
instead of the default 1e-3) to show what the synthesis' per-state scaling buys.

The cost in noise at equal bandwidth: the least-squares gain L = 5 1/s · pinv(∂h/∂x) of
each model (the simulation's default gain), where the extra column of ∂h/∂x for m_r is
all that differs, on the same runs.

    python benchmarks/augment_bench.py [--duration 30] [--seeds 3] [--quick] [--pinv-only]
        [--structure whitened-jt]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import workbench as wb
from workbench import augment as ag
from workbench import gains as gn
from workbench import metrics as mt
from workbench import simulation as sm
from workbench.gainlaws import STRUCTURES
from workbench.sampling import default_grid, refined_scenarios, scenario_grid


def second_half_mae(res: sm.SimulationResult) -> float:
    """The observer's ``Metrics.ss_mae`` (mean position error over the second half of the
    run, :func:`workbench.metrics.steady_mae`), mean over seeds, m."""
    return sum(m.ss_mae for m in res.metrics["observer"]) / len(res.metrics["observer"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=30.0, help="s (default: 30)")
    ap.add_argument("--seeds", type=int, default=3, help="noise seeds (default: 3)")
    ap.add_argument("--quick", action="store_true", help="small gain designs (seconds)")
    ap.add_argument("--pinv-only", action="store_true", help="only the pinv-gain table")
    ap.add_argument("--structure", default="diagonal-jt", choices=STRUCTURES,
                    help="gain structure of both certified designs (default: diagonal-jt; at "
                         "the library's gain bound the augmented diagonal-jt design is "
                         "infeasible on the synchronous-rolling model, whitened-jt is not)")
    args = ap.parse_args()

    model = wb.load_model("milliroller")
    aug = ag.augment(model, "m_r")
    if not args.pinv_only:
        designed(model, aug, args)
    print(f"\npinv gains at 5 1/s (equal bandwidth), circle, steady-state MAE (second half of "
          f"{args.duration:g} s, {args.seeds} seeds), mm")
    print("noise_uT delta   plain  augmented  plain/augmented")
    for noise, delta in ((10e-6, 0.0), (80e-6, 0.0), (10e-6, 0.2)):
        o = sm.SimulationOptions(duration_s=args.duration, seeds=args.seeds, delta=delta,
                                 delta_params=("m_r",), noise_std_T=noise,
                                 estimators=("observer",))
        row = {k: second_half_mae(sm.run(m, None, o)) for k, m in (("plain", model),
                                                                    ("augmented", aug))}
        print(f"{noise * 1e6:8.0f} {delta:+5.2f} {row['plain'] * 1e3:7.4f} "
              f"{row['augmented'] * 1e3:10.4f} {row['plain'] / row['augmented']:8.3f}",
              flush=True)


def designed(model, aug, args) -> None:
    """The certified designs of both models and their runs (the first two tables)."""
    opts = gn.GainOptions(grid=3, r_points=(4, 4, 2), validation_samples=20_000) if args.quick \
        else gn.GainOptions()
    opts = replace(opts, structure=args.structure)
    designs = {}
    for key, m in (("plain", model), ("augmented", aug)):
        t0 = time.perf_counter()
        d = gn.run(m, opts)
        designs[key] = d
        print(f"{key:9s} n_x {m.n_x}: {d.verdict}, certified alpha {d.alpha:.4g} 1/s, "
              f"x_scale {d.scaling['x_scale']}, {time.perf_counter() - t0:.1f} s", flush=True)
    bad = [k for k, d in designs.items() if not d.feasible]
    if bad:  # nothing to simulate with: say why instead of failing in to_gain()
        for k in bad:
            print(f"{k}: infeasible at these options, no runs: {designs[k].reason}", flush=True)
        return

    # the same design set, m_r unscaled (A*m^2 per solver unit): does the scaling matter?
    grid = default_grid(aug.n_x) if opts.grid is None else opts.grid
    rp = None if opts.r_points is None else list(opts.r_points)
    ds = scenario_grid(aug, grid, rp, opts.delta, list(aug.definition.uncertain))
    val = refined_scenarios(ds, opts.validation_factor, opts.validation_samples, opts.seed)
    t0 = time.perf_counter()
    raw = gn.synthesize_gains(aug, ds, opts.structure, gain_bound_m_s=opts.gain_bound_m_s,
                              min_alpha=opts.min_alpha_per_s, validation=val,
                              x_scale=[1e-3, 1e-3, 1.0])
    print(f"augmented, m_r unscaled (x_scale [1e-3, 1e-3, 1]): {raw.verdict}, certified "
          f"alpha {raw.alpha:.4g} 1/s, {time.perf_counter() - t0:.1f} s", flush=True)

    i = model.parameter_index("m_r")
    print(f"\nsteady-state MAE (second half of {args.duration:g} s, {args.seeds} seeds), mm")
    print("scenario noise_uT delta   plain  augmented  ratio  m_r_est/true-1  m_r_std/true  "
          "conv_plain_s conv_aug_s")
    for scenario in ("circle", "square"):
        for noise, delta in ((10e-6, 0.0), (10e-6, 0.1), (10e-6, 0.2), (80e-6, 0.0)):
            o = sm.SimulationOptions(scenario=scenario, duration_s=args.duration,
                                     seeds=args.seeds, delta=delta, delta_params=("m_r",),
                                     noise_std_T=noise, estimators=("observer",))
            row, conv = {}, {}
            for key, m in (("plain", model), ("augmented", aug)):
                res = sm.run(m, designs[key].to_gain(), o)
                row[key] = second_half_mae(res)
                conv[key] = mt.aggregate(res.metrics["observer"])["convergence_s"]["mean"]
                if key == "augmented":
                    rel = res.config["augmented"]["estimators"]["observer"]["relative_error"][0]
                    K = len(res.plant.t)
                    spread = float(res.estimates["observer"][:, K // 2:, 2].std(axis=1).mean()
                                   / res.plant.x[0, 2])
                    assert res.plant.theta_plant[i] == model.theta_nominal[i] * (1 + delta)
            print(f"{scenario:8s} {noise * 1e6:8.0f} {delta:+5.2f} {row['plain'] * 1e3:7.4f} "
                  f"{row['augmented'] * 1e3:10.4f} {row['plain'] / row['augmented']:6.2f} "
                  f"{rel:+15.2e} {spread:13.2e}  {_s(conv['plain']):>12s} "
                  f"{_s(conv['augmented']):>10s}", flush=True)


def _s(v) -> str:
    return "never" if v is None else f"{v:.3f}"


if __name__ == "__main__":
    main()
