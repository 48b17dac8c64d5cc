"""The design report: one self-contained HTML page for a :class:`~workbench.pipeline.DesignResult`.

The page opens with one sentence per stage saying what a designer should conclude and the
design-at-a-glance figure (:func:`summary_figure`: the observability map, the certified-rate
map, the estimation error of every estimator, the C budget), then one section per stage
with its metrics as tables (units in the headers, missing values saying why), the stage's
figures (the PNGs in its subdirectory, with links to their vector files) and the config.
:func:`save` writes every stage's output (each through its ``report.<stage>.save``), then
``design.png`` (+ ``design.svg|pdf``) and ``report.html``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..io import write_json
from . import (
    Missing,
    bullet_list,
    esc,
    figure_html,
    html_page,
    html_table,
    kv_table,
    section,
    style,
)
from .certificate import plot_local_rate, summary_rows
from .gains import certified_rate_map, plot_rate_map
from .observability import plot_map

__all__ = ["REPORT_FILE", "STAGE_DIRS", "SUMMARY_STEM", "design_report", "save",
           "stage_sentence", "summary_figure"]

#: Subdirectory of the design output that holds each stage's files.
STAGE_DIRS = {"observability": "observability", "gains": "gains", "simulation": "simulation",
              "codegen": "generated"}
SUMMARY_STEM = "design"
REPORT_FILE = "report.html"


def _result(result, name):
    s = next((s for s in result.stages if s.name == name), None)
    return None if s is None or s.status != "ok" else s.result


def _mm(units) -> tuple[float, str]:
    return (1e3, "mm") if all(u == "m" for u in units) else (1.0, "/".join(dict.fromkeys(units)))


# --------------------------------------------------------------------------- verdicts
def _threshold_text(sim) -> str:
    mo = sim.config.get("metric_options", {})
    return (f"did not converge within {mo.get('threshold_m', float('nan')) * 1e3:g} mm in "
            f"{sim.config.get('duration_s', float('nan')):g} s")


def _sim_rows(sim) -> dict:
    out = {}
    for name, est in sim.to_json()["estimators"].items():
        agg = est["aggregate"]
        out[name] = {k: (agg[k]["mean"] if isinstance(agg.get(k), dict) else agg.get(k))
                     for k in ("mae_mm", "ss_mae_mm", "convergence_s", "max_error_mm",
                               "final_error_mm", "mae_xy_mm")}
        out[name]["converged_fraction"] = agg.get("converged_fraction")
        out[name]["n_seeds"] = agg.get("n_seeds")
    return out


def stage_sentence(stage, result) -> str:
    """One sentence for a person: what this stage's outcome means for the design."""
    r, s = stage.result, stage.summary
    if stage.status == "skipped":
        return f"{stage.name.capitalize()}: not run (a previous stage failed)."
    if stage.status == "failed" and r is None:
        return f"{stage.name.capitalize()} failed: {stage.verdict}."
    if stage.name == "model":
        m = result.model
        return (f"Model: {m.name} with {m.n_x} states ({', '.join(m.state_names)}), {m.n_u} "
                f"inputs and {m.n_y} sensor outputs.")
    if stage.name == "observability":
        k, unit = _mm(r.state_units)
        if not s["observable_everywhere"]:
            return (f"Observability: the state is not observable from these outputs at "
                    f"{s['n_unobservable_any_input']} of {s['n_points']} grid points; move or "
                    "add sensors before designing a gain.")
        worst = np.unravel_index(np.nanargmax(r.condition_worst), r.condition_worst.shape)
        at = [r.grid.x_axis[worst[0]] * k, r.grid.y_axis[worst[1]] * k] \
            if r.condition_worst.ndim == 2 else None
        where = f", worst near ({at[0]:.0f}, {at[1]:.0f}) {unit}" if at else ""
        mean = s["condition_mean_over_workspace"]
        sat = r.saturation_text()
        return (f"Observability: the state is observable everywhere in the workspace from "
                f"{r.m} outputs; the condition number N_c is {mean:.2f} on average "
                f"and at most {s['condition_worst']:.2f}{where} (1 is ideal)"
                + (f"; but {sat}." if sat else "."))
    if stage.name == "gains":
        d = r
        sc = d.design.scenarios.definition
        err = (f"a ±{sc['delta'] * 100:g} % error on {', '.join(sc['vary'])}"
               if sc.get("vary") and sc.get("delta") else "the nominal parameters")
        if sc.get("envelope"):
            err += (" inside the operating envelope "
                    + ", ".join(f"{k} ≤ {v:g}" for k, v in sc["envelope"].items())
                    + f" ({sc['n_outside_envelope']} scenarios outside it are not certified)")
        if not d.feasible:
            return (f"Gains: no {d.structure} gain is certified under {err}: {d.reason}.")
        rate = certified_rate_map(d, d.design) if len(d.design.scenarios.axes) == 2 else None
        k, unit = _mm(d.state_units)
        slow = ""
        if rate is not None and np.isfinite(rate).any():
            i = np.unravel_index(np.nanargmin(rate), rate.shape)
            ax = d.design.scenarios.axes
            slow = (f"; the slowest position is ({ax[0][i[0]] * k:.0f}, {ax[1][i[1]] * k:.0f}) "
                    f"{unit}")
        cert = result.certificate
        pred = "" if cert is None else (
            f"; locally it predicts {cert.predicted_s:.2g} s to "
            f"{cert.options.threshold_m * k:g} {unit} from the start "
            + ("(not simulated)" if cert.simulated_s is None else
               f"(simulated {cert.simulated_s:.2g} s)")
            + (f", and errors up to {cert.region.radius_min_m * k:.3g} {unit} are certified to "
               "converge (nonlinear region of attraction)" if cert.region.level > 0 else
               ", but no region of attraction is certified for the sampled observer (V grows "
               "already at the smallest error sampled)"))
        return (f"Gains: the {d.structure} gain is certified: under {err} every estimation "
                f"error decays at least as e^(−{d.alpha:.3g} t), a time constant of "
                f"{1e3 / d.alpha:.0f} ms{slow}{pred}.")
    if stage.name == "simulation":
        rows = _sim_rows(r)
        c = r.config
        obs = rows.get("observer")
        head = (f"Simulation ({c.get('scenario_arg', c.get('reference'))}, "
                f"{c['duration_s']:g} s, noise {c['sensors']['noise_std_T'] * 1e6:g} µT, "
                f"plant parameters off by {c['delta'] * 100:g} %): ")
        if obs is None or obs["mae_mm"] is None:
            return head + stage.verdict + "."
        txt = f"the observer tracks with a mean error of {obs['mae_mm']:.2g} mm"
        txt += (f" and converges in {obs['convergence_s']:.2g} s" if obs["convergence_s"]
                is not None else f" but {_threshold_text(r)}")
        others = [(n, v["mae_mm"]) for n, v in rows.items()
                  if n != "observer" and v["mae_mm"] is not None]
        comp = []
        for n, v in others:
            ratio = obs["mae_mm"] / v if v > 0 else float("inf")
            comp.append(f"the {n.upper()} is {ratio:.1f}× better" if ratio > 1.1 else
                        f"the {n.upper()} is {1 / ratio:.1f}× worse" if ratio < 1 / 1.1 else
                        f"the {n.upper()} is as good")
        if stage.status == "failed":
            txt += f"; the design gate fails: {stage.verdict}"
        notes = "".join(f"; {n}" for n in getattr(r, "notes", ()))
        return head + txt + ("; " + ", ".join(comp) if comp else "") + notes + "."
    if stage.name == "codegen":
        ins = s.get("instructions", {})
        chk = s.get("check")
        worst = max(chk["max_rel_error"].values()) if chk else None
        bound = max(chk.get("max_error_to_bound", {}).values(), default=None) if chk else None
        within = (f", within the float bound (at most {bound:.2g} of it)"
                  if chk and chk.get("real") == "float" and chk.get("ok") else "")
        tail = ("was not compiled (no C compiler)" if chk is None else
                f"differs from CasADi beyond the {chk.get('real')} bound on {chk['checks']} "
                f"inputs" if not chk.get("ok", True) else
                f"matches CasADi {'exactly' if worst == 0 else f'to {worst:.1g} (relative)'} "
                f"on {chk['checks']} inputs{within}")
        mem = (f"; {s['flash_bytes'] / 1024:.0f} kB flash and {s['stack_bytes']} B of stack "
               f"(host build)" if "flash_bytes" in s else "")
        return (f"C code: {len(ins)} functions ({s.get('real')}), {sum(ins.values())} CasADi "
                f"operations per loop in all; the strict build {tail}{mem}; the loop deadline is "
                f"{s['deadline_s'] * 1e6:.0f} µs." if "deadline_s" in s else
                f"C code: {stage.verdict}.")
    return f"{stage.name}: {stage.verdict}."


# --------------------------------------------------------------------------- the summary figure
@style.styled
def _error_trace(sim, ax) -> None:
    p = sim.plant
    for name, X in reversed(list(sim.estimates.items())):
        e = np.linalg.norm((p.x - X[0])[:, :2], axis=1) * 1e3
        ax.plot(p.t, e, color=style.ESTIMATOR_COLOURS.get(name), lw=0.9, label=name)
    thr = sim.config.get("metric_options", {}).get("threshold_m")
    if thr:
        ax.axhline(thr * 1e3, color="0.4", ls=":", lw=0.8, label="convergence threshold")
    ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("position error |e| [mm]")
    ax.grid(True)
    style.title(ax, f"(c) estimation error, {sim.config.get('scenario_arg', '')}, "
                    f"seed {sim.seeds[0]}")
    style.legend(ax, ncol=4)


@style.styled
def _budget(summary: dict, ax) -> None:
    ins = summary.get("instructions") or {}
    names = list(ins)
    ax.barh(names, [ins[n] for n in names], color="0.45")
    for i, n in enumerate(names):
        ax.annotate(f"{ins[n]}", (ins[n], i), xytext=(3, 0), textcoords="offset points",
                    va="center", fontsize=style.FONT_PT - 1)
    ax.set_xlabel("CasADi operations per call [-]")
    ax.set_xlim(0, max(ins.values(), default=1) * 1.25)
    lines = [f"loop deadline {summary['deadline_s'] * 1e6:.0f} µs "
             f"({1 / summary['deadline_s']:g} Hz sensing)"] if "deadline_s" in summary else []
    if "work_bytes" in summary:
        lines.append(f"work array {summary['work_bytes']} B ({summary.get('real')})")
    if "flash_bytes" in summary:
        lines.append(f"flash {summary['flash_bytes'] / 1024:.1f} kB, stack "
                     f"{summary['stack_bytes']} B ({summary['memory_build']})")
    else:
        lines.append("flash/stack: not measured (no C compiler); see benchmarks/codegen_bench.py")
    ax.text(0.98, 0.04, "\n".join(lines), transform=ax.transAxes, ha="right", va="bottom",
            fontsize=style.FONT_PT - 1.5, color="0.2",
            bbox={"facecolor": "white", "edgecolor": "0.8", "boxstyle": "round"})
    style.title(ax, "(d) C budget of one loop")


@style.styled
def summary_figure(result):
    """The design at a glance (2 × 2): (a) N_c map, (b) certified-rate map (worst local
    decay rate per position over the design scenarios), (c) estimation error |e|(t) of every
    estimator, (d) the C budget. Panels of stages that did not run say so. None if no
    stage after the model ran."""
    omap, design = _result(result, "observability"), _result(result, "gains")
    sim, code = _result(result, "simulation"), _result(result, "codegen")
    if omap is None and design is None:
        return None
    fig = style.figure(1.0, 8.4)
    axs = fig.subplots(2, 2).ravel()
    if omap is not None and omap.condition_mean.ndim == 2:
        plot_map(omap, "condition_mean", ax=axs[0],
                 title=f"(a) observability: N_c from {omap.m} outputs (lower is better)")
    else:
        _empty(axs[0], "(a) observability map: not drawn (no 2-D map)")
    cert = None if design is None else result.certificate
    if cert is not None and len(cert.rates["axes"]) == 2:  # report/certificate.py
        plot_local_rate(cert, design, axs[1], "rate",
                        f"(b) local certified rate ({design.structure}; worst case α = "
                        f"{design.alpha:.3g} 1/s)")
        style.legend(axs[1], ncol=1)
    elif design is not None and len(design.design.scenarios.axes) == 2:
        plot_rate_map(design, design.design, axs[1],
                      f"(b) certified decay rate ({design.structure}), worst over "
                      "scenarios per position")
        style.legend(axs[1])
    else:
        _empty(axs[1], "(b) certified-rate map: " + ("the gain design did not finish"
                                                     if design is None else "not a 2-D grid"))
    if sim is not None:
        _error_trace(sim, axs[2])
    else:
        _empty(axs[2], "(c) estimation error: the simulation did not run")
    cstage = next((s for s in result.stages if s.name == "codegen"), None)
    if code is not None and cstage is not None:
        _budget(cstage.summary, axs[3])
    else:
        _empty(axs[3], "(d) C budget: the code generation did not run")
    style.suptitle(fig, f"{result.model.name}: design at a glance")
    return fig


def _empty(ax, text: str) -> None:
    ax.set_axis_off()
    ax.text(0.5, 0.5, style.wrap(text, 4.0), ha="center", va="center", transform=ax.transAxes,
            color="0.35")


# --------------------------------------------------------------------------- stage tables
def _obs_table(stage, result=None) -> str:
    s = stage.summary
    r = stage.result
    unit = r.sigma_unit.split(" (")[0] if r is not None else "SI"
    rows = [("outputs m", s.get("m")), ("grid points", s.get("n_points")),
            ("mean N_c over the workspace [-]", _val(s.get("condition_mean_over_workspace"),
                                                    "rank deficient everywhere")),
            ("median N_c [-]", _val(s.get("condition_median_over_workspace"),
                                    "rank deficient everywhere")),
            ("best N_c [-]", _val(s.get("condition_min"), "rank deficient everywhere")),
            ("worst N_c over inputs [-]", _val(s.get("condition_worst"),
                                              "rank deficient everywhere")),
            (f"worst σ_min [{unit}]", s.get("sigma_min_worst")),
            ("rank-deficient points (any input)", s.get("n_unobservable_any_input"))]
    rc = s.get("sensor_range")
    if rc:
        sens = rc.get("saturated_sensors") or {}
        rows += [(f"workspace where a reading reaches the ±{rc['range_T'] * 1e3:g} mT range "
                  "[%]" if rc.get("range_T") is not None else "workspace where a reading "
                  "reaches the sensor range [%]", rc["saturated_fraction"] * 100),
                 ("largest reading (output + actuator field) [mT]", rc["max_reading_T"] * 1e3),
                 ("sensors reaching it (share of the workspace)",
                  ", ".join(f"{k} ({v * 100:.2g} %)" for k, v in sens.items()) or "none")]
    if r is not None:
        rows[1:1] = [("Lie order", r.order), ("scaling", r.scaling)]
    return kv_table(rows)


def _val(v, why: str):
    return Missing(why) if v is None else v


def _gains_table(stage, result) -> str:
    d = stage.result
    s = stage.summary
    if d is None:
        return kv_table([(k, v) for k, v in s.items() if not isinstance(v, list | dict)])
    val = d.validation
    return kv_table([
        ("structure", d.structure),
        ("verdict", f"{d.verdict}: {d.reason}"),
        ("certified decay rate α [1/s]", d.alpha),
        ("time constant 1/α [ms]", 1e3 / d.alpha if d.alpha > 0 else Missing("α ≤ 0")),
        ("required α [1/s]", d.min_alpha),
        ("decay rate reached by the solver [1/s]", d.alpha_solver),
        ("design scenarios", d.design.scenarios.n),
        ("validation scenarios", val.scenarios.n if val is not None else Missing("none drawn")),
        ("outputs injected (columns of L)", len(d.outputs)),
        ("synthesis time [s]", d.timings.get("total")),
        *([] if result.certificate is None else summary_rows(result.certificate, d)),
    ])


def _sim_table(stage, result=None) -> str:
    r = stage.result
    if r is None:
        return ""
    miss = _threshold_text(r)
    rows = []
    for name, v in _sim_rows(r).items():
        rows.append([name, v["mae_mm"], ", ".join(f"{x:.3g}" for x in v["mae_xy_mm"] or []),
                     _val(v["ss_mae_mm"], miss), _val(v["convergence_s"], miss),
                     v["max_error_mm"], v["final_error_mm"],
                     f"{(v['converged_fraction'] or 0) * 100:.0f} % of {v['n_seeds']}"])
    return html_table(rows, ["estimator", "MAE |e| [mm]", "MAE (x, y) [mm]",
                             "steady-state MAE, 2nd half [mm]", "convergence time [s]",
                             "max |e| [mm]", "final |e| [mm]", "seeds converged"])


def _codegen_tables(stage, result=None) -> str:
    s = stage.summary
    if not s:
        return ""
    chk = s.get("check") or {}
    errs = chk.get("max_rel_error", {})
    ratio = chk.get("max_error_to_bound", {})
    nochk = Missing("not compiled: no C compiler" if "check" not in s else "not checked")
    fun = html_table([[n, k, errs.get(n, nochk), ratio.get(n, nochk)]
                      for n, k in s.get("instructions", {}).items()],
                     ["function", "CasADi operations", "max rel. error C vs CasADi [-]",
                      f"max error / {s.get('real', '')} bound [-]"])
    why = Missing("not measured: no C compiler")
    mem = kv_table([
        ("real type", s.get("real")),
        ("loop deadline (one sensing period) [µs]", s["deadline_s"] * 1e6
         if "deadline_s" in s else Missing("not recorded")),
        ("work array [B]", s.get("work_bytes", Missing("not recorded"))),
        ("flash, text + data [kB]", s["flash_bytes"] / 1024 if "flash_bytes" in s else why),
        ("deepest stack frame [B]", s.get("stack_bytes", why)),
        ("memory measured with", s.get("memory_build", why)),
        ("C-vs-CasADi inputs", chk.get("checks", nochk)),
    ])
    return fun + mem


TABLES = {"observability": _obs_table, "gains": _gains_table, "simulation": _sim_table,
          "codegen": _codegen_tables}


def _stage_figures(d: Path, name: str) -> list[str]:
    out = []
    for p in sorted(d.glob("*.png")):
        vec = [f"{STAGE_DIRS[name]}/{v.name}" for v in sorted(d.glob(p.stem + ".*"))
               if v.suffix in (".svg", ".pdf")]
        out.append(figure_html(p, f"{name} {p.stem}", p.name, vec))
    return out


# --------------------------------------------------------------------------- page
def design_report(result, root: Path, fmt: str = "png", summary=None) -> str:
    """The HTML page of ``result`` (a DesignResult) whose stage outputs are under ``root``;
    the design-at-a-glance figure is embedded and, for ``fmt`` svg or pdf, its vector file
    ``design.<fmt>`` (written by :func:`save`) linked. ``summary``: the figure of
    :func:`summary_figure` when already drawn."""
    root = Path(root)
    stages = result.stages
    ok = result.ok
    failed = next((s for s in stages if s.status == "failed"), None)
    banner = (f'<p class="verdict {"ok" if ok else "bad"}">'
              + (f"design complete: every stage passed for model {esc(result.model.name)}"
                 if ok else
                 f"design FAILED at stage {esc(failed.name)}: {esc(failed.verdict)}")
              + "</p>")
    glance = [banner, bullet_list([stage_sentence(s, result) for s in stages], "verdicts")]
    fig = summary if summary is not None else summary_figure(result)
    if fig is not None:
        links = [f"{SUMMARY_STEM}.{fmt}"] if fmt != "png" else []
        glance.append(figure_html(fig, "design at a glance",
                                  "(a) N_c map with the sensors (hollow squares: the array, "
                                  "filled: the ones used), (b) certified local decay "
                                  "rate per position (phase mean when certified), (c) "
                                  "position error of every estimator "
                                  "(first seed), (d) C operations per function with the loop "
                                  "deadline and memory.", links))
    glance.append(html_table([(s.name, s.status, f"{s.seconds:.1f}", s.verdict) for s in stages],
                             ["stage", "status", "time [s]", "verdict"]))
    sections = [section("At a glance", *glance)]
    for s in stages:
        if s.name == "model":
            continue
        body = [f"<p><b>{esc(s.status)}</b>: {esc(s.verdict)}</p>"]
        if s.name in TABLES and s.status != "skipped":
            body.append(TABLES[s.name](s, result))
        if s.name == "gains" and result.tradeoff is not None:
            from .tradeoff import tradeoff_section
            body.append(tradeoff_section(result.tradeoff, fmt))
        d = root / STAGE_DIRS.get(s.name, "")
        if s.name in STAGE_DIRS and d.is_dir():
            body += _stage_figures(d, s.name)
            if (d / REPORT_FILE).exists():
                body.append(f'<p><a href="{STAGE_DIRS[s.name]}/{REPORT_FILE}">full {s.name} '
                            "report</a></p>")
            if s.name == "codegen":
                files = sorted(p.name for p in d.iterdir() if p.is_file()
                               and not p.name.startswith("."))
                body.append("<p>generated files: " + ", ".join(map(esc, files)) + "</p>")
        sections.append(section(s.name, *body))
    sections.append(section("Configuration",
                            f"<pre>{esc(json.dumps(result.config.to_json(), indent=2))}</pre>"))
    return html_page(f"Design report: {result.model.name}", sections,
                     subtitle="model → observability → gains → simulation → codegen")


def save(result, directory, *, figures: bool = True, fmt: str = "png") -> list[Path]:
    """Write a :class:`~workbench.pipeline.DesignResult` into the existing ``directory``.

    Layout: ``model.json``, ``observability/``, ``gains/`` (the gain-directory contract
    and the gain report, then the studies run beside the design: the certificate's entry
    in ``gains.json``, :func:`workbench.report.certificate.save`, and ``tradeoff.json``,
    :func:`workbench.report.tradeoff.save`), ``simulation/``, ``generated/`` (the C build,
    :func:`workbench.report.codegen.save`), then ``design.png`` (+ ``design.<fmt>``) and
    ``report.html`` (:func:`design_report`) last. A stage that failed or was skipped
    writes nothing.

    Parameters
    ----------
    result : DesignResult
    directory : path
        An existing directory (the CLI's: the staging directory of
        :class:`workbench.io.OutputDir`).
    figures : bool
        Write the figure files (the stages' PNGs and ``design.png``); False writes the
        data and the page (which still embeds the glance figure).
    fmt : {"png", "svg", "pdf"}
        svg or pdf also writes every figure as a vector file beside its PNG.

    Returns
    -------
    list of Path
        The top-level entries written, ``report.html`` last.
    """
    from . import certificate as rcf
    from . import codegen as rcg
    from . import gains as rgn
    from . import observability as rob
    from . import simulation as rsm
    from . import tradeoff as rtd

    style.check_format(fmt, "figures")
    root = Path(directory)
    written = [write_json(root / "model.json", result.model.describe())]
    savers = {"observability": rob.save, "gains": rgn.save, "simulation": rsm.save,
              "codegen": rcg.save}
    for s in result.stages:
        if s.result is None or s.name not in savers:
            continue
        d = root / STAGE_DIRS[s.name]
        d.mkdir()
        if s.name in ("observability", "simulation"):
            savers[s.name](s.result, d, figures=figures, fmt=fmt)
        elif s.name == "gains":   # the design, then its studies into the same directory
            rgn.save(s.result, d, fmt=fmt, certificate=result.certificate,
                     tradeoff=result.tradeoff)
            if result.tradeoff is not None:
                rtd.save(result.tradeoff, d, fmt=fmt)
            if result.certificate is not None:
                rcf.save(result.certificate, d, fmt=fmt)
        else:
            savers[s.name](s.result, d, fmt=fmt)
        written.append(d)
    fig = summary_figure(result) if figures else None
    if fig is not None:
        written += style.save(fig, root, SUMMARY_STEM, fmt)
    report = root / REPORT_FILE
    report.write_text(design_report(result, root, fmt, fig), encoding="utf-8")
    return [*written, report]
