"""Figures and tables of a :class:`~workbench.certificate.Certificate` (mm at this edge).

:func:`rate_figure` (the local certified decay-rate map and the predicted time to the
threshold over the workspace), :func:`region_figure` (the certified region of attraction in
the error plane with the runs started on its boundary), :func:`draw_region` (its outline
on any error-plane axes, e.g. over the simulated region of attraction of
:func:`workbench.report.simulation.plot_roa`), :func:`certificate_section` (the HTML
section of the gains report) and :func:`save` (its entry in ``gains.json`` and its vector
figures). The report hooks in :mod:`workbench.report.gains` and
:mod:`workbench.report.design` call these.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from . import Missing, kv_table, paragraph, section, style

MM = 1e3


def _edge(units) -> tuple[float, str]:
    return (MM, "mm") if all(u == "m" for u in units) else (1.0, "/".join(dict.fromkeys(units)))


def ellipse(P, level: float, scale: float = MM, n: int = 120) -> np.ndarray:
    """Boundary of {e : eᵀPe ≤ level} in the plane of the first two states, (n, 2), in
    state units times ``scale`` (mm for positions in m)."""
    w, V = np.linalg.eigh(np.asarray(P, float)[:2, :2])
    t = np.linspace(0, 2 * np.pi, n)
    circ = np.stack([np.cos(t), np.sin(t)], axis=1)
    return (circ / np.sqrt(w)[None]) @ V.T * math.sqrt(max(level, 0.0)) * scale


def draw_region(ax, P, level: float, label: str | None = "certified region",
                scale: float = MM, **kw) -> None:
    """The outline of the certified level set on error-plane axes in mm (``P`` SI 1/m²;
    ``scale`` 1 for states that are not lengths)."""
    if not level > 0:
        return
    pts = ellipse(P, level, scale)
    ax.plot(pts[:, 0], pts[:, 1], **{"color": "w", "lw": 1.6, "ls": "--", **kw}, label=label)


def draw_region_json(ax, region: dict | None) -> None:
    """:func:`draw_region` from the ``region`` entry of a certificate's JSON (gains.json)."""
    if region and region.get("level") and region.get("P") is not None:
        rmin, rmax = region["radius_min_mm"], region["radius_max_mm"]
        draw_region(ax, np.asarray(region["P"], float), float(region["level"]),
                    f"certified region (dV/dt ≤ −{region['margin_per_s']:.3g} V): "
                    f"{rmin:.3g}–{rmax:.3g} mm")


def _start(cert, k):
    return cert.start_m[0] * k, cert.start_m[1] * k


def _extent(axes) -> list[float]:
    """imshow extent with every grid point at a pixel centre."""
    out = []
    for a in axes:
        h = (a[1] - a[0]) / 2 if len(a) > 1 else 0.5
        out += [a[0] - h, a[-1] + h]
    return out


def _sim_text(cert) -> str:
    return ("not simulated" if cert.simulated_s is None else
            "simulated: did not converge" if not np.isfinite(cert.simulated_s) else
            f"simulated {cert.simulated_s:.3g} s")


@style.styled
def plot_local_rate(cert, design, ax, which: str = "rate", title: str = "") -> None:
    """One panel over the workspace (mm): ``which`` "rate" the local certified rate α_loc
    (phase mean where the model has a phase, else the worst), 1/s; "time" the predicted
    time to the threshold from the start error, s. The start is marked."""
    r = cert.rates
    k, unit = _edge(design.state_units)
    axes = [a * k for a in r["axes"]]
    if which == "rate":
        data = r["phase_mean"] if r["phase_mean"] is not None else r["worst"]
        kind, lab = "rate", "local certified rate α_loc [1/s]"
    else:
        data = cert.time_map_s
        kind, lab = "time", f"predicted time to {cert.options.threshold_m * k:g} {unit} [s]"
    im = ax.imshow(np.ma.masked_invalid(np.asarray(data, float).T), origin="lower",
                   extent=_extent(axes), cmap=style.cmap(kind), aspect="equal")
    style.colorbar(im, ax, lab)
    x, y = _start(cert, k)
    ax.plot(x, y, "o", mfc="none", mec="tab:red", ms=9, mew=2,
            label=f"start ({x:.3g}, {y:.3g}) {unit}: predicted {cert.predicted_s:.3g} s, "
                  f"{_sim_text(cert)}")
    ax.set_xlabel(f"{design.state_names[0]} [{unit}]")
    ax.set_ylabel(f"{design.state_names[1]} [{unit}]")
    style.title(ax, title)


@style.styled
def rate_figure(cert, design) -> Figure | None:
    """(a) local certified decay rate per position (phase mean where the model has a phase,
    else the worst), 1/s; (b) the predicted time to the threshold from the start error, s.
    None for a state that is not 2-D."""
    if len(cert.rates["axes"]) != 2:
        return None
    k, unit = _edge(design.state_units)
    which = ("phase mean of the worst" if cert.rates["phase_mean"] is not None else "worst")
    fig = style.figure(1.0, 4.8)
    axs = fig.subplots(1, 2)
    plot_local_rate(cert, design, axs[0], "rate",
                    f"(a) local certified rate ({which} over r and vertices)")
    x, y = _start(cert, k)
    plot_local_rate(cert, design, axs[1], "time",
                    f"(b) predicted time from ‖e(0)‖ = {cert.initial_error_m * k:.3g} {unit}; "
                    f"from the start ({x:.3g}, {y:.3g}) {unit} ({cert.options.scenario}): "
                    f"{cert.predicted_s:.3g} s, "
                    f"{_sim_text(cert)}")
    style.suptitle(fig, f"what the certificate predicts (certified worst case α = "
                        f"{design.alpha:.3g} 1/s everywhere)")
    return fig


@style.styled
def region_figure(cert, design) -> Figure | None:
    """The certified region of attraction in the error plane (mm): its outline, the sample
    that bounds it, and the runs started on its boundary (converged: filled)."""
    reg = cert.region
    if reg.P.shape[0] < 2:
        return None
    k, unit = _edge(design.state_units)
    fig = style.figure(0.6, 5.2)
    ax = fig.add_subplot(1, 1, 1)
    draw_region(ax, reg.P, reg.level, f"V ≤ c: radius {reg.radius_min_m * k:.3g}–"
                                      f"{reg.radius_max_m * k:.3g} {unit}", k,
                color="tab:blue", ls="-")
    w = np.linalg.eigvalsh(reg.P)
    big = ellipse(reg.P, reg.sampled_max_m ** 2 * w[-1], k)
    ax.plot(big[:, 0], big[:, 1], color="0.6", lw=0.8, ls=":",
            label=f"largest shell sampled ({reg.sampled_max_m * k:.3g} {unit})")
    if reg.first_failure is not None:
        e = np.asarray(reg.first_failure["error_m"]) * k
        ax.plot(e[0], e[1], "x", color="tab:red", ms=8, mew=2,
                label=f"first failure: (dV/dt)/V = "
                      f"{reg.first_failure['vdot_over_v_per_s']:.3g} 1/s")
    if len(cert.boundary_errors_m):
        e = cert.boundary_errors_m * k
        ok = cert.boundary_converged
        ax.plot(e[ok, 0], e[ok, 1], "o", color="tab:green", ms=6,
                label=f"runs from the boundary: {int(ok.sum())} of {len(ok)} converge")
        if (~ok).any():
            ax.plot(e[~ok, 0], e[~ok, 1], "o", mfc="none", mec="tab:red", ms=6,
                    label="did not converge")
    ax.set_aspect("equal")
    ax.set_xlabel(f"error e_1 ({design.state_names[0]}) [{unit}]")
    ax.set_ylabel(f"error e_2 ({design.state_names[1]}) [{unit}]")
    ax.grid(True, lw=0.4)
    cond = ("V(e + T_s ė) ≤ (1 − m T_s) V(e)" if reg.sensing_period_s else "dV/dt ≤ −m V")
    style.title(ax, (f"certified region of attraction: {cond}, m = {reg.margin_per_s:.3g} 1/s, "
                     if reg.level > 0 else
                     f"no certified region: {cond} (m = {reg.margin_per_s:.3g} 1/s) fails "
                     "already at the smallest shell, ") + f"{reg.n_samples} samples")
    style.legend(ax, ncol=1)
    return fig


def figures(cert, design) -> dict[str, Figure]:
    """The certificate's figures by file stem (``certificate_rates``, ``certificate_region``)."""
    out = {}
    for stem, fn in (("certificate_rates", rate_figure), ("certificate_region", region_figure)):
        fig = fn(cert, design)
        if fig is not None:
            out[stem] = fig
    return out


_figures = figures  # :func:`save`'s flag ``figures`` shadows the function there


def summary_rows(cert, design) -> list[tuple[str, object]]:
    """Key/value rows (mm at the edge) for the gains and the design report."""
    k, unit = _edge(design.state_units)
    o, reg = cert.options, cert.region
    sim = (Missing(cert.note or "not simulated") if cert.simulated_s is None else
           Missing(f"did not converge within {o.duration_s:g} s")
           if not np.isfinite(cert.simulated_s) else cert.simulated_s)
    ratio = cert.prediction_ratio
    x, y = _start(cert, k)
    ff = reg.first_failure
    return [
        ("start; initial error ‖x̂(0) − x(0)‖", f"({x:.3g}, {y:.3g}) {unit}; "
                                                 f"{cert.initial_error_m * k:.3g} {unit}"),
        ("local certified rate at the start, worst / phase mean [1/s]",
         f"{_rate_at(cert, 'worst'):.3g} / " + (f"{_rate_at(cert, 'phase_mean'):.3g}"
                                                if cert.rates["phase_mean"] is not None
                                                else "no phase coordinate")),
        (f"predicted time to {o.threshold_m * k:g} {unit} (phase mean) [s]", cert.predicted_s),
        ("predicted with the worst local rate [s]", cert.predicted_worst_s),
        (f"simulated convergence time ({o.scenario}, {o.duration_s:g} s, observer, "
         f"{o.window_s:g} s window) [s]", sim),
        ("predicted / simulated [-]", Missing("no simulated time") if ratio is None else ratio),
        (f"certified region V = eᵀPe ≤ c, radius worst / best direction [{unit}]",
         f"{reg.radius_min_m * k:.4g} / {reg.radius_max_m * k:.4g}"
         + (" (the largest shell sampled: the region may be larger)"
            if reg.limited_by_sampling else "")),
        ("region condition",
         (f"V(e + T_s ė) ≤ (1 − {reg.margin_per_s:.4g} T_s) V(e), T_s = "
          f"{reg.sensing_period_s * 1e3:.3g} ms (the sampled observer)"
          if reg.sensing_period_s else f"V̇ ≤ −{reg.margin_per_s:.4g} V (1/s)")
         + f", nonlinear f and h, gain at the {reg.schedule}"),
        ("samples (scenarios × directions × shells)",
         f"{reg.n_samples} ({reg.n_scenarios} scenarios × {reg.n_directions} directions, "
         f"{len(reg.shells_m)} shells up to {reg.sampled_max_m * k:.3g} {unit})"),
        ("the sample that bounds the region",
         "none failed" if ff is None else
         f"x = ({', '.join(f'{v * k:.3g}' for v in ff['x_m'])}) {unit}, r = "
         f"({', '.join(f'{v:.3g}' for v in ff['r'])}), {ff['vertex']}, e = "
         f"({', '.join(f'{v * k:.3g}' for v in ff['error_m'])}) {unit}: V̇/V = "
         f"{ff['vdot_over_v_per_s']:.3g} 1/s"),
        ("runs started on the region's boundary",
         Missing("not simulated") if not len(cert.boundary_converged) else
         f"{int(cert.boundary_converged.sum())} of {len(cert.boundary_converged)} converge; "
         f"max V(e(t))/c = {cert.boundary_max_level.max():.3g}; final ‖e‖ ≤ "
         f"{cert.boundary_final_error_m.max() * k:.3g} {unit}"),
        ("time (rate map, region, simulation) [s]",
         ", ".join(f"{cert.timings.get(n, float('nan')):.2g}"
                   for n in ("rate_map", "region", "simulation"))),
    ]


def _rate_at(cert, key: str) -> float:
    """The map's value at the grid position nearest the start."""
    r = cert.rates
    axes = r["axes"]
    idx = tuple(int(np.argmin(np.abs(a - v))) for a, v in zip(axes, cert.start_m, strict=False))
    return float(np.asarray(r[key])[idx])


def certificate_section(cert, design, vector: str = "png") -> str:
    """The HTML section of the gains report."""
    from . import figure_html

    figs = figures(cert, design)
    return section(
        "What the certificate predicts: local rate, convergence time, region of attraction",
        paragraph("With the common P every scenario k satisfies V̇ ≤ −2 α_k V, so near a "
                  "position the local rate α_k (worst over the scenario coordinates and the "
                  "parameter vertices within one design-grid step), averaged over the "
                  "actuator phase where the model has one, predicts the time to the threshold: "
                  "t = ln(sqrt(κ(P)) ‖e(0)‖ / threshold) / α_loc. The certified region of "
                  "attraction is the largest level set of V on which the nonlinear error "
                  "dynamics (true f and h, the gain scheduled as the observer runs it) satisfy "
                  "V̇ ≤ −m V at every sample (docs/gains.md)."),
        kv_table(summary_rows(cert, design)),
        *(figure_html(fig, stem.replace("_", " "),
                      links=[f"{stem}.{vector}"] if vector != "png" else ())
          for stem, fig in figs.items()))


def save(result, directory, *, figures: bool = True, fmt: str = "png") -> list[Path]:
    """Write a :class:`~workbench.certificate.Certificate` into the gain directory
    ``directory`` (where :func:`workbench.report.gains.save` wrote its design).

    ``DIR/gains.json`` gets the entry ``certificate``
    (:meth:`~workbench.certificate.Certificate.to_json`, after the design's own entries);
    with ``figures`` and ``fmt`` svg or pdf every figure of :func:`figures` is also
    written as ``DIR/<stem>.<fmt>`` (the gains report embeds the PNGs:
    :func:`workbench.report.gains.gain_report` with ``certificate``).

    Parameters
    ----------
    result : Certificate
        With its ``design`` (:func:`workbench.certificate.run` sets it).
    directory : path
        An existing gain directory (``gains.json`` there).
    figures : bool
        Write the vector figure files (``fmt`` svg or pdf).
    fmt : {"png", "svg", "pdf"}

    Returns
    -------
    list of Path
        The files written, ``gains.json`` last.
    """
    from ..certificate import Certificate
    from ..errors import ParameterError, received
    from ..io import GAIN_JSON, write_atomic, write_json

    style.check_format(fmt, "fmt")
    if not isinstance(result, Certificate):
        raise ParameterError(received("result", type(result).__name__, "a Certificate"))
    d = Path(directory)
    data_file = d / GAIN_JSON
    if not data_file.is_file():
        raise ParameterError(received("certificate directory", str(d),
                                      f"a gain directory with {GAIN_JSON} "
                                      "(workbench.report.gains.save first)"))
    written = []
    if figures and fmt != "png":
        for stem, fig in _figures(result, result.design).items():
            written.append(write_atomic(d / f"{stem}.{fmt}",
                                        lambda p, fig=fig: style.save_vector(fig, p, fmt)))
    data = json.loads(data_file.read_text(encoding="utf-8"))
    data["certificate"] = result.to_json()
    written.append(write_json(data_file, data))
    return written
