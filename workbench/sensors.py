"""Sensor selection: which k sensors keep the worst-case sigma_min of O (17) largest.

sigma_min(O)^2 = lambda_min(sum_s O_s^T O_s) over the sensors s read, so adding a sensor
never lowers it, and the worst case over the workspace grid and the input samples is
computed from per-sensor Gram blocks of one sweep of O (:func:`workbench.observability.sweep`).
Greedy forward selection, single-swap local search, exhaustive search where the number of
subsets is small, and an optional convex relaxation (cvxpy). The stage entry point is
:func:`run` with :class:`SelectionOptions` (``workbench observability select``).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from .bulk import Backend, evaluate_scenarios
from .errors import ParameterError, SelectionError, received
from .fig2 import default_panel_sensors
from .gaincheck import design_function
from .io import jsonable
from .observability import (
    Scaling,
    Sweep,
    SweepOptions,
    check_order,
    check_scaling,
    options_or_default,
    output_rows,
    sweep,
)
from .options import ranged
from .sampling import Grid, InputSet, ScenarioSet, default_inputs, workspace_grid

__all__ = [
    "SensorSelection", "select_sensors", "default_diagonal_outputs", "SelectionOptions", "run",
]


@dataclass(frozen=True)
class SensorSelection:
    """Choice of k sensors maximising the worst-case sigma_min (noise-normalised).

    Attributes
    ----------
    order : tuple of int
        Sensors in the order the greedy search added them.
    sigma_min_worst : ndarray, shape (n_s,)
        Worst case over grid and inputs of sigma_min of the first k greedy sensors,
        in ``sigma_unit``.
    full : float
        The same for every sensor of the model.
    k95 : int
        Fewest sensors (best set found) reaching 95 % of ``full``.
    compare : dict
        Label -> (sensors, worst-case sigma_min) for given reference choices.
    grid_points, n_input_samples : int
        Size of the sweep: workspace points and input samples.
    scaling : str
    order_k : int
        Lie derivative order k.
    best_sets : tuple of tuple of int
        For each k, the greedy prefix improved by single-swap local search.
    best_sigma_min_worst : ndarray, shape (n_s,)
        Its worst-case sigma_min.
    exact_k : tuple of int
        The k for which every subset was evaluated (``best_sets[k-1]`` optimal on the grid).
    relaxation : dict or None
        Convex relaxation (cvxpy) result per k, if requested.
    identity : dict
        Model identity (``model.identity``).
    inputs : InputSet or None
        The input samples of the sweep.
    sigma_unit : str
        Unit of the singular values (:func:`workbench.observability.scale_factors`).
    """

    order: tuple[int, ...]
    sigma_min_worst: np.ndarray
    full: float
    k95: int
    compare: dict
    grid_points: int
    n_input_samples: int
    scaling: str
    order_k: int
    best_sets: tuple = ()
    best_sigma_min_worst: np.ndarray | None = None
    exact_k: tuple = ()
    relaxation: dict | None = None
    identity: dict = field(default_factory=dict)
    inputs: InputSet | None = None
    sigma_unit: str = ""

    def to_json(self) -> dict:
        """JSON-safe dict (the content of ``selection.json``)."""
        return jsonable({
            "model": self.identity,
            "greedy_order": list(self.order),
            "sigma_min_worst": self.sigma_min_worst.tolist(),
            "best_sets": [list(b) for b in self.best_sets],
            "best_sigma_min_worst": np.asarray(self.best_sigma_min_worst).tolist(),
            "exact_k": list(self.exact_k),
            "fraction_of_full": ((np.asarray(self.best_sigma_min_worst) / self.full).tolist()
                                 if self.full > 0 else None),  # unobservable array
            "full_array_sigma_min_worst": self.full, "k95": self.k95,
            "criterion": "max over sensor sets of min over grid points and input samples "
                         "of sigma_min(O), noise-normalised scaling" if self.scaling == "noise"
                         else "worst-case sigma_min, raw scaling",
            "compare": self.compare, "grid_points": self.grid_points,
            "n_input_samples": self.n_input_samples, "lie_order": self.order_k,
            "relaxation": self.relaxation,
            "inputs": None if self.inputs is None else self.inputs.to_json()})


def _sensor_grams(model, sw: Sweep, sensors) -> np.ndarray:
    """Per-sensor Gram contributions O_s^T O_s, shape (n_s, n_samples * N, n_x, n_x)."""
    O = np.concatenate(sw.O, axis=0)  # (S*N, rows, n_x)
    out = []
    for s in sensors:
        rows = output_rows(model.n_y, sw.order, [i for i, si in enumerate(model.output_sensors)
                                           if si == s])
        Os = O[:, rows, :]
        out.append(np.einsum("pri,prj->pij", Os, Os))
    return np.array(out)


def _worst_sigma(G: np.ndarray) -> float:
    """sqrt of the smallest eigenvalue over a stack of Gram matrices (P, n, n)."""
    if G.shape[-1] == 2:  # closed form, same result as eigvalsh, ~10x faster
        a, b, c = G[:, 0, 0], G[:, 0, 1], G[:, 1, 1]
        lam = 0.5 * (a + c) - np.sqrt(0.25 * (a - c) ** 2 + b * b)
    else:
        lam = np.linalg.eigvalsh(G)[:, 0]
    return float(np.sqrt(max(lam.min(), 0.0)))


def select_sensors(model, *, grid: int | Grid = 21, order: int | None = None,
                   scaling: Scaling = "noise", inputs: InputSet | None = None, theta=None,
                   compare: Mapping[str, Sequence[int]] | None = None,
                   relaxation_k: Sequence[int] = (), max_exhaustive: int = 2000,
                   backend: Backend = "numpy", progress: bool = False) -> SensorSelection:
    """Greedy sensor selection on the worst-case sigma_min of O over workspace and inputs.

    sigma_min^2 = lambda_min(sum_s O_s^T O_s), so adding a sensor never lowers it and the
    worst case over points and inputs is evaluated from per-sensor Gram blocks. With
    ``relaxation_k`` a convex relaxation is solved for each k with cvxpy (Clarabel):
    maximise t s.t. sum_s w_s G_s(p) >= t I at every point p, sum w = k, 0 <= w <= 1;
    its top-k weights are rounded to a sensor set. For every k with at most
    ``max_exhaustive`` subsets all are evaluated, so ``best_sets[k-1]`` is then optimal on
    the grid (``exact_k`` lists those k).
    """
    order = check_order(model, order)
    scaling = check_scaling(scaling)
    sensors = sorted({s for s in model.output_sensors if s is not None})
    if not sensors:
        raise SelectionError(received("model outputs", model.output_names, "outputs of sensors"))
    g = grid if isinstance(grid, Grid) else workspace_grid(model, grid)
    inputs = default_inputs(model) if inputs is None else inputs
    sw = sweep(model, g, order, scaling, inputs, theta, backend, progress, desc="selection")
    G = _sensor_grams(model, sw, sensors)
    chosen: list[int] = []
    acc = np.zeros(G.shape[1:])
    values = []
    remaining = list(range(len(sensors)))
    while remaining:
        scores = [_worst_sigma(acc + G[j]) for j in remaining]
        best = remaining[int(np.argmax(scores))]
        chosen.append(best)
        remaining.remove(best)
        acc = acc + G[best]
        values.append(max(scores))
    full = _worst_sigma(G.sum(axis=0))
    values = np.array(values)
    relax = {int(k): _relaxation(G, sensors, k) for k in relaxation_k}
    # Greedy is not optimal for a max-min criterion: improve each k by single-swap local
    # search from several seeds (greedy prefix, previous best plus one, rounded relaxation,
    # the reference choices) and keep the best set found.
    refs = [[sensors.index(s) for s in ss] for ss in (compare or {}).values()
            if all(s in sensors for s in ss)]
    improved, improved_values, prev, exact = [], [], [], []
    for k in range(1, len(sensors) + 1):
        seeds = [list(chosen[:k])]
        if prev:
            rest = [j for j in range(len(sensors)) if j not in prev]
            add = max(rest, key=lambda j: _worst_sigma(G[prev + [j]].sum(axis=0)))
            seeds.append(prev + [add])
        if k in relax and "rounded" in relax[k]:
            seeds.append([sensors.index(s) for s in relax[k]["rounded"]])
        seeds += [r for r in refs if len(r) == k]
        found = [_swap_search(G, sd, _worst_sigma(G[sd].sum(axis=0))) for sd in seeds]
        if math.comb(len(sensors), k) <= max_exhaustive:
            found += [(list(c), _worst_sigma(G[list(c)].sum(axis=0)))
                      for c in itertools.combinations(range(len(sensors)), k)]
            exact.append(k)
        best_set, best = max(found, key=lambda t: t[1])
        prev = list(best_set)
        improved.append(tuple(sorted(sensors[j] for j in best_set)))
        improved_values.append(best)
    improved_values = np.array(improved_values)
    k95 = int(np.argmax(improved_values >= 0.95 * full - 1e-15 * full) + 1)
    cmp = {}
    for label, ss in (compare or {}).items():
        idx = [sensors.index(s) for s in ss if s in sensors]
        if len(idx) != len(ss):
            raise SelectionError(received(f"compare[{label}]", list(ss), f"sensors in {sensors}"))
        cmp[label] = {"sensors": list(ss), "sigma_min_worst": _worst_sigma(G[idx].sum(axis=0)),
                      "greedy_same_k": float(values[len(ss) - 1]),
                      "best_same_k": float(improved_values[len(ss) - 1]),
                      "best_sensors": list(improved[len(ss) - 1]),
                      "greedy_sensors": [sensors[j] for j in chosen[:len(ss)]]}
    relax = {str(k): v for k, v in relax.items()} or None
    return SensorSelection(tuple(sensors[j] for j in chosen), values, full, k95, cmp,
                           int(np.prod(g.shape)), inputs.n_samples, scaling, order,
                           tuple(improved), improved_values, tuple(exact), relax,
                           identity=dict(model.identity), inputs=inputs,
                           sigma_unit=sw.sigma_unit)


def _swap_search(G: np.ndarray, chosen: list[int], value: float, max_rounds: int = 20):
    """Best-improvement single-swap local search from ``chosen`` (indices into G)."""
    n_s = G.shape[0]
    for _ in range(max_rounds):
        base = G[chosen].sum(axis=0)
        best_move, best_val = None, value
        for i in chosen:
            for j in range(n_s):
                if j in chosen:
                    continue
                v = _worst_sigma(base - G[i] + G[j])
                if v > best_val * (1 + 1e-12):
                    best_move, best_val = (i, j), v
        if best_move is None:
            break
        chosen = [best_move[1] if c == best_move[0] else c for c in chosen]
        value = best_val
    return chosen, value


def _relaxation(G: np.ndarray, sensors, k: int) -> dict:
    """Convex relaxation of worst-case sigma_min selection, vectorised for n_x = 2."""
    import cvxpy as cp

    n_s, P, n, _ = G.shape
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or not 1 <= k <= n_s:
        raise ParameterError(received("relaxation k", k, f"an integer in 1..{n_s}"))
    if n != 2:
        raise ParameterError(received("relaxation n_x", n, "2 states (vectorised 2x2 LMI as SOC)"))
    scale = float(np.abs(G).max()) or 1.0
    a, b, c = (G[:, :, 0, 0].T / scale, G[:, :, 0, 1].T / scale, G[:, :, 1, 1].T / scale)
    w, t = cp.Variable(n_s), cp.Variable()
    A, B, C = a @ w, b @ w, c @ w
    # [[A - t, B], [B, C - t]] >= 0  <=>  A + C - 2t >= ||(A - C, 2B)||
    cons = [cp.SOC(A + C - 2 * t, cp.vstack([A - C, 2 * B]), axis=0),
            cp.sum(w) == k, w >= 0, w <= 1]
    prob = cp.Problem(cp.Maximize(t), cons)
    prob.solve(solver=cp.CLARABEL)
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return {"status": prob.status}
    wv = np.asarray(w.value).ravel()
    top = sorted(np.argsort(-wv)[:k].tolist())
    return {"status": prob.status, "bound_sigma_min": float(math.sqrt(max(t.value, 0) * scale)),
            "weights": wv.round(4).tolist(), "rounded": [sensors[j] for j in top],
            "rounded_sigma_min_worst": _worst_sigma(G[top].sum(axis=0))}


# --------------------------------------------------------------------------- gain outputs
def default_diagonal_outputs(model, scenarios: ScenarioSet, quantile: float = 10.0) -> list[str]:
    """The n_x outputs the ``diagonal`` structure uses by default, one per state.

    Among the model's selected outputs, choose the n_x-subset (assigned to the states)
    whose noise-scaled Jacobian Σ^(-1/2) ∂h/∂x has the largest ``quantile``-th
    percentile of |det| over the nominal scenarios: the minimal measurement set that
    keeps the roller locally observable through eq. (15) in the most scenarios. The
    assignment to states maximises the same percentile of the diagonal product, so
    that diag(l) acts on the output each state moves most. Exhaustive up to 20 000
    subsets, otherwise greedy per state.
    """
    n = model.n_x
    if model.n_y < n:
        raise SelectionError(received("outputs", model.n_y, f"at least n_x = {n} outputs"))
    nom = ScenarioSet(scenarios.positions, scenarios.r, scenarios.theta_nominal[None],
                      ("nominal",), scenarios.theta_nominal, scenarios.axes)
    fn = design_function(model, "diagonal")
    _, C, _, _ = evaluate_scenarios(fn, nom)
    scale = np.diff(np.asarray(model.workspace), axis=1).ravel()
    Cs = C / np.asarray(model.noise_std)[None, :, None] * scale[None, None, :]
    if math.comb(model.n_y, n) * math.factorial(n) <= 20000:
        best, pick = -1.0, None
        for sub in itertools.permutations(range(model.n_y), n):
            sel = Cs[:, list(sub), :]
            d = np.percentile(np.abs(np.linalg.det(sel)), quantile)
            diag = np.percentile(np.abs(np.prod(sel[:, np.arange(n), np.arange(n)], axis=1)),
                                 quantile)
            score = (d, diag)
            if pick is None or score > best:
                best, pick = score, sub
    else:
        pick, used = [], set()
        for i in range(n):
            q = np.percentile(np.abs(Cs[:, :, i]), quantile, axis=0)
            q[list(used)] = -1
            j = int(np.argmax(q))
            pick.append(j)
            used.add(j)
    return [model.output_names[j] for j in pick]


# --------------------------------------------------------------------------- stage options
@dataclass(frozen=True)
class SelectionOptions(SweepOptions):
    """Options of ``workbench observability select``: a 21-point grid and noise scaling.

    Grid, order, scaling, inputs, samples and backend as in
    :class:`~workbench.observability.SweepOptions`.

    Attributes
    ----------
    relaxation_k : tuple of int
        Solve the convex relaxation (cvxpy) for these k too.
    max_exhaustive : int
        Evaluate every subset for each k with at most this many subsets (>= 0).
    compare : mapping str -> tuple of int (stored as pairs), or None
        Reference sensor sets, label -> sensors; None: the Fig. 2 panels
        (:func:`~workbench.fig2.default_panel_sensors`) as ``"fig2 m=M"``.
    """

    grid: int = ranged(21, 2, why="points per axis")
    scaling: Scaling = "noise"
    relaxation_k: tuple[int, ...] = ranged((), 1)
    max_exhaustive: int = ranged(2000, 0)
    compare: (Mapping[str, tuple[int, ...]] | tuple[tuple[str, tuple[int, ...]], ...]
              | None) = None

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "relaxation_k", tuple(int(k) for k in self.relaxation_k))
        object.__setattr__(self, "max_exhaustive", int(self.max_exhaustive))
        if self.compare is not None:
            items = self.compare.items() if isinstance(self.compare, Mapping) else self.compare
            try:
                pairs = tuple((str(k), tuple(v)) for k, v in items)
            except (TypeError, ValueError):
                pairs = None
            if pairs is None or any(isinstance(i, bool) or not isinstance(i, int | np.integer)
                                    for _, v in pairs for i in v):
                raise ParameterError(received("compare", self.compare,
                                              "labels with sensor sets, e.g. {'fig2': (5, 10)}"))
            object.__setattr__(self, "compare",
                               tuple((k, tuple(int(i) for i in v)) for k, v in pairs))


def run(model, options: SelectionOptions | None = None, *, progress: bool = False
        ) -> SensorSelection:
    """Sensor selection for ``model``: ``workbench observability select`` (writes nothing).

    Save the result with :func:`workbench.report.observability.save`.
    """
    o = options_or_default(options, SelectionOptions)
    compare = ({f"fig2 m={m}": v for m, v in default_panel_sensors(model).items()}
               if o.compare is None else dict(o.compare))
    return select_sensors(model, grid=o.grid, order=o.order, scaling=o.scaling,
                          inputs=o.input_set(model), compare=compare,
                          relaxation_k=o.relaxation_k, max_exhaustive=o.max_exhaustive,
                          backend=o.backend, progress=progress)
