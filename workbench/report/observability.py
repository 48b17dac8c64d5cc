"""Figures and files of the observability stage: maps of O (17), Fig. 2, sensor selection.

:func:`save` writes a result of :func:`workbench.observability.run` (``observability.json``
and PNG maps), :func:`workbench.observability.run_fig2` (``fig2.json``, ``fig2*.png``) or
:func:`workbench.sensors.run` (``selection.json``, ``selection.png``) into an existing
directory, e.g. the staging directory of :class:`workbench.io.OutputDir`. The ``plot_*``
functions draw the same figures for notebooks; axes are in mm where the state is in m.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import matplotlib.colors as mcolors
import numpy as np
from matplotlib.figure import Figure

from .. import io
from ..errors import ParameterError, received
from ..observability import SCALING_TEXT, ConditionCurve, Fig2Result, ObservabilityMap
from ..sensors import SensorSelection

#: Quantities of an :class:`ObservabilityMap` that can be drawn, with their labels.
MAP_LABELS = {
    "condition_mean": "N_c, mean over inputs",
    "condition_worst": "N_c, worst over inputs",
    "sigma_min_mean": "sigma_min, mean over inputs",
    "sigma_min_worst": "sigma_min, worst over inputs",
}
#: Panels of the summary PNG of a map (``observability.png``, ``fig2_m*.png``).
MAP_PANELS = ("condition_mean", "condition_worst", "sigma_min_worst")
DPI = 130


# --------------------------------------------------------------------------- maps
def plot_map(omap: ObservabilityMap, quantity: str = "condition_mean", ax=None, log=True,
             title: str | None = None):
    """Draw one map (axes in mm, sensors drawn, rank-deficient points marked).

    ``ax`` None opens a pyplot figure (notebooks); returns the axes.
    """
    if quantity not in MAP_LABELS:
        raise ParameterError(received("quantity", quantity, "one of " + ", ".join(MAP_LABELS)))
    if ax is None:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots(figsize=(5.2, 4.4))
    data = np.asarray(getattr(omap, quantity), float)
    bad = omap.unobservable_any if quantity.startswith("condition") else np.zeros_like(data, bool)
    masked = np.ma.masked_where(bad | ~np.isfinite(data), data)
    g = omap.grid
    to_mm = [1e3 if omap.state_units[a] == "m" else 1.0 for a in g.axes]
    ext = [g.x_axis[0] * to_mm[0], g.x_axis[-1] * to_mm[0], g.y_axis[0] * to_mm[1],
           g.y_axis[-1] * to_mm[1]]
    vals = masked.compressed()
    norm = None
    if log and vals.size and vals.min() > 0 and vals.max() > 10 * vals.min():
        norm = mcolors.LogNorm(vals.min(), vals.max())
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.6")
    im = ax.imshow(masked, origin="lower", extent=ext, cmap=cmap, norm=norm, aspect="equal",
                   interpolation="nearest")
    unit = "" if quantity.startswith("condition") else f" [{omap.sigma_unit}]"
    cb = ax.figure.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    cb.set_label(f"{MAP_LABELS[quantity]}{unit}\n{omap.scaling} scaling", fontsize=7)
    ps = omap.sensor_positions
    if ps.size:
        used = list(omap.sensors)
        ax.scatter(ps[:, 0] * 1e3, ps[:, 1] * 1e3, marker="s", s=18, facecolors="none",
                   edgecolors="0.3", linewidths=0.6, label="sensors")
        if used:
            ax.scatter(ps[used, 0] * 1e3, ps[used, 1] * 1e3, marker="s", s=26, c="k",
                       label="sensors used")
        for i, (px, py) in enumerate(ps[:, :2] * 1e3):
            ax.annotate(str(i), (px, py), fontsize=5, xytext=(2, 2), textcoords="offset points")
    if bad.any():
        ax.plot([], [], "s", color="0.6", label=f"rank deficient ({int(bad.sum())} pts)")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=3, fontsize=6, frameon=False)
    shown = ["mm" if omap.state_units[a] == "m" else omap.state_units[a] for a in g.axes]
    names = [f"{omap.state_names[a]} [{u}]" for a, u in zip(g.axes, shown, strict=True)]
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    note = " (rank deficient everywhere)" if omap.unobservable_all.all() else ""
    ax.set_title((title or f"m = {omap.m}, Lie order {omap.order}") + note, fontsize=9)
    return ax


def map_figure(omap: ObservabilityMap, quantities=MAP_PANELS) -> Figure:
    """A labelled figure with one panel per quantity and the input set in the caption."""
    fig = Figure(figsize=(5.0 * len(quantities), 4.6))
    axes = fig.subplots(1, len(quantities))
    for ax, q in zip(np.atleast_1d(axes), quantities, strict=True):
        plot_map(omap, q, ax=ax)
    fig.suptitle(f"{omap.identity.get('model', '')}: observability (17), m = {omap.m} outputs, "
                 f"Lie order {omap.order}, {SCALING_TEXT[omap.scaling]}", fontsize=9)
    fig.text(0.01, 0.01, "inputs: " + omap.inputs.description, fontsize=6, wrap=True)
    fig.tight_layout(rect=(0, 0.05, 1, 0.95))
    return fig


def save_map_figure(omap: ObservabilityMap, path, quantities=MAP_PANELS) -> None:
    """Save :func:`map_figure` as a PNG at ``path``."""
    map_figure(omap, quantities).savefig(path, dpi=DPI)


# --------------------------------------------------------------------------- Fig. 2
def plot_condition_curve(curve: ConditionCurve, ax, tag: str = "") -> None:
    """Fig. 2(e): mean N_c over the workspace against the number of measurements m."""
    ax.plot(curve.m, curve.condition_mean, "o", ms=4, label="mean N_c over workspace")
    if curve.fit["a"] is not None:
        mm = np.linspace(curve.m.min(), curve.m.max(), 200)
        ax.plot(mm, curve.trend(mm), "k-", lw=1,
                label=f"fit {curve.fit['a']:.3g} m^{curve.fit['b']:.3g}")
    ax.set_xlabel("number of field measurements m")
    ax.set_ylabel("mean condition number N_c")
    ax.set_title(f"{tag} N_c against m".strip(), fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)


def _draw_fig2(fig, res: Fig2Result, scaling: str | None) -> None:
    pm0 = next(iter(res.panels.values()))
    scaling = pm0.scaling if scaling is None else scaling
    n = len(res.panels)
    axes = fig.subplots(1, n + 1)
    for i, (ax, pm) in enumerate(zip(axes, res.panels.values(), strict=False)):
        plot_map(pm, "condition_mean", ax=ax,
                 title=f"({'abcdefgh'[i]}) m = {pm.m}, sensors {list(pm.sensors)}")
    plot_condition_curve(res.curve, axes[-1], f"({'abcdefgh'[n]})")
    fig.suptitle(f"Fig. 2 reproduction: N_c of O (17), Lie order {pm0.order}, "
                 f"{SCALING_TEXT[scaling]}", fontsize=9)
    fig.text(0.01, 0.01, "inputs: " + pm0.inputs.description, fontsize=6)
    fig.tight_layout(rect=(0, 0.04, 1, 0.95))


def _fig2_size(res: Fig2Result) -> tuple[float, float]:
    return 4.4 * (len(res.panels) + 1), 4.2


def plot_fig2(res: Fig2Result, scaling: str | None = None):
    """Fig. 2 reproduced: the N_c maps of every panel and the N_c(m) curve, one pyplot figure.

    ``scaling`` (for the title) defaults to the panels' scaling.
    """
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=_fig2_size(res))
    _draw_fig2(fig, res, scaling)
    return fig


# --------------------------------------------------------------------------- selection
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
    ax.set_xlabel("number of sensors k")
    unit = sel.sigma_unit.split(" (")[0]
    ax.set_ylabel(f"worst-case sigma_min [{unit}]\n({sel.scaling} scaling)", fontsize=8)
    ax.set_title(f"sensor selection over {sel.grid_points} points x {sel.n_input_samples} "
                 f"inputs; k95 = {sel.k95}", fontsize=9)
    ax.legend(fontsize=6)
    ax.grid(alpha=0.3)


# --------------------------------------------------------------------------- saving
def save(result: ObservabilityMap | Fig2Result | SensorSelection, directory, *,
         figures: bool = True) -> list[Path]:
    """Write ``result`` into the existing ``directory``; returns the paths written.

    - :class:`ObservabilityMap`: ``observability.json``; with ``figures``
      ``observability.png`` (N_c mean and worst, sigma_min worst) and one
      ``map_<quantity>.png`` per quantity of :data:`MAP_LABELS`.
    - :class:`Fig2Result`: ``fig2.json``; with ``figures`` ``fig2.png`` (every panel and
      the curve), ``fig2_curve.png`` and ``fig2_m<M>.png`` per panel.
    - :class:`SensorSelection`: ``selection.json``; with ``figures`` ``selection.png``.

    JSON goes through :func:`workbench.io.write_json` (NaN and inf as null).
    """
    d = Path(directory)
    if not d.is_dir():
        raise ParameterError(received("directory", str(directory), "an existing directory"))
    if isinstance(result, ObservabilityMap):
        return _save_map(result, d, figures)
    if isinstance(result, Fig2Result):
        return _save_fig2(result, d, figures)
    if isinstance(result, SensorSelection):
        return _save_selection(result, d, figures)
    raise ParameterError(received("result", type(result).__name__,
                                  "an ObservabilityMap, Fig2Result or SensorSelection"))


def _png(fig: Figure, path: Path, written: list[Path]) -> None:
    fig.savefig(path, dpi=DPI)
    written.append(path)


def _save_map(omap: ObservabilityMap, d: Path, figures: bool) -> list[Path]:
    written = [io.write_json(d / "observability.json", omap.to_json())]
    if figures:
        _png(map_figure(omap), d / "observability.png", written)
        for q in MAP_LABELS:
            _png(map_figure(omap, (q,)), d / f"map_{q}.png", written)
    return written


def _save_fig2(res: Fig2Result, d: Path, figures: bool) -> list[Path]:
    written = [io.write_json(d / "fig2.json", res.to_json())]
    if figures:
        fig = Figure(figsize=_fig2_size(res))
        _draw_fig2(fig, res, None)
        _png(fig, d / "fig2.png", written)
        fig = Figure(figsize=(5, 4))
        plot_condition_curve(res.curve, fig.subplots(), "(e)")
        fig.tight_layout()
        _png(fig, d / "fig2_curve.png", written)
        for pm in res.panels.values():
            _png(map_figure(pm), d / f"fig2_m{pm.m}.png", written)
    return written


def _save_selection(sel: SensorSelection, d: Path, figures: bool) -> list[Path]:
    written = [io.write_json(d / "selection.json", sel.to_json())]
    if figures:
        fig = Figure(figsize=(5.5, 4))
        plot_selection(sel, fig.subplots())
        fig.tight_layout()
        _png(fig, d / "selection.png", written)
    return written
