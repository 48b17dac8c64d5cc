"""The one-command design pipeline and its self-contained HTML design report.

model check -> observability maps -> gain synthesis with certificate -> simulation with
the designed gain -> code generation (+ strict compile and C-vs-CasADi check when a C
compiler is present) -> ``report.html``. Each stage runs through its own ``workbench``
subcommand (the same validated entry point a user types), into a temporary directory
beside the output; the output directory appears only when the report is written.
A failing stage stops the pipeline; the report then says which stage failed and why.
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import math
import shutil
import subprocess
import sys
import time
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from . import report as rep
from .errors import ParameterError, WorkbenchError, received
from .model import _unknown, load_model
from .outdir import check_output_dir, install_dir, staging_dir

#: Every key a design config may set, with its default. Keys map to the stage's CLI flag
#: ``--<key with - for _>``; None or "" leaves the stage's own default. A model package may
#: ship a ``design.toml`` beside its parameter file: it is used when no config is given.
DEFAULTS: dict[str, dict[str, object]] = {
    "observability": {"grid": 41, "scaling": "noise", "order": None},
    "gains": {"structure": "diagonal-jt", "grid": 11, "delta": 0.2, "gain_bound": None,
              "r_points": "", "vary": ""},
    "simulation": {"scenario": "circle", "duration": 30.0, "seeds": 3, "noise": 10e-6,
                   "delta": 0.1, "estimators": "observer,ekf,lm", "max_mae_mm": 5.0},
    "codegen": {"real": "double", "integrator": "euler", "compile": True, "checks": 200,
                "actuator_field": "", "dipole_inputs": "", "actuator_mass": "",
                "actuator_radius": "", "phase": ""},
}

STAGES = ("model", "observability", "gains", "simulation", "codegen")


@dataclass(frozen=True)
class StageResult:
    """Outcome of one pipeline stage.

    ``status`` is "ok", "failed" or "skipped"; ``verdict`` one line for the report.
    """

    name: str
    status: str
    verdict: str
    seconds: float
    summary: dict


@dataclass(frozen=True)
class DesignResult:
    """The pipeline's outcome: stage results and where the report was written."""

    model: str
    stages: tuple[StageResult, ...]
    out: Path
    report: Path

    @property
    def ok(self) -> bool:
        return all(s.status == "ok" for s in self.stages)


# --------------------------------------------------------------------------- config
def load_config(path: str | Path | None = None) -> dict[str, dict[str, object]]:
    """The defaults, updated and validated from a TOML design config.

    Raises
    ------
    ParameterError
        For an unknown table or key (with a suggestion) or a value of the wrong type.
    """
    cfg = {k: dict(v) for k, v in DEFAULTS.items()}
    if path is None:
        return cfg
    try:
        raw = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ParameterError(received("--config", str(path), "an existing TOML file")) from None
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError(f"{path}: not valid TOML ({exc})") from None
    for table, entries in raw.items():
        if table not in DEFAULTS:
            raise _unknown(table, list(DEFAULTS), "")
        if not isinstance(entries, Mapping):
            raise ParameterError(received(table, entries, f"a table [{table}]"))
        for key, value in entries.items():
            if key not in DEFAULTS[table]:
                raise _unknown(key, list(DEFAULTS[table]), f"{table}.")
            cfg[table][key] = _check_type(f"{table}.{key}", value, DEFAULTS[table][key])
    return cfg


def model_config(model) -> dict[str, dict[str, object]]:
    """The design config a model package ships (``design.toml`` beside its parameter
    file), validated; the defaults where it has none. ``model``: a Model or a name/path."""
    if not hasattr(model, "params_source"):
        model = load_model(model)
    own = Path(model.definition.params_file).parent / "design.toml"
    return load_config(own if own.is_file() else None)


def _check_type(key, value, default):
    if default is None:
        ok = isinstance(value, int | float) and not isinstance(value, bool) and value > 0
        expected = "a positive number"
    elif isinstance(default, bool):
        ok, expected = isinstance(value, bool), "true or false"
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool) and value > 0
        expected = "a positive integer"
    elif isinstance(default, float):
        ok = (isinstance(value, int | float) and not isinstance(value, bool)
              and math.isfinite(value) and value >= 0)
        expected = "a non-negative number"
    else:
        ok, expected = isinstance(value, str), "a string"
    if not ok:
        raise ParameterError(received(key, value, expected))
    return value


def _flags(entries: Mapping[str, object], skip=()) -> list[str]:
    out = []
    for key, value in entries.items():
        if value is None or value == "" or key in skip:
            continue
        out += [f"--{key.replace('_', '-')}", str(value)]
    return out


# --------------------------------------------------------------------------- stages
def _run_cli(argv: list[str], log: Path) -> tuple[int, str]:
    """Run one ``workbench`` subcommand in-process; its output goes to ``log``."""
    from .cli import main  # the CLI imports this module's stage: import at call time

    buf_out, buf_err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(buf_out), contextlib.redirect_stderr(buf_err):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse usage errors
            code = int(exc.code or 0)
    err = buf_err.getvalue()
    log.write_text("$ workbench " + " ".join(argv) + "\n" + buf_out.getvalue() + err)
    errors = [ln for ln in err.splitlines() if ln.startswith("workbench")]
    return code, errors[-1] if errors else ""


def _model_args(model: str, params, overrides) -> list[str]:
    args = ["--model", str(model)]
    if params is not None:
        args += ["--params", str(params)]
    for k, v in (overrides or {}).items():
        args += ["--set", f"{k}={v}"]
    return args


def _physical_inputs(model, fn: ca.Function, rng) -> list[np.ndarray]:
    """Inputs of a generated function near the operating envelope, chosen by input name:
    states uniform over the workspace, ``u`` from the feed-forward law, ``y`` from ``h``,
    ``theta`` within 1 % of nominal, ``dt`` the 0.94 kHz period, masks all valid; any other
    input standard normal."""
    lo, hi = model.workspace[:, 0], model.workspace[:, 1]
    x = lo + (hi - lo) * rng.uniform(size=model.n_x)
    th = model.theta_nominal * (1 + 0.01 * rng.standard_normal(model.n_theta))
    r = rng.uniform(0, 2 * np.pi, len(model.scenario)) if model.U is not None else None
    u = np.array(model.U(x, r, th)).ravel() if r is not None else model.u_nominal
    y = np.array(model.h(x + 1e-3 * rng.standard_normal(model.n_x), u, th)).ravel()
    by_name = {"theta": th, "u": u, "y": y, "dt": np.array([1 / 940]), "r": r,
               "valid": np.ones(model.n_y)}
    args = []
    for i in range(fn.n_in()):
        name, size = fn.name_in(i), fn.size_in(i)
        if name.startswith("x"):
            v = lo + (hi - lo) * rng.uniform(size=model.n_x)
        else:
            v = by_name.get(name)
        if v is None or np.size(v) != size[0] * size[1]:
            v = rng.standard_normal(size[0] * size[1])
        args.append(np.asarray(v, float).reshape(size, order="F"))
    return args


def _check_generated(gen: Path, real: str, checks: int, model, rng) -> dict:
    """Compile the generated C strictly, load it with casadi.external and compare each
    function with its ``.casadi`` twin on inputs near the operating envelope.

    The error of an output is max |C - CasADi| over its entries divided by its largest
    |CasADi| entry; non-finite entries must agree in place."""
    from .codegen import compile_flags

    man = json.loads((gen / "manifest.json").read_text())
    sources = sorted(str(p) for p in gen.glob("*_funcs.c"))
    lib = gen.parent / f"_{gen.name}_check.so"
    cmd = ["gcc", *compile_flags(real), "-O2", "-shared", "-fPIC", *sources, "-o", str(lib),
           "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise WorkbenchError(f"strict compile failed: {r.stderr.strip()[:400]}")
    worst = {}
    try:
        for name, info in man["functions"].items():
            twin = ca.Function.load(str(gen / f"{info['symbol']}.casadi"))
            ext = ca.external(info["symbol"], str(lib))
            err = 0.0
            for _ in range(checks):
                args = _physical_inputs(model, twin, rng)
                for va, vb in zip(twin.call(args), ext.call(args), strict=True):
                    va, vb = np.array(va), np.array(vb)
                    fin = np.isfinite(va)
                    if not np.array_equal(fin, np.isfinite(vb)):
                        err = math.inf
                        continue
                    if fin.any():
                        scale = max(float(np.max(np.abs(va[fin]))), 1e-300)
                        err = max(err, float(np.max(np.abs(va[fin] - vb[fin]))) / scale)
            worst[name] = err
    finally:
        lib.unlink(missing_ok=True)
    return {"compile": " ".join(cmd[:1 + len(compile_flags(real))]) + " ...",
            "max_rel_error": worst, "checks": checks,
            "inputs": "states over the workspace, u = U(x, r), y = h(x), theta within 1 %"}


def run_design(model: str = "milliroller", out: str | Path = "design", *,
               config: Mapping | None = None, params=None, overrides=None,
               progress: bool = True) -> DesignResult:
    """Run the whole pipeline on ``model`` and write ``out/report.html``.

    Parameters
    ----------
    config : mapping, optional
        Validated design config (:func:`load_config`); default: the model package's
        ``design.toml`` if it has one, else :data:`DEFAULTS`.

    Returns
    -------
    DesignResult
        ``ok`` is False when a stage failed; the report and the stage outputs up to the
        failure are still written (the output directory appears only complete).
    """
    cfg = config if config is not None else model_config(
        load_model(model, params=params, overrides=overrides))
    out = check_output_dir(out, "report.html")
    tmp = staging_dir(out)
    margs = _model_args(model, params, overrides)
    stages: list[StageResult] = []
    cc = shutil.which("gcc")

    def say(text):
        if progress:
            print(text, file=sys.stderr, flush=True)

    def stage(i, name, fn):
        say(f"[{i}/{len(STAGES)}] {name} ...")
        t0 = time.perf_counter()
        try:
            status, verdict, summary = fn()
        except WorkbenchError as exc:
            status, verdict, summary = "failed", str(exc), {}
        res = StageResult(name, status, verdict, time.perf_counter() - t0, summary)
        stages.append(res)
        say(f"[{i}/{len(STAGES)}] {name}: {status} ({res.seconds:.1f} s) {verdict}")
        return status == "ok"

    def cli_stage(name, argv, summarize):
        code, message = _run_cli(argv, tmp / f"{name}.log")
        if code != 0:
            return "failed", message or f"exit code {code}", {}
        return "ok", *summarize()

    def model_stage():
        m = load_model(model, params=params, overrides=overrides)
        (tmp / "model.json").write_text(json.dumps(m.describe(), indent=2))
        return "ok", (f"{m.n_x} states, {m.n_u} inputs, {m.n_y} outputs, {m.n_theta} "
                      f"parameters from {Path(m.params_source).name}"), m.identity

    def obs_summary():
        s = json.loads((tmp / "observability" / "observability.json").read_text())["summary"]
        verdict = (f"observable everywhere; N_c mean {s['condition_mean_over_workspace']:.3g}, "
                   f"worst {s['condition_worst']:.3g}" if s["observable_everywhere"] else
                   f"rank-deficient at {s['n_unobservable_any_input']} of {s['n_points']} points")
        return verdict, s

    def gains_summary():
        g = json.loads((tmp / "gains" / "gains.json").read_text())
        return (f"{g['structure']}: {g['verdict']}, certified decay rate "
                f"{g['alpha']:.3g} {g.get('alpha_unit', '1/s')}"), {
            k: g[k] for k in ("structure", "alpha", "verdict", "reason", "outputs") if k in g}

    def sim_summary():
        s = json.loads((tmp / "simulation" / "metrics.json").read_text())
        rows = {}
        for name, est in s["estimators"].items():
            agg = est["aggregate"]

            def mean(k, agg=agg):
                return agg[k]["mean"] if isinstance(agg.get(k), dict) else agg.get(k)

            rows[name] = {"mae_mm": mean("mae_mm"), "ss_mae_mm": mean("ss_mae_mm"),
                          "convergence_s": mean("convergence_s"),
                          "max_error_mm": mean("max_error_mm"),
                          "converged_fraction": agg.get("converged_fraction"),
                          "n_seeds": agg.get("n_seeds")}
        verdict = "; ".join(f"{n} MAE {r['mae_mm']:.3g} mm" for n, r in rows.items()
                            if isinstance(r["mae_mm"], float))
        limit = float(cfg["simulation"]["max_mae_mm"])
        obs = rows.get("observer", {}).get("mae_mm")
        if isinstance(obs, float) and not obs <= limit:
            raise WorkbenchError(f"observer MAE {obs:.3g} mm exceeds simulation.max_mae_mm = "
                                 f"{limit:g} mm ({verdict})")
        return verdict, rows

    def codegen_stage():
        gen = tmp / "generated"
        code, message = _run_cli(["codegen", *margs, "--gain", str(tmp / "gains"),
                                  "--out", str(gen),
                                  *_flags(cfg["codegen"], skip=("compile", "checks"))],
                                 tmp / "codegen.log")
        if code != 0:
            return "failed", message or f"exit code {code}", {}
        man = json.loads((gen / "manifest.json").read_text())
        summary = {"sizes": man["sizes"], "real": man["real"],
                   "instructions": {k: v.get("n_instructions")
                                    for k, v in man["functions"].items()}}
        if cfg["codegen"]["compile"] and cc:
            chk = _check_generated(gen, man["real"], int(cfg["codegen"]["checks"]),
                                   load_model(model, params=params, overrides=overrides),
                                   np.random.default_rng(0))
            summary["check"] = chk
            bound = 1e-9 if man["real"] == "double" else 1e-3
            worst = max(chk["max_rel_error"].values())
            if worst > bound:
                return "failed", f"C differs from CasADi: max rel error {worst:.3g}", summary
            verdict = (f"{len(man['functions'])} functions, strict {man['real']} build, C == "
                       f"CasADi on {chk['checks']} inputs in the operating envelope (max rel error "
                       f"{worst:.2g})")
        else:
            verdict = f"{len(man['functions'])} functions ({man['real']}); " + (
                "no C compiler: compile check skipped" if not cc else "compile check off")
        return "ok", verdict, summary

    o, g, s = cfg["observability"], cfg["gains"], cfg["simulation"]
    plan = [
        ("model", model_stage),
        ("observability", lambda: cli_stage("observability", [
            "observability", *margs, "--out", str(tmp / "observability"), "--quiet",
            *_flags(o)], obs_summary)),
        ("gains", lambda: cli_stage("gains", [
            "gains", *margs, "--out", str(tmp / "gains"), "--quiet", *_flags(g)],
            gains_summary)),
        ("simulation", lambda: cli_stage("simulation", [
            "simulate", *margs, "--gain", str(tmp / "gains"), "--out",
            str(tmp / "simulation"), *_flags(s, skip=("max_mae_mm",))], sim_summary)),
        ("codegen", codegen_stage),
    ]
    try:
        failed = False
        for i, (name, fn) in enumerate(plan, 1):
            if failed:
                stages.append(StageResult(name, "skipped", "an earlier stage failed", 0.0, {}))
                continue
            failed = not stage(i, name, fn)
        html = design_report(model, stages, tmp, cfg)
        (tmp / "report.html").write_text(html)
        install_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return DesignResult(str(model), tuple(stages), out, out / "report.html")


# --------------------------------------------------------------------------- report
def _png(path: Path, alt: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<figure><img alt="{rep.esc(alt)}" src="data:image/png;base64,{data}">' \
           f"<figcaption>{rep.esc(path.name)}</figcaption></figure>"


def _kv(summary: Mapping) -> str:
    items = [(k, json.dumps(v) if isinstance(v, dict | list) else rep.fmt(v))
             for k, v in summary.items() if not (isinstance(v, list) and len(v) > 8)]
    return rep.kv_table(items) if items else ""


def design_report(model: str, stages, root: Path, cfg: Mapping) -> str:
    """One self-contained HTML page: a verdict line per stage, key figures, the plots."""
    ok = all(s.status == "ok" for s in stages)
    rows = [(s.name, s.status, f"{s.seconds:.1f} s", s.verdict) for s in stages]
    head = [
        f'<p class="verdict {"ok" if ok else "bad"}">'
        + (f"design complete: every stage passed for model {rep.esc(model)}" if ok else
           "design FAILED at stage " + rep.esc(next(s.name for s in stages
                                                    if s.status == "failed"))
           + ": " + rep.esc(next(s.verdict for s in stages if s.status == "failed")))
        + "</p>",
        rep.html_table(rows, ["stage", "status", "time", "verdict"]),
    ]
    sections = [rep.section("Verdict", *head)]
    dirs = {"observability": "observability", "gains": "gains", "simulation": "simulation",
            "codegen": "generated"}
    for s in stages:
        body = [f"<p><b>{rep.esc(s.status)}</b>: {rep.esc(s.verdict)}</p>", _kv(s.summary)]
        d = root / dirs.get(s.name, "")
        if s.name in dirs and d.is_dir():
            body += [_png(p, f"{s.name} {p.stem}") for p in sorted(d.glob("*.png"))]
            if (d / "report.html").exists():
                body.append(f'<p><a href="{dirs[s.name]}/report.html">full {s.name} report</a>'
                            "</p>")
            if s.name == "codegen":
                files = sorted(p.name for p in d.iterdir() if p.is_file())
                body.append("<p>generated files: " + ", ".join(map(rep.esc, files)) + "</p>")
        if (root / f"{s.name}.log").exists():
            body.append(f'<p><a href="{s.name}.log">log</a></p>')
        sections.append(rep.section(f"{s.name}", *body))
    sections.append(rep.section("Configuration", f"<pre>{rep.esc(json.dumps(cfg, indent=2))}"
                                                 "</pre>"))
    return rep.html_page(f"Design report: {model}", sections,
                         subtitle="model -> observability -> gains -> simulation -> codegen")
