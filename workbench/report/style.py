"""The one figure style of the workbench: every figure of :mod:`workbench.report` uses it.

- Sizes are set for the HTML page (72em ≈ 1100 px at :data:`DPI`): :func:`figure` takes a
  width as a fraction of :data:`PAGE_WIDTH_IN`, so fonts are the same size on the page in
  every figure; the layout is matplotlib's constrained layout (nothing clipped, colour
  bars and legends get their own room).
- Titles are wrapped to the axes' width (:func:`title`, :func:`suptitle`), never cut.
- Every axis and colour bar carries its unit (:func:`colorbar` takes the label with the
  unit in brackets).
- Colour maps follow the quantity (:data:`CMAPS`): sequential for magnitudes (N_c,
  sigma_min, times), diverging and centred on zero where the sign matters (eigenvalue real
  parts, margins).
- Legends sit outside the data (:func:`legend`), sensors are drawn the same way everywhere
  (:func:`draw_sensors`).
- :func:`save` writes a figure as the PNG the HTML embeds and, for ``--figures svg|pdf``,
  the vector file beside it.
"""

from __future__ import annotations

import functools
import textwrap
from pathlib import Path

import matplotlib
import matplotlib.colors as mcolors
import numpy as np
from matplotlib.figure import Figure

from ..errors import ParameterError, received

__all__ = [
    "BAD_COLOUR", "CMAPS", "DPI", "ESTIMATOR_COLOURS", "FONT_PT", "FORMATS",
    "PAGE_WIDTH_IN", "RC", "SENSOR_STYLE", "SENSOR_USED_STYLE", "caption",
    "check_format", "cmap", "colorbar", "draw_sensors", "figure", "legend", "norm_for",
    "save", "save_vector", "styled", "suptitle", "title", "wrap",
]

#: Figure file formats of ``--figures``: PNG always (the HTML embeds it), plus a vector file.
FORMATS = ("png", "svg", "pdf")
DPI = 110
#: Width of a full-page figure, inches (the HTML page is ~1100 px wide at :data:`DPI`).
PAGE_WIDTH_IN = 10.0
FONT_PT = 9.0

RC = {
    "font.size": FONT_PT,
    "axes.titlesize": FONT_PT + 0.5,
    "axes.labelsize": FONT_PT,
    "xtick.labelsize": FONT_PT - 1,
    "ytick.labelsize": FONT_PT - 1,
    "legend.fontsize": FONT_PT - 1,
    "legend.frameon": False,
    "figure.titlesize": FONT_PT + 1.5,
    "axes.grid": False,
    "grid.alpha": 0.3,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "image.interpolation": "nearest",
    "savefig.dpi": DPI,
    "svg.fonttype": "path",        # self-contained SVG: no font needed to view it
    "pdf.fonttype": 42,
    "svg.hashsalt": "workbench",   # reproducible SVG ids
}

#: Colour map per kind of quantity.
CMAPS = {
    "condition": "viridis",       # N_c >= 1, sequential (log norm when it spans a decade)
    "sigma": "cividis",           # sigma_min, sequential
    "rate": "viridis",            # decay rates > 0, sequential
    "signed": "RdBu_r",           # sign matters, negative is good (max Re λ): diverging at 0
    "margin": "RdBu",             # sign matters, positive is good (margins): diverging at 0
    "time": "viridis",            # convergence times
}
BAD_COLOUR = "0.75"
#: One colour per estimator, everywhere.
ESTIMATOR_COLOURS = {"observer": "tab:red", "ekf": "tab:blue", "lm": "tab:green"}
#: The one sensor-marker style: hollow squares for the array, filled for the sensors used.
SENSOR_STYLE = {"marker": "s", "s": 22, "facecolors": "none", "edgecolors": "0.25",
                "linewidths": 0.7}
SENSOR_USED_STYLE = {"marker": "s", "s": 22, "c": "k"}


def check_format(value: str, key: str = "--figures") -> str:
    """``value`` if it is one of :data:`FORMATS`, else a :class:`ParameterError`."""
    if value not in FORMATS:
        raise ParameterError(received(key, value, "one of " + ", ".join(FORMATS)))
    return value


def styled(fn):
    """Run a drawing function inside the project's rcParams (text sizes are set at creation)."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with matplotlib.rc_context(RC):
            return fn(*args, **kwargs)
    return wrapper


@styled
def figure(width: float = 1.0, height_in: float = 4.0) -> Figure:
    """A constrained-layout :class:`Figure` ``width`` page widths wide, ``height_in`` high."""
    return Figure(figsize=(PAGE_WIDTH_IN * width, height_in), layout="constrained")


def _chars(width_in: float, size_pt: float) -> int:
    return max(20, int(width_in * 72 / (0.55 * size_pt)))


def wrap(text: str, width_in: float, size_pt: float = FONT_PT) -> str:
    """``text`` wrapped to lines that fit ``width_in`` inches at ``size_pt``."""
    return "\n".join(textwrap.fill(part, _chars(width_in, size_pt))
                     for part in str(text).split("\n"))


def _axes_width_in(ax) -> float:
    fig = ax.figure
    n_cols = ax.get_subplotspec().get_gridspec().ncols if ax.get_subplotspec() else 1
    return fig.get_figwidth() / max(n_cols, 1) * 0.62  # minus colour bar and labels


def title(ax, text: str) -> None:
    """An axes title wrapped to the axes' width."""
    size = RC["axes.titlesize"]
    ax.set_title(wrap(text, _axes_width_in(ax), size), fontsize=size)


def suptitle(fig, text: str) -> None:
    """A figure title wrapped to the figure's width."""
    size = RC["figure.titlesize"]
    fig.suptitle(wrap(text, fig.get_figwidth() * 0.95, size), fontsize=size)


def caption(fig, text: str) -> None:
    """A caption under the figure at the tick-label size, wrapped to the figure's width."""
    size = RC["xtick.labelsize"]
    fig.supxlabel(wrap(text, fig.get_figwidth() * 0.95, size), fontsize=size, color="0.3")


def colorbar(im, ax, label: str):
    """A colour bar beside ``ax`` labelled with the quantity and its unit."""
    cb = ax.figure.colorbar(im, ax=ax, shrink=0.9)
    cb.set_label(label)
    return cb


def norm_for(values, kind: str):
    """The colour normalisation for ``kind``: log for N_c spanning a decade, centred on 0 for
    signed quantities, linear otherwise (None)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if not v.size:
        return None
    if kind == "condition" and v.min() > 0 and v.max() > 10 * v.min():
        return mcolors.LogNorm(v.min(), v.max())
    if kind in ("signed", "margin"):
        lim = float(np.max(np.abs(v))) or 1.0
        return mcolors.TwoSlopeNorm(0.0, -lim, lim)
    return None


def cmap(kind: str):
    """The colour map for ``kind`` (a key of :data:`CMAPS`), grey where data is missing."""
    return matplotlib.colormaps[CMAPS[kind]].with_extremes(bad=BAD_COLOUR)


def draw_sensors(ax, positions_mm, used=(), labels: bool = True) -> None:
    """Sensors at ``positions_mm`` (n, >= 2) as hollow squares, ``used`` ones filled, with
    their indices set off above-right of each marker (small arrays only)."""
    ps = np.asarray(positions_mm, float)
    if not ps.size:
        return
    ax.scatter(ps[:, 0], ps[:, 1], label="sensor", zorder=3, **SENSOR_STYLE)
    used = list(used)
    if used and len(used) < len(ps):
        ax.scatter(ps[used, 0], ps[used, 1], label="sensor used", zorder=3,
                   **SENSOR_USED_STYLE)
    if labels and len(ps) <= 25:
        for i, (px, py) in enumerate(ps[:, :2]):
            ax.annotate(str(i), (px, py), fontsize=FONT_PT - 3, xytext=(4, 3),
                        textcoords="offset points", color="0.15", zorder=4)


def legend(ax, where: str = "below", ncol: int | None = None) -> None:
    """A legend off the data: ``below`` the axes or to the ``right``; none when empty."""
    handles, labels = ax.get_legend_handles_labels()
    if not handles:
        return
    if where == "right":
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0)
    else:
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.18), borderaxespad=0,
                  ncol=ncol or min(len(handles), 3))


def save(fig: Figure, directory, stem: str, fmt: str = "png") -> list[Path]:
    """Write ``fig`` as ``directory/stem.png`` and, for ``fmt`` svg or pdf, also as
    ``stem.<fmt>``; returns the paths written."""
    check_format(fmt, "figure format")
    d = Path(directory)
    out = [d / f"{stem}.png"]
    with matplotlib.rc_context(RC):
        fig.savefig(out[0], dpi=DPI)
    if fmt != "png":
        out.append(save_vector(fig, d / f"{stem}.{fmt}", fmt))
    return out


def save_vector(fig: Figure, path, fmt: str) -> Path:
    """Write ``fig`` to ``path`` as ``fmt`` (svg or pdf) without a date stamp."""
    with matplotlib.rc_context(RC):
        fig.savefig(path, format=fmt, metadata=_metadata(fmt))
    return Path(path)


def _metadata(fmt: str) -> dict:
    # no creation date: reruns write identical vector files
    return {"Date": None} if fmt == "svg" else {"CreationDate": None}
