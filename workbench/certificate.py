"""What a gain certificate predicts: a local-rate map, a convergence time, a region of attraction.

The common Lyapunov function V = eᵀPe of a :class:`~workbench.gains.GainDesign` says more
than its worst-case rate α (docs/gains.md, "A certificate that predicts"):

* :func:`rate_map` — the local certified decay rate at every position of the design grid
  (worst over the scenario coordinates and Δ vertices near it, and its mean over the
  phase), and :func:`predicted_time` turns it into the time to reach a
  threshold from an initial error;
* :func:`certified_region` — the largest level set {e : V(e) ≤ c} on which the
  *nonlinear* error dynamics decrease with a stated margin, V̇ ≤ −m·V, verified on a
  dense sample of positions × scenario coordinates × vertices × errors on level-set
  shells (:class:`CertifiedRegion`);
* :func:`run` — both, plus simulations with the real observer (:mod:`workbench.simulation`):
  the simulated convergence time from the start error beside the predicted one, and runs
  started on the boundary of the certified region (:class:`Certificate`).

Everything is SI; :mod:`workbench.report.certificate` draws and tabulates in mm.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import casadi as ca
import numpy as np

from .bulk import evaluate_scenarios, map_columns
from .errors import ModelError, ParameterError, received
from .gainlaws import Gain, check_gain
from .gains import GainDesign
from .io import jsonable
from .options import ranged, validate
from .sampling import grid_points

__all__ = [
    "Schedule", "CertificateOptions", "local_rate", "predicted_time", "rate_map",
    "CertifiedRegion", "certified_region", "Certificate", "certified_gain", "run",
]

Schedule = Literal["reference", "estimate"]


@dataclass(frozen=True)
class CertificateOptions:
    """What :func:`run` samples and simulates (every default is THE default).

    Attributes
    ----------
    enabled : bool
        Whether the design pipeline runs :func:`run` after a feasible gain design
        (``[certificate] enabled = false`` in a design config skips it).
    margin_per_s : float or None
        The region requires V̇ ≤ −margin·V along the nonlinear error dynamics (sampled:
        see ``discrete``), 1/s; None:
        the design's certified α (half the linear certificate's 2α: the error then
        decays at least as e^(−α t / 2) inside the region).
    directions : int
        Error directions per shell (unit vectors of the P-whitened error, evenly spaced on
        the circle for n_x = 2, seeded random plus ± the axes of P otherwise), >= 2.
    shells : int
        Level-set shells, geometrically spaced radii from ``max_radius_m``/30 to
        ``max_radius_m`` (radius = the smallest semi-axis of the ellipse V = c), >= 2.
    refine : int
        Extra shells evenly between the last passing and the first failing shell, >= 0.
    max_radius_m : float or None
        Largest smallest-semi-axis sampled, m (state units); None: the smallest workspace
        span (an error as large as the workspace).
    scenario_samples : int or None
        Check a seeded random subset of this many of the design and validation scenarios
        (positions × r × vertices; the validation set's lie between the design grid's);
        None: all of them.
    discrete : bool
        Check the sampled observer: V(e + T_s ė) ≤ (1 − margin·T_s) V(e), the observer's
        update over one sensing period T_s (its injection T_s·L·(z − h(x̂)) exactly, the
        prediction to first order); False: the continuous-time V̇ ≤ −margin·V.
    sensing_rate_hz : float or None
        1 / T_s, Hz; None: the model's sensing rate (the simulation's default).
    schedule : {"reference", "estimate"}
        Where the observer evaluates its gain: at x̄ (eq. (13), the simulation's default,
        :class:`~workbench.simulation.SimulationOptions`) or at the estimate x̂ = x + e.
    seed : int
        Seed of the scenario subset and of the directions for n_x > 2.
    simulate : bool
        Run the observer (:func:`workbench.simulation.run`) from the start error and from
        the boundary of the certified region.
    scenario : str
        Reference of those runs (a built-in one, see :data:`workbench.references.SCENARIOS`).
    ic_m, xhat0_m : tuple of float or None
        True initial position and initial estimate of the convergence run, m; None: the
        simulation's defaults (the paper's I.C.2 = (−5, 5) mm from (0, 0) mm).
    duration_s : float
        Length of every run, s.
    threshold_m, window_s : float
        Convergence: the trailing ``window_s`` mean of ‖e‖ below ``threshold_m`` (m, s);
        also the threshold of the predicted time.
    boundary_points : int
        Runs started on the boundary of the certified region (evenly in the whitened
        angle), >= 1.
    noise_std_T : float or None
        Sensor noise of the runs, T; None: the model's.
    """

    enabled: bool = True
    margin_per_s: float | None = ranged(None, unit="1/s", gt=0)
    directions: int = ranged(16, 2)
    shells: int = ranged(12, 2)
    refine: int = ranged(4, 0)
    max_radius_m: float | None = ranged(None, unit="m", gt=0)
    scenario_samples: int | None = ranged(8192, 1)
    discrete: bool = True
    sensing_rate_hz: float | None = ranged(None, unit="Hz", gt=0)
    schedule: Schedule = "reference"
    seed: int = ranged(0, 0)
    simulate: bool = True
    scenario: str = "circle"
    ic_m: tuple[float, ...] | None = None
    xhat0_m: tuple[float, ...] = (0.0, 0.0)
    duration_s: float = ranged(4.0, unit="s", gt=0)
    threshold_m: float = ranged(0.5e-3, unit="m", gt=0)
    window_s: float = ranged(0.02, unit="s", gt=0)
    boundary_points: int = ranged(8, 1)
    noise_std_T: float | None = ranged(None, 0, None, "T")

    def __post_init__(self):
        validate(self)
        # the simulation options check the scenario and the initial conditions
        self.simulation_options()

    def simulation_options(self, **over):
        """The :class:`~workbench.simulation.SimulationOptions` of the runs."""
        from .simulation import SimulationOptions

        kw = dict(scenario=self.scenario, ic_m=self.ic_m, xhat0_m=tuple(self.xhat0_m),
                  duration_s=self.duration_s, seeds=1, threshold_m=self.threshold_m,
                  window_s=self.window_s, estimators=("observer",),
                  noise_std_T=self.noise_std_T, schedule=self.schedule,
                  sensing_rate_hz=self.sensing_rate_hz)
        kw.update(over)
        return SimulationOptions(**kw)


# --------------------------------------------------------------------------- prediction
def local_rate(design: GainDesign, x: Sequence[float] | np.ndarray, radius: float | None = None,
               average: int | None = None) -> float | np.ndarray:
    """The certified local decay rate near x, 1/s.

    The smallest α_local over every checked scenario (design, validation and added: all
    scenario coordinates and Δ vertices) whose position lies within ``radius`` of x in every state
    (default: one design-grid step, so that the cell around x is covered by points on
    both sides). With the common P, V̇ ≤ −2 α_k V at every scenario k, so while the
    roller stays near x: ‖e(t)‖ ≤ sqrt(κ(P)) e^(−∫α dt) ‖e(0)‖.

    ``average``: index of a scenario coordinate that sweeps uniformly in time (the
    actuator phase, ``model.scenario_index("phase")``): the worst over the
    other coordinates and the vertices at each of its values, then the mean over its
    values — the rate ∫α dt / t of V over whole turns (the phase is not chosen by an adversary, it
    advances at the actuator's rate).

    ``x`` of shape (n_x,) gives a float; shape (M, n_x) (e.g. every design-grid position,
    the map of :func:`workbench.certificate.rate_map`) gives shape (M,), NaN where no
    checked scenario is near. Vectorised: one reduction per (position, value of the
    averaged coordinate), then one over the neighbourhood of each point.
    """
    pts = np.asarray(x, float)
    single = pts.ndim == 1
    pts = np.atleast_2d(pts)
    checks = [c for c in (design.design, design.validation, design.added) if c is not None]
    if radius is None:
        step = [np.diff(a).min() if len(a) > 1 else np.inf for a in design.design.scenarios.axes]
        near = np.asarray(step, float)
    else:
        near = np.full(pts.shape[1], float(radius))
    worst: dict[float, np.ndarray] = {}
    for c in checks:
        s = c.scenarios
        ip, ir, _ = s.unravel(np.arange(s.n))
        key = np.zeros(s.n) if average is None else np.round(s.r[ir, average], 9)
        keys, ik = np.unique(key, return_inverse=True)
        table = np.full((len(s.positions), len(keys)), np.inf)   # min per (position, key)
        np.minimum.at(table, (ip, ik), c.alpha_local)
        close = np.all(np.abs(s.positions[None] - pts[:, None]) <= near * (1 + 1e-9), axis=2)
        vals = np.where(close[:, :, None], table[None], np.inf).min(axis=1)   # (M, n_keys)
        for j, v in enumerate(keys):
            prev = worst.get(float(v), np.full(len(pts), np.inf))
            worst[float(v)] = np.minimum(prev, vals[:, j])
    table = np.array(list(worst.values())).T if worst else np.full((len(pts), 1), np.inf)
    seen = table != np.inf
    out = np.where(seen.any(axis=1), np.where(seen, table, 0).sum(axis=1)
                   / np.maximum(seen.sum(axis=1), 1), np.nan)
    if single:
        if np.isnan(out[0]):
            raise ParameterError(received("x", pts[0].tolist(),
                                          "a state inside the checked scenario set"))
        return float(out[0])
    return out



def predicted_time(design: GainDesign, x: Sequence[float] | np.ndarray, error0: float,
                   threshold: float = 0.5e-3, average: int | None = None) -> float | np.ndarray:
    """Time the certificate predicts for ‖e‖ to fall from ``error0`` to ``threshold``, s.

    t = ln(sqrt(κ(P)) · error0 / threshold) / α_loc with α_loc = :func:`local_rate` at x
    (``average`` as there; 0 when error0·sqrt(κ) is already below the threshold; inf where
    α_loc ≤ 0: the certificate promises no decay there). Units of ``error0`` and
    ``threshold``: the state's (m for the milli-roller). ``x`` of shape (M, n_x) gives
    shape (M,) (NaN where no checked scenario is near).
    """
    w = np.linalg.eigvalsh(design.P)
    ratio = math.sqrt(w[-1] / w[0]) * float(error0) / float(threshold)
    rate = local_rate(design, x, average=average)
    if ratio <= 1:
        return 0.0 if np.ndim(rate) == 0 else np.where(np.isnan(rate), np.nan, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(np.asarray(rate) > 0, math.log(ratio) / np.asarray(rate), np.inf)
    t = np.where(np.isnan(rate), np.nan, t)
    return float(t) if np.ndim(rate) == 0 else t


# --------------------------------------------------------------------------- the rate map
def rate_map(design: GainDesign, model=None) -> dict[str, np.ndarray]:
    """The local certified decay rate at every design-grid position, 1/s.

    Returns ``{"axes": tuple of the grid axes (m), "worst": (n_1, n_2, ...) worst α_local
    over the scenario coordinates and vertices within one grid step (design and
    validation scenarios, :func:`local_rate`), "phase_mean": the same
    averaged over the phase coordinate (None for a model without one)}``.
    """
    s = design.design.scenarios
    axes = tuple(np.asarray(a, float) for a in s.axes)
    if not axes:
        raise ParameterError(received("design scenarios", "scattered positions",
                                      "a design grid (axes) to map"))
    pts = grid_points(axes)
    shape = tuple(len(a) for a in axes)
    ph = _phase(design, model)
    worst = local_rate(design, pts).reshape(shape)
    mean = None if ph is None else local_rate(design, pts, average=ph).reshape(shape)
    return {"axes": axes, "worst": worst, "phase_mean": mean, "phase_index": ph}


def _phase(design: GainDesign, model) -> int | None:
    if model is not None:
        return model.scenario_index("phase")
    names = design.design.scenarios.definition.get("r_roles") or []
    return names.index("phase") if "phase" in names else None


# --------------------------------------------------------------------------- the region
@dataclass(frozen=True)
class CertifiedRegion:
    """The largest sampled level set of V = eᵀPe on which the nonlinear error decays.

    Attributes
    ----------
    P : ndarray, shape (n_x, n_x)
        The design's Lyapunov matrix, SI (1 / state unit²).
    level : float
        c of the region {e : eᵀPe ≤ c} (0: not even the smallest shell passes).
    radius_min_m, radius_max_m : float
        Its smallest and largest semi-axis, state units (m): the radius along the worst
        and along the best direction.
    margin_per_s : float
        Every sample satisfies V̇ ≤ −margin·V, 1/s.
    shells_m : ndarray, shape (S,)
        Smallest semi-axis of every shell checked (refinement included), m, sorted.
    sampled_max_m : float
        The largest shell sampled, m; ``limited_by_sampling`` when the region reaches it
        (the true region may be larger).
    n_scenarios, n_directions, n_samples : int
        Scenarios (positions × r × vertices), error directions and V̇ evaluations.
    first_failure : dict or None
        The sample that bounds the region: position x, r, vertex, the error e (m) and
        V̇/V there (1/s); None when every shell passed.
    schedule : str
        Where the gain was evaluated (``"reference"``: x̄ = x, eq. (13); ``"estimate"``).
    sensing_period_s : float or None
        T_s of the sampled condition (None: continuous time).
    timing_s : float
    """

    P: np.ndarray
    level: float
    radius_min_m: float
    radius_max_m: float
    margin_per_s: float
    shells_m: np.ndarray
    sampled_max_m: float
    limited_by_sampling: bool
    n_scenarios: int
    n_directions: int
    n_samples: int
    first_failure: dict | None
    schedule: str
    sensing_period_s: float | None = None
    timing_s: float = 0.0

    def problem(self) -> str | None:
        """None when the region holds an error; else one line saying that it is empty
        and where the smallest shell failed (the gain is then certified for no error the
        sampled observer will meet, however small)."""
        if self.level > 0:
            return None
        f = self.first_failure or {}
        where = ""
        if f:
            x = ", ".join(f"{1e3 * v:.3g}" for v in f["x_m"])
            where = (f": at x = ({x}) mm, r = ({', '.join(f'{v:.3g}' for v in f['r'])}), "
                     f"{f['vertex']}, an error of {1e3 * float(np.linalg.norm(f['error_m'])):.3g}"
                     f" mm gives dV/dt / V = {f['vdot_over_v_per_s']:.3g} 1/s")
        sampled = (f" for the update sampled every {1e3 * self.sensing_period_s:.3g} ms"
                   if self.sensing_period_s else "")
        return (f"the certified region of attraction is empty{sampled}: even the smallest "
                f"shell ({1e3 * float(self.shells_m[0]):.3g} mm) does not decay by "
                f"{self.margin_per_s:.3g} 1/s{where}")

    def boundary(self, n: int = 64) -> np.ndarray:
        """n points of the boundary eᵀPe = c in the plane of the first two states
        (other states zero), shape (n, 2), m."""
        P2 = self.P[:2, :2]
        w, V = np.linalg.eigh(P2)
        t = np.linspace(0, 2 * np.pi, n, endpoint=(n > 8))
        circ = np.stack([np.cos(t), np.sin(t)], axis=1)
        return (circ / np.sqrt(w)[None]) @ V.T * math.sqrt(self.level)

    def to_json(self) -> dict:
        return jsonable({
            "level": self.level, "radius_min_mm": self.radius_min_m * 1e3,
            "radius_max_mm": self.radius_max_m * 1e3, "margin_per_s": self.margin_per_s,
            "condition": "dV/dt <= -margin V on every sample (nonlinear f and h; sampled: "
                         "V(e + Ts de/dt) <= (1 - margin Ts) V(e) when sensing_period_s)",
            "P": self.P, "shells_mm": self.shells_m * 1e3,
            "sampled_max_mm": self.sampled_max_m * 1e3,
            "limited_by_sampling": self.limited_by_sampling,
            "n_scenarios": self.n_scenarios, "n_directions": self.n_directions,
            "n_samples": self.n_samples, "first_failure": self.first_failure,
            "schedule": self.schedule, "sensing_period_s": self.sensing_period_s,
            "timing_s": self.timing_s})


def _directions(n_x: int, n: int, seed: int) -> np.ndarray:
    """Unit vectors (n_x, D) of the whitened error."""
    if n_x == 1:
        return np.array([[1.0, -1.0]])
    if n_x == 2:
        t = 2 * np.pi * np.arange(n) / n
        return np.stack([np.cos(t), np.sin(t)])
    rng = np.random.default_rng(seed)
    w = rng.standard_normal((n_x, n))
    return np.hstack([np.eye(n_x), -np.eye(n_x), w / np.linalg.norm(w, axis=0)])


def _scenario_data(model, gain_fn: ca.Function) -> ca.Function:
    """``(x, r, θ_k, θ̄) -> (u_k, ū, vec L(x, ū, θ̄), f(x, u_k, θ_k), h(x, u_k, θ_k))``."""
    x, th = model.x, model.theta
    r = ca.SX.sym("r", model.U.size1_in(1))
    tk = ca.SX.sym("theta_k", model.n_theta)
    uk, ub = model.U(x, r, tk), model.U(x, r, th)
    L = gain_fn(x, ub, th)
    return ca.Function("scenario_data", [x, r, tk, th],
                       [uk, ub, ca.vec(L), model.f(x, uk, tk), model.h(x, uk, tk)])


def _rate_ratio(model, gain_fn: ca.Function, P: np.ndarray, schedule: str,
                Ts: float | None) -> ca.Function:
    """``(x, e, u_k, ū, θ_k, θ̄, vec L, f0, h0) -> V̇/V`` (1/s) of the nonlinear error.

    ė = f(x + e, u_k, θ_k) − f(x, u_k, θ_k) − L·(h(x + e, u_k, θ_k) − h(x, u_k, θ_k)),
    L = L(x̄ = x, ū, θ̄) (``reference``) or L(x + e, ū, θ̄) (``estimate``); with a sensing
    period ``Ts`` the sampled version (V(e + T_s ė) − V(e)) / (T_s V(e)) (eq. (R2)).
    """
    n, m = model.n_x, model.n_y
    x, th = model.x, model.theta
    e = ca.SX.sym("e", n)
    uk = ca.SX.sym("u_k", model.n_u)
    ub = ca.SX.sym("u_bar", model.n_u)
    tk = ca.SX.sym("theta_k", model.n_theta)
    Lv = ca.SX.sym("L", n * m)
    f0 = ca.SX.sym("f0", n)
    h0 = ca.SX.sym("h0", m)
    L = ca.reshape(Lv, n, m) if schedule == "reference" else gain_fn(x + e, ub, th)
    ed = model.f(x + e, uk, tk) - f0 - L @ (model.h(x + e, uk, tk) - h0)
    Pd = ca.DM(P)
    ratio = 2 * ca.dot(e, Pd @ ed) / ca.dot(e, Pd @ e)
    if Ts is not None:  # + T_s ėᵀPė / V: the one-period change of V, per second
        ratio = ratio + Ts * ca.dot(ed, Pd @ ed) / ca.dot(e, Pd @ e)
    return ca.Function("vdot_over_v", [x, e, uk, ub, tk, th, Lv, f0, h0], [ratio])


def certified_region(model, design: GainDesign, options: CertificateOptions | None = None
                     ) -> CertifiedRegion:
    """The largest sampled level set of V = eᵀPe on which V̇ ≤ −m·V (docs/gains.md).

    For each scenario k (position x = x̄, coordinates r, plant vertex θ_k; a seeded subset
    of the design and validation scenarios, ``options.scenario_samples``), each whitened
    direction w and each shell radius ρ, the error e = ρ·sqrt(λ_max(P))·P^(−½)w lies on
    V = ρ²λ_max(P) (an ellipse of smallest semi-axis ρ) and V̇/V = 2eᵀPė / eᵀPe is evaluated with the
    true f and h (:func:`_rate_ratio`). The region is the largest shell such that every
    sample on it and on every smaller shell passes; between the last passing and the
    first failing shell ``options.refine`` more shells are checked.

    Parameters
    ----------
    model : Model
        The model the design was made for (with its output selection or the full one:
        restricted to the design's outputs by :func:`workbench.gainlaws.check_gain`).
    design : GainDesign
        A feasible design.
    options : CertificateOptions, optional

    Returns
    -------
    CertifiedRegion
    """
    t0 = time.perf_counter()
    o = CertificateOptions() if options is None else options
    if not design.feasible:
        raise ParameterError(received("gain design", design.verdict,
                                      "a feasible design (an infeasible one certifies nothing)"))
    model = check_gain(model, design.to_gain())
    margin = float(design.alpha if o.margin_per_s is None else o.margin_per_s)
    if not margin > 0:
        raise ParameterError(received("margin_per_s", margin, "a rate > 0 in 1/s (the "
                                      "design's α is not positive; give margin_per_s)"))
    P = np.asarray(design.P, float)
    n = model.n_x
    # the design and the validation scenarios (positions and r between the design grid's)
    sets = [c.scenarios for c in (design.design, design.validation, design.added)
            if c is not None]
    sizes = np.array([S.n for S in sets])
    pick = np.arange(sizes.sum())
    if o.scenario_samples is not None and o.scenario_samples < sizes.sum():
        pick = np.sort(np.random.default_rng(o.seed).choice(sizes.sum(), o.scenario_samples,
                                                            replace=False))
    which = np.searchsorted(np.cumsum(sizes), pick, side="right")      # set of each pick
    local = pick - np.concatenate([[0], np.cumsum(sizes)])[which]       # index in its set
    data_fn = _scenario_data(model, design.gain_function)
    parts = []
    for i, S in enumerate(sets):
        k = local[which == i]
        if len(k):
            parts.append((*evaluate_scenarios(data_fn, S, k), *S.arrays(k)))
    uk, ub, Lv, f0, h0 = (np.concatenate([p[j] for p in parts]) for j in range(5))
    xs, rs, ths = (np.hstack([p[j] for p in parts]) for j in range(5, 8))
    order = np.concatenate([np.flatnonzero(which == i) for i in range(len(sets))])
    K = len(pick)
    th0 = design.design.scenarios.theta_nominal
    w, V = np.linalg.eigh(P)
    whiten = V @ np.diag(1 / np.sqrt(w)) @ V.T * math.sqrt(w[-1])   # ρ·this·u: min semi-axis ρ
    D = _directions(n, o.directions, o.seed)
    dirs = whiten @ D                                                # (n, D), radius 1 m
    span = np.diff(np.asarray(model.workspace, float), axis=1).ravel()
    rho_max = float(span.min() if o.max_radius_m is None else o.max_radius_m)
    shells = rho_max * np.geomspace(1 / 30, 1, o.shells)
    Ts = None
    if o.discrete:
        # the period the design was certified for (S1), else the model's
        Ts = (1.0 / o.sensing_rate_hz if o.sensing_rate_hz is not None
              else design.sensing_period_s or 1.0 / model.sensor.sensing_rate_hz)
    fn = _rate_ratio(model, design.gain_function, P, o.schedule, Ts)
    nd = dirs.shape[1]

    def worst_on(rhos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """max over directions of V̇/V + margin, shape (K, len(rhos)), and the argmax."""
        E = (dirs[:, None, :] * rhos[None, :, None]).reshape(n, -1)  # (n, R*D), shell-major
        M = E.shape[1]
        out = np.empty((K, len(rhos)))
        arg = np.empty((K, len(rhos)), int)
        step = max(1, 65536 // M)
        for a in range(0, K, step):
            b = min(K, a + step)
            rep = lambda arr, a=a, b=b: np.repeat(arr[a:b].reshape(b - a, -1).T, M, axis=1)  # noqa: E731
            N = (b - a) * M
            vals = map_columns(fn, N, np.repeat(xs[:, a:b], M, axis=1),
                               np.tile(E, (1, b - a)), rep(uk), rep(ub),
                               np.repeat(ths[:, a:b], M, axis=1), th0, rep(Lv), rep(f0),
                               rep(h0)).reshape(b - a, len(rhos), nd)
            vals = np.where(np.isfinite(vals), vals, np.inf)
            out[a:b] = vals.max(axis=2) + margin
            arg[a:b] = vals.argmax(axis=2)
        return out, arg

    viol, arg = worst_on(shells)
    n_samples = K * nd * len(shells)
    bad = (viol > 0).any(axis=0)
    checked = list(shells)
    fail_at = None
    if bad.any():
        j = int(np.argmax(bad))          # first failing shell
        lo = shells[j - 1] if j > 0 else 0.0
        fine = np.linspace(lo, shells[j], o.refine + 2)[1:-1]
        fine = fine[fine > 0]
        if len(fine):
            v2, a2 = worst_on(fine)
            n_samples += K * nd * len(fine)
            checked += list(fine)
            b2 = (v2 > 0).any(axis=0)
            if b2.any():
                jj = int(np.argmax(b2))
                rho = fine[jj - 1] if jj > 0 else lo
                fail_at = (fine[jj], v2[:, jj], a2[:, jj])
            else:
                rho = fine[-1]
                fail_at = (shells[j], viol[:, j], arg[:, j])
        else:
            rho = lo
            fail_at = (shells[j], viol[:, j], arg[:, j])
    else:
        rho = shells[-1]
    first = None
    if fail_at is not None:
        rf, v, a = fail_at
        k = int(np.argmax(v))
        q = int(order[k])                       # the pick it came from
        d = sets[int(which[q])].describe(int(local[q]))
        e = dirs[:, int(a[k])] * rf
        first = {"x_m": d["x"], "r": d["r"], "vertex": d["vertex"], "error_m": e.tolist(),
                 "vdot_over_v_per_s": float(v[k] - margin)}
    level = float(rho ** 2 * w[-1])
    return CertifiedRegion(
        P=P, level=level, radius_min_m=float(rho),
        radius_max_m=float(rho * math.sqrt(w[-1] / w[0])), margin_per_s=margin,
        shells_m=np.sort(np.asarray(checked)), sampled_max_m=float(shells[-1]),
        limited_by_sampling=bool(rho >= shells[-1]), n_scenarios=K, n_directions=nd,
        n_samples=int(n_samples), first_failure=first, schedule=o.schedule,
        sensing_period_s=Ts, timing_s=time.perf_counter() - t0)


# --------------------------------------------------------------------------- everything
@dataclass(frozen=True)
class Certificate:
    """The rate map, the predicted and simulated convergence, the certified region.

    Attributes
    ----------
    options : CertificateOptions
    rates : dict
        :func:`rate_map` (axes m, worst and phase-mean local rates 1/s).
    start_m : ndarray, shape (n_x,)
        True initial state of the convergence run, m.
    initial_error_m : float
        ‖x̂(0) − x(0)‖, m.
    predicted_s, predicted_worst_s : float
        Time to ``options.threshold_m`` from :func:`predicted_time` at the
        start, with the phase-averaged (if the model has a phase) and the worst local rate.
    time_map_s : ndarray
        The predicted time from ``initial_error_m`` at every grid position (phase mean
        where available), s.
    simulated_s : float or None
        The observer's simulated convergence time (``convergence_s`` with the threshold
        and window of the options), s; nan: it did not converge; None: not simulated.
    region : CertifiedRegion
    boundary_errors_m : ndarray, shape (B, n_x)
        Initial errors of the runs started on the region's boundary, m.
    boundary_converged : ndarray of bool, shape (B,)
    boundary_final_error_m : ndarray, shape (B,)
        Mean ‖e‖ over the last 10 % of those runs, m.
    boundary_max_level : ndarray, shape (B,)
        max over each run of V(e(t)) / c (≤ 1: the error stayed in the region).
    timings : dict
    note : str or None
        Why the runs were not simulated (a model without a planar reference), if so.
    design : GainDesign or None
        The design this certifies (what its figures draw: state names and units, α); not
        part of :meth:`to_json`.
    """

    options: CertificateOptions
    rates: dict
    start_m: np.ndarray
    initial_error_m: float
    predicted_s: float
    predicted_worst_s: float
    time_map_s: np.ndarray
    simulated_s: float | None
    region: CertifiedRegion
    boundary_errors_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    boundary_converged: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    boundary_final_error_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    boundary_max_level: np.ndarray = field(default_factory=lambda: np.zeros(0))
    timings: dict = field(default_factory=dict)
    note: str | None = None
    design: GainDesign | None = field(default=None, repr=False, compare=False)

    @property
    def prediction_ratio(self) -> float | None:
        """predicted / simulated convergence time (None: not simulated or not converged)."""
        if self.simulated_s is None or not np.isfinite(self.simulated_s) or self.simulated_s <= 0:
            return None
        return self.predicted_s / self.simulated_s

    def to_json(self) -> dict:
        o = self.options
        r = self.rates
        return jsonable({
            "rate_map": {"axes_mm": [a * 1e3 for a in r["axes"]], "worst_per_s": r["worst"],
                         "phase_mean_per_s": r["phase_mean"],
                         "meaning": "local certified decay rate of V = e^T P e, worst over the "
                                    "scenario coordinates and vertices within one design-grid "
                                    "step (phase mean: averaged over the phase)"},
            "prediction": {"start_mm": self.start_m * 1e3,
                           "xhat0_mm": [v * 1e3 for v in o.xhat0_m],
                           "initial_error_mm": self.initial_error_m * 1e3,
                           "threshold_mm": o.threshold_m * 1e3,
                           "predicted_s": self.predicted_s,
                           "predicted_worst_s": self.predicted_worst_s,
                           "simulated_s": self.simulated_s,
                           "ratio_predicted_over_simulated": self.prediction_ratio,
                           "scenario": o.scenario, "duration_s": o.duration_s},
            "region": self.region.to_json(),
            "boundary_runs": {"initial_error_mm": self.boundary_errors_m * 1e3,
                              "converged": self.boundary_converged,
                              "final_error_mm": self.boundary_final_error_m * 1e3,
                              "max_level_ratio": self.boundary_max_level},
            "timings_s": self.timings, "note": self.note,
        })


def run(model, design: GainDesign, options: CertificateOptions | None = None, *,
        progress: bool = False) -> Certificate:
    """The certificate stage: the rate map, the predicted vs simulated convergence and the
    certified region of attraction of a feasible ``design`` (a frozen :class:`Certificate`,
    in memory; :mod:`workbench.report.certificate` draws it).

    The convergence run is :func:`workbench.simulation.run` with the observer alone
    (``options.simulation_options()``); the boundary runs start the observer at
    x̂(0) = x(0) + e_j on the same plant and noise for ``options.boundary_points`` errors
    e_j on V(e) = c (the observer's error, not only the start, must then converge).
    """
    from . import metrics as mt
    from . import plant as pl
    from . import references as refs
    from . import simulation as sim
    from .estimators import build_estimators, run_estimator

    o = CertificateOptions() if options is None else options
    t0 = time.perf_counter()
    timings = {}
    model = check_gain(model, design.to_gain())
    rates = rate_map(design, model)
    ph = rates["phase_index"]
    so = o.simulation_options().for_model(model)
    note = None
    try:
        x0 = sim.build_reference(model, so).xbar[0]
        simulate = o.simulate
    except ModelError as exc:  # no planar reference for this model: predict, do not simulate
        x0 = refs.planar_state(model, so.ic_m or sim.DEFAULT_IC_M)[0]
        simulate, note = False, f"not simulated: {exc}"
    xh0 = model.workspace.mean(axis=1).copy()
    xh0[:2] = so.xhat0_m
    e0 = float(np.linalg.norm(xh0 - x0))
    pts = grid_points(rates["axes"])
    tmap = predicted_time(design, pts, e0, o.threshold_m, average=ph).reshape(
        rates["worst"].shape)
    pred = predicted_time(design, x0, e0, o.threshold_m, average=ph)
    pred_w = predicted_time(design, x0, e0, o.threshold_m)
    timings["rate_map"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    region = certified_region(model, design, o)
    timings["region"] = time.perf_counter() - t1
    simulated = None
    extra = {}
    if simulate:
        t2 = time.perf_counter()
        gain = design.to_gain()
        res = sim.run(model, gain, so)
        met = res.metrics["observer"][0]
        simulated = float(met.convergence_s) if met.converged else math.nan
        B = o.boundary_points
        if region.level > 0 and model.n_x >= 2:
            ang = 2 * np.pi * (np.arange(B) + 0.5) / B
            w, V = np.linalg.eigh(region.P)
            u = np.zeros((model.n_x, B))
            u[0], u[1] = np.cos(ang), np.sin(ang)
            errs = (V @ np.diag(1 / np.sqrt(w)) @ V.T @ u).T * math.sqrt(region.level)
            plant = res.plant
            est = build_estimators(model, gain, plant.Ts, plant.seg_dt.shape[1],
                                   so.estimator_options)
            z = pl.measure(plant, so.sensors, so.seed0)
            var = pl.measurement_variance(so.sensors)
            starts = plant.x[0][:, None] + errs.T
            X = run_estimator(est, "observer", plant, z, starts, var)    # (B, K, n_x)
            E = X - plant.x[None]
            en = np.linalg.norm(E, axis=2)
            last = max(1, en.shape[1] // 10)
            k = mt.convergence_index(en, plant.sensing_rate, so.metric_options)
            fin = en[:, -last:].mean(axis=1)
            lev = np.einsum("bki,ij,bkj->bk", E, region.P, E).max(axis=1) / region.level
            extra = {"boundary_errors_m": errs, "boundary_converged":
                     (k < en.shape[1]) & (fin < o.threshold_m),
                     "boundary_final_error_m": fin, "boundary_max_level": lev}
        timings["simulation"] = time.perf_counter() - t2
    timings["total"] = time.perf_counter() - t0
    return Certificate(o, rates, np.asarray(x0, float), e0, float(pred), float(pred_w),
                       tmap, simulated, region, timings=timings, note=note, design=design,
                       **extra)


def certified_gain(design: GainDesign, certificate: Certificate | None = None) -> Gain:
    """The gain of a feasible ``design`` (:meth:`GainDesign.to_gain`) whose record also
    carries ``certificate`` (``info["certificate"]``, as ``gains.json`` does): what
    :func:`workbench.simulation.certified_region_of` and the generated ``gain/gains.json``
    read. None: the design's gain as it is."""
    gain = design.to_gain()
    if certificate is None:
        return gain
    return replace(gain, info={**gain.info, "certificate": certificate.to_json()})
