"""The trade-off figure and HTML section (:class:`workbench.tradeoff.Tradeoff`).

:func:`tradeoff_figure` draws (a) the certified noise bound and the simulated
steady-state error against the certified decay rate, (b) the simulated error against
the observer's own bandwidth with each gain's noise floor on the same run (a lower bound
of its expected steady state, :func:`workbench.estimators.noise_floors`) and the EKF's
point, the chosen design ringed; :func:`tradeoff_section` wraps it with a table for the
gains and design reports; :func:`save` writes ``tradeoff.json``. Lengths in mm at this
edge.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import ParameterError, received
from ..io import jsonable, write_atomic
from ..tradeoff import Tradeoff
from . import figure_html, html_table, paragraph, section, style

MM = 1e3
MARKERS = {"circle": "o", "square": "s", "sine": "^"}
FILE = "tradeoff.json"


def _colours(sigmas):
    return {s: c for s, c in zip(sigmas, ("tab:red", "tab:blue", "tab:green", "tab:purple",
                                          "tab:orange"), strict=False)}


@style.styled
def tradeoff_figure(t: Tradeoff):
    """Two panels, mm against 1/s on log axes (see the module docstring)."""
    fig = style.figure(1.0, 4.2)
    ax1, ax2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    col = _colours(t.options.sigmas_T)
    for s in t.options.sigmas_T:
        c, su = col[s], f"{s * 1e6:g} µT"
        pts = sorted((p for p in t.points if s in p["runs"]),
                     key=lambda p: p["designs"][s]["alpha"])
        a = [p["designs"][s]["alpha"] for p in pts]
        ax1.plot(a, [p["bound_m"][s] * MM for p in pts], "--", color=c,
                 label=f"certified bound (RMS), {su}")
        for sc in t.options.scenarios:
            mk = MARKERS.get(sc, "o")
            ax1.plot(a, [p["runs"][s][sc]["ss_mae_m"] * MM for p in pts], mk, color=c,
                     mfc="none", label=f"simulated, {sc}, {su}")
            lam = np.array([p["runs"][s][sc]["rate_per_s"] for p in pts])
            ax2.plot(lam, [p["runs"][s][sc]["ss_mae_m"] * MM for p in pts], mk, color=c,
                     mfc="none", label=f"observer, {sc}, {su}")
            ref = t.reference[s][sc]
            order = np.argsort(lam)
            floor = np.array([p["runs"][s][sc]["floor_m"] for p in pts]) * MM
            ax2.plot(lam[order], floor[order], ("-" if sc == "circle" else ":") + mk,
                     color=c, lw=1, ms=3,
                     label=f"noise floor of each gain (lower bound), {sc}, {su}")
            ax2.plot(ref["ekf"]["rate_per_s"], ref["ekf"]["ss_mae_m"] * MM, "x", color=c,
                     ms=8, mew=2, label=f"EKF, {sc}, {su}")
    ch = t.chosen
    if ch is not None and ch["runs"]:
        for s in ch["runs"]:
            for sc in t.options.scenarios:
                r = ch["runs"][s][sc]
                ax1.plot(ch["designs"][s]["alpha"], r["ss_mae_m"] * MM, "o", ms=13, mfc="none",
                         color="k")
                ax2.plot(r["rate_per_s"], r["ss_mae_m"] * MM, "o", ms=13, mfc="none",
                         color="k")
        ax1.plot([], [], "o", ms=13, mfc="none", color="k", label=f"chosen: {ch['label']}")
    for ax in (ax1, ax2):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.grid(True, which="both", lw=0.3)
        ax.set_ylabel("steady-state error [mm]")
    ax1.set_xlabel("certified decay rate α [1/s]")
    ax2.set_xlabel("observer bandwidth on the run (mean slowest rate) [1/s]")
    style.title(ax1, "(a) certified bound and simulated mean |e| vs certified α")
    style.title(ax2, "(b) simulated mean |e| vs bandwidth, each gain's noise floor, the EKF")
    style.legend(ax1, ncol=2)
    style.legend(ax2, ncol=2)
    return fig


def tradeoff_rows(t: Tradeoff) -> list[list]:
    rows = []
    for p in t.points:
        for s in t.options.sigmas_T:
            for sc in t.options.scenarios:
                r = p["runs"].get(s, {}).get(sc)
                ref = t.reference.get(s, {}).get(sc)
                d = p["designs"][s]
                rows.append([
                    p["label"] + (" ★" if p["chosen"] else ""), d["verdict"],
                    d["alpha"], f"{s * 1e6:g}", sc, p["bound_m"][s] * MM,
                    p["sensor_bound_m"][s] * MM,
                    None if r is None else r["ss_mae_m"] * MM,
                    None if r is None else r["rate_per_s"],
                    None if r is None else r["floor_m"] * MM,
                    None if r is None else r["ss_mae_m"] / r["floor_m"],
                    None if r is None or ref is None else r["ss_mae_m"] / ref["ekf"]["ss_mae_m"]])
    return rows


def tradeoff_section(t: Tradeoff, vector: str = "png") -> str:
    """The report section: the figure, one table row per design × σ × reference."""
    header = ["design", "verdict", "certified α (1/s)", "σ (µT)", "reference",
              "certified bound (mm RMS)", "of it sensor noise (mm RMS)",
              "simulated ss mean |e| (mm)",
              "observer bandwidth (1/s)", "noise floor of the gain (mm, lower bound)",
              "ratio to the noise floor (≥ 1 in expectation)", "ratio to the EKF"]
    o = t.options
    return section(
        "Trade-off: accuracy against certified rate",
        paragraph(f"Noise designs for the sensor noise alone at A = "
                  f"{', '.join(f'{a:g}' for a in o.alphas_per_s)} 1/s and with an unmodelled "
                  "velocity σ_v = "
                  f"{', '.join(f'{v * 1e3:g}' for v in o.velocity_stds_m_s) or 'none'} mm/s, "
                  f"each simulated on {', '.join(o.scenarios)} for {o.duration_s:g} s, "
                  f"{o.seeds} seeds, nominal plant, at σ = "
                  f"{', '.join(f'{s * 1e6:g}' for s in o.sigmas_T)} µT, each with the "
                  "design made for that σ; steady state = the mean |e| from "
                  f"{o.steady_from:.0%} of each run on (observer and EKF alike). Noise floor: "
                  "E|e| of the exact covariance of the gain's linearised sampled error from "
                  "the sensor noise over the same samples, a lower bound of the expected "
                  "steady state (its ratio scatters about 1 with the seeds' noise). "
                  f"Data: {FILE}; {t.seconds:.0f} s."),
        figure_html(tradeoff_figure(t), "trade-off",
                    links=[f"tradeoff.{vector}"] if vector != "png" else ()),
        html_table(tradeoff_rows(t), header))


def save(result: Tradeoff, directory, *, figures: bool = True, fmt: str = "png") -> list[Path]:
    """Write a :class:`~workbench.tradeoff.Tradeoff` into the existing ``directory`` (the
    gain directory of the design it was run beside).

    ``DIR/tradeoff.json`` (:meth:`~workbench.tradeoff.Tradeoff.to_json`); with ``figures``
    and ``fmt`` svg or pdf also ``DIR/tradeoff.<fmt>`` (:func:`tradeoff_figure`; the gains
    report embeds its PNG: :func:`workbench.report.gains.gain_report` with ``tradeoff``).

    Returns
    -------
    list of Path
        The files written.
    """
    style.check_format(fmt, "fmt")
    if not isinstance(result, Tradeoff):
        raise ParameterError(received("result", type(result).__name__, "a Tradeoff"))
    d = Path(directory)
    if not d.is_dir():
        raise ParameterError(received("tradeoff directory", str(d), "an existing directory"))
    written = []
    if figures and fmt != "png":
        fig = tradeoff_figure(result)
        written.append(write_atomic(d / f"tradeoff.{fmt}",
                                    lambda p: style.save_vector(fig, p, fmt)))
    text = json.dumps(jsonable(result.to_json()), indent=1)
    written.append(write_atomic(d / FILE,
                                lambda p: Path(p).write_text(text, encoding="utf-8")))
    return written
