"""Sampling: workspace grids, scenario sets and the bulk evaluator every stage uses.

A *scenario* is one operating point of the observer's error dynamics: a state x, the
scenario coordinates r of the feed-forward law u = U(x, r, θ) (eq. (13); for the
milli-roller the rolling heading and the actuator phase) and a plant parameter vector θ
(a modelling-error vertex). Observability samples (x, r) at the nominal θ
(:class:`InputSet` over a :class:`Grid`); the gain synthesis and its check use the
product positions × r × parameter vertices (:class:`ScenarioSet`). Everything is SI.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import casadi as ca
import numpy as np

from .bulk import evaluate_scenarios
from .errors import ParameterError, check_cost, received
from .options import validate

__all__ = [
    "MAX_POINTS", "MAX_SCENARIOS", "MAX_INPUT_SAMPLES", "Grid", "grid_points", "workspace_grid",
    "DEFAULT_POSITIONS", "default_grid", "InputSet", "nominal_inputs", "scenario_inputs",
    "RATE_SAMPLES", "default_sample_counts", "default_inputs",
    "ScenarioSet", "parameter_vertices", "scenario_grid", "refined_scenarios",
    "check_envelope", "within_envelope", "operating_inputs",
]

#: Most grid points / positions and scenarios one request may ask for (the default gain
#: design has 263 296 scenarios; observability 10 201 points).
MAX_POINTS = 4_000_000
MAX_SCENARIOS = 5_000_000
#: Most input samples of an observability sweep (the default is 32: 4 headings x 8 phases).
MAX_INPUT_SAMPLES = 100_000


# --------------------------------------------------------------------------- grids
@dataclass(frozen=True)
class Grid:
    """A rectangular grid over two states (others fixed), SI units.

    Attributes
    ----------
    axes : (int, int)
        State indices on the horizontal and vertical axis.
    x_axis, y_axis : ndarray, shape (n_1,), (n_2,)
    fixed : ndarray, shape (n_x,)
        Values of the states not gridded (grid columns overwrite the two gridded ones).
    """

    axes: tuple[int, int]
    x_axis: np.ndarray
    y_axis: np.ndarray
    fixed: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return (self.y_axis.size, self.x_axis.size)

    def points(self) -> np.ndarray:
        """All grid points as columns, shape (n_x, n_2 * n_1), row-major over (y, x)."""
        X, Y = np.meshgrid(self.x_axis, self.y_axis, indexing="xy")
        pts = np.repeat(self.fixed[:, None], X.size, axis=1)
        pts[self.axes[0]] = X.ravel()
        pts[self.axes[1]] = Y.ravel()
        return pts


def grid_points(axes) -> np.ndarray:
    """Every point of the product grid of ``axes`` (1-D arrays), shape (N, len(axes)), the
    last axis fastest (``indexing="ij"``): the one way a product of coordinates is laid
    out (positions, scenario coordinates, input samples, maps)."""
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes))


def workspace_grid(model, n: int | Sequence[int] = 101, axes: Sequence[int] = (0, 1),
                   bounds=None) -> Grid:
    """A grid of ``n`` (or ``(n_1, n_2)``) points per axis over ``model.workspace`` (m)."""
    if model.n_x < 2:
        raise ParameterError(received("model n_x", model.n_x, ">= 2 states for a 2-D map"))
    if isinstance(n, int | np.integer) and not isinstance(n, bool):
        counts = [n, n]
    elif isinstance(n, Sequence) and not isinstance(n, str):
        counts = list(n)
    else:
        raise ParameterError(received("grid", n, "an integer >= 2 points per axis"))
    for c in counts:
        if isinstance(c, bool) or not isinstance(c, int | np.integer) or c < 2:
            raise ParameterError(received("grid", n, "an integer >= 2 points per axis"))
    if len(counts) != 2:
        raise ParameterError(received("grid", n, "one count or two counts"))
    check_cost("grid", n, float(np.prod([float(c) for c in counts])), MAX_POINTS, "grid points")
    axes = tuple(int(a) for a in axes)
    if len(axes) != 2 or axes[0] == axes[1] or not all(0 <= a < model.n_x for a in axes):
        raise ParameterError(received("axes", axes,
                                      f"two distinct state indices in 0..{model.n_x - 1}"))
    ws = np.asarray(model.workspace if bounds is None else bounds, float)
    fixed = ws.mean(axis=1)
    return Grid(axes, np.linspace(*ws[axes[0]], counts[0]), np.linspace(*ws[axes[1]], counts[1]),
                fixed)


#: Positions of the default design grid, whatever the number of states (11 per axis in 2D).
DEFAULT_POSITIONS = 121


def default_grid(n_x: int) -> int:
    """Points per state of the default design grid: about 121 positions, at least 3 per axis.

    11 per axis for a planar state (5 mm steps on the 50 mm milli-roller workspace), 5 per
    axis for a 3D one, instead of 11^n_x.
    """
    return max(3, int(round(DEFAULT_POSITIONS ** (1 / n_x))))


# --------------------------------------------------------------------------- input sets
@dataclass(frozen=True)
class InputSet:
    """The inputs at which O is evaluated at every grid point.

    Attributes
    ----------
    kind : {"nominal", "fixed", "scenario"}
        ``nominal``/``fixed``: one input vector ``u`` everywhere. ``scenario``: the model's
        feed-forward law u = U(x, r, theta) of eq. (13) at each sample ``r``.
    u : ndarray, shape (n_u,) or None
    r : ndarray, shape (n_samples, n_r) or None
    description : str
        What the set covers, in words (goes on every plot and into JSON).
    """

    kind: Literal["nominal", "fixed", "scenario"]
    u: np.ndarray | None = None
    r: np.ndarray | None = None
    description: str = ""

    def __post_init__(self):
        validate(self, "InputSet.")
        if self.kind == "scenario" and (self.r is None or np.ndim(self.r) != 2
                                        or len(self.r) == 0):
            raise ParameterError(received("InputSet.r", self.r, "an array (n_samples, n_r)"))
        if self.kind != "scenario" and self.u is None:
            raise ParameterError(received("InputSet.u", None, "an input vector (n_u,)"))

    @property
    def n_samples(self) -> int:
        return 1 if self.r is None else int(self.r.shape[0])

    def to_json(self) -> dict:
        d = {"kind": self.kind, "description": self.description, "n_samples": self.n_samples}
        if self.u is not None:
            d["u"] = self.u.tolist()
        if self.r is not None:
            d["r"] = self.r.tolist()
        return d


def nominal_inputs(model) -> InputSet:
    """The model's nominal operating input everywhere."""
    return InputSet("nominal", u=np.asarray(model.u_nominal, float).copy(),
                    description="nominal input u_nominal of the parameter file")


def scenario_inputs(model, samples: Mapping[str, int] | Sequence[int] | None = None,
                    values: Mapping[str, Sequence[float]] | None = None) -> InputSet:
    """Full-factorial samples of the scenario coordinates r of the input law U(x, r, theta).

    Parameters
    ----------
    samples : mapping name -> count, or counts in the order of ``model.scenario``
        Angular coordinates (unit rad) are sampled uniformly on [0, 2 pi), a coordinate
        with a ``range`` (:attr:`~workbench.model.Signal.range`) uniformly over it,
        endpoints included (one sample: its middle); for the milli-roller
        ``{"heading": 4, "phase": 8, "rate": 2}`` covers 4 rolling directions, a full
        actuator turn in 8 phases and the lowest and highest rotation rate.
    values : mapping name -> explicit values, optional
        Overrides ``samples`` per coordinate (required for non-angular coordinates).
    """
    if model.U is None or not model.scenario:
        raise ParameterError(received("inputs", "scenario", "a model with an input law U(x, r)"))
    names = [s.name for s in model.scenario]
    if samples is None:
        samples = [4] * len(names)
    if isinstance(samples, Mapping):
        for k in samples:
            if k not in names:
                raise ParameterError(received("scenario coordinate", k,
                                              "one of " + ", ".join(names)))
        samples = [samples.get(n, 1) for n in names]
    if len(samples) != len(names):
        raise ParameterError(received("samples", list(samples), f"{len(names)} counts ({names})"))
    values = dict(values or {})
    sizes = [len(values[sig.name]) if sig.name in values else n
             for sig, n in zip(model.scenario, samples, strict=True)]
    if all(isinstance(n, int | np.integer) and not isinstance(n, bool) for n in sizes):
        check_cost("samples", dict(zip(names, map(int, sizes), strict=True)),
                   float(np.prod([float(n) for n in sizes])), MAX_INPUT_SAMPLES,
                   "input samples (the product over the scenario coordinates)",
                   "sample fewer values per coordinate")
    axes, parts = [], []
    for sig, n in zip(model.scenario, samples, strict=True):
        if sig.name in values:
            v = np.asarray(values[sig.name], float).ravel()
            if v.size == 0 or not np.isfinite(v).all():
                raise ParameterError(received(f"values[{sig.name}]", v.tolist(), "finite numbers"))
        else:
            if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
                raise ParameterError(received(f"samples[{sig.name}]", n, "an integer >= 1"))
            if sig.range is not None or sig.unit == "rad":   # a range (ends included) or a turn
                v = _r_axis(n, 0.0, sig.range)
            else:
                raise ParameterError(received(
                    f"samples[{sig.name}]", n,
                    f"explicit values for a coordinate in {sig.unit} without a range "
                    "(angles in rad and coordinates with a Signal.range are swept)"))
        axes.append(v)
        parts.append(f"{v.size} {sig.name} ({sig.description}) in "
                     f"[{v.min():.3g}, {v.max():.3g}] {sig.unit}")
    r = grid_points(axes)
    desc = ("input law U(x, r, theta), eq. (13), at " + " x ".join(parts)
            + f"; mean and worst over the {r.shape[0]} samples")
    return InputSet("scenario", r=r, description=desc)


#: Samples of a ``"rate"`` coordinate by default: the two ends of its range (below step-out
#: the error dynamics are affine in the rate, so a decay certified at both holds between).
RATE_SAMPLES = 2


def default_sample_counts(model, design: bool = False) -> dict[str, int]:
    """Default samples per scenario coordinate, by :attr:`~workbench.model.Signal.role`.

    ``design=True``: the gain design's (``GainOptions.r_points`` None,
    :func:`scenario_grid`): 8 per coordinate over its turn or range, ``RATE_SAMPLES`` for a
    ``rate``, whether U depends on it or not. Otherwise the observability sweep's:
    ``phase`` 8 (a full actuator turn in 45 degree steps); ``heading`` 4, or 8 when the law
    has no phase (the heading is then what turns the input); ``rate`` 2 (the ends of its
    range: below step-out the velocity, and so the error dynamics, is affine in the rate,
    so a decay certified at both ends holds between them); ``direction`` and a coordinate
    without a role 4; a coordinate the input law U does not depend on 1 (a constant
    coordinate is sampled once, whatever its name or role). For the milli-roller
    4 headings x 8 phases x 2 rates; for the helical swimmer 4 azimuths x 4 elevations x
    8 phases.
    """
    if design:
        return {s.name: RATE_SAMPLES if getattr(s, "role", None) == "rate" else 8
                for s in model.scenario}
    used = _used_coordinates(model)
    has_phase = any(s.role == "phase" and u for s, u in zip(model.scenario, used, strict=True))
    counts = {}
    for s, u in zip(model.scenario, used, strict=True):
        if not u:
            counts[s.name] = 1
        elif s.role == "phase":
            counts[s.name] = 8
        elif s.role == "heading":
            counts[s.name] = 4 if has_phase else 8
        elif s.role == "rate":
            counts[s.name] = RATE_SAMPLES
        else:
            counts[s.name] = 4
    return counts


def _used_coordinates(model) -> list[bool]:
    """Whether the input law U(x, r, theta) depends on each scenario coordinate r_i."""
    if model.U is None or not model.scenario:
        return [True] * len(model.scenario)
    r = ca.SX.sym("r", len(model.scenario))
    u = model.U(ca.SX.sym("x", model.n_x), r, ca.SX.sym("t", len(model.theta_nominal)))
    return [bool(ca.depends_on(u, r[i])) for i in range(len(model.scenario))]


def default_inputs(model) -> InputSet:
    """:func:`default_sample_counts` of the input law if the model has one, else nominal."""
    if model.U is not None and model.scenario and all(s.unit == "rad" or s.range is not None
                                                         for s in model.scenario):
        return scenario_inputs(model, default_sample_counts(model))
    return nominal_inputs(model)


# --------------------------------------------------------------------------- scenarios
@dataclass(frozen=True)
class ScenarioSet:
    """A product set of scenarios: positions × scenario coordinates r × parameter vertices.

    The flat scenario index is ``k = (i_position * n_r + i_r) * n_vertices + i_vertex``;
    with ``subset`` the set holds only those flat indices of the product (scenario k is
    product index ``subset[k]``).

    Attributes
    ----------
    positions : ndarray, shape (n_p, n_x)
        States (SI, for the milli-roller positions in m).
    r : ndarray, shape (n_r, n_rc)
        Coordinates of the feed-forward law U(x, r, θ) (rad for the milli-roller:
        heading, actuator phase).
    thetas : ndarray, shape (n_v, n_theta)
        Plant parameter vectors (the modelling-error vertices), SI.
    vertex_labels : tuple of str
        One label per vertex ("nominal", "eta+ R- m_r+ m_a-", ...).
    theta_nominal : ndarray, shape (n_theta,)
        The observer's parameters θ̄ (the gain and ū are evaluated there).
    axes : tuple of ndarray
        The 1-D grid of each state (SI), for maps; empty for scattered positions.
    definition : dict
        What built the set (JSON-serialisable), for reports.
    """

    positions: np.ndarray
    r: np.ndarray
    thetas: np.ndarray
    vertex_labels: tuple[str, ...]
    theta_nominal: np.ndarray
    axes: tuple = ()
    definition: dict = field(default_factory=dict)
    subset: np.ndarray | None = None

    @property
    def n(self) -> int:
        if self.subset is not None:
            return len(self.subset)
        return len(self.positions) * len(self.r) * len(self.thetas)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Shape of the full product (n_p, n_r, n_v), also when ``subset`` picks from it."""
        return len(self.positions), len(self.r), len(self.thetas)

    def unravel(self, k) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, r and vertex index of scenario indices ``k`` (0 <= k < n)."""
        k = np.asarray(k)
        return np.unravel_index(k if self.subset is None else self.subset[k], self.shape)

    def arrays(self, k) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Column-stacked ``x (n_x, K)``, ``r (n_rc, K)``, ``theta (n_theta, K)`` of indices k."""
        ip, ir, iv = self.unravel(k)
        return self.positions[ip].T, self.r[ir].T, self.thetas[iv].T

    def describe(self, k: int) -> dict:
        """One scenario as plain data (SI)."""
        ip, ir, iv = (int(i) for i in self.unravel(int(k)))
        return {"index": int(k), "x": self.positions[ip].tolist(), "r": self.r[ir].tolist(),
                "vertex": self.vertex_labels[iv]}


def parameter_vertices(model, vary: Sequence[str], delta: float):
    """Nominal θ plus every corner θ_i = θ̄_i (1 ± Δ) of the named parameters.

    Parameters
    ----------
    model : Model
    vary : sequence of str
        Parameter names (``model.parameter_names``) given the relative error Δ.
    delta : float
        Relative modelling error Δ, 0 <= Δ < 1 (0.2 = 20 %).

    Returns
    -------
    thetas : ndarray, shape (1 + 2**len(vary), n_theta)
        The nominal vector first (only it when Δ = 0 or ``vary`` is empty).
    labels : tuple of str
    """
    if isinstance(delta, bool) or not isinstance(delta, int | float) or not 0 <= delta < 1:
        raise ParameterError(received("delta", delta, "a relative error 0 <= delta < 1"))
    idx = [model.parameter_index(n) for n in vary]
    if len(set(idx)) != len(idx):
        raise ParameterError(received("vary", list(vary), "distinct parameter names"))
    th0 = np.asarray(model.theta_nominal, float)
    thetas, labels = [th0], ["nominal"]
    if delta > 0 and idx:
        for signs in itertools.product((-1.0, 1.0), repeat=len(idx)):
            th = th0.copy()
            th[idx] *= 1.0 + delta * np.array(signs)
            label = " ".join(f"{n}{'+' if s > 0 else '-'}"
                             for n, s in zip(vary, signs, strict=True))
            model.check_vertex(th, label, delta)  # bounds and the model's check, by vertex
            thetas.append(th)
            labels.append(label)
    return np.array(thetas), tuple(labels)


def scenario_grid(model, grid: int | Sequence[int] = 11, r_points: Sequence[int] | None = None,
                  delta: float = 0.2, vary: Sequence[str] = (), offset: float = 0.0,
                  workspace: np.ndarray | None = None) -> ScenarioSet:
    """Workspace grid × scenario coordinates over a full turn × parameter vertices.

    Parameters
    ----------
    model : Model
        Must define a feed-forward law ``model.U``.
    grid : int or sequence of int
        Points per state over ``workspace`` bounds (inclusive); >= 2.
    r_points : sequence of int, optional
        Points per scenario coordinate of U (``model.scenario``), each swept over a
        full turn [0, 2π) rad, or over its operating range (endpoints included) for a
        coordinate with a :attr:`~workbench.model.Signal.range`; default 8 per angle and
        2 (the ends) for a ``"rate"``.
    delta : float
        Relative modelling error Δ of the vertices (see :func:`parameter_vertices`).
    vary : sequence of str
        Names of the parameters given ±Δ.
    offset : float
        Shift of the r grid in steps (0.5 puts every r between two design values:
        the validation set).
    workspace : ndarray, shape (n_x, 2), optional
        Bounds (SI); default ``model.workspace``.
    """
    if model.U is None:
        raise ParameterError(received("model", model.name, "a model with a feed-forward law U"))
    ws = np.asarray(model.workspace if workspace is None else workspace, float)
    n_x, n_rc = model.n_x, len(model.scenario) or model.U.size1_in(1)
    gs = [grid] * n_x if isinstance(grid, int | np.integer) else list(grid)
    if len(gs) != n_x or any(isinstance(g, bool) or not isinstance(g, int | np.integer) or g < 2
                             for g in gs):
        raise ParameterError(received("grid", grid, f"an integer >= 2 or {n_x} of them"))
    rp = (list(default_sample_counts(model, design=True).values()) or [8] * n_rc) \
        if r_points is None else list(r_points)
    if len(rp) != n_rc or any(isinstance(p, bool) or not isinstance(p, int | np.integer) or p < 1
                              for p in rp):
        raise ParameterError(received("r_points", r_points,
                                      f"{n_rc} integers >= 1 (one per coordinate of U's r)"))
    n_v = 1 + (2 ** len(vary) if delta and len(vary) else 0)
    check_cost("grid", grid, float(np.prod([float(g) for g in gs])), MAX_POINTS,
               "workspace positions")
    check_cost("grid/r_points/vary", (grid, r_points, len(vary)),
               float(np.prod([float(g) for g in gs])) * float(np.prod([float(p) for p in rp]))
               * n_v, MAX_SCENARIOS, "scenarios (positions x r x parameter vertices)",
               "use a coarser grid, fewer r points or fewer varied parameters")
    axes = tuple(np.linspace(lo, hi, g) for (lo, hi), g in zip(ws, gs, strict=True))
    positions = grid_points(axes)
    ranges = [getattr(sig, "range", None) for sig in model.scenario] or [None] * n_rc
    r_axes = [_r_axis(p, offset, rng) for p, rng in zip(rp, ranges, strict=True)]
    r = grid_points(r_axes)
    thetas, labels = parameter_vertices(model, vary, delta)
    definition = {
        "grid": gs, "workspace": ws.tolist(), "r_points": rp, "r_offset_steps": offset,
        "r_names": [s.name for s in model.scenario], "r_ranges": ranges,
        "delta": delta, "vary": list(vary),
        "vertices": list(labels), "n_scenarios": len(positions) * len(r) * len(thetas),
    }
    return ScenarioSet(positions, r, thetas, labels, np.asarray(model.theta_nominal, float),
                       axes, definition)


def _r_axis(p: int, offset: float, rng) -> np.ndarray:
    """Values of one scenario coordinate: ``p`` angles over the full turn shifted by
    ``offset`` steps, or, for a coordinate with an operating range ``rng`` (low, high),
    ``p`` values over it with the endpoints (one: its middle; the offset is not applied)."""
    if rng is None:
        return (np.arange(p) + offset) * 2 * np.pi / p
    lo, hi = rng
    return np.array([(lo + hi) / 2]) if p == 1 else np.linspace(lo, hi, p)


def refined_scenarios(design: ScenarioSet, factor: int = 2, samples: int | None = None,
                      seed: int = 0) -> ScenarioSet:
    """A validation set: the design grid refined ``factor``-fold in every coordinate.

    Positions get (g − 1)·factor + 1 points per state over the same bounds, every
    coordinate of r ``factor`` × as many points over the full turn, the vertices are the
    same. Every (x, r) pair of the design set is removed, so the solver has seen none of
    the remaining scenarios (all of them lie between design points in at least one
    coordinate). With ``samples`` a uniformly random subset of that many scenarios is
    kept (seeded): the refined product grows as factor^(n_x + n_r).

    Parameters
    ----------
    design : ScenarioSet
        Made by :func:`scenario_grid` (needs its ``axes`` and ``definition``).
    factor : int
        Refinement, >= 2.
    samples : int, optional
        Keep at most this many scenarios (random, without replacement).
    seed : int
    """
    if isinstance(factor, bool) or not isinstance(factor, int) or factor < 2:
        raise ParameterError(received("factor", factor, "an integer >= 2"))
    if samples is not None and (isinstance(samples, bool) or not isinstance(samples, int)
                                or samples < 1):
        raise ParameterError(received("samples", samples, "a positive integer or None"))
    d = design.definition
    if not design.axes or "r_points" not in d:
        raise ParameterError(received("design", "scattered set", "a set from scenario_grid"))
    gs = [(len(a) - 1) * factor + 1 for a in design.axes]
    check_cost("validation_factor", factor, float(np.prod([float(g) for g in gs]))
               * float(np.prod([float(p) * factor for p in d["r_points"]]))
               * len(design.thetas), MAX_SCENARIOS * 20, "refined scenarios",
               "use a smaller validation factor")
    axes = tuple(np.linspace(a[0], a[-1], g) for a, g in zip(design.axes, gs, strict=True))
    positions = grid_points(axes)
    ranges = d.get("r_ranges") or [None] * len(d["r_points"])
    # angles: factor x the points over the turn; a range: the design points and
    # factor - 1 between each two (design index i -> refined index factor i)
    rp = [p * factor if rng is None else (p - 1) * factor + 1
          for p, rng in zip(d["r_points"], ranges, strict=True)]
    off = d.get("r_offset_steps", 0.0) * factor
    r_axes = [_r_axis(p, off, rng) for p, rng in zip(rp, ranges, strict=True)]
    r = grid_points(r_axes)
    # (x, r) pairs on the design grid: every per-axis index a multiple of factor
    on_p = np.all(np.stack(np.unravel_index(np.arange(len(positions)), gs)) % factor == 0, 0)
    on_r = np.all(np.stack(np.unravel_index(np.arange(len(r)), rp)) % factor == 0, 0)
    keep_pr = np.flatnonzero(~(on_p[:, None] & on_r[None, :]).ravel())
    n_v = len(design.thetas)
    flat = (keep_pr[:, None] * n_v + np.arange(n_v)[None, :]).ravel()
    total = len(flat)
    if samples is not None and samples < total:
        flat = np.sort(np.random.default_rng(seed).choice(flat, size=samples, replace=False))
    definition = {**d, "grid": gs, "r_points": rp, "r_offset_steps": off,
                  "refined_from_design": factor, "design_pairs_removed": True,
                  "n_refined_scenarios": int(total), "samples": samples, "seed": seed,
                  "n_scenarios": int(len(flat))}
    return ScenarioSet(positions, r, design.thetas, design.vertex_labels, design.theta_nominal,
                       axes, definition, subset=flat)


def check_envelope(model, bounds: Mapping[str, float]) -> dict[str, float]:
    """Validate an operating envelope ``{extra name: upper bound}`` against a model.

    Each name must be a scalar state extra of the model (``ExtraSpec(state=True)``, a
    function of (x, u, θ) with one output), each bound a finite number. Returns the
    envelope as a plain dict.

    Raises
    ------
    ParameterError
        Naming the offending key or value and what was expected.
    """
    if not isinstance(bounds, Mapping):
        raise ParameterError(received("envelope", bounds,
                                      "a table {extra name = upper bound}"))
    usable = sorted(k for k, f in model.extras.items() if not k.startswith("_")
                    and f.n_in() == 3 and f.numel_out(0) == 1)
    out = {}
    for name, v in bounds.items():
        if name not in usable:
            raise ParameterError(received(
                "envelope key", name, "a scalar state extra of model "
                f"{model.name!r}: " + (", ".join(usable) or "it has none")))
        if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
            raise ParameterError(received(f"envelope.{name}", v, "a finite upper bound"))
        out[str(name)] = float(v)
    return out


def within_envelope(model, scenarios: ScenarioSet, bounds: Mapping[str, float],
                    progress: bool = False) -> ScenarioSet:
    """The scenarios inside an operating envelope: each extra ≤ its bound at the plant.

    ``bounds`` maps scalar state extras of the model to upper bounds
    (:func:`check_envelope`); each is evaluated at the plant of every scenario, (x,
    u_k = U(x, r, θ_k), θ_k), and the scenarios where any exceeds its bound are dropped.
    For the milli-roller ``{"k_sync": 0.95}`` keeps the scenarios whose plant (every
    modelling-error vertex) rolls synchronously with a 5 % torque margin to step-out
    (docs/gains.md, "Operating envelope"). An empty ``bounds`` returns ``scenarios``.

    The result is a subset of the same product (``subset``); its ``definition`` records
    the envelope and how many scenarios it dropped (``n_outside_envelope``).

    Raises
    ------
    ParameterError
        For an envelope that does not fit the model (:func:`check_envelope`), or one that
        leaves no scenario.
    """
    env = check_envelope(model, bounds)
    if not env:
        return scenarios
    fns = [model.extras[k] for k in env]
    x, r, th = ca.SX.sym("x", model.n_x), ca.SX.sym("r", model.U.size1_in(1)), \
        ca.SX.sym("theta_k", model.n_theta)
    u = model.U(x, r, th)
    th0 = ca.SX.sym("theta", model.n_theta)
    fn = ca.Function("envelope", [x, r, th, th0],
                     [ca.vertcat(*[f(x, u, th) - b for f, b in zip(fns, env.values(),
                                                                     strict=True)])])
    (excess,) = evaluate_scenarios(fn, scenarios, progress=progress, desc="envelope")
    inside = np.all(excess[:, :, 0] <= 0, axis=1)
    if not inside.any():
        raise ParameterError(received(
            "envelope", env, f"bounds that keep some of the {scenarios.n} scenarios (none "
            "lies inside)"))
    index = np.flatnonzero(inside)
    subset = index if scenarios.subset is None else scenarios.subset[index]
    definition = {**scenarios.definition, "envelope": env,
                  "n_outside_envelope": int(scenarios.n - len(index)),
                  "n_scenarios": int(len(index))}
    return ScenarioSet(scenarios.positions, scenarios.r, scenarios.thetas,
                       scenarios.vertex_labels, scenarios.theta_nominal, scenarios.axes,
                       definition, subset=subset)


# --------------------------------------------------------------------------- operating points
def operating_inputs(model, fn: ca.Function, rng: np.random.Generator) -> list[np.ndarray]:
    """One set of inputs of a generated function near the operating envelope, by input name.

    States (inputs whose name starts with ``x``) uniform over the workspace, ``u`` from the
    feed-forward law U(x, r, θ) (``model.u_nominal`` without one), ``r`` uniform in
    [0, 2π), ``y`` = h(x + 1 mm noise, u, θ), ``theta`` within 1 % of nominal (normal),
    ``dt`` the model's sensing period (1 / ``model.sensor.sensing_rate_hz``, s), ``valid``
    all ones; any other input, or one whose size
    does not fit, standard normal. Used to compare generated C with CasADi
    (:func:`workbench.codegen.check_c`).

    Parameters
    ----------
    model : Model
        With the output selection of ``fn``'s ``y``.
    fn : casadi.Function
    rng : numpy.random.Generator

    Returns
    -------
    list of ndarray
        One array per input of ``fn``, shaped like it.
    """
    lo, hi = model.workspace[:, 0], model.workspace[:, 1]
    x = lo + (hi - lo) * rng.uniform(size=model.n_x)
    th = model.theta_nominal * (1 + 0.01 * rng.standard_normal(model.n_theta))
    r = rng.uniform(0, 2 * np.pi, len(model.scenario)) if model.U is not None else None
    u = np.array(model.U(x, r, th)).ravel() if r is not None else model.u_nominal
    y = np.array(model.h(x + 1e-3 * rng.standard_normal(model.n_x), u, th)).ravel()
    by_name = {"theta": th, "u": u, "y": y, "r": r, "valid": np.ones(model.n_y),
               "dt": np.array([1 / model.sensor.sensing_rate_hz])}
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
