"""Figures, table and files of the control stage (:mod:`workbench.control`).

:func:`save` writes a :class:`~workbench.control.ControlResult` into an existing directory
(the CLI's staging directory): ``metrics.json`` (config, problems, per estimator and seed
the true roller's distance from the path, waypoint reach times, the in-loop estimation
error and the commands, and the open loop beside them), ``paths.png`` (path, truth and
estimate of each estimator in the loop, mm) and ``report.html`` (the figure and the
table); ``fmt`` svg|pdf adds a vector file beside the PNG.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..control import ControlResult
from ..io import write_atomic, write_json
from . import esc, figure_html, html_page, html_table, paragraph, section, style

COLOURS = style.ESTIMATOR_COLOURS


def title(result: ControlResult) -> str:
    """Model, target, start, noise, modelling error and gain of a study."""
    c = result.config
    ic = c["x0_mm"]
    return (f"{c['model']['model']}, closed loop on {c['target']}, start ({ic[0]:g}, "
            f"{ic[1]:g}) mm, noise {c['noise_std_T'] * 1e6:g} uT, delta "
            f"{c['delta'] * 100:g} %, gain {c['gain']['kind']}")


@style.styled
def plot_paths(result: ControlResult):
    """Target path (and waypoints), the true path and the estimate of each estimator in
    the loop (first seed), and the open-loop true path, in mm."""
    names = list(result.runs)
    fig = style.figure(1.0, 3.2 + 2.4 * math.ceil(len(names) / 2))
    axes = fig.subplots(math.ceil(len(names) / 2), min(len(names), 2), squeeze=False).ravel()
    for ax in axes[len(names):]:
        ax.set_visible(False)
    path = result.guidance.path * 1e3
    for ax, name in zip(axes, names, strict=False):
        r = result.runs[name][0]
        ax.plot(path[:, 0], path[:, 1], "--", color="0.35", lw=1, zorder=4, label="target path")
        if result.waypoints is not None:
            w = result.waypoints * 1e3
            ax.plot(w[:, 0], w[:, 1], "s", mfc="none", color="0.3", ms=7, label="waypoints")
        if result.open_loop is not None:
            x = result.open_loop.plant.x * 1e3
            ax.plot(x[:, 0], x[:, 1], "-", color="0.75", lw=1, label="open loop, true")
        ax.plot(r.x[:, 0] * 1e3, r.x[:, 1] * 1e3, "k-", lw=1.3, label="closed loop, true")
        ax.plot(r.xhat[:, 0] * 1e3, r.xhat[:, 1] * 1e3, ":", color=COLOURS.get(name), lw=1.2,
                label=f"{name} estimate")
        ax.plot(*r.x[0, :2] * 1e3, "ko", ms=4)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
        style.title(ax, f"{name} in the loop (seed {r.seed})")
        ax.legend(loc="best", fontsize="small")
    style.suptitle(fig, title(result))
    return fig


def _fmt(v, nd: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{nd}g}"


def table_rows(result: ControlResult) -> tuple[list[str], list[list[str]]]:
    """The comparison table: one row per estimator in the loop (first seed) and the open
    loop; lengths in mm, times in s."""
    m = result.metrics
    wps = result.waypoints is not None
    header = ["run", "mean dist. [mm]", "p95 [mm]", "max [mm]", "final [mm]",
              "est. MAE [mm]", "est. ss MAE [mm]", "rate [Hz]"]
    if wps:
        header.append("waypoints reached at [s]")
    rows = []
    for name, per in m["closed_loop"].items():
        r = per[0]
        d = r["path_distance_mm"]
        rate = r["command"].get("rate_rad_s")
        row = [f"{name} in the loop", _fmt(d["mean"]), _fmt(d["p95"]), _fmt(d["max"]),
               _fmt(r.get("final_error_mm", r["final_path_distance_mm"])),
               _fmt(r["estimation"]["mae_mm"]), _fmt(r["estimation"]["ss_mae_mm"]),
               "-" if rate is None else
               f"{rate['min'] / (2 * np.pi):.3g}-{rate['max'] / (2 * np.pi):.3g}"]
        if wps:
            row.append(", ".join(_fmt(w["reached_s"]) for w in r["waypoints"]))
        rows.append(row)
    o = m.get("open_loop")
    if o is not None:
        d = o["path_distance_mm"]
        row = ["open loop (feed-forward)", _fmt(d["mean"]), _fmt(d["p95"]), _fmt(d["max"]),
               _fmt(o.get("final_error_mm", o["final_path_distance_mm"])),
               ", ".join(f"{k} {_fmt(v[0])}" for k, v in o["estimation_mae_mm"].items()),
               "-", f"{result.config['frequency_hz']:g}"]
        if wps:
            row.append(", ".join(_fmt(w["reached_s"]) for w in o["waypoints"]))
        rows.append(row)
    return header, rows


def save(result: ControlResult, directory, *, figures: bool = True,
         fmt: str = "png") -> list[Path]:
    """Write ``metrics.json``, ``paths.png`` and ``report.html`` into ``directory``."""
    d = Path(directory)
    written = [write_json(d / "metrics.json", result.to_json())]
    body = []
    header, rows = table_rows(result)
    c = result.config
    env = c["envelope"]
    body.append(section(
        "Closed loop on the estimate",
        paragraph(esc(
            f"Line-of-sight guidance on the estimate (look-ahead {c['lookahead_mm']:g} mm, "
            f"latency {c['latency_samples']} sensing period(s)), {c['duration_s']:g} s at "
            f"{c['sensing_rate_hz']:g} Hz sensing / {c['actuation_rate_hz']:g} Hz actuation; "
            f"commanded rate inside "
            + (", ".join(f"{k} <= {v:g}" for k, v in env.items()) if env else "no envelope")
            + f" ({c['envelope_source']}). Distances: the true roller from the target path.")),
        html_table(rows, header)))
    problems = result.problems
    body.append(section("Verdict", paragraph(esc("ok: every waypoint reached, every command "
                                                 "inside the range and the envelope")
                                             if not problems else "; ".join(problems))))
    if figures:
        fig = plot_paths(result)
        written += style.save(fig, d, "paths", fmt)
        body.insert(1, section("Paths", figure_html(
            fig, "paths", "Target path, true path and estimate of each estimator in the "
            "loop, and the open-loop true path (mm).")))
    html = html_page("workbench control", body, subtitle=esc(title(result)))
    written.append(write_atomic(d / "report.html",
                                lambda p: Path(p).write_text(html, encoding="utf-8")))
    return written
