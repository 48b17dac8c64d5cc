"""Benchmark: the bulk stages compiled (workbench.compiled) against the interpreter.

In one run, on the milli-roller with the stage defaults, three paths alternate
``--repeats`` times, each run in a fresh process that times only the stage call:

* ``today``: the code at git revision ``--baseline`` (default 7c5d5d9, the commit before
  issue #14's changes), extracted with ``git archive`` (``workbench`` and ``models``);
* ``interpreter``: the current code with ``WORKBENCH_COMPILE=0`` (CasADi's interpreter);
* ``compiled``: the current code (gcc-compiled bulk functions; the per-machine cache is
  filled once before the timed runs, its time printed as "first run").

Stages: the gains stage (``gains.run``, default design + validation sets) and the 60 s
simulation (``simulation.run``: reference, plant, sensors, observer + EKF + LM over the
seeds). The table gives the min of each path; the results are compared (the current code
evaluates the dipole field in a form that rounds differently: relative differences of
order 1e-15, so "today" agrees to a tolerance, interpreter and compiled bit for bit).
Then ``import workbench`` against ``import casadi`` (fresh interpreters, min of 7).

Targets (issue #14): gains >= 2.5x and simulation >= 1.8x faster than today's code;
``import workbench`` <= 1.5x ``import casadi``.

    python benchmarks/compiled_bench.py [--repeats 2] [--stages gains,simulation]
    python benchmarks/compiled_bench.py --stages none          # import time only
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

RUNNER = r"""
import json, sys, time
import numpy as np
import workbench as wb
stage = sys.argv[1]
m = wb.load_model("milliroller")
if stage == "gains":
    from workbench import gains as g
    t0 = time.perf_counter()
    d = g.run(m, g.GainOptions())
    dt = time.perf_counter() - t0
    key = [float(d.alpha)] + np.ravel(d.gain).tolist() + np.ravel(d.P).tolist()
else:
    from workbench import simulation as sim
    t0 = time.perf_counter()
    r = sim.run(m, None, sim.SimulationOptions())
    dt = time.perf_counter() - t0
    key = np.concatenate([np.ravel(r.estimates[k]) for k in sorted(r.estimates)]).tolist()
np.save(sys.argv[2], np.asarray(key))
print(json.dumps({"t": dt, "where": wb.__file__}))
"""


def import_time(stmt: str, env=None, n: int = 7) -> float:
    """min wall time of ``python -c stmt`` minus that of ``python -c pass``, s."""
    def once(s: str) -> float:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", s], check=True, env=env)
        return time.perf_counter() - t0
    base = min(once("pass") for _ in range(n))
    return min(once(stmt) for _ in range(n)) - base


def run_stage(stage: str, env: dict, out: Path, where: Path) -> float:
    """One timed stage call in a fresh process (run outside the repository, so that
    ``PYTHONPATH`` decides which ``workbench`` it imports; checked against ``where``)."""
    res = subprocess.run([sys.executable, "-c", RUNNER, stage, str(out)], env=env,
                         capture_output=True, text=True, cwd=out.parent)
    if res.returncode != 0:
        raise SystemExit(f"{stage} failed:\n{res.stderr[-2000:]}")
    rec = json.loads(res.stdout.strip().splitlines()[-1])
    if not Path(rec["where"]).resolve().is_relative_to(where.resolve()):
        raise SystemExit(f"{stage}: imported {rec['where']}, expected under {where}")
    return rec["t"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=2, help="alternating runs (default: 2)")
    ap.add_argument("--stages", default="gains,simulation",
                    help="comma-separated: gains, simulation, or none")
    ap.add_argument("--baseline", default="7c5d5d9", help="git revision of 'today's code'")
    args = ap.parse_args()
    stages = [s for s in args.stages.split(",") if s and s != "none"]

    t_ca = import_time("import casadi")
    t_wb = import_time("import workbench")
    print(f"import casadi {t_ca * 1e3:.0f} ms, import workbench {t_wb * 1e3:.0f} ms: "
          f"{t_wb / t_ca:.2f}x (target <= 1.5x -> {'met' if t_wb <= 1.5 * t_ca else 'MISSED'})")
    if not stages:
        return

    with tempfile.TemporaryDirectory(prefix="wb_bench_") as tmp:
        base = Path(tmp) / "today"
        base.mkdir()
        tar = subprocess.run(["git", "-C", str(ROOT), "archive", args.baseline, "workbench",
                              "models"], capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(base)], input=tar, check=True)
        (base / "models").rename(base / "workbench_models")
        env0 = {k: v for k, v in os.environ.items() if k not in ("WORKBENCH_COMPILE",
                                                                  "PYTHONPATH")}
        paths = {
            "today": {**env0, "PYTHONPATH": str(base)},
            "interpreter": {**env0, "WORKBENCH_COMPILE": "0"},
            "compiled": {**env0, "WORKBENCH_COMPILE": "1"},
        }
        for stage in stages:
            where = {"today": base, "interpreter": ROOT, "compiled": ROOT}
            first = run_stage(stage, paths["compiled"], Path(tmp) / "warm.npy", ROOT)
            times = {p: [] for p in paths}
            for _ in range(args.repeats):
                for p, env in paths.items():
                    times[p].append(run_stage(stage, env, Path(tmp) / f"{p}.npy", where[p]))
            keys = {p: np.load(Path(tmp) / f"{p}.npy") for p in paths}
            best = {p: min(v) for p, v in times.items()}
            rel = float(np.max(np.abs(keys["today"] - keys["compiled"]))
                        / np.max(np.abs(keys["today"])))
            same = bool(np.array_equal(keys["interpreter"], keys["compiled"]))
            target = {"gains": 2.5, "simulation": 1.8}[stage]
            sp = best["today"] / best["compiled"]
            print(f"{stage}: today {best['today']:6.2f} s, interpreter "
                  f"{best['interpreter']:6.2f} s, compiled {best['compiled']:6.2f} s "
                  f"(min of {args.repeats}; first compiled run {first:.2f} s)")
            print(f"  speed-up over today's code {sp:.2f}x (target >= {target}x -> "
                  f"{'met' if sp >= target else 'MISSED'}), over the interpreter "
                  f"{best['interpreter'] / best['compiled']:.2f}x; compiled == interpreter "
                  f"bit for bit: {same}; vs today max relative difference {rel:.1e}")


if __name__ == "__main__":
    main()
