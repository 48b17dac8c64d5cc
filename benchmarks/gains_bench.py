"""Benchmark: gain synthesis plus validation over >= 10^4 scenarios.

Compares, in the same run and on the same scenario set,

* the workbench method: cutting plane over the scenarios, one vectorised second-order
  cone constraint for the active ones (2 x 2 LMIs), α by bisection with a DPP-compiled
  problem, numpy check of every scenario;
* the baseline: one problem holding one cvxpy PSD constraint per scenario, the same
  bisection and the same numpy check.

Prints the times, the certified decay rates (they must agree) and the speed-up of the
synthesis step and of the whole run. Target (issue #4): the workbench method < 30 s for
synthesis + validation, and >= 10x faster than the baseline.

``--objectives`` instead compares the two design objectives in the same run on the
default design set (grid 11, r 8 x 8 x 2, 17 vertices: 263 296 scenarios, and the default
400 000-scenario validation sample): ``rate`` (today's design) and ``noise`` at
``--min-alpha`` (issue #13). Target: the noise synthesis in under 2x the rate synthesis.

    python benchmarks/gains_bench.py [--grid 7] [--r-points 4,4,2] [--skip-baseline]
    python benchmarks/gains_bench.py --objectives [--min-alpha 0.1]
    python benchmarks/gains_bench.py --tradeoff [--sigmas 10e-6,80e-6] [--alphas 0.03,...]
        [--velocity-stds 0.25e-3,1e-3,4e-3]
        [--figure docs/img/gains_tradeoff.png]
    python benchmarks/gains_bench.py --predict [--min-alpha 0.1]
    python benchmarks/gains_bench.py --certificate [--min-alpha 0.1] [--models milliroller,coils]

``--certificate`` runs :func:`workbench.certificate.run` (default options) on the
default designs of each model (the milli-roller's rate design and its noise design at
``--min-alpha``; the other models' design.toml ``[gains]``) and, to show that the sample is
dense enough, the certified region once more with 4x the scenarios and 2x the directions
and shells (the radius must not shrink much), and the region of the continuous-time
condition (``discrete=False``) beside the sampled observer's.
"""

from __future__ import annotations

import argparse
import time

import workbench as wb
from workbench import certificate as cf
from workbench import gains as g
from workbench import sampling

VARY = ["eta", "R", "m_r", "m_a"]


def run(model, S, V, **kw):
    t0 = time.perf_counter()
    d = g.synthesize_gains(model, S, "diagonal-jt", validation=V, **kw)
    return d, time.perf_counter() - t0


def objectives(model, min_alpha: float) -> None:
    """rate vs noise on the default design and validation sets, same run."""
    from workbench import pipeline

    out = {}
    shipped = pipeline.load_config(None, model).gains  # design.toml's noise design
    for obj, o in (("rate", g.GainOptions(objective="rate", min_alpha_per_s=0.01)),
                   ("noise", g.GainOptions(objective="noise", min_alpha_per_s=min_alpha)),
                   ("design.toml", shipped)):
        t0 = time.perf_counter()
        d = g.run(model, o)
        out[obj] = (d, time.perf_counter() - t0)
        print(f"{obj:5s} ({o.structure}, {o.objective}, sigma_v {o.velocity_std_m_s:g}): "
              f"total {out[obj][1]:6.2f} s (jacobians {d.timings['design_jacobians']:.2f} s, LMI "
              f"{d.timings['lmi']:.2f} s, checks {d.timings['checks']:.2f} s), "
              f"{d.design.scenarios.n} design + {d.validation.scenarios.n} validation scenarios, "
              f"{len(d.solver['rounds'])} rounds, {d.solver['n_solves']} solves, "
              f"alpha {d.alpha:.4f} 1/s, noise bound {d.noise_bound_rms * 1e3:.4f} mm RMS, "
              f"{d.solver['final_status']}, {d.verdict}")
    for key in ("noise", "design.toml"):
        ratio = out[key][1] / out["rate"][1]
        lmi = out[key][0].timings["lmi"] / out["rate"][0].timings["lmi"]
        print(f"ratio {key}/rate: whole synthesis {ratio:.2f}x (target < 2x -> "
              f"{'met' if ratio < 2 else 'NOT met'}), LMI step {lmi:.2f}x")


def tradeoff(sigmas, alphas, velocity_stds, figure: str | None) -> None:
    """:func:`workbench.tradeoff.run` on the default design sets: one noise design per A
    and σ (made for that σ, design.toml's structure and σ_v), each simulated on the circle
    and the square from I.C.2 (30 s, 2 seeds, observer + EKF) at each σ; the chosen design
    is the milli-roller's design.toml one. One JSON line per design and σ, the figure
    written to ``figure``."""
    import json

    from workbench import pipeline
    from workbench import tradeoff as td
    from workbench.report import style
    from workbench.report.tradeoff import tradeoff_figure, tradeoff_rows

    m = wb.load_model("milliroller")
    cfg = pipeline.load_config(None, m)
    chosen = g.run(m, cfg.gains)
    t = td.run(m, cfg.gains, td.TradeoffOptions(alphas_per_s=tuple(alphas),
                                                  velocity_stds_m_s=tuple(velocity_stds),
                                                  sigmas_T=tuple(sigmas)),
                 chosen=chosen, simulation=cfg.simulation, progress=True)
    head = ["design", "verdict", "alpha", "sigma_uT", "reference", "bound_mm",
            "sensor_bound_mm", "ss_mae_mm",
            "bandwidth_per_s", "noise_floor_mm", "ratio_noise_floor", "ratio_ekf"]
    for row in tradeoff_rows(t):
        print(json.dumps(dict(zip(head, row, strict=True))), flush=True)
    for s, by in t.reference.items():
        for sc, ref in by.items():
            print(json.dumps({"sigma_uT": s * 1e6, "reference": sc,
                              "ekf_ss_mae_mm": ref["ekf"]["ss_mae_m"] * 1e3,
                              "ekf_bandwidth_per_s": ref["ekf"]["rate_per_s"]}))
    print(f"sweep: {t.seconds:.0f} s")
    if figure:
        from pathlib import Path
        p = Path(figure)
        style.save(tradeoff_figure(t), p.parent, p.stem)


def predict(alpha: float) -> None:
    """Predicted (local rate, worst and phase-averaged) vs simulated time to 0.5 mm from
    I.C.2 and I.C.3 on the circle, for the rate design and the noise design at ``alpha``."""
    import json
    import math

    import numpy as np

    from workbench import simulation as sim

    m = wb.load_model("milliroller")
    ph = m.scenario_index("phase")
    for name, o in (("rate", g.GainOptions()),
                    (f"noise A={alpha:g}", g.GainOptions(objective="noise",
                                                         min_alpha_per_s=alpha))):
        d = g.run(m, o)
        for ic in ((-5e-3, 5e-3), (-9e-3, 9e-3)):
            e0 = math.hypot(*ic)
            r = sim.run(m, d.to_gain(), sim.SimulationOptions(
                scenario="circle", ic_m=ic, duration_s=6.0, seeds=2, threshold_m=0.5e-3,
                window_s=0.02, estimators=("observer",)))
            ts = float(np.mean([x.convergence_s for x in r.metrics["observer"]]))
            tp = cf.predicted_time(d, ic, e0, average=ph)
            print(json.dumps({
                "design": name, "alpha": d.alpha, "ic_mm": [1e3 * c for c in ic],
                "rate_worst": cf.local_rate(d, ic),
                "rate_phase_mean": cf.local_rate(d, ic, average=ph),
                "pred_worst_s": cf.predicted_time(d, ic, e0), "pred_phase_mean_s": tp,
                "simulated_s": ts, "ratio": tp / ts}), flush=True)


def certificate_table(models: list[str], alpha: float) -> None:
    """What the certificate predicts on the default designs (see the module docstring)."""
    import dataclasses
    import json

    from workbench import certificate as cf
    from workbench.pipeline import load_config

    for name in models:
        m = wb.load_model(name)
        cfg = load_config(None, m)
        designs = [("design.toml [gains]", cfg.gains)]
        if name == "milliroller":
            designs = [("rate (default)", cfg.gains),
                       (f"noise A={alpha:g}", dataclasses.replace(
                           cfg.gains, objective="noise", min_alpha_per_s=alpha))]
        for label, o in designs:
            t0 = time.perf_counter()
            d = g.run(m, o)
            t_design = time.perf_counter() - t0
            c = cf.run(m, d, cfg.certificate)
            co = cfg.certificate
            dense = dataclasses.replace(
                co, scenario_samples=None if co.scenario_samples is None
                else 4 * co.scenario_samples, directions=2 * co.directions,
                shells=2 * co.shells)
            rd = cf.certified_region(m, d, dense)
            rc = cf.certified_region(m, d, dataclasses.replace(co, discrete=False))
            reg = c.region
            print(json.dumps({
                "model": name, "design": label, "alpha": d.alpha, "design_s": t_design,
                "start_mm": (c.start_m * 1e3).tolist(), "e0_mm": c.initial_error_m * 1e3,
                "predicted_s": c.predicted_s, "predicted_worst_s": c.predicted_worst_s,
                "simulated_s": c.simulated_s, "ratio": c.prediction_ratio,
                "region_mm": [reg.radius_min_m * 1e3, reg.radius_max_m * 1e3],
                "margin_per_s": reg.margin_per_s, "samples": reg.n_samples,
                "limited_by_sampling": reg.limited_by_sampling,
                "first_failure": reg.first_failure,
                "dense_region_mm": [rd.radius_min_m * 1e3, rd.radius_max_m * 1e3],
                "dense_samples": rd.n_samples, "dense_region_s": rd.timing_s,
                "continuous_time_region_mm": [rc.radius_min_m * 1e3, rc.radius_max_m * 1e3],
                "boundary_converged": f"{int(c.boundary_converged.sum())}/"
                                      f"{len(c.boundary_converged)}",
                "boundary_max_level": float(c.boundary_max_level.max())
                if len(c.boundary_max_level) else None,
                "timings_s": c.timings}), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=int, default=7)
    ap.add_argument("--r-points", default="4,4,2")
    ap.add_argument("--delta", type=float, default=0.2)
    ap.add_argument("--skip-baseline", action="store_true")
    ap.add_argument("--objectives", action="store_true",
                    help="compare --objective rate and noise on the default sets instead")
    ap.add_argument("--min-alpha", type=float, default=0.1,
                    help="decay rate the noise design certifies, 1/s (with --objectives)")
    ap.add_argument("--tradeoff", action="store_true",
                    help="design + simulate the noise designs at --alphas for each --sigmas")
    ap.add_argument("--sigmas", default="10e-6,80e-6", help="sensor noise std, T")
    ap.add_argument("--alphas", default="0.03,0.05,0.1,0.3,1.0",
                    help="A of the noise designs, 1/s")
    ap.add_argument("--velocity-stds", default="0.25e-3,1e-3,4e-3",
                    help="sigma_v of the noise designs with unmodelled motion, m/s ('' for none)")
    ap.add_argument("--figure", default=None, help="--tradeoff: write the figure here (.png)")
    ap.add_argument("--predict", action="store_true",
                    help="predicted vs simulated convergence time (noise design at --min-alpha)")
    ap.add_argument("--certificate", action="store_true",
                    help="what the certificate predicts on the default designs (--models)")
    ap.add_argument("--models", default="milliroller,coils")
    a = ap.parse_args()
    if a.certificate:
        certificate_table(a.models.split(","), a.min_alpha)
        return
    rp = [int(v) for v in a.r_points.split(",")]
    if a.tradeoff:
        tradeoff([float(v) for v in a.sigmas.split(",")], [float(v) for v in a.alphas.split(",")],
                 [float(v) for v in a.velocity_stds.split(",") if v.strip()], a.figure)
        return
    if a.predict:
        predict(a.min_alpha)
        return
    m = wb.load_model("milliroller")
    if a.objectives:
        objectives(m, a.min_alpha)
        return
    S = sampling.scenario_grid(m, a.grid, rp, a.delta, VARY)
    V = sampling.refined_scenarios(S, 2)  # every refined scenario, design pairs removed
    print(f"design scenarios {S.n}, validation scenarios {V.n}")

    ours, t_ours = run(m, S, V)
    lmi_ours = ours.timings["lmi"]
    print(f"workbench : total {t_ours:7.2f} s  (jacobians {ours.timings['design_jacobians']:.2f}"
          f" s, LMI {lmi_ours:.2f} s, checks {ours.timings['checks']:.2f} s), "
          f"{len(ours.solver['rounds'])} rounds, {ours.solver['n_solves']} solves, "
          f"alpha {ours.alpha:.5f} 1/s (solver {ours.alpha_solver:.5f}), "
          f"status {ours.solver['final_status']}, verdict {ours.verdict}")
    print(f"target    : total < 30 s -> {'met' if t_ours < 30 else 'NOT met'}")
    if a.skip_baseline:
        return
    base, t_base = run(m, S, V, initial=S.n, lmi_form="per-scenario")
    lmi_base = base.timings["lmi"]
    print(f"baseline  : total {t_base:7.2f} s  (LMI build+solves {lmi_base:.2f} s), "
          f"{base.solver['n_solves']} solves, alpha {base.alpha:.5f} 1/s "
          f"(solver {base.alpha_solver:.5f}), status {base.solver['final_status']}")
    print(f"speed-up  : synthesis (LMI) {lmi_base / lmi_ours:6.1f}x, "
          f"whole run {t_base / t_ours:5.2f}x  (target >= 10x on the synthesis)")
    print(f"agreement : |alpha_ours - alpha_base| = {abs(ours.alpha - base.alpha):.2e} 1/s")


if __name__ == "__main__":
    main()
