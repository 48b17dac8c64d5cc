"""Figures and files of the observability stage: maps of O (17), Fig. 2, sensor selection.

:func:`save` writes a result of :func:`workbench.observability.run` (``observability.json``
and PNG maps), :func:`workbench.fig2.run` (``fig2.json``, ``fig2*.png``) or
:func:`workbench.sensors.run` (``selection.json``, ``selection.png``) into an existing
directory, e.g. the staging directory of :class:`workbench.io.OutputDir`. The ``plot_*``
functions draw the same figures for notebooks; axes are in mm where the state is in m.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure

from .. import io
from ..errors import ParameterError, received
from ..fig2 import ConditionCurve, Fig2Result
from ..observability import SCALING_TEXT, ObservabilityMap
from ..sensors import SensorSelection
from . import style

#: Quantities of an :class:`ObservabilityMap` that can be drawn, with their labels.
MAP_LABELS = {
    "condition_mean": "N_c, mean over inputs",
    "condition_worst": "N_c, worst over inputs",
    "sigma_min_mean": "sigma_min, mean over inputs",
    "sigma_min_worst": "sigma_min, worst over inputs",
}
#: Panels of the summary PNG of a map (``observability.png``, ``fig2_m*.png``).
MAP_PANELS = ("condition_mean", "condition_worst", "sigma_min_worst")
DPI = style.DPI


# --------------------------------------------------------------------------- maps
def _axis_labels(omap: ObservabilityMap) -> tuple[list[float], list[str]]:
    g = omap.grid
    to_mm = [1e3 if omap.state_units[a] == "m" else 1.0 for a in g.axes]
    shown = ["mm" if omap.state_units[a] == "m" else omap.state_units[a] for a in g.axes]
    return to_mm, [f"{omap.state_names[a]} [{u}]" for a, u in zip(g.axes, shown, strict=True)]


@style.styled
def plot_map(omap: ObservabilityMap, quantity: str = "condition_mean", ax=None, log=True,
             title: str | None = None, legend: bool = True):
    """Draw one map (axes in mm, sensors drawn, rank-deficient points marked).

    ``ax`` None opens a pyplot figure (notebooks); returns the axes.
    """
    if quantity not in MAP_LABELS:
        raise ParameterError(received("quantity", quantity, "one of " + ", ".join(MAP_LABELS)))
    if ax is None:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots(figsize=(5.2, 4.4), layout="constrained")
    data = np.asarray(getattr(omap, quantity), float)
    cond = quantity.startswith("condition")
    bad = omap.unobservable_any if cond else np.zeros_like(data, bool)
    masked = np.ma.masked_where(bad | ~np.isfinite(data), data)
    g = omap.grid
    to_mm, names = _axis_labels(omap)
    ext = [g.x_axis[0] * to_mm[0], g.x_axis[-1] * to_mm[0], g.y_axis[0] * to_mm[1],
           g.y_axis[-1] * to_mm[1]]
    kind = "condition" if cond else "sigma"
    norm = style.norm_for(masked.compressed(), kind) if log else None
    im = ax.imshow(masked, origin="lower", extent=ext, cmap=style.cmap(kind), norm=norm,
                   aspect="equal")
    unit = "[-]" if cond else f"[{omap.sigma_unit.split(' (')[0]}]"
    style.colorbar(im, ax, f"{MAP_LABELS[quantity]} {unit}")
    ps = omap.sensor_positions
    if ps.size:
        style.draw_sensors(ax, ps[:, :2] * 1e3, used=list(omap.sensors))
    if bad.any():
        ax.plot([], [], "s", color=style.BAD_COLOUR, label=f"rank deficient ({int(bad.sum())} pts)")
    rc = omap.range_check
    if rc is not None and rc.saturated.any() and 0 < rc.saturated.sum() < rc.saturated.size:
        # where some reading reaches the sensor range (those samples are masked)
        ax.contour(g.x_axis * to_mm[0], g.y_axis * to_mm[1], rc.saturated.astype(float),
                   levels=[0.5], colors="k", linewidths=0.9, linestyles="--")
        ax.plot([], [], "k--", lw=0.9, label=f"reading ≥ ±{rc.range_T * 1e3:g} mT "
                                             f"({rc.fraction * 100:.2g} %)")
    if legend:
        style.legend(ax, ncol=1 if len(ax.get_legend_handles_labels()[0]) > 1 else None)
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    note = " (rank deficient everywhere)" if omap.unobservable_all.all() else ""
    style.title(ax, (title or MAP_LABELS[quantity]) + note)
    return ax


@style.styled
def map_figure(omap: ObservabilityMap, quantities=MAP_PANELS) -> Figure:
    """A labelled figure with one panel per quantity and the input set in the caption."""
    n = len(quantities)
    fig = style.figure(min(1.0, 0.42 * n), 4.3 if n > 1 else 4.6)
    axes = fig.subplots(1, n)
    for ax, q in zip(np.atleast_1d(axes), quantities, strict=True):
        plot_map(omap, q, ax=ax)
    style.suptitle(fig, f"{omap.identity.get('model', '')}: observability matrix O (17), "
                        f"m = {omap.m} outputs, Lie order {omap.order}; "
                        f"{SCALING_TEXT[omap.scaling]}")
    style.caption(fig, "inputs: " + omap.inputs.description + fixed_states(omap))
    return fig


def fixed_states(omap: ObservabilityMap) -> str:
    """The states the map does not grid and their values ("; fixed: m_r = 0.07 A*m^2")."""
    g = omap.grid
    rest = [i for i in range(len(omap.state_names)) if i not in g.axes]
    if not rest:
        return ""
    vals = [f"{omap.state_names[i]} = {g.fixed[i] * 1e3:.4g} mm" if omap.state_units[i] == "m"
            else f"{omap.state_names[i]} = {g.fixed[i]:.4g} {omap.state_units[i]}"
            for i in rest]
    return "; fixed: " + ", ".join(vals)


def save_map_figure(omap: ObservabilityMap, path, quantities=MAP_PANELS) -> None:
    """Save :func:`map_figure` at ``path`` (format from the suffix)."""
    with matplotlib.rc_context(style.RC):
        map_figure(omap, quantities).savefig(path, dpi=DPI)


# --------------------------------------------------------------------------- Fig. 2
@style.styled
def plot_condition_curve(curve: ConditionCurve, ax, tag: str = "") -> None:
    """Fig. 2(e): mean N_c over the workspace against the number of measurements m."""
    ax.plot(curve.m, curve.condition_mean, "o", ms=4, color="k", label="mean N_c over workspace")
    if curve.fit["a"] is not None:
        mm = np.linspace(curve.m.min(), curve.m.max(), 200)
        ax.plot(mm, curve.trend(mm), "k-", lw=1,
                label=f"fit {curve.fit['a']:.3g} m^{curve.fit['b']:.3g}")
    ax.set_xlabel("number of field measurements m [-]")
    ax.set_ylabel("mean condition number N_c [-]")
    style.title(ax, f"{tag} N_c against m".strip())
    ax.grid(True)
    style.legend(ax, ncol=1)


@style.styled
def _draw_fig2(fig, res: Fig2Result, scaling: str | None) -> None:
    pm0 = next(iter(res.panels.values()))
    scaling = pm0.scaling if scaling is None else scaling
    n = len(res.panels)
    ncols = 3 if n + 1 > 3 else n + 1
    axes = fig.subplots(-(-(n + 1) // ncols), ncols, squeeze=False).ravel()
    for i, (ax, pm) in enumerate(zip(axes, res.panels.values(), strict=False)):
        plot_map(pm, "condition_mean", ax=ax, legend=False,
                 title=f"({'abcdefgh'[i]}) m = {pm.m}, sensors {list(pm.sensors)}")
    plot_condition_curve(res.curve, axes[n], f"({'abcdefgh'[n]})")
    for ax in axes[n + 1:]:
        ax.set_axis_off()
    style.suptitle(fig, f"Fig. 2 reproduction: N_c of O (17), Lie order {pm0.order}, "
                        f"{SCALING_TEXT[scaling]}; hollow squares: sensors, filled: used")
    style.caption(fig, "inputs: " + pm0.inputs.description)


def _fig2_size(res: Fig2Result) -> tuple[float, float]:
    n = len(res.panels) + 1
    rows = -(-n // 3) if n > 3 else 1
    return style.PAGE_WIDTH_IN * (1.0 if n >= 3 else 0.35 * n), 3.6 * rows + 0.8


def plot_fig2(res: Fig2Result, scaling: str | None = None):
    """Fig. 2 reproduced: the N_c maps of every panel and the N_c(m) curve, one pyplot figure.

    ``scaling`` (for the title) defaults to the panels' scaling.
    """
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=_fig2_size(res), layout="constrained")
    _draw_fig2(fig, res, scaling)
    return fig


# --------------------------------------------------------------------------- selection
@style.styled
def plot_selection(sel: SensorSelection, ax) -> None:
    """Worst-case sigma_min against the number of sensors k: greedy, best found, references."""
    k = np.arange(1, len(sel.order) + 1)
    ax.plot(k, sel.sigma_min_worst, "o-", ms=4, label="greedy")
    ax.plot(k, sel.best_sigma_min_worst, "x--", ms=5,
            label="best found (swaps; exhaustive where C(n, k) <= 2000)")
    ax.axhline(sel.full, color="k", lw=0.8, label="full array")
    ax.axhline(0.95 * sel.full, color="k", ls="--", lw=0.8, label="95 % of full")
    for label, c in sel.compare.items():
        ax.plot(len(c["sensors"]), c["sigma_min_worst"], "s", label=label)
    ax.set_xlabel("number of sensors k [-]")
    unit = sel.sigma_unit.split(" (")[0]
    ax.set_ylabel(f"worst-case sigma_min [{unit}] ({sel.scaling} scaling)")
    style.title(ax, f"sensor selection over {sel.grid_points} points x {sel.n_input_samples} "
                    f"inputs; k95 = {sel.k95}")
    ax.grid(True)
    style.legend(ax, where="right")


# --------------------------------------------------------------------------- saving
def save(result: ObservabilityMap | Fig2Result | SensorSelection, directory, *,
         figures: bool = True, fmt: str = "png") -> list[Path]:
    """Write ``result`` into the existing ``directory``; returns the paths written.

    - :class:`ObservabilityMap`: ``observability.json``; with ``figures``
      ``observability.png`` (N_c mean and worst, sigma_min worst) and one
      ``map_<quantity>.png`` per quantity of :data:`MAP_LABELS`.
    - :class:`Fig2Result`: ``fig2.json``; with ``figures`` ``fig2.png`` (every panel and
      the curve), ``fig2_curve.png`` and ``fig2_m<M>.png`` per panel.
    - :class:`SensorSelection`: ``selection.json``; with ``figures`` ``selection.png``.

    ``fmt`` svg or pdf also writes every figure as a vector file beside its PNG
    (:func:`workbench.report.style.save`). JSON goes through :func:`workbench.io.write_json`
    (NaN and inf as null).
    """
    style.check_format(fmt, "fmt")
    d = Path(directory)
    if not d.is_dir():
        raise ParameterError(received("directory", str(directory), "an existing directory"))
    if isinstance(result, ObservabilityMap):
        return _save_map(result, d, figures, fmt)
    if isinstance(result, Fig2Result):
        return _save_fig2(result, d, figures, fmt)
    if isinstance(result, SensorSelection):
        return _save_selection(result, d, figures, fmt)
    raise ParameterError(received("result", type(result).__name__,
                                  "an ObservabilityMap, Fig2Result or SensorSelection"))


def _save_map(omap: ObservabilityMap, d: Path, figures: bool, fmt: str) -> list[Path]:
    written = [io.write_json(d / "observability.json", omap.to_json())]
    if figures:
        written += style.save(map_figure(omap), d, "observability", fmt)
        for q in MAP_LABELS:
            written += style.save(map_figure(omap, (q,)), d, f"map_{q}", fmt)
    return written


def _save_fig2(res: Fig2Result, d: Path, figures: bool, fmt: str) -> list[Path]:
    written = [io.write_json(d / "fig2.json", res.to_json())]
    if figures:
        fig = style.figure(*_fig2_panel_size(res))
        _draw_fig2(fig, res, None)
        written += style.save(fig, d, "fig2", fmt)
        fig = style.figure(0.5, 3.8)
        plot_condition_curve(res.curve, fig.subplots(), "(e)")
        written += style.save(fig, d, "fig2_curve", fmt)
        for pm in res.panels.values():
            written += style.save(map_figure(pm), d, f"fig2_m{pm.m}", fmt)
    return written


def _fig2_panel_size(res: Fig2Result) -> tuple[float, float]:
    w, h = _fig2_size(res)
    return w / style.PAGE_WIDTH_IN, h


def _save_selection(sel: SensorSelection, d: Path, figures: bool, fmt: str) -> list[Path]:
    written = [io.write_json(d / "selection.json", sel.to_json())]
    if figures:
        fig = style.figure(0.85, 4.0)
        plot_selection(sel, fig.subplots())
        written += style.save(fig, d, "selection", fmt)
    return written
