"""Figures, tables and files of the simulation stage (:mod:`workbench.simulation`).

:func:`save` writes a result into an existing directory (the CLI's or the pipeline's
staging directory): a :class:`~workbench.simulation.SimulationResult` as ``metrics.json``
+ ``traces.parquet`` (its time series, :mod:`workbench.traces`) + ``paths.png`` +
``errors.png`` (drawn from the same trace table), a :class:`~workbench.roa.RegionOfAttraction` as
``roa.json`` + ``roa.png``, a :class:`~workbench.section3.Section3Result` as
``section3.json`` + ``section3.md`` + ``fig3.png``/``fig4.png`` (the paper's panel
layouts) + ``section3_noise.png``; ``fmt`` svg|pdf adds a vector file beside each PNG.
Plots are in mm, in the style of :mod:`workbench.report.style`.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib
import numpy as np

from ..io import write_atomic, write_json
from ..roa import RegionOfAttraction
from ..section3 import Section3Result
from ..simulation import SimulationResult
from ..traces import DEFAULT_MAX_ROWS, FILE, Traces, from_simulation, write_traces
from . import style
from .certificate import draw_region_json

COLOURS = style.ESTIMATOR_COLOURS
DPI = style.DPI
UNITS = "lengths in mm, times in s; metrics per estimator, per seed and aggregated"


# --------------------------------------------------------------------------- one study
def run_title(result: SimulationResult) -> str:
    """Model, scenario, initial position, noise, modelling error and gain of a run."""
    c = result.config
    ic = c["x0_mm"]
    return (f"{c['model']['model']}, {c.get('scenario_arg', c['reference'])}, "
            f"IC ({ic[0]:g}, {ic[1]:g}) mm, noise {c['sensors']['noise_std_T'] * 1e6:g} uT, "
            f"delta {c['delta'] * 100:g} %, gain {c['gain']['kind']}")


def state_labels(config: dict) -> tuple[str, str]:
    """Names and plot units of the first two states (lengths in m shown in mm), from the
    model's signals recorded in ``config["states"]``."""
    states = config.get("states") or [{"name": "x_0", "unit": "m"}, {"name": "x_1", "unit": "m"}]
    return tuple((s["name"], "mm" if s["unit"] == "m" else s["unit"]) for s in states[:2])


@style.styled
def plot_paths(result: SimulationResult, title: str = "", traces: Traces | None = None):
    """True path, reference and each estimator's estimate (first seed), in mm, like Fig. 3.

    The time series come from ``traces`` (default :func:`~workbench.traces.from_simulation`
    of ``result``), the table ``traces.parquet`` holds."""
    tr = from_simulation(result) if traces is None else traces
    seed = tr.seeds[0]
    x = tr.series("true", seed)
    fig = style.figure(0.75, 5.2)
    ax = fig.add_subplot()
    ref = tr.series("reference", seed) * 1e3
    ax.plot(ref[:, 0], ref[:, 1], "--", color="0.6", lw=1, label="reference")
    ax.plot(x[:, 0] * 1e3, x[:, 1] * 1e3, "k-", lw=1.5, label="true path")
    names = tr.metadata["estimators"]
    for name in reversed(names):   # observer drawn last, on top
        X = tr.series(name, seed)
        ax.plot(X[:, 0] * 1e3, X[:, 1] * 1e3, ":", color=COLOURS.get(name), lw=1.2,
                alpha=0.5 if name == "lm" else 1.0,
                label=f"{name} estimate (seed {seed})")
    ax.plot(*x[0, :2] * 1e3, "ko", ms=5, label="true start")
    for name in names:
        ax.plot(*tr.series(name, seed)[0, :2] * 1e3, "s", color=COLOURS.get(name), ms=4)
    (n0, u0), (n1, u1) = state_labels(result.config)
    ax.set_xlabel(f"{n0} [{u0}]")
    ax.set_ylabel(f"{n1} [{u1}]")
    ax.set_aspect("equal", adjustable="datalim")
    style.title(ax, title)
    style.legend(ax, where="right")
    ax.grid(True)
    return fig


@style.styled
def plot_errors(result: SimulationResult, title: str = "", traces: Traces | None = None):
    """Estimation error over time (norm and per axis, mm, first seed), like Fig. 4; with
    parameters as states (``config["augmented"]``) a last panel of their relative error.

    The time series come from ``traces`` (as :func:`plot_paths`), the convergence times
    from ``result.metrics``."""
    tr = from_simulation(result) if traces is None else traces
    seed = tr.seeds[0]
    t = tr.time(seed)
    x = tr.series("true", seed)
    aug = result.config.get("augmented")
    nm = len(next(iter(result.metrics.values()))[0].mae_xy)   # the true model's states
    fig = style.figure(0.8, 6.5 if aug is None else 8.0)
    axs = fig.subplots(3 if aug is None else 4, 1, sharex=True)
    for name in reversed(tr.metadata["estimators"]):
        X = tr.series(name, seed)
        e = (x[:, :nm] - X[:, :nm]) * 1e3
        c = COLOURS.get(name)
        axs[0].plot(t, np.linalg.norm(e, axis=1), color=c, lw=0.8, label=name)
        axs[1].plot(t, e[:, 0], color=c, lw=0.8, label=name)
        axs[2].plot(t, e[:, 1], color=c, lw=0.8, label=name)
        if aug is not None:
            for k, n in enumerate(aug["names"]):
                rel = (X[:, nm + k] / x[:, nm + k] - 1) * 100
                axs[3].plot(t, rel, color=c, lw=0.8,
                            ls="-" if k == 0 else "--", label=f"{name} {n}")
        conv = result.metrics[name][0].convergence_s
        if math.isfinite(conv):
            axs[0].axvline(conv, color=c, ls="--", lw=0.8)
    axs[0].set_yscale("log")
    axs[0].set_ylabel("|e| [mm]")
    (n0, u0), (n1, u1) = state_labels(result.config)
    axs[1].set_ylabel(f"error in {n0} [{u0}]")
    axs[2].set_ylabel(f"error in {n1} [{u1}]")
    if aug is not None:
        axs[3].set_ylabel(f"error in {', '.join(aug['names'])} [%]")
        axs[3].axhline(0.0, color="0.5", lw=0.6)
    axs[-1].set_xlabel("t [s]")
    style.suptitle(fig, title + "  (dashed: convergence time)")
    style.legend(axs[0], where="right")
    for a in axs:
        a.grid(True)
    return fig


def _timed_json(result) -> dict:
    """``result.to_json()`` with the run's wall time (``timing_s``) when it has one."""
    data = result.to_json()
    if result.timing_s is not None:
        data["timing_s"] = result.timing_s
    return data


def run_json(result: SimulationResult) -> dict:
    """The content of ``metrics.json``: :meth:`SimulationResult.to_json`, timing and units."""
    return {**_timed_json(result), "units": UNITS}


# --------------------------------------------------------------------------- region of attraction
def roa_title(roa: RegionOfAttraction) -> str:
    c = roa.config
    ic = c["x0_mm"]
    return (f"region of attraction, {roa.scenario or c['reference']} from ({ic[0]:g}, "
            f"{ic[1]:g}) mm, {c['duration_s']:g} s, noise {c['noise_std_T'] * 1e6:g} uT, "
            f"delta {c['delta'] * 100:g} %, gain {c['gain']['kind']}, "
            f"{len(c['model']['outputs'])} outputs")


@style.styled
def plot_roa(roa: RegionOfAttraction, title: str = ""):
    """Region of attraction: convergence time per initial error, red where it fails; the
    gain's certified region (a level set of V = eᵀPe, when its gains.json carries a
    certificate) drawn over it."""
    names = list(roa.converged)
    fig = style.figure(min(1.0, 0.36 * len(names)), 4.0)
    axs = fig.subplots(1, len(names), squeeze=False)
    off = roa.offsets * 1e3
    ext = [off[..., 0].min(), off[..., 0].max(), off[..., 1].min(), off[..., 1].max()]
    step = (off[0, 1, 0] - off[0, 0, 0]) / 2
    ext = [ext[0] - step, ext[1] + step, ext[2] - step, ext[3] + step]
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="tab:red")
    vmax = max([np.nanmax(v) for v in roa.convergence_s.values() if np.isfinite(v).any()],
               default=1.0)
    for a, name in zip(axs[0], names, strict=True):
        im = a.imshow(np.ma.masked_invalid(roa.convergence_s[name]), origin="lower", extent=ext,
                      cmap=cmap, vmin=0, vmax=vmax)
        style.title(a, f"{name}: {roa.fraction[name] * 100:.0f} % converge (red: not)")
        a.set_xlabel("initial error e_x(0) [mm]")
        a.set_ylabel("initial error e_y(0) [mm]")
        style.colorbar(im, a, "convergence time [s]")
        region = roa.config.get("gain", {}).get("certified_region")
        if region:  # the gain's certified region of attraction (workbench.certificate)
            draw_region_json(a, region)
            style.legend(a)
    style.suptitle(fig, title)
    return fig


def roa_json(roa: RegionOfAttraction) -> dict:
    """The content of ``roa.json``: :meth:`RegionOfAttraction.to_json` and timing."""
    return _timed_json(roa)


# --------------------------------------------------------------------------- Section III
def _fmt_pair(v, s=None, nd=2):
    if v is None:
        return "-"
    txt = ", ".join(f"{a:.{nd}f}" + (f" ± {b:.{nd}f}" if s is not None else "")
                    for a, b in zip(v, s if s is not None else v, strict=True))
    return f"({txt})"


def section3_table(rows: list[dict], estimators: list[str]) -> str:
    """Markdown table of the Section III grid: the paper's numbers beside every estimator's
    and the noise-limited bound of each (``bound`` of a row, see
    :func:`workbench.estimators.noise_bound`)."""
    head = ["case", "fig.", "traj.", "IC (mm)", "σ (µT)", "Δ", "paper MAE (x, y) mm",
            "observer MAE (x, y) ± std mm", "observer ‖e‖ MAE mm",
            "SS-MAE (2nd half) mm", "conv. s",
            "final ‖e‖ mm", "seeds"]
    extra = [e for e in estimators if e != "observer"]
    head += [f"{e} MAE (x, y) ± std mm" for e in extra]
    bounded = [e for e in estimators
               if any((r["ours"].get(e) or {}).get("bound") for r in rows)]
    head += [f"{e} noise bound (x, y) mm" for e in bounded]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        p = r["paper"]
        paper = _fmt_pair(p.get("mae_xy_mm"), p.get("std_xy_mm")) if p else "-"
        o = r["ours"].get("observer")
        if o is None:
            continue
        agg = o["aggregate"]
        ss = agg["ss_mae_mm"]["mean"]
        cv = agg["convergence_s"]["mean"]
        side = r.get("delta_on", "all")
        cells = [r["id"], r["figure"], r["scenario"],
                 f"{r['ic_name']} ({r['ic_mm'][0]:g}, {r['ic_mm'][1]:g})",
                 f"{r['noise_T'] * 1e6:g}",
                 f"{r['delta'] * 100:+g} %" + ("" if side == "all" else f" ({side})")
                 if r["delta"] else "0 %", paper,
                 _fmt_pair(agg["mae_xy_mm"]["mean"], agg["std_xy_mm"]["mean"]),
                 f"{agg['mae_mm']['mean']:.3f}",
                 "-" if ss is None else f"{ss:.3g}",
                 "never < thr." if cv is None else f"{cv:.2f}",
                 f"{agg['final_error_mm']['mean']:.3g}", f"{agg['n_seeds']}"]
        for e in extra:
            a = (r["ours"].get(e) or {}).get("aggregate")
            cells.append("-" if a is None else _fmt_pair(a["mae_xy_mm"]["mean"],
                                                         a["std_xy_mm"]["mean"]))
        for e in bounded:
            b = (r["ours"].get(e) or {}).get("bound")
            cells.append("-" if not b else _fmt_pair([v * 1e3 for v in b["mae_xy_m"]], nd=3))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def section3_markdown(result: Section3Result) -> str:
    """``section3.md``: the run's settings and :func:`section3_table`."""
    o = result.options
    g = result.gain
    table = section3_table(list(result.rows), list(result.estimators))
    md = ["# Section III reproduced", "",
          f"Model `{result.model['model']}` ({len(result.model['outputs'])} outputs), gain "
          f"{g['kind']} ({g['source']}), {o.seeds} seeds, {o.duration_s:g} s per run, rotation "
          f"{o.frequency_hz:g} Hz, sensing {o.sensing_rate_hz:g} Hz, actuation "
          f"{o.actuation_rate_hz:g} Hz. Paper numbers are per-axis MAE (x, y) in mm (± the std "
          "of the error, Fig. 4); ours are means over seeds. SS-MAE: the mean ‖e‖ over the "
          "second half of each run (the steady state, whether or not it converged). "
          "`never < thr.`: the error never settled below the convergence threshold "
          f"({o.threshold_m * 1e3:g} mm, {o.window_s:g} s window). Δ (h) / (f): the error "
          "only on the parameters the measurement depends on / on the others. Noise bound: "
          "the per-axis MAE the sensor noise alone leaves each estimator, √(2/π)·√P_ii with "
          "P the per-sample bound (HᵀH/r)⁻¹ averaged over the estimator's effective number "
          "of samples "
          "(workbench.estimators.noise_bound; docs/simulation.md). "
          f"Run time {result.timing_s:.0f} s.", "", table, ""]
    return "\n".join(md)


@style.styled
def plot_noise(rows: list[dict]):
    """Observer MAE against the noise std on the circle at Δ = 0, per initial condition
    (cf. Fig. 3(e)); None when no row fits."""
    pts: dict = {}
    for r in rows:
        if r["scenario"] == "circle" and r["delta"] == 0 and "observer" in r["ours"]:
            a = r["ours"]["observer"]["aggregate"]["mae_mm"]
            pts.setdefault(r["ic_name"], {})[r["noise_T"] * 1e6] = (a["mean"], a["std"])
    if not pts:
        return None
    fig = style.figure(0.55, 3.8)
    ax = fig.add_subplot()
    for ic, d in sorted(pts.items()):
        s = sorted(d)
        ax.errorbar(s, [d[k][0] for k in s], yerr=[d[k][1] for k in s], marker="o", capsize=3,
                    label=ic)
    ax.set_xlabel("noise std σ [µT]")
    ax.set_ylabel("observer MAE |e| [mm]")
    style.title(ax, "circular trajectory, MAE vs noise (cf. Fig. 3(e))")
    style.legend(ax, where="right")
    ax.grid(True)
    return fig


@style.styled
def plot_section3_panels(result: Section3Result, figure_no: str):
    """The panel layout of the paper's Fig. ``figure_no`` ("3" or "4"), one panel per
    paper panel (a), (b), ...: Fig. 3(a)-(d) the roller's path and the observer's
    estimate in the plane; Fig. 4(a)-(h) the observer's position estimation error e_x, e_y
    against time, solid for the panel's first initial condition and dashed for its second
    (as in the paper). Each title gives our per-axis MAE beside the paper's. Fig. 3(e) is
    :func:`plot_noise`. None when no case of that figure has a trace.
    """
    panels: dict[str, list[dict]] = {}
    for r in result.rows:
        if (r["figure"].startswith(f"{figure_no}(") and r["figure"] != "3(e)"
                and r["id"] in result.traces):
            panels.setdefault(r["figure"], []).append(r)
    if not panels:
        return None
    ncols = 4 if figure_no == "4" else 2
    nrows = -(-len(panels) // ncols)
    fig = style.figure(1.0, (2.6 if figure_no == "4" else 3.6) * nrows + 1.0)
    axs = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax, (label, rows) in zip(axs, panels.items(), strict=False):
        parts = []
        for i, r in enumerate(rows):
            t, x, xh = result.traces[r["id"]]
            ls = "-" if i == 0 else "--"
            if figure_no == "3":
                ax.plot(x[:, 0] * 1e3, x[:, 1] * 1e3, color="k", lw=1.0, ls=ls,
                        label="roller" if i == 0 else None)
                ax.plot(xh[:, 0] * 1e3, xh[:, 1] * 1e3, color=COLOURS["observer"], lw=0.8,
                        ls=ls, label="observer estimate" if i == 0 else None)
                ax.set_aspect("equal", adjustable="datalim")
            else:
                e = (xh[:, :2] - x[:, :2]) * 1e3
                ax.plot(t, e[:, 0], color="tab:blue", lw=0.8, ls=ls,
                        label="e_x" if i == 0 else None)
                ax.plot(t, e[:, 1], color="tab:orange", lw=0.8, ls=ls,
                        label="e_y" if i == 0 else None)
            ours = r["ours"].get("observer", {}).get("aggregate", {}).get("mae_xy_mm", {})
            paper = (r["paper"] or {}).get("mae_xy_mm")
            mean = ours.get("mean") if isinstance(ours, dict) else None
            ic = f"from ({r['ic_mm'][0]:g}, {r['ic_mm'][1]:g})"
            parts.append(f"{ic}: ours ({mean[0]:.2f}, {mean[1]:.2f})" if mean else ic)
            if paper:
                parts[-1] += f", paper ({paper[0]:g}, {paper[1]:g})"
        r0 = rows[0]
        if figure_no == "3":
            ax.set(xlabel="p_x [mm]", ylabel="p_y [mm]")
        else:
            ax.set(xlabel="t [s]", ylabel="estimation error [mm]")
        ax.grid(True)
        style.title(ax, f"({label[2:-1]}) {r0['scenario']}, σ {r0['noise_T'] * 1e6:g} µT, "
                        f"Δ {r0['delta'] * 100:g} %; MAE (x, y) mm " + "; ".join(parts))
    for ax in axs[len(panels):]:
        ax.set_axis_off()
    handles, labels = axs[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels))
    what = ("path and observer estimate" if figure_no == "3" else
            "observer position estimation error (solid: first, dashed: second initial "
            "condition of the panel)")
    style.suptitle(fig, f"Fig. {figure_no} reproduction: {what}, first seed")
    return fig


def section3_figures(result: Section3Result) -> dict:
    """Every figure of a Section III run by file stem: ``fig3`` and ``fig4`` (the paper's
    panel layouts) and ``section3_noise`` (Fig. 3(e)); absent ones left out."""
    figs = {"fig3": plot_section3_panels(result, "3"), "fig4": plot_section3_panels(result, "4"),
            "section3_noise": plot_noise(list(result.rows))}
    return {k: v for k, v in figs.items() if v is not None}


# --------------------------------------------------------------------------- saving
def _text(path: Path, text: str) -> None:
    write_atomic(path, lambda p: Path(p).write_text(text, encoding="utf-8"))


def save(result, directory, *, figures: bool = True, fmt: str = "png",
         trace_rows: int | None = DEFAULT_MAX_ROWS) -> list[Path]:
    """Write a simulation result into the existing ``directory``.

    Parameters
    ----------
    result : SimulationResult, RegionOfAttraction or Section3Result
    directory : path
        An existing directory (e.g. the staging directory of :class:`workbench.io.OutputDir`).
    figures : bool
        Also write the PNG figures.
    fmt : {"png", "svg", "pdf"}
        svg or pdf also writes every figure as a vector file beside its PNG
        (a Section III run: ``fig3``, ``fig4``, the paper's panel layouts).
    trace_rows : int or None
        A SimulationResult's ``traces.parquet`` holds at most this many rows over all
        seeds: every sample up to it, else every k-th (:func:`workbench.traces.write_traces`;
        None: every sample). The figures use every sample either way.

    Returns
    -------
    list of Path
        The files written.
    """
    style.check_format(fmt, "fmt")
    d = Path(directory)
    out: list[Path] = []
    if isinstance(result, SimulationResult):
        out.append(write_json(d / "metrics.json", run_json(result)))
        traces = from_simulation(result)
        out.append(write_traces(traces, d / FILE, max_rows=trace_rows))
        if figures:
            title = run_title(result)
            for fig, name in ((plot_paths(result, title, traces), "paths"),
                              (plot_errors(result, title, traces), "errors")):
                out += style.save(fig, d, name, fmt)
    elif isinstance(result, RegionOfAttraction):
        out.append(write_json(d / "roa.json", roa_json(result)))
        if figures:
            out += style.save(plot_roa(result, roa_title(result)), d, "roa", fmt)
    elif isinstance(result, Section3Result):
        out.append(write_json(d / "section3.json", result.to_json()))
        _text(d / "section3.md", section3_markdown(result))
        out.append(d / "section3.md")
        for stem, fig in (section3_figures(result).items() if figures else ()):
            out += style.save(fig, d, stem, fmt)
    else:
        raise TypeError(f"save: a simulation result, not {type(result).__name__}")
    return out
